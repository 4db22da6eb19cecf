"""Magnitude caps of the contract: the largest value a cost, a state, an action or a parameter may have.

Where it sits: under every model that carries physical numbers (steps 1, 4 and 5 of the loop). The base
model (:mod:`schemas.base`) refuses ``NaN`` and ``Infinity``; finite extremes (``1e308``) passed it and
broke the learner further on (a box of ``+-1e308`` has an infinite width, so every draw from it is
infinite; BO fed costs of ``+-1e308`` overflows its standardisation into ``NaN`` gradients). These caps
close that gap where physics allows: each is far beyond any real robot's value and far below where float64
arithmetic in the learner (sums over a trial, squares in a GP, the width of a search box) overflows.

========================  ===========  ==========================================================
cap                       value        where
========================  ===========  ==========================================================
:data:`MAX_STEP_COST`     ``1e9``      ``|cost|`` of one step (``StepRecord.cost``); a violation's
                                       step carries the cut-off steps' cost (at most ~1e5 steps x
                                       the task's largest step cost, 1 for the saturating costs)
:data:`MAX_TRIAL_COST`    ``1e12``     ``|total_cost|`` of a trial (``TrialResult``), the expected
                                       costs of a proposal
:data:`MAX_STATE`         ``1e9``      each state and action entry of a trial file (m, rad, m/s,
                                       N, N m: a robot's are below 1e4)
:data:`MAX_PARAM`         ``1e6``      each gain, policy parameter and search-box bound of a spec
                                       (``LinearPolicySpec``, ``GaitPolicySpec``, PILCO params,
                                       ``bounds`` of ``random`` and ``bo``)
:data:`MAX_INFO`          ``1e12``     each value a controller reports per step (``StepRecord.info``)
========================  ===========  ==========================================================

A value beyond its cap is refused with the field named (``bounds[0]``, ``weights[1][2]``,
``total_cost``); :func:`check_magnitudes` checks a list (of rows) and names the first entry beyond.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Annotated, Any

from pydantic import Field

#: Largest ``|cost|`` of one control step.
MAX_STEP_COST = 1e9
#: Largest ``|total_cost|`` of one trial.
MAX_TRIAL_COST = 1e12
#: Largest ``|value|`` of a recorded state or action entry.
MAX_STATE = 1e9
#: Largest ``|value|`` of a gain, a policy parameter or a search-box bound.
MAX_PARAM = 1e6
#: Largest ``|value|`` a controller reports for a step (planning time, expected cost).
MAX_INFO = 1e12

#: A trial's cost: finite and within :data:`MAX_TRIAL_COST`.
TrialCost = Annotated[float, Field(ge=-MAX_TRIAL_COST, le=MAX_TRIAL_COST)]
#: One step's cost: finite and within :data:`MAX_STEP_COST`.
StepCost = Annotated[float, Field(ge=-MAX_STEP_COST, le=MAX_STEP_COST)]
#: A recorded state or action entry: within :data:`MAX_STATE`.
StateValue = Annotated[float, Field(ge=-MAX_STATE, le=MAX_STATE)]
#: A gain, policy parameter or bound: within :data:`MAX_PARAM`.
Param = Annotated[float, Field(ge=-MAX_PARAM, le=MAX_PARAM)]
#: A value a controller reports for a step: within :data:`MAX_INFO`.
InfoValue = Annotated[float, Field(ge=-MAX_INFO, le=MAX_INFO)]


def check_magnitudes(values: Sequence[Any], name: str, cap: float = MAX_PARAM) -> None:
    """Refuse a list (or a list of rows) with an entry that is not finite or beyond ``cap`` in magnitude.

    Args:
        values: The entries, flat or as rows.
        name: The field, as the refusal names it (``weights``).
        cap: The largest magnitude allowed.

    Raises:
        ValueError: ``<name>[i][j] = v: expected a finite value with |v| <= cap``.
    """
    for i, row in enumerate(values):
        entries: list[tuple[str, float]]
        if isinstance(row, int | float):
            entries = [(f"[{i}]", float(row))]
        else:
            entries = [(f"[{i}][{j}]", float(v)) for j, v in enumerate(row)]
        for where, v in entries:
            if not (math.isfinite(v) and abs(v) <= cap):
                raise ValueError(f"{name}{where} = {v!r}: expected a finite value with |value| <= {cap:g}")
