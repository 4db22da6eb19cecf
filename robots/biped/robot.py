"""The biped robot: joins the generated MJCF model (:mod:`.model`) and the ``walk`` task (:mod:`.task`).

Built by :func:`robots.registry.make_robot` for rollout jobs whose robot is ``biped``. The state is
MuJoCo's ``qpos`` followed by its ``qvel`` over the seven joints in the order of
:data:`robots.biped.card.JOINTS` (``rootx, rootz, pitch, hip_left, knee_left, hip_right,
knee_right``), so ``S = 14``; the actions are the four joint torques ``[hip_left, knee_left,
hip_right, knee_right]`` (N m), each within ``[-max_torque, max_torque]``. A fall is terminal (see
:meth:`robots.base.Task.terminal`): after it the robot holds still and further steps cost nothing.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from robots.base import Robot, Task
from robots.biped.card import JOINTS, STATE_NAMES, card
from robots.biped.descriptor import descriptor
from robots.biped.model import biped_mjcf
from robots.biped.task import SIDES, WalkTask, leg_points
from schemas.robots import BipedConfig, RobotCard
from schemas.specs import TaskConfig


class Biped(Robot):
    """Planar biped on a boom: torso, two legs of thigh and shank, point-like feet, four torque motors.

    Args:
        config: Physical parameters.
        task_config: ``walk``.
    """

    name = "biped"
    config_type = BipedConfig

    @staticmethod
    def make_card(config: Any) -> RobotCard:
        """The robot's card (:func:`robots.biped.card.card`)."""
        return card(config)

    config: BipedConfig
    task: WalkTask

    def __init__(self, config: BipedConfig, task_config: TaskConfig) -> None:
        super().__init__(config, task_config)
        joints = [self.model.joint(n) for n in JOINTS]
        self._q = np.array([int(j.qposadr[0]) for j in joints])
        self._v = np.array([int(j.dofadr[0]) for j in joints])
        actuated = [self.model.actuator(n).trnid[0] for n in self.action_names]
        if [self.model.joint(int(j)).name for j in actuated] != list(self.action_names):
            raise AssertionError("actuator order does not match the action names")
        self._floor = int(self.model.geom("floor").id)
        self._feet = [int(self.model.geom(f"foot_{side}").id) for side in SIDES]
        self._contacts: list[tuple[bool, bool]] = []

    def reset(self, rng: np.random.Generator) -> np.ndarray:
        """Start a trial (see :meth:`robots.base.Robot.reset`) and forget the contact log."""
        self._contacts = []
        return super().reset(rng)

    def foot_contacts(self) -> tuple[bool, bool]:
        """Whether the left and the right foot sphere touch the floor now (a MuJoCo contact between them)."""
        n = int(self.data.ncon)
        if n == 0:
            return False, False
        floor, (left, right) = self._floor, self._feet
        on_floor = {b if a == floor else a for a, b in self.data.contact.geom[:n].tolist() if floor in (a, b)}
        return left in on_floor, right in on_floor

    def _after_step(self) -> None:
        self._contacts.append(self.foot_contacts())

    @property
    def contact_log(self) -> np.ndarray:
        """``(T, 2)`` foot contacts (left, right) after each simulated control step since the last reset."""
        return np.array(self._contacts, dtype=bool).reshape(-1, 2)

    def descriptor(self) -> list[float] | None:
        """The trial's duty factors ``[duty_left, duty_right]`` (:func:`robots.biped.descriptor.descriptor`)."""
        return descriptor(self.contact_log)

    @property
    def leg_length(self) -> float:
        """The mean leg length ``thigh + shank`` over the two sides as built (m): the fall test's scale."""
        return float(self.task.leg_length)

    def _build_model(self) -> mujoco.MjModel:
        return mujoco.MjModel.from_xml_string(biped_mjcf(self.config))

    def _make_task(self, task_config: TaskConfig) -> Task:
        c = self.config
        return WalkTask(task_config, c.thigh_length, c.shank_length, c.dt, c.start_perturbation,
                        legs={side: c.leg(side) for side in SIDES}, locks=c.locks())

    def _read_state(self) -> np.ndarray:
        return np.concatenate([self.data.qpos[self._q], self.data.qvel[self._v]]).astype(np.float64)

    def _write_state(self, state: np.ndarray) -> None:
        s = np.asarray(state, dtype=np.float64).reshape(-1)
        if s.shape != (len(STATE_NAMES),):
            raise ValueError(f"a biped state has {len(STATE_NAMES)} entries, got shape {s.shape}")
        self.data.qpos[self._q] = s[:7]
        self.data.qvel[self._v] = s[7:]

    def foot_positions(self) -> dict[str, np.ndarray]:
        """``(2,)`` current foot-centre positions ``(x, z)`` per side, from MuJoCo's kinematics."""
        return {side: self.data.site(f"foot_{side}").xpos[[0, 2]].copy() for side in ("left", "right")}

    def kinematic_feet(self, state: np.ndarray) -> dict[str, np.ndarray]:
        """``(2,)`` foot-centre positions per side computed from a state by planar kinematics (legs as built)."""
        return {side: leg_points(state, *self.config.leg(side), side)[1] for side in SIDES}
