"""The row codec: each stored message written and parsed in one place, each base64 payload decoded in one place.

Where it sits: between the :class:`~orchestrator.server.store.Store`'s rows (:mod:`orchestrator.server.rows`,
which hold JSON text) and the
rest of the daemon side, which sees only typed messages. The ledger (:mod:`orchestrator.server.ledger`)
writes a spec, a trial, a result, a proposal through the ``*_json`` functions; the index, the queries,
the start-up recovery and the migrations read them back through the parsers here, so a stored row has
one reader. A running experiment's spec is parsed once, when the index is built or the experiment is
submitted, and kept parsed in the :class:`~orchestrator.server.index.Index`; ``gplab status`` reads its
trial budget from the ``experiments.max_trials`` column and parses no spec.

A parser raises pydantic's ``ValidationError`` for a row that no longer validates (a damaged or
hand-edited database); :func:`reason` turns one into the one-line reason that quarantine and the
``unreadable`` refusal give. :func:`decode_b64` is the one base64 decoder of the trial files (step 4 of
the loop, the completion's ``mcap_b64``) and the model artifacts (step 5, the proposal's ``model_b64``).
"""

from __future__ import annotations

import base64
import binascii
from typing import Any

from pydantic import ValidationError

from orchestrator.server.rows import ExperimentRow, ProposalRow, TrialRow, WorkerRow
from schemas.errors import SpecError, UnreadableError
from schemas.messages import Proposal, TrialRecord, TrialResult, WorkerDescriptor
from schemas.specs import ExperimentSpec, TrialSpec, format_validation_error


def decode_b64(text: str, where: str) -> bytes:
    """The bytes of a base64 field of a message (strict: no characters outside the alphabet).

    Args:
        text: The field's text.
        where: The field, as the refusal names it (``mcap_b64``, ``proposal.model_b64``).

    Raises:
        SpecError: ``<where>: not valid base64``.
    """
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        raise SpecError(f"{where}: not valid base64") from None


def reason(e: ValidationError) -> str:
    """Why a stored row does not validate, in one line (each offending field and what was expected)."""
    return format_validation_error(e).replace("\n", "; ")


def unreadable(what: str, exp_id: str, e: ValidationError) -> UnreadableError:
    """The refusal of a read whose stored rows (``what``: trials, proposals) no longer validate."""
    return UnreadableError(f"the stored {what} of {exp_id} cannot be read: {reason(e)}")


# ------------------------------------------------------------------ writing
def spec_json(spec: ExperimentSpec) -> str:
    return spec.model_dump_json()


def trial_json(trial: TrialSpec) -> str:
    return trial.model_dump_json()


def result_data(result: TrialResult) -> dict[str, Any]:
    """A trial's result as the store takes it (plain JSON data: it copies the cost, success and seconds)."""
    return result.model_dump(mode="json")


def proposal_json(body: Proposal) -> str:
    return body.model_dump_json()


def descriptor_json(w: WorkerDescriptor) -> str:
    return w.model_dump_json()


# ------------------------------------------------------------------ reading
def experiment_spec(row: ExperimentRow) -> ExperimentSpec:
    """The experiment's submitted spec."""
    return ExperimentSpec.model_validate_json(row.spec)


def trial_spec(row: TrialRow) -> TrialSpec:
    """What the trial runs."""
    return TrialSpec.model_validate_json(row.spec)


def trial_result(row: TrialRow) -> TrialResult | None:
    """The trial's result, ``None`` before it is done."""
    return TrialResult.model_validate_json(row.result) if row.result else None


def trial_record(row: TrialRow) -> TrialRecord:
    """The trial as the ``trials`` endpoint and a learn job carry it."""
    return TrialRecord(index=row.idx, state=row.state, spec=trial_spec(row), result=trial_result(row),
                       attempts=row.attempts, worker_id=row.worker_id, mcap_path=row.mcap_path,
                       failure_reason=row.failure_reason)


def proposal(row: ProposalRow) -> Proposal:
    """A learner's stored proposal (without its model artifact's bytes: those are a file)."""
    return Proposal.model_validate_json(row.body)


def descriptor(row: WorkerRow) -> WorkerDescriptor:
    """What a worker said it is, at its last lease."""
    return WorkerDescriptor.model_validate_json(row.descriptor)


def max_trials_of(spec_text: str) -> int:
    """The trial budget of a stored spec, ``0`` when it no longer validates (what ``gplab status`` showed
    before the budget had its column; the migration to store version 5 fills the column with it)."""
    try:
        return ExperimentSpec.model_validate_json(spec_text).budget.max_trials
    except ValidationError:
        return 0
