"""What a learn job has observed so far (step 5 of the loop: finished trials become model data).

A learn job carries every trial of the experiment. :func:`collect_observations` splits them into the
usable observations of a search strategy (one parameter row and finite total cost per trial that
finished cleanly), the parameter rows still pending (queued or running) and a count of the excluded
rest (failed, no result, non-finite cost, another policy kind or size). One bad trial therefore
never reaches a model. :func:`observation_summary` gives the counts and the incumbent (the best
observed trial) that every search strategy reports.

Candidates run from several starts (``starts_per_evaluation > 1``) are several trials with the same
parameter row. :func:`group_candidates` collects them again, and :func:`best_candidate` is then the
incumbent: the lowest *mean* cost over a candidate's finished starts, among the candidates with the
most starts finished (up to ``starts_per_evaluation``), so one lucky start never makes a gait the
incumbent. With ``replicate: survivors``, :func:`survivors_to_confirm` picks the candidates that earn
another start.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

from schemas.messages import TrialRecord
from schemas.predictions import Incumbent
from workers.learner.strategies.params import policy_to_params


@dataclass
class Observations:
    """Usable data of a job: one row per successful trial of the searched policy.

    Attributes:
        X: ``n x d`` parameter rows.
        costs: ``n`` total costs (lower is better).
        indices: ``n`` trial indices.
        pending: parameter rows of trials still queued or running (no result yet).
        excluded: number of finished trials left out (failed, no result, non-finite cost, wrong shape).
    """

    X: list[list[float]] = field(default_factory=list)
    costs: list[float] = field(default_factory=list)
    indices: list[int] = field(default_factory=list)
    pending: list[list[float]] = field(default_factory=list)
    excluded: int = 0

    def __len__(self) -> int:
        return len(self.costs)

    def best(self) -> int | None:
        """Position (into ``X``/``costs``) of the lowest cost (the first on ties), or ``None`` when empty."""
        return min(range(len(self.costs)), key=self.costs.__getitem__) if self.costs else None


def is_usable(trial: TrialRecord) -> bool:
    """True for a trial that finished and reported a finite cost without a failure reason."""
    r = trial.result
    return (
        trial.state == "done"
        and trial.failure_reason is None
        and r is not None
        and r.failure_reason is None
        and math.isfinite(r.total_cost)
    )


def collect_observations(trials: Sequence[TrialRecord], dim: int) -> Observations:
    """Split a job's trials into usable observations, pending points and the excluded rest.

    Args:
        trials: The job's trial records.
        dim: Length of the searched parameter vector; trials with another length are excluded.
    """
    obs = Observations()
    for t in trials:
        params = policy_to_params(t.spec.policy)
        if params is not None and len(params) != dim:
            params = None
        if t.state in ("queued", "running") and t.result is None:
            if params is not None:
                obs.pending.append(params)
        elif params is not None and t.result is not None and is_usable(t):
            obs.X.append(params)
            obs.costs.append(float(t.result.total_cost))
            obs.indices.append(t.index)
        else:
            obs.excluded += 1
    return obs


@dataclass(frozen=True)
class Candidate:
    """One parameter row and its finished starts (trials with exactly that row).

    Attributes:
        params: The ``d`` parameters.
        positions: Positions of its observations in ``Observations.X`` / ``costs``, in order.
        indices: Their trial indices.
        costs: Their total costs.
    """

    params: list[float]
    positions: list[int]
    indices: list[int]
    costs: list[float]

    @property
    def starts(self) -> int:
        """Finished starts of the candidate."""
        return len(self.positions)

    @property
    def mean_cost(self) -> float:
        """Mean total cost over the finished starts."""
        return math.fsum(self.costs) / len(self.costs)


def group_candidates(obs: Observations) -> list[Candidate]:
    """Group the observations by identical parameter row, in order of first appearance.

    Rows are compared exactly: the starts of one candidate carry the same floats (one proposed row,
    repeated), while two proposed candidates differ in some parameter.
    """
    groups: dict[tuple[float, ...], Candidate] = {}
    for pos, (row, cost, index) in enumerate(zip(obs.X, obs.costs, obs.indices, strict=True)):
        c = groups.setdefault(tuple(row), Candidate(list(row), [], [], []))
        c.positions.append(pos)
        c.indices.append(index)
        c.costs.append(cost)
    return list(groups.values())


def best_candidate(obs: Observations, starts: int) -> Candidate | None:
    """The incumbent of a search whose candidates run from ``starts`` starts each.

    Among the candidates with at least ``min(starts, most finished starts of any candidate)`` finished
    starts, the one with the lowest mean cost (the first on ties); ``None`` without observations. With
    ``starts == 1`` this is the lowest single cost, :meth:`Observations.best`.

    Raises:
        ValueError: ``starts < 1``.
    """
    if starts < 1:
        raise ValueError(f"a candidate runs from at least one start, got starts={starts}")
    groups = group_candidates(obs)
    if not groups:
        return None
    need = min(starts, max(c.starts for c in groups))
    return min((c for c in groups if c.starts >= need), key=lambda c: c.mean_cost)


def observation_summary(obs: Observations, starts: int = 1) -> tuple[dict[str, float], Incumbent | None]:
    """Diagnostics (counts, best observed cost) and the incumbent of ``obs``.

    Args:
        obs: The job's observations.
        starts: Starts per candidate (``starts_per_evaluation``); above 1 the incumbent is
            :func:`best_candidate` and its cost the mean over its starts.

    Returns:
        ``diagnostics`` with ``n_observations``, ``n_excluded``, ``n_pending`` and, when there is an
        observation, ``best_observed_cost``; the :class:`~schemas.predictions.Incumbent`
        (``trial_index``, ``params``, ``cost``) when there is one, else ``None``. With ``starts > 1``
        also ``n_candidates`` in the diagnostics and ``trial_indices`` / ``starts`` in the incumbent
        (``trial_index`` is then its first start).
    """
    diagnostics = {"n_observations": float(len(obs)), "n_excluded": float(obs.excluded),
                   "n_pending": float(len(obs.pending))}
    if starts > 1:
        diagnostics["n_candidates"] = float(len(group_candidates(obs)))
        c = best_candidate(obs, starts)
        if c is None:
            return diagnostics, None
        diagnostics["best_observed_cost"] = c.mean_cost
        return diagnostics, Incumbent(trial_index=c.indices[0], trial_indices=c.indices, params=c.params,
                                      cost=c.mean_cost, starts=c.starts)
    b = obs.best()
    if b is None:
        return diagnostics, None
    diagnostics["best_observed_cost"] = obs.costs[b]
    return diagnostics, Incumbent(trial_index=obs.indices[b], params=obs.X[b], cost=obs.costs[b])


def survivors_to_confirm(trials: Sequence[TrialRecord], dim: int, starts: int, horizon: int,
                         slots: int) -> list[list[float]]:
    """Candidates to run from one more start (``replicate: survivors``), best first.

    A candidate qualifies when it has at least one finished start, every finished start ran all
    ``horizon`` control steps (no fall, no failure), and its trials so far (finished, queued or
    running) number fewer than ``starts``. The qualifying candidates are ranked by their mean cost over
    the finished starts (the first seen on ties) and the first ``slots`` returned, one row each: a
    candidate gets at most one more start per batch, so the next is only spent once this one stood.

    Args:
        trials: The job's trial records.
        dim: Length of the searched parameter vector.
        starts: Starts a candidate should reach (``starts_per_evaluation``).
        horizon: Control steps of a full trial.
        slots: Most rows to return.

    Returns:
        Up to ``slots`` parameter rows.

    Raises:
        ValueError: ``starts``, ``horizon`` or ``slots`` below 1.
    """
    if starts < 1 or horizon < 1 or slots < 1:
        raise ValueError(f"expected starts, horizon and slots >= 1, got {starts}, {horizon}, {slots}")
    tried: dict[tuple[float, ...], int] = {}
    fell: set[tuple[float, ...]] = set()
    for t in trials:
        params = policy_to_params(t.spec.policy)
        if params is None or len(params) != dim:
            continue
        key = tuple(params)
        tried[key] = tried.get(key, 0) + 1
        finished = t.state not in ("queued", "running") or t.result is not None
        if finished and not (is_usable(t) and t.result is not None and t.result.steps >= horizon):
            fell.add(key)
    obs = collect_observations(trials, dim)
    ok = [c for c in group_candidates(obs) if tuple(c.params) not in fell and tried[tuple(c.params)] < starts]
    ok.sort(key=lambda c: c.mean_cost)  # stable: the first seen on ties
    return [list(c.params) for c in ok[:slots]]
