"""The toy pendulum in MuJoCo: the state ``[theta, theta_dot]`` is the hinge's position and velocity."""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from robots.base import Robot, Task
from schemas.robots import RobotCard
from schemas.specs import TaskConfig
from tests.robots.pendulum.card import PendulumConfig, card
from tests.robots.pendulum.model import pendulum_mjcf
from tests.robots.pendulum.task import SwingUp


class Pendulum(Robot):
    """A rod on a hinge with a torque motor."""

    name = "pendulum"
    config_type = PendulumConfig
    config: PendulumConfig

    @staticmethod
    def make_card(config: Any) -> RobotCard:
        """The toy's card (:func:`tests.robots.pendulum.card.card`)."""
        return card(config)

    def __init__(self, config: PendulumConfig, task_config: TaskConfig) -> None:
        super().__init__(config, task_config)
        hinge = self.model.joint("hinge")
        self._q, self._v = int(hinge.qposadr[0]), int(hinge.dofadr[0])

    def _build_model(self) -> mujoco.MjModel:
        return mujoco.MjModel.from_xml_string(pendulum_mjcf(self.config))

    def _make_task(self, task_config: TaskConfig) -> Task:
        return SwingUp(task_config, self.card, self.config.length)

    def _read_state(self) -> np.ndarray:
        return np.array([self.data.qpos[self._q], self.data.qvel[self._v]], dtype=np.float64)

    def _write_state(self, state: np.ndarray) -> None:
        s = np.asarray(state, dtype=np.float64).reshape(2)
        self.data.qpos[self._q], self.data.qvel[self._v] = s
