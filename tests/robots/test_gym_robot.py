"""A Gymnasium environment as a lab robot: seeded resets, clipped actions, the card's cost or the reward,
noise on the observation only, termination, truncation and violations ending a trial, MuJoCo geometry."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

from robots.base import SimulationDiverged
from robots.registry import make_robot
from robots.user.gym import MAX_SEED, GymRobot
from robots.user.gym_facts import complete_config
from schemas.messages import RolloutJob
from schemas.specs import RandomPolicySpec, TaskConfig, TrialSpec
from schemas.user_robots import GymRobotConfig, NamedConstraint, UserSuccess, UserTask
from tests.helpers.gym_envs import register_point
from workers.monitoring.sim import GeomScene
from workers.sim.rollout import run_rollout, trial_generators


def gym(env_id: str, *tasks: UserTask, **fields: object) -> GymRobotConfig:
    raw: dict[str, object] = {"env_id": env_id, **fields}
    if tasks:
        raw["tasks"] = list(tasks)
    return complete_config(GymRobotConfig.model_validate(raw))


REWARD = UserTask(name="task", start="reset", cost="reward", success=UserSuccess(return_above=20.0))


def test_reset_is_the_environments_seeded_from_the_trial() -> None:
    robot = GymRobot(gym("InvertedPendulum-v5", REWARD), TaskConfig(name="task", duration_s=1.0))
    env = gymnasium.make("InvertedPendulum-v5")
    for seed in (0, 1, 2):
        expected, _ = env.reset(seed=int(np.random.default_rng(seed).integers(0, MAX_SEED)))
        np.testing.assert_array_equal(robot.reset(np.random.default_rng(seed)), expected)


def test_a_mujoco_environment_is_the_robots_model_and_its_reward_the_cost() -> None:
    robot = make_robot(gym("InvertedPendulum-v5", REWARD), TaskConfig(name="task", duration_s=2.0))
    assert isinstance(robot, GymRobot) and robot.mujoco_env
    assert robot.model is robot.env.unwrapped.model and robot.data is robot.env.unwrapped.data
    assert robot.substeps == 2 and robot.model.opt.timestep * robot.substeps == pytest.approx(robot.dt)
    scene = GeomScene(robot.model)
    assert scene.geoms and scene.dynamic  # the worker streams the environment's own geometry
    robot.reset(np.random.default_rng(0))
    _, cost, done = robot.step(np.array([10.0]))
    np.testing.assert_array_equal(robot.data.ctrl, [3.0])  # clipped to the card's bounds, the env's ctrlrange
    assert cost == -1.0 and not done  # InvertedPendulum pays 1 per step upright
    costs = [cost]
    while not done:
        _, cost, done = robot.step(np.array([3.0]))  # full push: the pole falls
        costs.append(cost)
    assert robot.ended == "terminated" and robot.terminated and not robot.violated
    assert robot.step(np.array([0.0]))[1:] == (0.0, True)  # after the end: held, at no cost
    history = np.zeros((len(costs), robot.state_dim))
    assert robot.success(history) == (-sum(costs) >= 20.0)


def test_truncation_ends_the_trial() -> None:
    cfg = gym("Pendulum-v1", UserTask(name="up", start="reset", target={"cos_theta": 1.0}),
              kwargs={"max_episode_steps": 5}, states=[{"name": n} for n in ("cos_theta", "sin_theta", "theta_dot")])
    job = RolloutJob(experiment_id="g", trial_index=0, robot=cfg, task=TaskConfig(name="up", duration_s=2.0),
                     trial=TrialSpec(policy=RandomPolicySpec(), seed=3))
    traj = run_rollout(job)
    assert traj.result.steps == 5 and traj.result.failure_reason is None  # 40 steps asked, the env's limit is 5
    assert traj.result.ended == "truncated" and not traj.result.violated
    robot = make_robot(cfg, job.task)
    robot.reset(trial_generators(3)[0])
    for a in traj.actions:
        robot.step(a)
    assert isinstance(robot, GymRobot) and robot.ended == "truncated"


def test_a_constraint_of_the_card_ends_the_trial_as_a_violation() -> None:
    wall = UserTask(name="task", start="reset", cost="reward",
                    constraints=[NamedConstraint(coeffs={"obs_0": 1.0}, upper=0.05)])
    job = RolloutJob(experiment_id="g", trial_index=0, robot=gym("InvertedPendulum-v5", wall),
                     task=TaskConfig(name="task", duration_s=2.0),
                     trial=TrialSpec(policy={"kind": "linear", "weights": [[0, 0, 0, 0]], "bias": [3.0]}, seed=1))
    traj = run_rollout(job)
    r = traj.result
    assert r.violated and r.violation_step is not None and r.steps == r.violation_step < 50 and not r.success
    assert r.ended is None  # a violation says so itself
    assert traj.states[r.steps, 0] > 0.05 >= traj.states[r.steps - 1, 0]  # the cart passed x = 0.05 there


def test_a_terminated_episode_says_so_in_the_result() -> None:
    push = {"kind": "linear", "weights": [[0, 0, 0, 0]], "bias": [3.0]}
    job = RolloutJob(experiment_id="g", trial_index=0, robot=gym("InvertedPendulum-v5", REWARD),
                     task=TaskConfig(name="task", duration_s=2.0), trial=TrialSpec(policy=push, seed=1))
    r = run_rollout(job).result
    assert r.ended == "terminated" and r.steps < 50 and not r.violated and r.total_cost == -(r.steps - 1)
    hold = {"kind": "linear", "weights": [[1.45, 10.8, -0.8, 2.1]]}  # a balancing feedback
    r = run_rollout(job.model_copy(update={"trial": TrialSpec(policy=hold, seed=1)})).result
    assert r.ended is None and r.steps == 50 and r.total_cost == -50 and r.success  # return 50 >= 20


def test_noise_is_drawn_from_the_trial_and_only_on_the_observation() -> None:
    task = TaskConfig(name="swingup", duration_s=1.0)
    clean, noisy = make_robot(GymRobotConfig(), task), make_robot(GymRobotConfig(noise_std=0.05), task)
    first = noisy.reset(np.random.default_rng(4))
    clean.reset(np.random.default_rng(4))
    assert not np.array_equal(first, clean.state)
    np.testing.assert_array_equal(noisy.state, clean.state)  # the same episode under the noise
    for _ in range(10):
        obs, cost, _ = noisy.step(np.array([1.0]))
        clean.step(np.array([1.0]))
        np.testing.assert_array_equal(noisy.state, clean.state)
        assert 0 < np.max(np.abs(obs - noisy.state)) < 0.3
        assert cost == pytest.approx(noisy.cost(obs))  # the cost is of what the robot observed


def test_a_non_finite_observation_is_a_diverged_simulation() -> None:
    env_id = register_point("nan", nan_at=3)
    robot = make_robot(gym(env_id), TaskConfig(name="task", duration_s=1.0))
    robot.reset(np.random.default_rng(0))
    robot.step(np.zeros(2))
    robot.step(np.zeros(2))
    with pytest.raises(SimulationDiverged, match="non-finite observation"):
        robot.step(np.zeros(2))
    job = RolloutJob(experiment_id="g", trial_index=0, robot=gym(env_id), task=TaskConfig(name="task", duration_s=1),
                     trial=TrialSpec(policy=RandomPolicySpec(), seed=0))
    r = run_rollout(job).result
    assert r.steps == 2 and r.failure_reason is not None
    assert r.failure_reason.startswith("simulation diverged at step 2")


def test_the_card_must_fit_the_environment() -> None:
    with pytest.raises(ValueError, match="spaces are"):
        GymRobot(GymRobotConfig(env_id="InvertedPendulum-v5", states=[{"name": "a"}], actions=[
            {"name": "u", "low": -1, "high": 1}], dt=0.04), TaskConfig(name="task"))
    with pytest.raises(ValueError, match="not available"):
        GymRobot(GymRobotConfig(), TaskConfig(name="task"))


def test_repeat_holds_the_action_and_sums_the_rewards() -> None:
    once = GymRobot(gym("Pendulum-v1", REWARD), TaskConfig(name="task", duration_s=1.0))
    twice = GymRobot(gym("Pendulum-v1", REWARD, repeat=2), TaskConfig(name="task", duration_s=1.0))
    assert twice.dt == pytest.approx(2 * once.dt) == pytest.approx(0.1) and twice.steps == 10
    np.testing.assert_array_equal(once.reset(np.random.default_rng(4)), twice.reset(np.random.default_rng(4)))
    a = np.array([1.5])
    first, second = once.step(a), once.step(a)
    both = twice.step(a)
    np.testing.assert_array_equal(both[0], second[0])  # the state after two environment steps
    assert both[1] == pytest.approx(first[1] + second[1], abs=1e-12)  # the rewards of both, as one cost


def test_the_planning_start_of_a_reset_is_its_moment_fit() -> None:
    from robots.cards import card_for

    cfg = gym("Pendulum-v1", UserTask(name="swingup", start="reset", target={"obs_0": 1.0}, weights={"obs_0": 1.0}))
    assert cfg.reset_start is not None
    mean, std = card_for(cfg).start_vectors("swingup")  # type: ignore[misc]
    # theta ~ U[-pi, pi], theta_dot ~ U[-1, 1]: cos and sin have std 1/sqrt(2), the rate 1/sqrt(3) (256 resets).
    assert np.allclose(std, [0.5**0.5, 0.5**0.5, (1 / 3) ** 0.5], atol=0.06)
    assert np.allclose(mean, 0.0, atol=0.15)  # the standard error of 256 draws is about 0.04
    assert gym("Pendulum-v1", UserTask(name="swingup", start="reset", target={"obs_0": 1.0}, weights={"obs_0": 1.0})
               ) == cfg  # the same resets on every host: the same card


def test_a_fall_on_a_saturating_task_is_charged_the_steps_it_cut_off() -> None:
    balance = UserTask(name="balance", start="reset", target={}, weights={"obs_0": 1.0, "obs_1": 4.0})
    push = {"kind": "linear", "weights": [[0, 0, 0, 0]], "bias": [3.0]}
    job = RolloutJob(experiment_id="g", trial_index=0, robot=gym("InvertedPendulum-v5", balance),
                     task=TaskConfig(name="balance", duration_s=2.0, cost_width=0.5),
                     trial=TrialSpec(policy=push, seed=1))
    traj = run_rollout(job)
    r = traj.result
    assert r.ended == "terminated" and r.steps < 50
    robot = make_robot(job.robot, job.task)
    seen = traj.states[1: r.steps + 1]
    state_costs = robot.task.costs(seen)  # type: ignore[attr-defined]
    # The steps the fall cut off cost 1 each (the saturating cost's most), added to the last step's cost.
    assert r.total_cost == pytest.approx(float(state_costs.sum()) + (50 - r.steps), abs=1e-9)
    assert traj.costs[-1] == pytest.approx(float(state_costs[-1]) + (50 - r.steps), abs=1e-9)
    assert r.total_cost > 50 - r.steps  # never cheaper than holding on at any cost below 1
