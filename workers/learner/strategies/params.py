"""Policy parameter vectors <-> policy specs (step 5 of the loop: candidates become trials).

Search strategies (``random``, ``bo``) optimise a flat parameter vector in ``algorithm.bounds``. How
that vector maps onto a policy is the spec's :class:`PolicyLayout`: with ``algorithm.policy ==
"linear"`` it holds the row-major ``actions x states`` gains of a clipped linear state-feedback
policy; with ``"gait"`` it holds the biped gait controller's :data:`~schemas.specs.GAIT_PARAMS`
parameters. :func:`make_trials` turns candidate rows into trial specs with their seeds;
:func:`policy_to_params` reads a finished trial's vector back for the model.

Several starts per candidate (``starts_per_evaluation``): :func:`candidate_count` says how many
candidates a batch can hold when the budget counts every start, :func:`repeat_rows` repeats each
candidate row once per start (``make_trials`` then gives every start its own seed, so its own
perturbed initial state), and :func:`proposed_candidates` counts the distinct rows proposed so far.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

from robots.cards import card_for
from schemas.messages import TrialRecord
from schemas.specs import GAIT_PARAMS, ExperimentSpec, GaitPolicySpec, LinearPolicySpec, TrialSpec
from workers.learner.strategies.base import StrategyError
from workers.learner.strategies.seeding import trial_seeds


@dataclass(frozen=True)
class PolicyLayout:
    """How a parameter vector maps onto a policy of a robot.

    Attributes:
        kind: ``"linear"`` (a row-major ``actions x states`` gain matrix) or ``"gait"`` (the biped's
            gait controller, :data:`~schemas.specs.GAIT_PARAMS` parameters).
        actions: The robot's action dimension.
        states: The robot's state dimension.
    """

    kind: Literal["linear", "gait"]
    actions: int
    states: int

    @property
    def size(self) -> int:
        """Length of the parameter vector: ``actions * states`` for ``"linear"``, ``GAIT_PARAMS`` for ``"gait"``."""
        return GAIT_PARAMS if self.kind == "gait" else self.actions * self.states


def policy_layout(spec: ExperimentSpec) -> PolicyLayout:
    """The layout of the spec's policy: ``spec.algorithm.policy`` (default ``"linear"``) on the spec's
    robot (dimensions from its card, :func:`robots.cards.card_for`)."""
    info = card_for(spec.robot)
    kind: Literal["linear", "gait"] = "gait" if getattr(spec.algorithm, "policy", "linear") == "gait" else "linear"
    return PolicyLayout(kind, info.action_dim, info.state_dim)


def params_to_policy(params: Sequence[float], layout: PolicyLayout) -> LinearPolicySpec | GaitPolicySpec:
    """Map a parameter vector onto the policy ``layout`` describes.

    Args:
        params: ``layout.size`` values: row-major gains (``"linear"``) or gait parameters (``"gait"``).
        layout: The policy layout.

    Returns:
        A clipped linear policy towards the target, or a :class:`~schemas.specs.GaitPolicySpec`.

    Raises:
        StrategyError: The vector length does not match the layout, or a gait parameter is not finite.
    """
    values = [float(v) for v in params]
    if layout.kind == "gait":
        if len(values) != GAIT_PARAMS or not all(math.isfinite(v) for v in values):
            raise StrategyError(f"expected {GAIT_PARAMS} finite gait parameters, got {values}")
        return GaitPolicySpec(params=values)
    u, s = layout.actions, layout.states
    if len(values) != u * s:
        raise StrategyError(f"expected {u * s} policy parameters for a {u}x{s} gain matrix, got {len(values)}")
    weights = [values[i * s : (i + 1) * s] for i in range(u)]
    return LinearPolicySpec(weights=weights, reference="target", saturation="clip")


def policy_to_params(policy: Any) -> list[float] | None:
    """Parameter vector of a linear policy (row-major gains) or a gait policy (its parameters);
    ``None`` for any other policy kind."""
    if isinstance(policy, GaitPolicySpec):
        return [float(v) for v in policy.params]
    if not isinstance(policy, LinearPolicySpec):
        return None
    return [float(v) for row in policy.weights for v in row]


def make_trials(rows: Sequence[Sequence[float]], spec: ExperimentSpec, iteration: int) -> list[TrialSpec]:
    """Turn parameter rows (``n`` rows of ``policy_layout(spec).size``) into the trial specs of
    ``iteration``, each with its derived seed."""
    layout = policy_layout(spec)
    seeds = trial_seeds(spec.seed, iteration, len(rows))
    return [
        TrialSpec(policy=params_to_policy(row, layout), seed=seed, iteration=iteration)
        for row, seed in zip(rows, seeds, strict=True)
    ]


def candidate_count(wanted: int, starts: int, remaining_trials: int) -> int:
    """Candidates of a batch whose candidates run from ``starts`` starts, one trial each.

    At most ``wanted``, at most ``ceil(remaining_trials / starts)`` (the budget counts every start), at
    least 1 while any trial is left; 0 when none is.

    Raises:
        ValueError: ``starts < 1`` or a negative count.
    """
    if starts < 1 or wanted < 0 or remaining_trials < 0:
        raise ValueError(f"expected starts >= 1 and non-negative counts, got wanted={wanted}, starts={starts}, "
                         f"remaining_trials={remaining_trials}")
    if remaining_trials == 0:
        return 0
    return max(1, min(wanted, -(-remaining_trials // starts)))


def repeat_rows(rows: Sequence[Sequence[float]], starts: int, remaining_trials: int) -> list[list[float]]:
    """Each candidate row ``starts`` times in a row, cut to ``remaining_trials`` rows.

    Only the last candidate can lose starts to the cut (a budget that is not a multiple of
    ``starts``); its finished starts are still observations of it.

    Raises:
        ValueError: ``starts < 1`` or ``remaining_trials < 0``.
    """
    if starts < 1 or remaining_trials < 0:
        raise ValueError(f"expected starts >= 1 and remaining_trials >= 0, got {starts}, {remaining_trials}")
    out = [[float(v) for v in row] for row in rows for _ in range(starts)]
    return out[:remaining_trials]


def proposed_candidates(trials: Sequence[TrialRecord]) -> int:
    """Distinct candidates among ``trials``: distinct parameter rows, plus
    every trial of a policy without a parameter vector."""
    rows: set[tuple[float, ...]] = set()
    other = 0
    for t in trials:
        params = policy_to_params(t.spec.policy)
        if params is None:
            other += 1
        else:
            rows.add(tuple(params))
    return len(rows) + other
