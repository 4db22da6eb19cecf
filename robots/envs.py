"""Gymnasium environments around the robots, for users who want them outside the platform.

Importing :mod:`robots` after Gymnasium (or this module, or calling :func:`robots.register_envs`) registers one
environment per robot with Gymnasium, by entry-point string (MuJoCo loads when an environment is made)::

    import gymnasium, robots
    env = gymnasium.make("gplab/Biped-v0")                    # or gplab/CartPole-v0, gplab/Arm-v0
    env = gymnasium.make("gplab/Arm-v0", robot_config={"target": (0.3, 0.6)},
                         task={"name": "reach", "duration_s": 2.0})
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

:class:`RobotEnv` drives exactly the robot a sim worker drives (:func:`robots.registry.make_robot`):
the observation is the robot's state (float64, with the configured measurement noise), the action is
clipped to the robot's bounds, and the reward is the negated step cost (what :meth:`Robot.step` returns), so
an episode's return is the negated total cost a platform trial reports. An episode is *terminated*
when the task says so (the biped fell) and *truncated* after the trial's ``round(duration_s / dt)``
control steps. All randomness (initial state, noise) comes from the environment's ``np_random``.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from robots import ENV_IDS, register_envs
from robots.base import Robot
from robots.cards import default_card, entry
from robots.registry import make_robot
from schemas.specs import TaskConfig

#: The task each environment runs by default.
DEFAULT_TASKS: dict[str, dict[str, Any]] = {
    "cartpole": {"name": "swingup", "duration_s": 3.0},
    "arm": {"name": "reach", "duration_s": 3.0},
    "biped": {"name": "walk", "duration_s": 10.0},
}


class RobotEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """One gplab robot and task as a Gymnasium environment.

    Args:
        robot: Registered robot name (``cartpole``, ``arm``, ``biped``).
        robot_config: The robot's parameters: a config model or a mapping of fields (defaults: the
            config's defaults).
        task: The task: a :class:`~schemas.specs.TaskConfig` or a mapping of its fields (default:
            :data:`DEFAULT_TASKS` of the robot).

    Attributes:
        robot: The underlying :class:`~robots.base.Robot`.
        observation_space: ``Box(-inf, inf, (S,), float64)``.
        action_space: ``Box(action_low, action_high, (U,), float64)``.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 - Gymnasium's own declaration

    def __init__(self, robot: str = "cartpole", robot_config: Any = None, task: Any = None) -> None:
        if robot_config is None or isinstance(robot_config, dict):
            config = entry(robot).config_type(**(robot_config or {}))
        else:
            config = robot_config
        if task is None or isinstance(task, dict):
            task_config = TaskConfig(**(task or DEFAULT_TASKS.get(robot, {"name": default_card(robot).task_names[0]})))
        else:
            task_config = task
        self.robot: Robot = make_robot(config, task_config)
        s, low, high = self.robot.state_dim, self.robot.action_low, self.robot.action_high
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(s,), dtype=np.float64)
        self.action_space = spaces.Box(low, high, shape=low.shape, dtype=np.float64)
        self._k = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode: draw the initial state from the task with ``np_random``.

        Args:
            seed: Reseeds ``np_random`` when given (same seed, same episode for the same actions).
            options: Unused.

        Returns:
            ``(observation, info)`` with ``info["t"] = 0.0``.
        """
        super().reset(seed=seed)
        self._k = 0
        obs = self.robot.reset(self.np_random)
        return obs.copy(), {"t": 0.0}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply ``action`` (clipped to the bounds) for one control period.

        Returns:
            ``(observation, reward, terminated, truncated, info)``: ``reward = -cost`` of the step;
            ``info`` holds ``cost``, ``t`` (s) and ``step``.

        Raises:
            robots.base.SimulationDiverged: if the physics became unstable.
        """
        obs, cost, terminated = self.robot.step(np.asarray(action, dtype=np.float64))
        self._k += 1
        truncated = not terminated and self._k >= self.robot.steps
        info = {"cost": float(cost), "t": self._k * self.robot.dt, "step": self._k, "violated": self.robot.violated}
        return obs.copy(), -float(cost), terminated, truncated, info


__all__ = ["DEFAULT_TASKS", "ENV_IDS", "RobotEnv", "register_envs"]

register_envs()
