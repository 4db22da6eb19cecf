"""What the model-based methods know about each robot: its start distribution and its cost in closed form.

Where it sits: shared by the learner's PILCO and GP-MPC strategies (step 5 of the loop), which predict
with them, and by the sim worker's GP-MPC controller (step 4), which plans with the same cost at
every control step. A robot joins these methods with one entry in :data:`ROBOT_MODELS`. The cart-pole's
wall (``task.wall_x``) is a linear state constraint (:func:`wall_constraints`): GP-MPC plans under it,
PILCO pays a penalty on the probability of breaking it (:func:`task_cost`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from robots.base import Robot
from schemas.errors import SpecError
from schemas.gpmpc import StateConstraint
from schemas.specs import TaskConfig
from workers.algorithms.costs import ConstraintPenalty, ExpectedCost, SaturatingCost, arm_reach_cost, cartpole_cost
from workers.algorithms.mpc import LinearConstraint

DTYPE = torch.float64
Tensor = torch.Tensor


@dataclass(frozen=True)
class RobotModel:
    """What the model-based methods need to know about a robot beyond its state layout and action bounds.

    Attributes:
        initial: ``initial(robot) -> (m0 (S,), s0 (S, S))``, the initial state distribution.
        cost: ``cost(robot, width) -> SaturatingCost``, the task cost in closed form.
    """

    initial: Callable[[Robot], tuple[Tensor, Tensor]]
    cost: Callable[[Robot, float], SaturatingCost]


def _task_initial(robot: Robot) -> tuple[Tensor, Tensor]:
    """The task's diagonal Gaussian start, ``N(task.initial_mean, diag(task.initial_std^2))``."""
    task: Any = robot.task
    m0 = torch.as_tensor(task.initial_mean, dtype=DTYPE)
    s0 = torch.diag(torch.as_tensor(task.initial_std, dtype=DTYPE) ** 2)
    return m0, s0


def _cartpole_cost(robot: Robot, width: float) -> SaturatingCost:
    return cartpole_cost(float(robot.config.pole_length), width, state_dim=robot.state_dim, x_index=0,
                         theta_index=robot.angle_indices[0])


def _arm_cost(robot: Robot, width: float) -> SaturatingCost:
    c: Any = robot.config
    return arm_reach_cost(tuple(c.link_lengths), tuple(c.target), width, state_dim=robot.state_dim,
                          q1_index=robot.angle_indices[0], q2_index=robot.angle_indices[1])


#: Per robot name: initial state distribution and cost builder.
ROBOT_MODELS: dict[str, RobotModel] = {
    "cartpole": RobotModel(_task_initial, _cartpole_cost),
    "arm": RobotModel(_task_initial, _arm_cost),
}


def robot_model(name: str, method: str) -> RobotModel:
    """The entry of robot ``name``.

    Raises:
        KeyError: with the known robots, naming the method that asked (``pilco``, ``gpmpc``).
    """
    try:
        return ROBOT_MODELS[name]
    except KeyError:
        raise KeyError(f"{method} knows no model of robot {name!r}; known: {sorted(ROBOT_MODELS)}") from None


def wall_constraints(task: TaskConfig) -> list[StateConstraint]:
    """The cart-pole's wall as a state constraint on ``x`` (state index 0): ``x >= wall_x`` for a wall left
    of the origin, ``x <= wall_x`` for one on the right; none without a wall."""
    if task.wall_x is None:
        return []
    if task.wall_x < 0:
        return [StateConstraint(coeffs=[-1.0, 0.0, 0.0, 0.0], upper=-task.wall_x)]
    return [StateConstraint(coeffs=[1.0, 0.0, 0.0, 0.0], upper=task.wall_x)]


def task_cost(robot: Robot, width: float, wall_penalty: float = 0.0) -> ExpectedCost:
    """The robot's saturating cost; with ``wall_penalty > 0`` and a wall, plus ``wall_penalty`` times the
    probability of being beyond it (PILCO's way to respect the wall, as its comparison in the GP-MPC paper)."""
    base = robot_model(robot.name, "the cost").cost(robot, width)
    walls = wall_constraints(robot.task_config)
    if wall_penalty <= 0 or not walls:
        return base
    (c,) = walls
    return ConstraintPenalty(base, torch.tensor(c.coeffs, dtype=DTYPE), c.upper, wall_penalty)


def planning_constraint(constraints: Sequence[StateConstraint], state_dim: int) -> LinearConstraint | None:
    """State constraints as the planner's rows ``A x <= b`` (``None`` when there are none).

    Raises:
        SpecError: a row does not have one coefficient per state dimension.
    """
    if not constraints:
        return None
    for i, c in enumerate(constraints):
        if len(c.coeffs) != state_dim:
            raise SpecError(f"constraint {i} has {len(c.coeffs)} coefficients; the state has {state_dim}")
    a = torch.tensor([c.coeffs for c in constraints], dtype=DTYPE)
    b = torch.tensor([c.upper for c in constraints], dtype=DTYPE)
    return LinearConstraint(a, b)
