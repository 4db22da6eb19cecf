"""The learner's data loader and its quarantine: a bad trial is set aside with a reason, the job goes on.

Where it sits: step 5 of the loop, between the learn job (its trial records) plus the trial files fetched
through :class:`~workers.learner.strategies.base.TrialData`, and every strategy. :meth:`Strategy.propose
<workers.learner.strategies.base.Strategy.propose>` calls :func:`screen` before the strategy sees the job:

* every finished trial's record is validated again under the current contract (:mod:`schemas.magnitudes`:
  a cost of ``1e308`` or a gain of ``1e300`` from a store written before the caps, non-finite values);
* for the strategies that learn from trajectories (PILCO, GP-MPC, meta-RL), every finished trial's MCAP file
  is fetched once per process and checked by the contract's :func:`~schemas.trial_file.check_trial_file`
  (the same check the orchestrator runs before it stores a file) against the trial's result, then parsed:
  :func:`trajectory` is the one place the learner reads a trial file.

A trial that fails is *quarantined*: the job the strategy sees has it as ``failed`` with the reason and no
result, so no strategy learns from it, and the proposal reports it (diagnostics ``quarantined_trials`` and
``quarantined_trial_<index>``, the reasons in its message; the learner service logs them). Fetch errors are
not quarantine: an orchestrator that is away makes the job retry, as before.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar

import numpy as np
from pydantic import ValidationError

from schemas.messages import LearnJob, Proposal, TrialRecord, TrialResult
from schemas.specs import TrialSpec
from schemas.trial_file import check_trial_file
from workers.cache import ArtifactCache
from workers.recording import read_trial_mcap

if TYPE_CHECKING:  # (base calls screen: the accessor's type only, no import cycle)
    from workers.learner.strategies.base import TrialData

_CACHE_SIZE = 4096
#: A trial's ``(states (T+1, S), actions (T, U))``, or the reason its file is quarantined.
Loaded = tuple[np.ndarray, np.ndarray] | str
_LOADED: ArtifactCache[tuple[str, int], Loaded] = ArtifactCache(_CACHE_SIZE)


def clear_cache() -> None:
    """Forget every loaded trial and verdict (tests)."""
    _LOADED.clear()


def _first_error(what: str, e: ValidationError) -> str:
    err = e.errors()[0]
    where = ".".join(str(p) for p in err["loc"])
    more = f" ({e.error_count() - 1} more)" if e.error_count() > 1 else ""
    return f"{what}.{where}: {err['msg']}{more}" if where else f"{what}: {err['msg']}{more}"


def record_problem(trial: TrialRecord) -> str | None:
    """Why a finished trial's record breaks the current contract (``None``: it does not).

    The record is validated again (its result and spec), so a value a store kept from before a cap, or a
    record built without validation, is named as the wire would name it (``result.total_cost: ...``).
    """
    try:
        if trial.result is not None:
            TrialResult.model_validate_json(trial.result.model_dump_json())  # as the wire would read it
    except ValidationError as e:
        return _first_error("result", e)
    try:
        TrialSpec.model_validate_json(trial.spec.model_dump_json())
    except ValidationError as e:
        return _first_error("spec", e)
    return None


def load(experiment_id: str, trial: TrialRecord, data: TrialData) -> Loaded:
    """A trial's states and actions, or why its file is quarantined; fetched and checked once per process."""
    def parse() -> Loaded:
        raw = data.mcap(trial.index)
        reasons = check_trial_file(raw, trial.result, same_summary=False)
        if reasons:
            return "trial file: " + "; ".join(reasons)
        recorded = read_trial_mcap(raw)
        if recorded.record == "summary":  # (a spec with record: summary refuses these strategies)
            return "trial file: recorded as a summary (record: summary), it has no steps to learn from"
        parsed = recorded.trajectory
        states = np.asarray(parsed.states, dtype=np.float64)
        actions = np.asarray(parsed.actions, dtype=np.float64)
        return states[: actions.shape[0] + 1], actions

    return _LOADED.get((experiment_id, trial.index), parse)


@dataclass
class Screened:
    """A learn job with its bad trials quarantined.

    Attributes:
        job: The job the strategy sees: each quarantined trial ``failed``, with the reason and no result.
        quarantined: The reason of each quarantined trial, by index.
    """

    job: LearnJob
    quarantined: dict[int, str] = field(default_factory=dict)

    PREFIX: ClassVar[str] = "quarantined by the learner: "

    def report(self, proposal: Proposal) -> Proposal:
        """``proposal`` with the quarantine in its diagnostics and message (unchanged when none)."""
        if not self.quarantined:
            return proposal
        diagnostics = dict(proposal.diagnostics, quarantined_trials=float(len(self.quarantined)))
        diagnostics.update({f"quarantined_trial_{i}": 1.0 for i in self.quarantined})
        note = "; ".join(f"trial {i} quarantined ({why})" for i, why in sorted(self.quarantined.items()))
        message = f"{proposal.message}; {note}" if proposal.message else note
        return proposal.model_copy(update={"diagnostics": diagnostics, "message": message})


def screen(job: LearnJob, data: TrialData | None) -> Screened:
    """Quarantine the finished trials whose record, or (with ``data``) whose file, breaks the contract.

    Args:
        job: The learn job.
        data: The trial files, for a strategy that learns from trajectories; ``None``: records only.

    Returns:
        The job as the strategy should see it, and the reasons.
    """
    quarantined: dict[int, str] = {}
    for t in job.trials:
        if t.state != "done" or t.result is None:
            continue
        why = record_problem(t)
        if why is None and data is not None:
            loaded = load(job.experiment_id, t, data)
            why = loaded if isinstance(loaded, str) else None
        if why is not None:
            quarantined[t.index] = why
    if not quarantined:
        return Screened(job)
    trials = [t.model_copy(update={"state": "failed", "result": None,
                                   "failure_reason": Screened.PREFIX + quarantined[t.index]})
              if t.index in quarantined else t for t in job.trials]
    return Screened(job.model_copy(update={"trials": trials}), quarantined)
