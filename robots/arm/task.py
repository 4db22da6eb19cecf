"""The arm's ``reach`` task: kinematics, start distribution, saturating distance cost and success.

This is the task half of the arm robot (the physics half is :mod:`robots.arm.model`); it is pure
NumPy over states ``[q1, q2, q1_dot, q2_dot]`` (shoulder and elbow angle, rad, and their rates). The
end effector (hand) is at::

    hand(s) = (l1 cos q1 + l2 cos(q1 + q2),  l1 sin q1 + l2 sin(q1 + q2))

in the shoulder frame, and the cost is PILCO's saturating cost on its distance ``d`` to the target::

    cost(s) = 1 - exp(-d^2 / (2 w^2)),   d = |hand(s) - target|,   w = task.cost_width

Success: the hand stays within :data:`~robots.arm.card.SUCCESS_RADIUS` of the target over the last
:data:`~robots.arm.card.SUCCESS_TIME` seconds of the trial (every control step in that window; the card's
numbers). The start is near the stretched arm at rest, ``s0 ~ N(0, diag(INITIAL_STD^2))``, with the elbow
kept inside its limit. The target *state* is the arm at rest with the hand on the target (elbow-positive
inverse kinematics).
"""

from __future__ import annotations

import math

import numpy as np

from robots.arm.card import START_STD, SUCCESS_RADIUS, SUCCESS_TIME
from robots.base import DistanceTask
from schemas.specs import TaskConfig

#: Per-dimension std of the initial state ``[q1, q2, q1_dot, q2_dot]`` (rad, rad/s; the card's).
INITIAL_STD = np.full(4, START_STD)


def hand_position(states: np.ndarray, link_lengths: tuple[float, float]) -> np.ndarray:
    """End-effector position in the shoulder frame.

    Args:
        states: ``(..., 4)`` states ``[q1, q2, q1_dot, q2_dot]``.
        link_lengths: ``(l1, l2)`` (m).

    Returns:
        ``(..., 2)`` hand coordinates ``(x, y)``.
    """
    s = np.asarray(states, dtype=np.float64)
    l1, l2 = link_lengths
    q1, q12 = s[..., 0], s[..., 0] + s[..., 1]
    return np.stack([l1 * np.cos(q1) + l2 * np.cos(q12), l1 * np.sin(q1) + l2 * np.sin(q12)], axis=-1)


def inverse_kinematics(point: tuple[float, float], link_lengths: tuple[float, float]) -> tuple[float, float]:
    """Joint angles ``(q1, q2)`` with ``q2 >= 0`` that put the hand at ``point``.

    Raises:
        ValueError: if the point is out of reach.
    """
    x, y = float(point[0]), float(point[1])
    l1, l2 = float(link_lengths[0]), float(link_lengths[1])
    c2 = (x * x + y * y - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
    if c2 < -1.0 - 1e-12 or c2 > 1.0 + 1e-12:
        raise ValueError(f"point {point} is out of reach of links {link_lengths}")
    q2 = math.acos(min(1.0, max(-1.0, c2)))
    q1 = math.atan2(y, x) - math.atan2(l2 * math.sin(q2), l1 + l2 * math.cos(q2))
    return q1, q2


class ReachTask(DistanceTask):
    """Bring the hand to a fixed target and hold it there.

    Args:
        config: Task name (``reach``), trial duration and cost width.
        link_lengths: ``(l1, l2)`` of the arm (m).
        target: Target ``(x, y)`` of the hand in the shoulder frame (m).
        joint_limit: Elbow limit ``|q2| <= joint_limit`` (rad); the start stays inside it.
        dt: Control period (s).
    """

    def __init__(self, config: TaskConfig, link_lengths: tuple[float, float], target: tuple[float, float],
                 joint_limit: float, dt: float) -> None:
        if config.name != "reach":
            raise ValueError(f"unknown arm task {config.name!r}; expected 'reach'")
        super().__init__(config, dt)
        self.link_lengths = (float(link_lengths[0]), float(link_lengths[1]))
        self.hand_target = np.array([float(target[0]), float(target[1])])
        self.joint_limit = float(joint_limit)
        self.width = float(config.cost_width)
        self.success_radius = SUCCESS_RADIUS
        self.success_steps = max(1, round(SUCCESS_TIME / dt))
        q1, q2 = inverse_kinematics((target[0], target[1]), self.link_lengths)
        self._target_state = np.array([q1, q2, 0.0, 0.0])

    @property
    def target(self) -> np.ndarray:
        """``(4,)`` the arm at rest with the hand on the target."""
        return self._target_state.copy()

    @property
    def initial_mean(self) -> np.ndarray:
        """``(4,)`` mean of the initial state distribution (the stretched arm at rest)."""
        return np.zeros(4)

    @property
    def initial_std(self) -> np.ndarray:
        """``(4,)`` per-dimension std of the (diagonal Gaussian) initial state distribution."""
        return INITIAL_STD.copy()

    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        """Draw ``s0 ~ N(0, diag(INITIAL_STD^2))`` with the elbow clipped inside its limit.

        Args:
            rng: The trial's generator.

        Returns:
            ``(4,)`` initial state.
        """
        s: np.ndarray = self.initial_mean + self.initial_std * rng.standard_normal(4)
        s[1] = np.clip(s[1], -self.joint_limit, self.joint_limit)
        return s

    def distances(self, states: np.ndarray) -> np.ndarray:
        """``(...)`` distance (m) of the hand to the target for ``(..., 4)`` states."""
        d: np.ndarray = np.linalg.norm(hand_position(states, self.link_lengths) - self.hand_target, axis=-1)
        return d
