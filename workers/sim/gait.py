"""Policy kind ``gait``: the biped's finite-state-machine gait controller in the sim worker (step 4).

Importing this module registers a factory with :func:`workers.sim.policies.register_policy`, so
that :func:`workers.sim.policies.build_policy` turns a :class:`schemas.specs.GaitPolicySpec` (the 8
parameters a BO or random-search strategy proposed with ``algorithm.policy: gait``) into a
:class:`robots.biped.gait.GaitController` for the trial's biped. The controller is deterministic and
draws nothing from the policy generator; it restarts its phase machine at control step 0.

The sim worker must import this module once (``import workers.sim.gait``) before serving jobs.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from pydantic import ValidationError

from robots.base import Robot
from robots.biped.card import GAIT_BOUNDS, GAIT_PARAM_NAMES
from robots.biped.gait import GaitController
from robots.biped.robot import Biped
from schemas.errors import SpecError
from schemas.specs import GaitPolicySpec
from workers.sim.policies import Policy, PolicyContext, register_policy

__all__ = ["GAIT_BOUNDS", "GAIT_PARAM_NAMES", "build_gait_policy"]

#: The policy kind this module registers.
KIND = "gait"


def _as_spec(spec: Any) -> GaitPolicySpec:
    if isinstance(spec, GaitPolicySpec):
        return spec
    try:
        data = dict(spec) if isinstance(spec, Mapping) else spec.model_dump()
        return GaitPolicySpec.model_validate(data)
    except (ValidationError, AttributeError, TypeError) as e:
        raise SpecError(f"invalid gait policy spec: {e}") from None


def build_gait_policy(spec: Any, robot: Robot, rng: np.random.Generator,
                      context: PolicyContext | None = None) -> Policy:
    """The factory of policy kind ``gait``: a gait controller for a biped.

    Args:
        spec: A :class:`~schemas.specs.GaitPolicySpec` (or a mapping with ``kind`` and ``params``).
        robot: The trial's robot; it must be a :class:`robots.biped.Biped`.
        rng: The policy generator (unused: the controller is deterministic).
        context: Unused.

    Returns:
        A fresh :class:`~robots.biped.gait.GaitController`.

    Raises:
        SpecError: if the robot is not a biped or the parameters are not a valid gait.
    """
    gait = _as_spec(spec)
    if not isinstance(robot, Biped):
        raise SpecError(f"a gait policy drives the biped, not {robot.name}")
    try:
        return GaitController(gait.params, robot)
    except ValueError as e:
        raise SpecError(f"invalid gait parameters: {e}") from None


register_policy(KIND, build_gait_policy)
