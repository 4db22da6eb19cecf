"""Reads of the orchestrator's records as messages: status, trials, proposals, trial data, workers.

Where it sits: the daemon's ``status``, ``trials``, ``cancel``, ``workers`` and ``trial-data``
endpoints answer from here (``gplab status/watch/workers`` and the SDK), and so does the engine when
it builds a learn job (step 5 of the loop: the experiment's trial records). Every read goes to the
:class:`~orchestrator.server.store.Store` or the :class:`~orchestrator.server.artifacts.ArtifactStore`;
nothing here changes state. Who is alive and busy comes in as a
:class:`~orchestrator.server.index.Census` (the engine's in-memory view). Stored rows are parsed by the
row codec (:mod:`orchestrator.server.codec`); a running experiment's spec comes parsed from the index,
and a status reads the trial budget from its column, parsing no spec. The trials endpoint reads one page
(:meth:`Queries.trials_page`: ranges of the primary keys), so an experiment of 10^5 trials is never read whole
per request; a running experiment's status comes from the engine's index (its counts and aggregates, kept as
its trials move) and a finished one's is counted in SQL once.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

from pydantic import ValidationError

from orchestrator.server import codec
from orchestrator.server.artifacts import ArtifactStore
from orchestrator.server.index import Census, Stats
from orchestrator.server.rows import ExperimentRow, WorkerRow
from orchestrator.server.store import Store
from schemas.errors import NotFoundError
from schemas.messages import ExperimentStatus, Proposal, TrialRecord, TrialsReply, TrialsRequest, WorkerStatus
from schemas.specs import ExperimentSpec


class Queries:
    """The read side of the engine.

    Args:
        store: The database.
        artifacts: The trial files.
        running_spec: The parsed spec of a running experiment, ``None`` for one that is not running (its
            row is parsed then); default: every spec is parsed from its row.
    """

    def __init__(self, store: Store, artifacts: ArtifactStore,
                 running_spec: Callable[[str], ExperimentSpec | None] | None = None,
                 running_stats: Callable[[str], Stats | None] | None = None) -> None:
        self.store = store
        self.artifacts = artifacts
        self.running_spec = running_spec or (lambda exp_id: None)
        self.running_stats = running_stats or (lambda exp_id: None)
        #: The status of each finished experiment, read once (its trials no longer change).
        self._finished: dict[tuple[str, str, float | None], ExperimentStatus] = {}

    def experiment(self, exp_id: str) -> ExperimentRow:
        """The experiment's row.

        Raises:
            NotFoundError: no such experiment.
        """
        row = self.store.experiment(exp_id)
        if row is None:
            raise NotFoundError(f"no experiment {exp_id!r}")
        return row

    def status(self, exp_id: str | None = None) -> list[ExperimentStatus]:
        """One experiment's status, or every experiment's (oldest first).

        Raises:
            NotFoundError: ``exp_id`` names no experiment.
        """
        rows = [self.experiment(exp_id)] if exp_id else self.store.experiments()
        return [self._status(r) for r in rows]

    def _status(self, r: ExperimentRow) -> ExperimentStatus:
        """A running experiment's counts and aggregates come from the engine's index (kept as its trials move,
        no row read), a finished one's from SQL once."""
        key = (r.id, r.state, r.finished_at)
        if key in self._finished:
            return self._finished[key]
        stats = self.running_stats(r.id) if r.state == "running" else None
        if stats is not None:
            counts: Mapping[str, int] = stats.counts
            best_cost, best_trial = stats.best if stats.best is not None else (None, None)
            any_success, interaction_s = stats.any_success, stats.interaction_s
        else:
            counts = self.store.trial_counts(r.id)
            agg = self.store.trial_aggregates(r.id)
            best_cost, best_trial, any_success, interaction_s = (agg.best_cost, agg.best_trial, agg.any_success,
                                                                 agg.interaction_s)
        status = ExperimentStatus(
            experiment_id=r.id, name=r.name, state=r.state,
            robot=r.robot, algorithm=r.algorithm, trials_done=counts.get("done", 0),
            trials_failed=counts.get("failed", 0), trials_running=counts.get("running", 0),
            trials_queued=counts.get("queued", 0), max_trials=r.max_trials,
            iteration=r.iteration, best_cost=best_cost, best_trial=best_trial,
            any_success=any_success, interaction_s=interaction_s, created_at=r.created_at,
            finished_at=r.finished_at, reason=r.reason, data_dir=str(self.artifacts.experiment_dir(r.id)),
            owner=r.owner)
        if r.state != "running":
            self._finished[key] = status
        return status

    def trial_records(self, exp_id: str, since: int = 0, limit: int | None = None) -> list[TrialRecord]:
        """The trials of the experiment with index ``>= since``, in index order, at most ``limit`` (``None``:
        all of them); a trial of a robot variant says what its variant overrides (``variant_overrides``).

        Raises:
            NotFoundError: no such experiment.
        """
        row = self.experiment(exp_id)
        try:
            records = [codec.trial_record(r) for r in self.store.trials(exp_id, since, limit)]
            if any(t.spec.variant is not None for t in records):  # say what each trial's robot variant changes
                spec = self.running_spec(exp_id) or codec.experiment_spec(row)
                records = [t.model_copy(update={"variant_overrides": spec.variant_overrides(t.spec.variant)})
                           for t in records]
            return records
        except ValidationError as e:
            raise codec.unreadable("trials", exp_id, e) from None

    def unreadable(self, exp_id: str, since_trial: int = 0, since_iteration: int = 0) -> str | None:
        """Why the stored rows of an experiment cannot be read (its spec, its trials from index ``since_trial``
        and its proposals from iteration ``since_iteration``), or ``None``."""
        row = self.experiment(exp_id)
        try:
            codec.experiment_spec(row)
            for t in self.store.trials(exp_id, since_trial):
                codec.trial_record(t)
            for p in self.store.proposals(exp_id, since_iteration):
                codec.proposal(p)
        except ValidationError as e:
            return codec.reason(e)
        return None

    def proposals(self, exp_id: str, since: int = 0, limit: int | None = None) -> list[Proposal]:
        """The learner's proposals for the experiment of iteration ``>= since``, in iteration order, at most
        ``limit`` (``None``: all of them)."""
        try:
            return [codec.proposal(r) for r in self.store.proposals(exp_id, since, limit)]
        except ValidationError as e:
            raise codec.unreadable("proposals", exp_id, e) from None

    def trials_page(self, req: TrialsRequest) -> TrialsReply:
        """One page of trials and proposals (``orch/trials``): a range of each primary key, one row past the
        page read to tell whether more remain.

        Raises:
            NotFoundError: no such experiment.
        """
        trials = self.trial_records(req.experiment_id, req.since, req.limit + 1)
        more = len(trials) > req.limit
        proposals = self.proposals(req.experiment_id, req.proposals_since, req.proposals_limit + 1)
        more_p = len(proposals) > req.proposals_limit
        trials, proposals = trials[: req.limit], proposals[: req.proposals_limit]
        next_p = (proposals[-1].iteration + 1 if proposals else req.proposals_since) if more_p else None
        return TrialsReply(trials=trials, proposals=proposals, next_proposals_since=next_p,
                           next_since=(trials[-1].index + 1 if trials else req.since) if more else None)

    def trial_data(self, exp_id: str, index: int) -> bytes:
        """One trial's MCAP file.

        Raises:
            NotFoundError: no such experiment, or the trial has no recorded data.
        """
        self.experiment(exp_id)
        return self.artifacts.read_trial(exp_id, index)

    def model_data(self, exp_id: str, iteration: int) -> bytes:
        """The model artifact a learn iteration stored.

        Raises:
            NotFoundError: no such experiment, or that iteration stored no model.
        """
        self.experiment(exp_id)
        return self.artifacts.read_model(exp_id, iteration)

    def workers(self, census: Census) -> list[WorkerStatus]:
        """Every worker that ever leased, alive or not, busy or idle according to ``census``."""
        return [_worker_status(r, census) for r in self.store.workers()]


def _worker_status(r: WorkerRow, census: Census) -> WorkerStatus:
    return WorkerStatus(descriptor=codec.descriptor(r), alive=census.is_alive(r.id),
                        busy=census.is_busy(r.id), leases=census.leases_of(r.id), last_seen=r.last_seen,
                        jobs_done=r.jobs_done)
