"""The toy pendulum's swing-up task: the card's start and success numbers, the tip distance to upright."""

from __future__ import annotations

import math

import numpy as np

from robots.base import DistanceTask
from schemas.robots import DistanceSuccess, RobotCard
from schemas.specs import TaskConfig


class SwingUp(DistanceTask):
    """Swing the rod up and hold it: distance of the tip to ``(0, l)``, start and success from the card."""

    def __init__(self, config: TaskConfig, card: RobotCard, length: float) -> None:
        super().__init__(config, card.dt)
        task = card.task(config.name)
        assert isinstance(task.success, DistanceSuccess)
        vectors = card.start_vectors(config.name)
        assert vectors is not None
        self._mean, self._std = np.array(vectors[0]), np.array(vectors[1])
        self.length, self.width = float(length), float(config.cost_width)
        self.success_radius, self.success_steps = task.success.radius, task.success.steps

    @property
    def target(self) -> np.ndarray:
        """Upright at rest."""
        return np.array([math.pi, 0.0])

    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        """``N(mean, diag(std^2))`` of the card."""
        out: np.ndarray = self._mean + self._std * rng.standard_normal(2)
        return out

    def distances(self, states: np.ndarray) -> np.ndarray:
        """Tip distance to the upright tip for ``(..., 2)`` states."""
        theta = np.asarray(states, dtype=np.float64)[..., 0]
        d: np.ndarray = np.hypot(self.length * np.sin(theta), -self.length * np.cos(theta) - self.length)
        return d
