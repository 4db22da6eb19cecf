"""The toy pendulum's config and card: a rod of ``length`` and ``mass`` on a hinge, a torque motor.

State ``[theta, theta_dot]`` with ``theta = 0`` hanging down and ``theta = pi`` upright; the ``swingup``
task's cost is PILCO's saturating cost on the tip ``(l sin theta, -l cos theta)`` against ``(0, l)``.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from schemas.base import Model
from schemas.robots import (
    ActionDim,
    DistanceSuccess,
    RobotCard,
    SaturatingCostCard,
    StartDistribution,
    StateDim,
    TaskCard,
)


class PendulumConfig(Model):
    """The toy pendulum's parameters (a spec gives them as a custom robot's fields)."""

    name: Literal["pendulum"] = "pendulum"
    length: float = Field(0.5, gt=0.05, le=5)
    mass: float = Field(1.0, gt=0, le=10)
    max_torque: float = Field(2.0, gt=0, le=100)
    dt: float = Field(0.05, gt=0.001, le=1.0)
    substeps: int = Field(10, ge=1, le=1000)
    noise_std: float = Field(0.0, ge=0, le=1.0)


def card(config: PendulumConfig) -> RobotCard:
    """The pendulum's card (the tip geometry follows ``length``, the bound ``max_torque``)."""
    l, tau = float(config.length), float(config.max_torque)
    swingup = TaskCard(name="swingup", start=StartDistribution(std={"theta": 0.05, "theta_dot": 0.05}),
                       cost=SaturatingCostCard(angles=[0], task_map=[[0.0, 0.0, l, 0.0], [0.0, 0.0, 0.0, -l]],
                                               target=[0.0, l]),
                       success=DistanceSuccess(radius=0.1, steps=5))
    return RobotCard(name="pendulum", states=[StateDim(name="theta", angle=True), StateDim(name="theta_dot")],
                     actions=[ActionDim(name="torque", low=-tau, high=tau)], dt=config.dt,
                     noise_std=config.noise_std, tasks=[swingup])
