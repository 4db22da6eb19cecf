"""The task of a lab's own robot, read from its card: start, saturating cost, success, constraints, in NumPy.

Where it sits: the task half of an ``mjcf`` or ``gym`` robot (:mod:`robots.user.cards` builds the card; the robot
classes step the physics or the environment and call this for each reached state). It evaluates exactly the
cost the model-based methods plan with (:func:`workers.robot_models.saturating_cost` reads the same
:class:`~schemas.robots.SaturatingCostCard`)::

    r = T s                            # state_map, the identity when None
    z = [r, sin r_a1, cos r_a1, ...]   # each angle's sine and cosine, interleaved, appended
    y = A z                            # task_map
    d = sqrt((y - y*)^T W (y - y*))    # the task-space distance; cost = 1 - exp(-d^2 / (2 width^2))

Success (:class:`~schemas.robots.DistanceSuccess`): ``d <= radius`` at each of the last ``steps`` control steps; a
``return`` success (:class:`~schemas.robots.ReturnSuccess`): the trial's summed reward (its negated total cost) at
least ``above``. A linear state constraint of the card (``coeffs . s <= upper``) broken by the true state ends the
trial there as a violation, its remaining steps charged at the maximum step cost (1 for the saturating cost).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from robots.base import DistanceTask
from schemas.robots import DistanceSuccess, ReturnSuccess, RobotCard
from schemas.specs import TaskConfig


class CardTask(DistanceTask):
    """One task of a card with a saturating cost or a reward; see the module docstring.

    Args:
        config: The spec's task (its ``name`` picks the card's task, ``cost_width`` is the cost's width).
        card: The robot's card.
        goal: The task's target state by name (a name left out: 0), the reference of a linear policy.
        dt: Control period (s).
    """

    def __init__(self, config: TaskConfig, card: RobotCard, goal: Mapping[str, float], dt: float) -> None:
        super().__init__(config, dt)
        t = card.task(config.name)
        self.card = card
        self.width = float(config.cost_width)
        self._goal = np.array([float(goal.get(n, 0.0)) for n in card.state_names])
        vectors = card.start_vectors(config.name)
        self._start = None if vectors is None else (np.array(vectors[0]), np.array(vectors[1]))
        self.reward_only = t.cost is None
        if t.cost is not None:
            c = t.cost
            self._t = None if c.state_map is None else np.array(c.state_map, dtype=np.float64)
            self._angles = list(c.angles)
            self._a = np.array(c.task_map, dtype=np.float64)
            self._y = np.array(c.target, dtype=np.float64)
            k = len(c.target)
            self._w = np.eye(k) if c.weights is None else np.array(c.weights, dtype=np.float64)
        self._success = t.success
        if isinstance(t.success, DistanceSuccess):
            self.success_radius, self.success_steps = float(t.success.radius), int(t.success.steps)
        else:
            self.success_radius, self.success_steps = float("inf"), 1
        self._rows = np.array([c.coeffs for c in t.constraints], dtype=np.float64).reshape(-1, card.state_dim)
        self._upper = np.array([c.upper for c in t.constraints], dtype=np.float64)

    @property
    def target(self) -> np.ndarray:
        """``(S,)`` the task's target state (the card's ``target`` by name; 0 where it names none)."""
        return self._goal.copy()

    @property
    def has_start(self) -> bool:
        """Whether the card gives a Gaussian start (else the environment's own reset draws it)."""
        return self._start is not None

    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        """Draw ``s0 ~ N(mean, diag(std^2))`` from the card's start.

        Raises:
            RuntimeError: the task starts from an environment's reset (``start: reset``), which the robot draws.
        """
        if self._start is None:
            raise RuntimeError(f"task {self.name!r} starts from the environment's reset, not from a distribution")
        mean, std = self._start
        out: np.ndarray = mean + std * rng.standard_normal(mean.shape)
        return out

    def features(self, states: np.ndarray) -> np.ndarray:
        """``(..., K)`` task-space points ``y`` of ``(..., S)`` states.

        Raises:
            ValueError: the states are not ``(..., S)``, or the task has no saturating cost (``cost: reward``).
        """
        if self.reward_only:
            raise ValueError(f"task {self.name!r} is scored by the environment's reward; it has no task space")
        s = np.asarray(states, dtype=np.float64)
        if s.shape[-1:] != (self.card.state_dim,):
            raise ValueError(f"states must be (..., {self.card.state_dim}), got shape {s.shape}")
        r = s if self._t is None else s @ self._t.T
        ang = r[..., self._angles]
        trig = np.stack([np.sin(ang), np.cos(ang)], axis=-1).reshape(*r.shape[:-1], 2 * len(self._angles))
        out: np.ndarray = np.concatenate([r, trig], axis=-1) @ self._a.T
        return out

    def distances(self, states: np.ndarray) -> np.ndarray:
        """``(...)`` weighted task-space distance ``d`` of ``(..., S)`` states to the target."""
        e = self.features(states) - self._y
        d: np.ndarray = np.sqrt(np.maximum(np.einsum("...i,ij,...j->...", e, self._w, e), 0.0))
        return d

    def success(self, history: np.ndarray) -> bool:
        """The card's success test: a distance held (see :class:`~robots.base.DistanceTask`), or for a ``return``
        test, ``-sum(costs) >= above`` from the trial's ``(T,)`` step costs."""
        if isinstance(self._success, ReturnSuccess):
            h = np.asarray(history, dtype=np.float64)
            if h.ndim != 1:
                raise ValueError(f"a return success is judged from the (T,) step costs, got shape {h.shape}")
            return bool(-float(h.sum()) >= self._success.above)
        return super().success(history)

    def violated(self, state: np.ndarray) -> bool:
        """Whether the true ``(S,)`` state breaks one of the card's linear constraints."""
        if not len(self._upper):
            return False
        s = np.asarray(state, dtype=np.float64).reshape(-1)
        return bool(np.any(self._rows @ s > self._upper))
