"""What the model-based methods know about each robot: its start distribution and its cost, built from its card.

Where it sits: shared by the learner's PILCO and GP-MPC strategies (step 5 of the loop), which predict
with them, and by the sim worker's GP-MPC controller (step 4), which plans with the same cost at
every control step. Everything comes from the robot's card (:mod:`robots.cards`): a task with a Gaussian
start and a saturating cost (PILCO's ``lossSat`` as data) is one these methods can plan; the cost's linear
maps become the torch :class:`~workers.algorithms.costs.SaturatingCost` (or, for GP-MPC with ``cost:
quadratic``, the :class:`~workers.algorithms.costs.QuadraticCost` on the same maps, :func:`planning_cost`).
A task's wall (``task.wall_x`` on a card with a wall) and the linear state constraints of its card
(``TaskCard.constraints``, a user robot's task) are its constraints (:func:`task_constraints`): GP-MPC plans under
them, PILCO pays a penalty on the probability of breaking each (:func:`task_cost`). A task that starts from an
environment's own reset (``start: reset``, no Gaussian on the card) starts, for the planners, from a Gaussian fitted
to the observed first states of the experiment's trials (:func:`start_distribution`); the planners only plan once
trials have run (their first trials are random rollouts), so there always are some. A task without a cost model
(``cost: reward``, the biped's walk) is refused to them (:func:`model_problem`; at submit by
:func:`robots.cards.spec_problems`): BO and random search, which need only a trial's return, run on it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from robots import cards
from schemas.errors import SpecError
from schemas.gpmpc import StateConstraint
from schemas.robots import RobotCard
from schemas.specs import TaskConfig
from workers.algorithms.costs import ConstraintPenalty, ExpectedCost, QuadraticCost, SaturatingCost
from workers.algorithms.mpc import LinearConstraint

DTYPE = torch.float64
Tensor = torch.Tensor


#: Smallest standard deviation of a start fitted to the trials' first states, per state dimension (the fit of a
#: single trial, or of resets that always give the same state, stays a proper Gaussian).
START_STD_FLOOR = 1e-2


def plannable(card: RobotCard, task: str) -> bool:
    """Whether the model-based methods can plan task ``task`` of ``card``: it has a cost model (its start is the
    card's Gaussian, or one fitted to the trials' first states)."""
    return card.task(task).cost is not None


def model_robots() -> list[str]:
    """The robots with a task the model-based methods can plan (with their default configs), sorted."""
    def any_plannable(name: str) -> bool:
        card = cards.default_card(name)
        return any(plannable(card, t) for t in card.task_names)

    return sorted(filter(any_plannable, cards.robot_names()))


def model_problem(card: RobotCard, task: str, method: str) -> str | None:
    """Why ``method`` (``pilco``, ``gpmpc``) cannot plan task ``task`` of ``card``, or ``None`` when it can."""
    if task not in card.task_names:
        return f"{method}: task {task!r} is not available on {card.name}; expected one of {card.task_names}"
    return None if plannable(card, task) else cards.cost_model_line(card, task, method)


def initial(card: RobotCard, task: str) -> tuple[Tensor, Tensor]:
    """The task's diagonal Gaussian start ``(m0 (S,), s0 (S, S))`` from the card.

    Raises:
        KeyError: the task has no Gaussian start.
    """
    vectors = card.start_vectors(task)
    if vectors is None:
        raise KeyError(f"task {task!r} of {card.name} has no Gaussian start")
    mean, std = vectors
    return torch.tensor(mean, dtype=DTYPE), torch.diag(torch.tensor(std, dtype=DTYPE) ** 2)


def start_distribution(card: RobotCard, task: str, first_states: Sequence[Sequence[float]] | np.ndarray = ()
                       ) -> tuple[Tensor, Tensor]:
    """The start the planners predict from, ``(m0 (S,), s0 (S, S))``: the card's Gaussian (:func:`initial`), or for
    a task that starts from an environment's reset a diagonal Gaussian fitted to ``first_states``, the observed
    first states of the experiment's trials: their mean (a circular mean on angle dimensions) and variance, each
    standard deviation at least :data:`START_STD_FLOOR`.

    Raises:
        ValueError: a reset start and no first states (no trial has run: the planners propose random trials
            first), or first states that are not ``(N, S)`` and finite.
    """
    if card.task(task).start is not None:
        return initial(card, task)
    x = np.asarray(first_states, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] == 0 or x.shape[1] != card.state_dim or not np.isfinite(x).all():
        raise ValueError(f"task {task!r} of {card.name} starts from the environment's reset: fitting its start needs "
                         f"the (N, {card.state_dim}) first states of trials that ran, got shape {x.shape}")
    mean = x.mean(axis=0)
    dev = x - mean
    for a in card.angle_indices:  # circular mean, deviations wrapped to (-pi, pi]
        mean[a] = math.atan2(float(np.sin(x[:, a]).mean()), float(np.cos(x[:, a]).mean()))
        dev[:, a] = math.pi - np.mod(math.pi - (x[:, a] - mean[a]), 2.0 * math.pi)
    var = np.maximum((dev**2).mean(axis=0), START_STD_FLOOR**2)
    return torch.tensor(mean, dtype=DTYPE), torch.diag(torch.tensor(var, dtype=DTYPE))


def saturating_cost(card: RobotCard, task: str, width: float) -> SaturatingCost:
    """The task's saturating cost in torch, from the card's ``lossSat`` data, with width ``width``.

    Raises:
        KeyError: the task has no saturating cost.
    """
    c = card.task(task).cost
    if c is None:
        raise KeyError(f"task {task!r} of {card.name} has no saturating cost")
    k = len(c.target)
    weights = torch.eye(k, dtype=DTYPE) if c.weights is None else torch.tensor(c.weights, dtype=DTYPE)
    state_map = None if c.state_map is None else torch.tensor(c.state_map, dtype=DTYPE)
    return SaturatingCost(torch.tensor(c.target, dtype=DTYPE), weights, width, card.state_dim, tuple(c.angles),
                          torch.tensor(c.task_map, dtype=DTYPE), state_map)


def quadratic_cost(card: RobotCard, task: str, width: float) -> QuadraticCost:
    """The task's quadratic cost in torch: the card's maps and target, ``W / (2 width^2)`` as its weight.

    No card gives a quadratic cost of its own; this one is the saturating cost's second-order expansion at the
    target (``1 - exp(-q / (2 w^2)) ~ q / (2 w^2)``, ``q = |y - target|_W^2``): the same curvature there, no
    saturation far from it (GP-MPC's cost in the wall experiment of Kamthe & Deisenroth 2018).

    Raises:
        KeyError: the task has no cost on its card.
    """
    sat = saturating_cost(card, task, width)
    return QuadraticCost(sat.target, sat.W / (2.0 * width**2), sat.state_dim, sat.angle_idx, sat.A, sat.state_map)


def planning_cost(card: RobotCard, task: str, kind: str, width: float) -> SaturatingCost | QuadraticCost:
    """The cost GP-MPC plans with: ``kind`` ``"saturating"`` (:func:`saturating_cost`) or ``"quadratic"``
    (:func:`quadratic_cost`), both of width ``width``.

    Raises:
        SpecError: an unknown ``kind``.
    """
    if kind == "saturating":
        return saturating_cost(card, task, width)
    if kind == "quadratic":
        return quadratic_cost(card, task, width)
    raise SpecError(f"unknown GP-MPC cost {kind!r}; expected 'saturating' or 'quadratic'")


def wall_constraints(card: RobotCard, task: TaskConfig) -> list[StateConstraint]:
    """The task's wall as a state constraint on the card's wall state (the cart-pole's ``x``): ``x >= wall_x``
    for a wall left of the origin, ``x <= wall_x`` for one on the right; none without a wall."""
    wall = card.wall("wall_x")
    if task.wall_x is None or wall is None:
        return []
    side = -1.0 if task.wall_x < 0 else 1.0  # the row side * x <= side * wall_x keeps the cart off the wall
    coeffs = [0.0] * card.state_dim
    coeffs[card.index(wall.state)] = side
    return [StateConstraint(coeffs=coeffs, upper=side * task.wall_x)]


def task_constraints(card: RobotCard, task: TaskConfig) -> list[StateConstraint]:
    """The task's linear state constraints: its card's (``TaskCard.constraints``), then its wall's
    (:func:`wall_constraints`)."""
    return [*card.task(task.name).constraints, *wall_constraints(card, task)]


def task_cost(card: RobotCard, task: TaskConfig, width: float, wall_penalty: float = 0.0) -> ExpectedCost:
    """The task's saturating cost; with ``wall_penalty > 0``, plus ``wall_penalty`` times the probability of
    breaking each of its constraints (:func:`task_constraints`: the wall, the card's), PILCO's way to respect the
    wall, as its comparison in the GP-MPC paper."""
    cost: SaturatingCost | ConstraintPenalty = saturating_cost(card, task.name, width)
    if wall_penalty <= 0:
        return cost
    for c in task_constraints(card, task):
        cost = ConstraintPenalty(cost, torch.tensor(c.coeffs, dtype=DTYPE), c.upper, wall_penalty)
    return cost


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
