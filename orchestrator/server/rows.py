"""The typed rows of the orchestrator's database: one frozen dataclass per table, its fields the columns.

Where it sits: every read of the :class:`~orchestrator.server.store.Store` returns these
(:class:`ExperimentRow`, :class:`TrialRow`, :class:`JobRow`, :class:`ProposalRow`, :class:`WorkerRow`,
:class:`NamedModelRow`, :class:`ModelPinRow`, and the sums :class:`TrialAggregates`), selected by an
explicit column list: the row type's field names, in order (a test checks them against the on-disk
format of :mod:`orchestrator.server.migrations`). A row holds its messages as stored JSON text; the row
codec (:mod:`orchestrator.server.codec`) is their one reader and writer.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from schemas.messages import ExperimentState, JobKind, TrialState

JobState = Literal["queued", "leased", "done", "failed", "cancelled"]


@dataclass(frozen=True)
class ExperimentRow:
    """One row of ``experiments``; ``spec`` is the submitted :class:`~schemas.specs.ExperimentSpec` as JSON."""

    id: str
    seq: int
    name: str
    spec: str
    robot: str
    algorithm: str
    priority: int
    state: ExperimentState
    iteration: int
    strategy_stop: bool
    created_at: float
    finished_at: float | None
    reason: str | None
    request_id: str | None = None
    owner: str | None = None  # the bus identity that submitted it (None: before version 4, or in-process)
    max_trials: int = 0  # the spec's trial budget (``gplab status`` reads it here; 0: a stored spec unreadable)

    def __post_init__(self) -> None:
        object.__setattr__(self, "strategy_stop", bool(self.strategy_stop))  # stored as 0 / 1


@dataclass(frozen=True)
class TrialRow:
    """One row of ``trials``; ``spec`` and ``result`` are a TrialSpec and a TrialResult as JSON.

    ``total_cost``, ``success`` and ``interaction_s`` copy the result's fields for the aggregates.
    """

    experiment_id: str
    idx: int
    state: TrialState
    spec: str
    iteration: int
    result: str | None
    attempts: int
    worker_id: str | None
    mcap_path: str | None
    failure_reason: str | None
    total_cost: float | None
    success: bool | None
    interaction_s: float | None
    mcap_size: int | None = None
    mcap_sha256: str | None = None

    def __post_init__(self) -> None:
        if self.success is not None:
            object.__setattr__(self, "success", bool(self.success))  # stored as 0 / 1


@dataclass(frozen=True)
class JobRow:
    """One row of ``jobs`` (without its bookkeeping columns ``reason``, ``created_at``, ``updated_at``)."""

    id: int
    experiment_id: str
    kind: JobKind
    capability: str
    trial_idx: int | None
    iteration: int | None
    state: JobState
    attempt: int
    lease_id: str | None
    worker_id: str | None
    deadline: float | None
    holder: str | None = None  # the bus identity that took the current lease (None: taken before version 4)
    #: The lease's deadline on the host's monotonic clock (its boot: ``meta.boot_id``); None before version 6.
    mono_deadline: float | None = None


@dataclass(frozen=True)
class ProposalRow:
    """One row of ``proposals``; ``body`` is a :class:`~schemas.messages.Proposal` as JSON."""

    experiment_id: str
    iteration: int
    body: str
    created_at: float


@dataclass(frozen=True)
class WorkerRow:
    """One row of ``workers``; ``descriptor`` is a :class:`~schemas.messages.WorkerDescriptor` as JSON."""

    id: str
    descriptor: str
    alive: bool
    last_seen: float
    jobs_done: int
    identity: str | None = None  # the bus identity that registered this worker id (None: in-process, or earlier)

    def __post_init__(self) -> None:
        object.__setattr__(self, "alive", bool(self.alive))  # stored as 0 / 1


@dataclass(frozen=True)
class NamedModelRow:
    """One row of ``named_models``: a name, the experiment holding it and the artifact it points to (``None``
    until that experiment's learner ships one)."""

    name: str
    experiment_id: str
    iteration: int | None
    sha256: str | None
    size: int | None
    robot: str
    algorithm: str
    created_at: float
    updated_at: float


@dataclass(frozen=True)
class ModelPinRow:
    """One row of ``model_pins``: the named model artifact an experiment starts from, as pinned at its submit."""

    experiment_id: str
    name: str
    source_experiment: str
    iteration: int
    sha256: str
    size: int
    created_at: float


@dataclass(frozen=True)
class TrialAggregates:
    """What the done trials of one experiment add up to."""

    best_cost: float | None
    best_trial: int | None
    any_success: bool
    interaction_s: float
