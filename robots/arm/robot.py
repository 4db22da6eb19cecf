"""The arm robot: joins the generated MJCF model (:mod:`.model`) and the ``reach`` task (:mod:`.task`).

Built by :func:`robots.registry.make_robot` for rollout jobs whose robot is ``arm``. The state
``[q1, q2, q1_dot, q2_dot]`` maps onto MuJoCo's shoulder and elbow hinges (``qpos = [q1, q2]``,
``qvel = [q1_dot, q2_dot]``); both angles are angles for the policies (errors wrap to
``(-pi, pi]``). The actions are the shoulder and elbow torques (N m), each within
``[-max_torque, max_torque]``.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from robots.arm.card import card
from robots.arm.model import arm_mjcf
from robots.arm.task import ReachTask
from robots.base import Robot, Task
from schemas.robots import ArmConfig, RobotCard
from schemas.specs import TaskConfig


class Arm(Robot):
    """Planar two-link arm with torque-controlled shoulder and elbow, ``|tau| <= max_torque``.

    Args:
        config: Physical parameters and the reach target.
        task_config: ``reach``.
    """

    name = "arm"
    config_type = ArmConfig

    @staticmethod
    def make_card(config: Any) -> RobotCard:
        """The robot's card (:func:`robots.arm.card.card`)."""
        return card(config)

    config: ArmConfig
    task: ReachTask

    def __init__(self, config: ArmConfig, task_config: TaskConfig) -> None:
        super().__init__(config, task_config)
        joints = [self.model.joint(n) for n in ("shoulder", "elbow")]
        self._q = np.array([int(j.qposadr[0]) for j in joints])
        self._v = np.array([int(j.dofadr[0]) for j in joints])

    def _build_model(self) -> mujoco.MjModel:
        return mujoco.MjModel.from_xml_string(arm_mjcf(self.config))

    def _make_task(self, task_config: TaskConfig) -> Task:
        c = self.config
        return ReachTask(task_config, c.link_lengths, c.target, c.joint_limit, c.dt)

    def _read_state(self) -> np.ndarray:
        return np.concatenate([self.data.qpos[self._q], self.data.qvel[self._v]]).astype(np.float64)

    def _write_state(self, state: np.ndarray) -> None:
        s = np.asarray(state, dtype=np.float64).reshape(-1)
        if s.shape != (4,):
            raise ValueError(f"an arm state has 4 entries, got shape {s.shape}")
        self.data.qpos[self._q] = s[:2]
        self.data.qvel[self._v] = s[2:]

    def hand_position(self) -> np.ndarray:
        """``(2,)`` current hand position ``(x, y)`` from MuJoCo's kinematics."""
        hand: np.ndarray = self.data.site("hand").xpos[:2].copy()
        return hand
