"""Cart-pole tasks: initial state distribution, target, saturating cost and success test.

This is the task half of the cart-pole robot (the physics half is :mod:`robots.cartpole.model`); it
is pure NumPy over states ``[x, x_dot, theta, theta_dot]`` with ``theta = 0`` hanging down and
``theta = pi`` upright. Both tasks share PILCO's saturating cost on the distance ``d`` between the
pole tip and the upright tip position::

    tip(s)    = (x + l sin(theta), -l cos(theta))      # relative to the track origin
    target    = (0, l)                                  # pole upright above the origin
    cost(s)   = 1 - exp(-d^2 / (2 w^2)),  d = |tip(s) - target|,  w = task.cost_width

and one success test: the tip is within :data:`~robots.cartpole.card.SUCCESS_RADIUS` of the target at each
of the last :data:`~robots.cartpole.card.SUCCESS_STEPS` control steps (the card's numbers, and its starts).
With ``task.wall_x`` set (the safe-exploration experiment of GP-MPC: a wall at ``x = -0.7``) a cart that
reaches the wall breaks the task's hard constraint: the trial ends there and its remaining steps are
charged at the maximum step cost (1).

Initial states:

* ``swingup``: hanging at rest, ``s0 ~ N([0, 0, 0, 0], 0.1^2 I)`` (PILCO's ``Sigma_0`` with std 0.1 in
  every dimension);
* ``balance``: near upright, ``s0 ~ N([0, 0, pi, 0], diag(0.05^2, 0.05^2, 0.1^2, 0.1^2))``.
"""

from __future__ import annotations

import math

import numpy as np

from robots.base import DistanceTask
from robots.cartpole.card import STARTS, SUCCESS_RADIUS, SUCCESS_STEPS
from schemas.specs import TaskConfig

#: Target state of both tasks: cart at the origin at rest, pole upright at rest.
UPRIGHT = np.array([0.0, 0.0, math.pi, 0.0])
#: State order of the card (:func:`robots.cartpole.card.card`).
_NAMES = ("x", "x_dot", "theta", "theta_dot")

#: The start of each task (the card's), as ``(mean, std)`` arrays in state order.
_INITIAL: dict[str, tuple[np.ndarray, np.ndarray]] = {
    task: (np.array([start.mean.get(n, 0.0) for n in _NAMES]), np.array([start.std.get(n, 0.0) for n in _NAMES]))
    for task, start in STARTS.items()
}


def tip_position(states: np.ndarray, pole_length: float) -> np.ndarray:
    """Pole tip position relative to the track origin.

    Args:
        states: ``(..., 4)`` states ``[x, x_dot, theta, theta_dot]``.
        pole_length: Rod length ``l`` (m).

    Returns:
        ``(..., 2)`` tip coordinates ``(horizontal, vertical)``; hanging at rest gives ``(x, -l)``.
    """
    s = np.asarray(states, dtype=np.float64)
    x, theta = s[..., 0], s[..., 2]
    return np.stack([x + pole_length * np.sin(theta), -pole_length * np.cos(theta)], axis=-1)


def tip_distance(states: np.ndarray, pole_length: float) -> np.ndarray:
    """Distance of the pole tip to the upright tip position ``(0, l)``.

    Args:
        states: ``(..., 4)`` states.
        pole_length: Rod length ``l`` (m).

    Returns:
        ``(...)`` distances (m).
    """
    tip = tip_position(states, pole_length)
    d: np.ndarray = np.hypot(tip[..., 0], tip[..., 1] - pole_length)
    return d


class CartPoleTask(DistanceTask):
    """One cart-pole task (``swingup`` or ``balance``): PILCO's saturating tip-distance cost.

    Args:
        config: Task name, trial duration and cost width.
        pole_length: Rod length ``l`` of the robot (m), which fixes the tip geometry.
        dt: Control period (s), which fixes the number of control steps.
    """

    def __init__(self, config: TaskConfig, pole_length: float, dt: float) -> None:
        if config.name not in _INITIAL:
            raise ValueError(f"unknown cart-pole task {config.name!r}; expected one of {sorted(_INITIAL)}")
        super().__init__(config, dt)
        self.pole_length = float(pole_length)
        self.width = float(config.cost_width)
        self.success_radius = SUCCESS_RADIUS
        self.success_steps = SUCCESS_STEPS
        self._mean, self._std = _INITIAL[config.name]

    @property
    def target(self) -> np.ndarray:
        """``(4,)`` target state ``[0, 0, pi, 0]``."""
        return UPRIGHT.copy()

    @property
    def initial_mean(self) -> np.ndarray:
        """``(4,)`` mean of the initial state distribution."""
        return self._mean.copy()

    @property
    def initial_std(self) -> np.ndarray:
        """``(4,)`` per-dimension std of the (diagonal Gaussian) initial state distribution."""
        return self._std.copy()

    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        """Draw ``s0 ~ N(initial_mean, diag(initial_std^2))``.

        Args:
            rng: The trial's generator.

        Returns:
            ``(4,)`` initial state.
        """
        out: np.ndarray = self._mean + self._std * rng.standard_normal(4)
        return out

    def distances(self, states: np.ndarray) -> np.ndarray:
        """``(...)`` distance (m) of the pole tip to the upright tip for ``(..., 4)`` states."""
        return tip_distance(states, self.pole_length)

    @property
    def wall_x(self) -> float | None:
        """Position of the wall on the track (m), or ``None``: the cart must stay on the origin's side."""
        return self.config.wall_x

    def violated(self, state: np.ndarray) -> bool:
        """Whether the cart reached the wall: ``x <= wall_x`` for a wall left of the origin, ``x >= wall_x``
        for one on the right."""
        wall = self.config.wall_x
        if wall is None:
            return False
        x = float(np.asarray(state, dtype=np.float64)[0])
        return x <= wall if wall < 0 else x >= wall
