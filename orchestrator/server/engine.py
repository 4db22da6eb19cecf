"""The orchestrator's engine: every state transition of experiments, trials, jobs and leases.

Where it sits: the daemon (:mod:`orchestrator.server.daemon`) decodes a request from the bus and calls
one transition inside a SAVEPOINT of a group commit: :meth:`Engine.submit` and :meth:`Engine.cancel`
(step 1 of the loop), :meth:`Engine.lease` and :meth:`Engine.renew` (step 3), :meth:`Engine.complete`
(steps 4 and 5), and on liveliness changes and lease deadlines :meth:`Engine.worker_alive`,
:meth:`Engine.worker_lost` and :meth:`Engine.expire_leases`. The engine asks the pure
:mod:`orchestrator.server.scheduler` what to do and carries the answer out in the
:class:`~orchestrator.server.store.Store` and the in-memory :class:`~orchestrator.server.index.Index`
together: each kind of change has one private function (``_queue_job``, ``_lease_next``,
``_requeue_job``, ``_close_job``, ``_move_trial``, ..., in :mod:`orchestrator.server.changes`) that
updates both, so they cannot drift apart; the index is rebuilt from the database at start-up and after
any unexpected error. Worker presence and identities are :mod:`orchestrator.server.registry`, the
start-up steps :mod:`orchestrator.server.startup`. Reads that become
messages are in :mod:`orchestrator.server.queries`, model names (meta-RL) in
:mod:`orchestrator.server.models`; progress events are collected in :attr:`Engine.events` and published by
the daemon after the commit.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import time
import uuid
from collections.abc import Callable
from pathlib import Path

from orchestrator.server import scheduler
from orchestrator.server.artifacts import ArtifactStore, Incoming, disk_full
from orchestrator.server.changes import Changes
from orchestrator.server.holders import check_holder
from orchestrator.server.index import LEARNER, Index, Presence, capability
from orchestrator.server.limits import Limits
from orchestrator.server.models import NamedModels, checked_model
from orchestrator.server.queries import Queries
from orchestrator.server.registry import WorkerRegistry
from orchestrator.server.startup import StartUp
from orchestrator.server.store import JobRow, Store
from schemas.errors import BusyError, ConflictError, ForbiddenError, SpecError, StaleLeaseError, StorageFullError
from schemas.messages import (
    Completion,
    CompletionReply,
    ExperimentStatus,
    LearnJob,
    Lease,
    LeaseRequest,
    ProgressEvent,
    Proposal,
    RenewReply,
    RenewRequest,
    RolloutJob,
    TrialRecord,
    TrialState,
)
from schemas.specs import ExperimentSpec, TrialSpec


class Engine(Changes, StartUp, WorkerRegistry):
    """The state machine of the lab over one database.

    Args:
        store: The database (the caller groups transitions in its transactions).
        artifacts: Where trial files go.
        lease_ttl_s: How long a lease lives without renewal.
        clock: Wall-clock seconds, for what is recorded (creation and finish times, events, last seen).
        monotonic: Monotonic seconds, for every deadline: lease expiry never follows a step of the wall
            clock (the database keeps the wall-clock deadline for people to read, nothing decides on it).
        restart_grace_s: At start-up, leases that were live get this long to be renewed.
        limits: Bounds on running experiments, worker rows and proposal sizes.
    """

    def __init__(self, store: Store, artifacts: ArtifactStore, lease_ttl_s: float = 3.0,
                 clock: Callable[[], float] = time.time, restart_grace_s: float = 5.0,
                 monotonic: Callable[[], float] = time.monotonic, limits: Limits | None = None) -> None:
        self.limits = limits or Limits()
        #: The data disk is full: completions are refused "storage full" (retryable), nothing new is leased.
        self.storage_full = False
        self.refused_identity = 0
        self.ignored_tokens = 0
        self.store = store
        self.artifacts = artifacts
        self.lease_ttl_s = lease_ttl_s
        self.clock = clock
        self.monotonic = monotonic
        self.restart_grace_s = restart_grace_s
        self.events: list[ProgressEvent] = []
        self.presence = Presence()
        self.queries = Queries(store, artifacts)
        #: Model names (meta-RL): who holds each, what it points at, what an experiment is pinned to.
        self.models = NamedModels(store)
        self.index = Index()
        with store.transaction():
            #: Experiments set aside at start-up because their rows could not be read (id, reason).
            self.quarantined = self._quarantine_unreadable()
            self._resume(restart_grace_s)
            self.expire_workers()
        self.rebuild_index()

    def rebuild_index(self) -> None:
        """Rebuild the in-memory index from the database (worker presence is kept)."""
        self.index = self.rebuilt_index()

    def rebuilt_index(self) -> Index:
        """A fresh index of what the database holds. Live leases keep their monotonic deadlines (a lease the
        index did not know, at start-up, gets the restart grace period from now) and the fair-share passes
        and what each learner has seen are kept (they live in memory only: after a restart every experiment
        starts level, and its next learn job sends every trial)."""
        known = {lid: live.deadline for lid, live in self.index.leases.items()}
        fresh = self.monotonic() + self.restart_grace_s
        idx = Index.rebuild(self.store, lambda job: known.get(job.lease_id or "", fresh))
        idx.passes, idx.floor = self.index.passes, self.index.floor
        for exp_id, stats in idx.stats.items():  # what the learner has seen: in memory only, kept too
            old = self.index.stats.get(exp_id)
            stats.seen_by_learner = old.seen_by_learner if old is not None else 0
        return idx

    # ------------------------------------------------------------------ submit / cancel
    def submitted_before(self, request_id: str) -> str | None:
        """The experiment an earlier submit with this client request id created, if any."""
        known = self.store.experiment_by_request(request_id)
        return None if known is None else known.id

    def submit(self, spec: ExperimentSpec, request_id: str | None = None, owner: str | None = None) -> str:
        """Store a new experiment and queue its first learn job; returns its id.

        Args:
            spec: The experiment.
            request_id: The client's id of this submit: a retried submit (its reply was lost) gets the
                experiment the first one created instead of a second one.
            owner: The bus identity submitting (from its key); only it may cancel the experiment
                (``None``: in-process callers, anyone may).
        """
        if request_id is not None and (known := self.submitted_before(request_id)) is not None:
            return known
        if len(self.index.specs) >= self.limits.max_running_experiments:
            raise BusyError(f"{len(self.index.specs)} experiments are running, the bound of this lab "
                            f"(--max-running-experiments); submit again when one has finished")
        pin = self.models.admit(spec)  # before anything is stored: a refusal leaves the index as it was
        now = self.clock()
        seq = self.store.next_seq()
        exp_id = f"{spec.name[:40]}-{seq:04d}-{uuid.uuid4().hex[:6]}"
        self._add_experiment(exp_id, seq, spec, now, request_id, owner)
        self.models.record(exp_id, spec, pin, now)
        self._event(exp_id, "submitted", message=f"{spec.algorithm.kind} on {spec.robot.name}/{spec.task.name}")
        self._plan(exp_id)
        return exp_id

    def cancel(self, exp_id: str, identity: str | None = None) -> None:
        """Cancel a running experiment and its open jobs; ``identity`` (the caller's, from its key) must own it.

        Raises:
            NotFoundError: no such experiment.
            ForbiddenError: another identity submitted it; nothing changes.
            ConflictError: it is not running.
        """
        row = self.queries.experiment(exp_id)
        if identity is not None and row.owner is not None and row.owner != identity:
            raise ForbiddenError(f"experiment {exp_id} was submitted by identity {row.owner!r}, not {identity!r}: "
                                 "only its owner may cancel it; nothing changed")
        if row.state != "running":
            raise ConflictError(f"experiment {exp_id} is already {row.state}")
        self._finish(exp_id, "cancelled", "cancelled by user" if identity is None else f"cancelled by {identity}")

    # ------------------------------------------------------------------ leases
    def lease(self, req: LeaseRequest, identity: str | None = None) -> Lease | None:
        """The next job for this worker (fair share between experiments), or ``None`` when nothing is queued.

        ``identity``: the bus identity asking (from its key); the lease is bound to it, and only it may
        renew and complete the lease (``None``: in-process callers, bound to nobody).
        """
        now = self.clock()
        w = req.worker
        if w.role == "sim" and not w.robot:
            raise SpecError("worker.robot: a sim worker must name its robot")
        self._see_worker(w, now, identity)
        if self.storage_full:  # a trial's result could not be stored: hand out no work until space returns
            return None
        cap = capability(w)
        exp_id = scheduler.choose_experiment(self.index.candidates(cap))
        if exp_id is None:
            return None
        job, lease_id = self._lease_next(cap, exp_id, w.worker_id, now, identity)
        spec = self.index.specs[exp_id][0]
        payload: RolloutJob | LearnJob
        if job.kind == "rollout":
            assert job.trial_idx is not None
            self._move_trial(exp_id, job.trial_idx, "queued", "running", worker_id=w.worker_id, attempts=job.attempt)
            trow = self.store.trial(exp_id, job.trial_idx)
            assert trow is not None
            trial = TrialSpec.model_validate_json(trow.spec)
            payload = RolloutJob(experiment_id=exp_id, trial_index=job.trial_idx, robot=spec.robot_for(trial.variant),
                                 task=spec.task, trial=trial)
        else:
            first = self.index.stats[exp_id].seen_by_learner
            payload = LearnJob(experiment_id=exp_id, iteration=int(job.iteration or 0), spec=spec,
                               trials=self.queries.trial_records(exp_id, since=first), first_trial=first,
                               parallelism=max(1, self.census().count("sim", spec.robot.name).alive),
                               remaining_trials=max(0, spec.budget.max_trials - self.index.stats[exp_id].created),
                               base_model=self.models.pin(exp_id))
        return Lease(lease_id=lease_id, job_id=job.id, attempt=job.attempt, ttl_s=self.lease_ttl_s, job=payload)

    def has_work(self, cap: str) -> bool:
        return self.index.has_work(cap)

    def renew(self, req: RenewRequest, identity: str | None = None) -> RenewReply:
        """Extend a live lease; a lease whose experiment was cancelled answers ``cancelled``.

        Raises:
            StaleLeaseError: the lease is not live, not this worker's, or another identity took it.
        """
        live = self.index.leases.get(req.lease_id)
        if live is not None and identity is not None:
            self._check_holder(live.holder, identity, req.lease_id, "renewal")
        if live is None or live.worker_id != req.worker_id:
            job = self.store.job_by_lease(req.lease_id)
            if job is not None and job.state == "cancelled":
                return RenewReply(ttl_s=0.0, cancelled=True)
            raise StaleLeaseError(f"lease {req.lease_id} is no longer current")
        self._renew_lease(live)
        if live.holder is None and identity is not None:  # taken before version 4: bound by this renewal
            live.holder = identity
            self.store.bind_holder(live.job_id, identity)
        return RenewReply(ttl_s=self.lease_ttl_s)

    def complete(self, c: Completion, incoming: Incoming | None = None, identity: str | None = None) -> CompletionReply:
        """Close a lease exactly once: a result, a proposal or a failure.

        ``incoming``: the completion's trial file, already received and synced (the daemon's file
        receiver); it is moved into place instead of written from ``c.mcap_b64``. ``identity``: the bus
        identity completing; a lease another identity took is refused before anything changes.

        Raises:
            StaleLeaseError: the lease is not current (requeued or expired), or another identity took it.
            ConflictError: its experiment was cancelled or finished.
            SpecError: the completion lacks what its outcome needs.
        """
        job = self.store.job_by_lease(c.lease_id)
        if job is not None and identity is not None:
            self._check_holder(job.holder, identity, c.lease_id, "completion")
        if job is None or job.worker_id != c.worker_id:
            raise StaleLeaseError(f"lease {c.lease_id} is not current (requeued after the worker was lost or "
                                  "the lease expired); the result was discarded")
        if job.state == "done":
            return CompletionReply(accepted=True, duplicate=True)
        if job.state == "cancelled":
            raise ConflictError(f"the experiment of lease {c.lease_id} was cancelled or finished")
        if job.state != "leased":
            raise StaleLeaseError(f"lease {c.lease_id} is not current (job is {job.state})")
        if job.holder is None and identity is not None:  # taken before version 4 (an error rolls this back)
            self.store.bind_holder(job.id, identity)
        if c.outcome == "failed":
            self._fail_attempt(job, c.failure_reason or "worker reported a failure", c.retryable)
        elif job.kind == "rollout":
            self._complete_rollout(job, c, incoming)
        else:
            self._complete_learn(job, c)
        return CompletionReply(accepted=True)

    def _complete_rollout(self, job: JobRow, c: Completion, incoming: Incoming | None = None) -> None:
        if c.result is None:
            raise SpecError("result: a rollout completion with outcome 'done' must carry a TrialResult")
        assert job.trial_idx is not None
        path: Path | None = None
        size: int | None = None
        digest: str | None = None
        if incoming is not None:
            idx = job.trial_idx
            path = self._write(lambda: self.artifacts.adopt_trial(job.experiment_id, idx, incoming))
            size, digest = incoming.size, incoming.sha256
        elif c.mcap_b64 is not None:
            try:
                data = base64.b64decode(c.mcap_b64, validate=True)
            except (binascii.Error, ValueError):
                raise SpecError("mcap_b64: not valid base64") from None
            idx = job.trial_idx
            path = self._write(lambda: self.artifacts.write_trial(job.experiment_id, idx, data))
            size, digest = len(data), hashlib.sha256(data).hexdigest()
        self._trial_done(job.experiment_id, job.trial_idx, c.result, path, c.worker_id, size, digest)
        self._close_job(job, "done", self.clock())
        stats = self.index.stats[job.experiment_id]
        self._event(job.experiment_id, "trial_done", trial_index=job.trial_idx, total_cost=c.result.total_cost,
                    success=c.result.success, best_cost=stats.best[0] if stats.best else None,
                    message=f"trial {job.trial_idx}: cost {c.result.total_cost:.3f}"
                    + (" (success)" if c.result.success else ""))
        self._plan(job.experiment_id)

    def _complete_learn(self, job: JobRow, c: Completion) -> None:
        p = c.proposal
        if p is None:
            raise SpecError("proposal: a learn completion with outcome 'done' must carry a Proposal")
        exp_id = job.experiment_id
        iteration = int(job.iteration or 0)
        if p.iteration != iteration:
            raise SpecError(f"proposal.iteration is {p.iteration}; this learn job is iteration {iteration}")
        spec = self.index.specs[exp_id][0]
        created = self.index.stats[exp_id].created
        asked = min(self.limits.max_proposal_trials, max(0, spec.budget.max_trials - created))
        if len(p.trials) > asked:
            raise SpecError(f"proposal.trials: {len(p.trials)} trials; this learn job asked for at most {asked} "
                            "(what is left of the budget, and the lab's bound)")
        for k, t in enumerate(p.trials):
            try:
                spec.check_variant(t.variant)
            except ValueError as e:
                raise SpecError(f"proposal.trials[{k}].variant: {e}") from None
        n = scheduler.trials_to_create(len(p.trials), created, spec.budget.max_trials)
        now = self.clock()
        self.index.stats[exp_id].seen_by_learner = created
        p = self._store_model(exp_id, iteration, p)
        for k, t in enumerate(p.trials[:n]):
            self._add_trial(exp_id, created + k, t.model_copy(update={"iteration": iteration}), iteration)
            self._queue_job(exp_id, "rollout", spec.robot.name, created + k, iteration, now)
        self._record_proposal(exp_id, p.model_copy(update={"stop": p.stop or not p.trials}), now)
        self._close_job(job, "done", now)
        self._event(exp_id, "proposal", message=p.message or f"iteration {iteration}: {n} trial(s) proposed",
                    trial_index=created if n else None, expected_cost_before=p.expected_cost_before,
                    expected_cost_after=p.expected_cost_after)
        self._plan(exp_id)

    # ------------------------------------------------------------------ failures
    def expire_leases(self) -> int:
        """Fail (and requeue, while attempts remain) every lease past its deadline; returns how many."""
        overdue = self.index.overdue(self.monotonic())
        for lid in overdue:
            job = self.store.job_by_lease(lid)
            assert job is not None
            self._fail_attempt(job, f"lease expired (no renewal from {job.worker_id} for {self.lease_ttl_s:g} s)",
                               retryable=True)
        return len(overdue)

    def next_deadline(self) -> float | None:
        """The earliest lease deadline (monotonic seconds), or ``None`` without leases."""
        return self.index.next_deadline()

    def _fail_attempt(self, job: JobRow, reason: str, retryable: bool) -> None:
        now = self.clock()
        spec = self.index.specs[job.experiment_id][0]
        self.store.record_failure(job.id, job.attempt, job.worker_id, reason, now)
        if scheduler.after_failure(job.attempt, spec.max_attempts, retryable) == "requeue":
            self._requeue_job(job, now)
            if job.trial_idx is not None:
                self._move_trial(job.experiment_id, job.trial_idx, "running", "queued", reason=reason)
            self._event(job.experiment_id, "requeued", trial_index=job.trial_idx,
                        message=f"attempt {job.attempt} failed: {reason}; requeued")
            return
        self._close_job(job, "failed", now, reason)
        if job.kind == "learn":
            self._finish(job.experiment_id, "failed", f"learner failed after {job.attempt} attempt(s): {reason}")
            return
        assert job.trial_idx is not None
        self._move_trial(job.experiment_id, job.trial_idx, "running", "failed", reason=reason)
        self._event(job.experiment_id, "trial_failed", trial_index=job.trial_idx, message=reason)
        self._plan(job.experiment_id)

    # ------------------------------------------------------------------ planning
    def _plan(self, exp_id: str) -> None:
        s = self.index.stats[exp_id]
        d = scheduler.plan(s.view(self.index.specs[exp_id][0].budget))
        if d.action == "learn":
            self._queue_job(exp_id, "learn", LEARNER, None, s.iteration, self.clock())
        elif d.action == "finish":
            self._finish(exp_id, "done", d.reason)

    def _finish(self, exp_id: str, state: str, reason: str) -> None:
        now = self.clock()
        for job in self.store.jobs_of(exp_id, ("queued", "leased")):
            self._close_job(job, "cancelled", now, reason)
            if job.trial_idx is not None:
                old: TrialState = "running" if job.state == "leased" else "queued"
                self._move_trial(exp_id, job.trial_idx, old, "cancelled", reason=reason)
        self._event(exp_id, "finished", state=state, message=reason)  # while the index still knows the experiment
        self._close_experiment(exp_id, state, reason, now)

    # ------------------------------------------------------------------ artifacts
    def _store_model(self, exp_id: str, iteration: int, p: Proposal) -> Proposal:
        """Write a proposal's model artifact (before the commit) and check every trial's reference to it.

        Returns:
            The proposal without the artifact's bytes (what the database keeps).

        Raises:
            SpecError: the artifact is not base64, or a trial names a model that is not this one and
                not one stored before (wrong iteration, digest or size).
        """
        data, digest = checked_model(self.artifacts, exp_id, iteration, p)
        if data is not None and digest is not None:
            self._write(lambda: self.artifacts.write_model(exp_id, iteration, data))
            self.models.artifact_stored(exp_id, self.index.specs[exp_id][0], iteration, digest, len(data), self.clock())
        return p.model_copy(update={"model_b64": None})

    def _write(self, write: Callable[[], Path]) -> Path:
        """Run a durable file write (before the commit); a full disk becomes :class:`StorageFullError`."""
        try:
            return write()
        except OSError as e:
            if disk_full(e):
                self.storage_full = True
                raise StorageFullError("the orchestrator's disk is full: nothing was stored; retry when space "
                                       "returns (leasing is paused until then)") from None
            raise

    def _check_holder(self, holder: str | None, identity: str, lease_id: str, what: str) -> None:
        """Refuse (and count) a renewal or completion of a lease that another identity took."""
        try:
            check_holder(holder, identity, lease_id, what)
        except StaleLeaseError:
            self.refused_identity += 1
            raise

    # ------------------------------------------------------------------ reads (the daemon uses self.queries)
    def status(self, exp_id: str | None = None) -> list[ExperimentStatus]:
        return self.queries.status(exp_id)

    def trial_records(self, exp_id: str) -> list[TrialRecord]:
        return self.queries.trial_records(exp_id)

    def trial_data(self, exp_id: str, index: int) -> bytes:
        return self.queries.trial_data(exp_id, index)

    # ------------------------------------------------------------------ events
