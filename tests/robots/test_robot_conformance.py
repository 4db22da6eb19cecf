"""Conformance of every registered robot on every task (dm_control style): one test suite, all robots."""

from __future__ import annotations

import numpy as np
import pytest

from robots.base import Robot
from robots.registry import get_robot, make_robot, register_robot, robot_names
from schemas.specs import ROBOT_DIMS, TaskConfig

CASES = [(name, task) for name in robot_names() for task in get_robot(name).tasks]


def build(name: str, task: str, **overrides: float) -> Robot:
    cls = get_robot(name)
    return make_robot(cls.config_type(**overrides), TaskConfig(name=task, duration_s=2.0))


def rollout(robot: Robot, seed: int, actions: np.ndarray) -> np.ndarray:
    states = [robot.reset(np.random.default_rng(seed))]
    states += [robot.step(a) for a in actions]
    return np.array(states)


def test_registry() -> None:
    assert "cartpole" in robot_names()
    with pytest.raises(KeyError, match="unknown robot"):
        get_robot("toaster")
    with pytest.raises(ValueError, match="already registered"):

        class Impostor(get_robot("cartpole")):  # type: ignore[misc]
            pass

        register_robot(Impostor)


@pytest.mark.parametrize(("name", "task"), CASES)
def test_dimensions_and_bounds(name: str, task: str) -> None:
    robot = build(name, task)
    assert (robot.state_dim, robot.action_dim) == ROBOT_DIMS[name]
    assert len(robot.state_names) == robot.state_dim and len(robot.action_names) == robot.action_dim
    assert all(0 <= i < robot.state_dim for i in robot.angle_indices)
    assert robot.action_low.shape == robot.action_high.shape == (robot.action_dim,)
    assert np.all(robot.action_low < robot.action_high)
    assert robot.target.shape == (robot.state_dim,)
    assert robot.dt > 0 and robot.substeps >= 1 and robot.steps == round(2.0 / robot.dt)
    assert robot.model.opt.timestep == pytest.approx(robot.dt / robot.substeps)
    assert robot.data.qpos.shape == (robot.model.nq,)


@pytest.mark.parametrize(("name", "task"), CASES)
def test_same_seed_same_trajectory(name: str, task: str) -> None:
    robot = build(name, task, noise_std=0.01)
    actions = np.random.default_rng(9).uniform(robot.action_low, robot.action_high, size=(15, robot.action_dim))
    a, b = rollout(robot, 3, actions), rollout(build(name, task, noise_std=0.01), 3, actions)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, rollout(robot, 4, actions))


@pytest.mark.parametrize(("name", "task"), CASES)
def test_initial_state_is_randomised(name: str, task: str) -> None:
    robot = build(name, task)
    starts = np.array([robot.reset(np.random.default_rng(s)) for s in range(20)])
    assert np.all(starts.std(0) > 0)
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
    np.testing.assert_array_equal(robot.data.ctrl, robot.action_low)
    np.testing.assert_array_equal(robot.clip_action(robot.action_high * 3), robot.action_high)


@pytest.mark.parametrize(("name", "task"), CASES)
def test_noise_only_on_the_observation(name: str, task: str) -> None:
    clean, noisy = build(name, task), build(name, task, noise_std=0.05)
    actions = np.random.default_rng(2).uniform(clean.action_low, clean.action_high, size=(10, clean.action_dim))
    rng_clean, rng_noisy = np.random.default_rng(7), np.random.default_rng(7)
    clean.reset(rng_clean)
    noisy.reset(rng_noisy)
    for a in actions:
        obs = noisy.step(a)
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


@pytest.mark.parametrize(("name", "task"), CASES)
def test_cost_and_success_at_target(name: str, task: str) -> None:
    robot = build(name, task)
    assert robot.cost(robot.target) == pytest.approx(0.0, abs=1e-12)
    assert robot.success(np.tile(robot.target, (20, 1)))
    robot.reset(np.random.default_rng(0))
    assert 0.0 <= robot.cost(robot.state) <= 1.0
