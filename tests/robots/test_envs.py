"""Gymnasium environments: registration on import of ``robots``, the env checker, episode semantics."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import robots
from robots.biped.task import FALL_PENALTY, SURVIVAL_REWARD
from robots.envs import ENV_IDS, RobotEnv

IDS = ["gplab/CartPole-v0", "gplab/Arm-v0", "gplab/Biped-v0"]


def test_registered_on_import() -> None:
    assert set(IDS) == set(ENV_IDS.values())
    for env_id in IDS:
        assert env_id in gymnasium.registry
    robots.register_envs()  # idempotent


@pytest.mark.parametrize("env_id", IDS)
def test_env_checker(env_id: str) -> None:
    env = gymnasium.make(env_id)
    with warnings.catch_warnings():
        # Gymnasium advises normalised, bounded spaces; these are physical units and states on purpose.
        warnings.filterwarnings("ignore", message=".*(recommend using a symmetric|infinity).*")
        check_env(env.unwrapped, skip_render_check=True)
    assert env.observation_space.dtype == np.float64 and env.action_space.dtype == np.float64
    env.close()


@pytest.mark.parametrize("env_id", IDS)
def test_episode_matches_the_robot(env_id: str) -> None:
    env = gymnasium.make(env_id).unwrapped
    assert isinstance(env, RobotEnv)
    obs, info = env.reset(seed=3)
    assert obs.shape == env.observation_space.shape and info["t"] == 0.0
    again, _ = env.reset(seed=3)
    np.testing.assert_array_equal(obs, again)
    env.action_space.seed(0)
    rewards, steps, done = [], 0, False
    while not done:
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert reward == -info["cost"] and np.all(np.isfinite(obs))
        rewards.append(reward)
        steps += 1
        done = terminated or truncated
    robot = env.robot
    assert steps == robot.steps or terminated
    assert truncated != terminated


def test_options_and_biped_fall_terminates() -> None:
    env = gymnasium.make("gplab/Biped-v0", robot_config={"max_torque": 5.0},
                         task={"name": "walk", "duration_s": 5.0}).unwrapped
    assert isinstance(env, RobotEnv)
    assert env.robot.config.max_torque == 5.0 and env.robot.steps == 250
    np.testing.assert_array_equal(env.action_space.high, [5.0] * 4)
    obs0, _ = env.reset(seed=0)
    total, terminated, truncated, info, steps = 0.0, False, False, {}, 0
    while not (terminated or truncated):
        obs, reward, terminated, truncated, info = env.step(np.zeros(4))  # limp: it falls
        total += reward
        steps += 1
    assert terminated and not truncated and info["t"] < 5.0
    survived = (steps - 1) * env.robot.dt  # the steps before the falling one
    assert -total == pytest.approx(-(obs[0] - obs0[0]) - SURVIVAL_REWARD * survived + FALL_PENALTY)


def test_arm_defaults() -> None:
    env = gymnasium.make("gplab/Arm-v0", task={"name": "reach", "duration_s": 1.0}).unwrapped
    assert isinstance(env, RobotEnv)
    assert env.robot.name == "arm" and env.robot.steps == 20
