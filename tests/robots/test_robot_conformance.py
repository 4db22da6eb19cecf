"""Conformance of every registered robot on every task (dm_control style): one test suite, all robots.

Each robot must keep finite float64 states, respect its action bounds, give the same trajectory for
the same seed, randomise its initial state, keep noise off the physics, refuse misuse, score its
target as a success, and survive the platform path: a ``run_rollout`` result written to MCAP with
``write_trial_mcap`` reads back unchanged.
"""

from __future__ import annotations

import numpy as np
import pytest

from robots.base import Robot
from robots.cards import card_for, default_card
from robots.registry import get_robot, make_robot, register_robot, robot_names
from schemas.messages import RolloutJob
from schemas.specs import RandomPolicySpec, TaskConfig, TrialSpec
from workers.recording import read_trial_mcap, write_trial_mcap
from workers.sim.rollout import run_rollout, trial_generators

CASES = [(name, task) for name in robot_names() for task in get_robot(name).tasks]


def build(name: str, task: str, **overrides: float) -> Robot:
    cls = get_robot(name)
    return make_robot(cls.config_type(**overrides), TaskConfig(name=task, duration_s=2.0))


def rollout(robot: Robot, seed: int, actions: np.ndarray) -> np.ndarray:
    states = [robot.reset(np.random.default_rng(seed))]
    states += [robot.step(a)[0] for a in actions]
    return np.array(states)


def random_actions(robot: Robot, n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(robot.action_low, robot.action_high, size=(n, robot.action_dim))


def test_registry() -> None:
    assert {"cartpole", "arm", "biped"} <= set(robot_names())
    with pytest.raises(KeyError, match="unknown robot"):
        get_robot("toaster")
    with pytest.raises(ValueError, match="already registered"):

        class Impostor(get_robot("cartpole")):  # type: ignore[misc]
            pass

        register_robot(Impostor)


@pytest.mark.parametrize(("name", "task"), CASES)
def test_dimensions_and_bounds(name: str, task: str) -> None:
    robot = build(name, task)
    assert robot.config_type().name == name
    info = default_card(name)  # the card: the one place the robot's facts are written down
    assert robot.card == card_for(robot.config) == info and (robot.state_dim, robot.action_dim) == (
        info.state_dim, info.action_dim)
    assert (robot.state_names, robot.action_names, robot.angle_indices) == (
        info.state_names, info.action_names, info.angle_indices)
    assert (tuple(robot.action_low), tuple(robot.action_high), robot.dt) == (info.action_low, info.action_high, info.dt)
    assert task in info.task_names
    assert len(robot.state_names) == robot.state_dim and len(robot.action_names) == robot.action_dim
    assert all(0 <= i < robot.state_dim for i in robot.angle_indices)
    assert robot.action_low.shape == robot.action_high.shape == (robot.action_dim,)
    assert np.all(robot.action_low < robot.action_high)
    assert robot.target.shape == (robot.state_dim,)
    assert robot.dt > 0 and robot.substeps >= 1 and robot.steps == round(2.0 / robot.dt)
    assert robot.model.opt.timestep == pytest.approx(robot.dt / robot.substeps)
    assert robot.data.qpos.shape == (robot.model.nq,)


@pytest.mark.parametrize(("name", "task"), CASES)
def test_states_are_finite_float64(name: str, task: str) -> None:
    robot = build(name, task)
    states = rollout(robot, 1, random_actions(robot, 40, 1))
    assert states.dtype == np.float64 and states.shape == (41, robot.state_dim)
    assert np.all(np.isfinite(states))
    assert robot.state.dtype == np.float64


@pytest.mark.parametrize(("name", "task"), CASES)
def test_same_seed_same_trajectory(name: str, task: str) -> None:
    robot = build(name, task, noise_std=0.01)
    actions = random_actions(robot, 15, 9)
    a, b = rollout(robot, 3, actions), rollout(build(name, task, noise_std=0.01), 3, actions)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, rollout(robot, 4, actions))


@pytest.mark.parametrize(("name", "task"), CASES)
def test_initial_state_is_randomised(name: str, task: str) -> None:
    robot = build(name, task)
    starts = np.array([robot.reset(np.random.default_rng(s)) for s in range(20)])
    assert len({s.tobytes() for s in starts}) == len(starts)  # every seed gives its own start
    assert np.count_nonzero(starts.std(0) > 0) >= robot.state_dim // 2  # most dimensions vary
    assert np.all(np.abs(starts.mean(0) - robot.target) < 10)  # sanity: finite, near the workspace


@pytest.mark.parametrize(("name", "task"), CASES)
def test_actions_are_clipped_to_bounds(name: str, task: str) -> None:
    robot = build(name, task)
    n = 10
    huge = np.tile(robot.action_high * 100.0, (n, 1))
    at_bound = np.tile(robot.action_high, (n, 1))
    np.testing.assert_array_equal(rollout(robot, 0, huge), rollout(robot, 0, at_bound))
    robot.reset(np.random.default_rng(0))
    robot.step(robot.action_low * 50.0)
    np.testing.assert_array_equal(applied(robot), robot.action_low)
    np.testing.assert_array_equal(robot.clip_action(robot.action_high * 3), robot.action_high)
    if robot.model.nu:
        np.testing.assert_allclose(robot.model.actuator_ctrlrange,
                                   np.column_stack([robot.action_low, robot.action_high]))


def applied(robot: Robot) -> np.ndarray:
    """The action the physics got: MuJoCo's ``ctrl``, or the one a robot without actuators in its model (a
    Gymnasium environment that is not MuJoCo's) sent to its environment."""
    if robot.model.nu:
        return np.asarray(robot.data.ctrl)
    return np.asarray(robot.last_action)  # type: ignore[attr-defined]


@pytest.mark.parametrize(("name", "task"), CASES)
def test_noise_only_on_the_observation(name: str, task: str) -> None:
    clean, noisy = build(name, task), build(name, task, noise_std=0.05)
    actions = random_actions(clean, 10, 2)
    rng_clean, rng_noisy = np.random.default_rng(7), np.random.default_rng(7)
    clean.reset(rng_clean)
    noisy.reset(rng_noisy)
    for a in actions:
        obs, _, _ = noisy.step(a)
        clean.step(a)
        # The initial state draw is the same; the physics never sees the noise.
        np.testing.assert_allclose(noisy.state, clean.state, atol=0, rtol=0)
        assert not np.allclose(obs, noisy.state)
        assert np.max(np.abs(obs - noisy.state)) < 0.05 * 6


@pytest.mark.parametrize(("name", "task"), CASES)
def test_misuse_is_refused(name: str, task: str) -> None:
    robot = build(name, task)
    with pytest.raises(RuntimeError, match="reset"):
        robot.step(np.zeros(robot.action_dim))
    robot.reset(np.random.default_rng(0))
    with pytest.raises(ValueError, match="finite"):
        robot.step(np.full(robot.action_dim, np.nan))
    with pytest.raises(ValueError, match="entries"):
        robot.step(np.zeros(robot.action_dim + 1))
    with pytest.raises(ValueError, match="entries"):
        robot.set_state(np.zeros(robot.state_dim + 1))


@pytest.mark.parametrize(("name", "task"), CASES)
def test_cost_and_success_at_target(name: str, task: str) -> None:
    robot = build(name, task)
    assert robot.cost(robot.target) == pytest.approx(0.0, abs=1e-12)
    assert robot.success(np.tile(robot.target, (20, 1)))
    robot.reset(np.random.default_rng(0))
    assert np.isfinite(robot.cost(robot.state))
    assert not robot.terminated


@pytest.mark.parametrize(("name", "task"), CASES)
def test_step_costs_add_up_to_the_rollout_total(name: str, task: str) -> None:
    job = job_for(name, task, seed=5, policy=RandomPolicySpec())
    traj = run_rollout(job)
    robot = make_robot(job.robot, job.task)
    robot.reset(trial_generators(job.trial.seed)[0])
    costs = []
    for k, a in enumerate(traj.actions):  # replay: same generator, same actions, same observations and costs
        obs, cost, terminated = robot.step(a)
        np.testing.assert_array_equal(obs, traj.states[k + 1])
        assert terminated == robot.terminated
        costs.append(cost)
    np.testing.assert_array_equal(costs, traj.costs)
    assert traj.result.total_cost == pytest.approx(float(np.sum(costs)), abs=1e-12)


def job_for(name: str, task: str, *, seed: int, policy: object) -> RolloutJob:
    cls = get_robot(name)
    return RolloutJob(experiment_id="conformance", trial_index=3, robot=cls.config_type(noise_std=0.01),
                      task=TaskConfig(name=task, duration_s=1.0), trial=TrialSpec(policy=policy, seed=seed))


@pytest.mark.parametrize(("name", "task"), CASES)
def test_mcap_round_trip(name: str, task: str) -> None:
    job = job_for(name, task, seed=11, policy=RandomPolicySpec())
    traj = run_rollout(job)
    assert traj.result.failure_reason is None
    recorded = read_trial_mcap(write_trial_mcap(job, traj))
    back = recorded.trajectory
    assert not recorded.recovered
    np.testing.assert_array_equal(back.states, traj.states)
    np.testing.assert_array_equal(back.actions, traj.actions)
    np.testing.assert_array_equal(back.costs, traj.costs)
    assert back.result == traj.result and back.dt == traj.dt and back.state_names == traj.state_names
    back = recorded
    assert back.info is not None and back.info.robot == job.robot and back.info.task == job.task
    assert back.info.state_names == list(get_robot(name).state_names)
    assert back.info.action_names == list(get_robot(name).action_names)
