"""The cart-pole robot: joins the generated MJCF model and the swing-up / balance tasks.

Built by :func:`robots.registry.make_robot` for rollout jobs whose robot is ``cartpole``. It maps the
state ``[x, x_dot, theta, theta_dot]`` onto MuJoCo's slider and hinge joints (``qpos = [x, theta]``,
``qvel = [x_dot, theta_dot]``); ``theta = 0`` hangs down, ``theta = pi`` is upright and positive
``theta`` moves the tip towards ``+x`` (see :mod:`robots.cartpole.model`). ``theta`` is not wrapped:
it is the hinge angle, so a full turn shows as ``2 pi``.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from robots.base import Robot, Task
from robots.cartpole.card import card
from robots.cartpole.model import cartpole_mjcf
from robots.cartpole.task import CartPoleTask
from schemas.robots import CartPoleConfig, RobotCard
from schemas.specs import TaskConfig


class CartPole(Robot):
    """PILCO cart-pole in MuJoCo: one horizontal force on the cart, ``|u| <= max_force``.

    Args:
        config: Physical parameters.
        task_config: ``swingup`` or ``balance``.
    """

    name = "cartpole"
    config_type = CartPoleConfig

    @staticmethod
    def make_card(config: Any) -> RobotCard:
        """The robot's card (:func:`robots.cartpole.card.card`)."""
        return card(config)

    config: CartPoleConfig
    task: CartPoleTask

    def __init__(self, config: CartPoleConfig, task_config: TaskConfig) -> None:
        super().__init__(config, task_config)
        # The state by name (the card's layout): positions and rates of the slider and the hinge.
        joints = {"x": self.model.joint("slider"), "theta": self.model.joint("hinge")}
        index = self.card.index
        self._pos = np.array([index(n) for n in joints])  # state slots of x, theta
        self._vel = np.array([index(f"{n}_dot") for n in joints])  # and of their rates
        self._q = np.array([int(j.qposadr[0]) for j in joints.values()])
        self._v = np.array([int(j.dofadr[0]) for j in joints.values()])

    @property
    def pole_length(self) -> float:
        """Rod length ``l`` (m)."""
        return float(self.config.pole_length)

    def _build_model(self) -> mujoco.MjModel:
        return mujoco.MjModel.from_xml_string(cartpole_mjcf(self.config))

    def _make_task(self, task_config: TaskConfig) -> Task:
        return CartPoleTask(task_config, self.config.pole_length, self.config.dt)

    def _read_state(self) -> np.ndarray:
        s = np.empty(4, dtype=np.float64)
        s[self._pos], s[self._vel] = self.data.qpos[self._q], self.data.qvel[self._v]
        return s

    def _write_state(self, state: np.ndarray) -> None:
        s = np.asarray(state, dtype=np.float64).reshape(-1)
        if s.shape != (4,):
            raise ValueError(f"a cart-pole state has 4 entries, got shape {s.shape}")
        self.data.qpos[self._q] = s[self._pos]
        self.data.qvel[self._v] = s[self._vel]

    def tip_position(self) -> np.ndarray:
        """``(2,)`` current tip position ``(x, z)`` from MuJoCo's kinematics (relative to the track
        origin; the drawing offset of the pole in ``y`` is ignored)."""
        site = self.data.site("tip").xpos
        return np.array([site[0], site[2]], dtype=np.float64)
