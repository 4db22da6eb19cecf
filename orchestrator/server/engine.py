"""The orchestrator's engine: every state transition of experiments, trials, jobs and leases.

Where it sits: the daemon (:mod:`orchestrator.server.daemon`) decodes a request from the bus and its
handler (:mod:`orchestrator.server.handlers`) calls one transition inside a SAVEPOINT of a group commit:
:meth:`Engine.submit` and :meth:`Engine.cancel` (step 1 of the loop), :meth:`Engine.lease` and
:meth:`Engine.renew` (step 3), :meth:`Engine.complete` (steps 4 and 5), and on liveliness changes and lease
deadlines :meth:`Engine.worker_alive`, :meth:`Engine.worker_lost` and :meth:`Engine.expire_leases`.

The engine is composed of parts with their own interfaces: the :class:`~orchestrator.server.ledger.Ledger`
(the store and the in-memory index, changed together, and the progress events), the
:class:`~orchestrator.server.registry.WorkerRegistry` (worker presence and identities: it returns a lost
worker's leases, the engine fails them), the :class:`~orchestrator.server.queries.Queries` (reads as
messages) and the :class:`~orchestrator.server.models.NamedModels` (model names, meta-RL). At construction
it runs the start-up recovery (:mod:`orchestrator.server.startup`). A transition checks its request here,
writes its files (the :class:`~orchestrator.server.artifacts.ArtifactStore`) and leaves what follows to
:mod:`orchestrator.server.course` (a done trial, a proposal, a failed attempt, the end of an experiment),
which asks the pure :mod:`orchestrator.server.scheduler`. The engine imports no bus: the daemon side owns
the bus's query objects, the identities read from their keys and the parked long polls.
"""

from __future__ import annotations

import hashlib
import json
import time
import uuid
from collections.abc import Callable, Mapping
from pathlib import Path

from orchestrator.server import codec, course, scheduler, startup
from orchestrator.server.artifacts import ArtifactStore, Incoming, disk_full
from orchestrator.server.index import Census, Index, capability
from orchestrator.server.ledger import Ledger
from orchestrator.server.limits import Limits
from orchestrator.server.models import NamedModels, checked_model
from orchestrator.server.queries import Queries
from orchestrator.server.registry import WorkerRegistry
from orchestrator.server.rows import JobRow
from orchestrator.server.store import Store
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
)
from schemas.specs import ExperimentSpec


class Engine:
    """The state machine of the lab over one database.

    Args:
        store: The database (the caller groups transitions in its transactions).
        artifacts: Where trial files go.
        lease_ttl_s: How long a lease lives without renewal.
        clock: Wall-clock seconds, for what is recorded (creation and finish times, events, last seen).
        monotonic: Monotonic seconds, for every deadline: lease expiry never follows a step of the wall
            clock (the database keeps the wall-clock deadline for people to read, nothing decides on it).
        restart_grace_s: At start-up, leases that were being renewed get at least this long to be renewed
            again (a lease whose worker had stopped renewing keeps its deadline: :mod:`~.startup`).
        limits: Bounds on running experiments, worker rows and proposal sizes.
        roles: Identity -> certificate role from the lab's access rules (the daemon's ``--acl``): a lease's
            kind follows it (:meth:`WorkerRegistry.check_role`); an identity not named leases as its
            descriptor says.
        boot: The host's boot id (default: :func:`orchestrator.server.startup.boot_id`), which stored
            monotonic deadlines count from.
    """

    def __init__(self, store: Store, artifacts: ArtifactStore, lease_ttl_s: float = 3.0,
                 clock: Callable[[], float] = time.time, restart_grace_s: float = 5.0,
                 monotonic: Callable[[], float] = time.monotonic, limits: Limits | None = None,
                 roles: Mapping[str, str] | None = None, boot: str | None = None) -> None:
        self.limits = limits or Limits()
        #: The data disk is full: completions are refused "storage full" (retryable), nothing new is leased.
        self.storage_full = False
        self.store = store
        self.artifacts = artifacts
        self.lease_ttl_s = lease_ttl_s
        self.clock = clock
        #: The store and the in-memory index, changed together; the progress events.
        self.ledger = Ledger(store, clock, monotonic, lease_ttl_s, restart_grace_s)
        self.queries = Queries(store, artifacts, self.ledger.running_spec,
                               lambda exp_id: self.ledger.index.stats.get(exp_id))
        #: Model names (meta-RL): who holds each, what it points at, what an experiment is pinned to.
        self.models = NamedModels(store)
        with store.transaction():
            #: Experiments set aside at start-up because their rows could not be read (id, reason).
            self.quarantined = startup.quarantine_unreadable(store, self.queries, clock)
            started = monotonic()
            deadlines = startup.lease_deadlines(store, boot or startup.boot_id(), clock(), started, lease_ttl_s,
                                                restart_grace_s)
            #: Worker presence, rows and identities.
            self.workers = WorkerRegistry(store, self.limits, clock, startup.resume(store), roles)
            self.workers.expire_workers()
        self.ledger.rebuild_index(deadlines)
        for live in self.ledger.index.leases.values():  # renewed until the restart: the grace, for now
            live.graced = live.deadline >= started + restart_grace_s

    @property
    def index(self) -> Index:
        """The ledger's in-memory index (read it here; it changes through the ledger only)."""
        return self.ledger.index

    def rebuild_index(self, deadlines: Mapping[str, float] | None = None) -> None:
        """Rebuild the in-memory index from the database (worker presence is kept; ``deadlines``: the leases'
        deadlines from before a transaction that failed, see :meth:`Ledger.rebuilt_index`)."""
        self.ledger.rebuild_index(deadlines)

    def census(self) -> Census:
        """Who is alive and busy now: the one count behind ``workers``, the lab rows and a learn job's parallelism."""
        return self.workers.census(self.ledger.index.leases)

    def take_events(self) -> list[ProgressEvent]:
        """The progress events of the transitions since the last call (the daemon publishes them)."""
        return self.ledger.take_events()

    # ------------------------------------------------------------------ submit / cancel
    def submitted_before(self, request_id: str, owner: str | None = None,
                         spec: ExperimentSpec | None = None) -> str | None:
        """The experiment an earlier submit by ``owner`` with this client request id created, if any.

        Request ids are each identity's own: another identity's submit with the same id is a new one.

        Raises:
            ConflictError: ``owner`` used this id for a submit of another spec than ``spec``; nothing changes.
        """
        known = self.store.experiment_by_request(request_id, owner)
        if known is None:
            return None
        if spec is not None and json.loads(known.spec) != json.loads(codec.spec_json(spec)):
            who = "this caller" if owner is None else f"identity {owner!r}"
            raise ConflictError(f"request_id {request_id!r} was used by {who} for experiment {known.id} with "
                                "another spec: a retried submit sends the same spec; give a new submit a new "
                                "request id; nothing was submitted")
        return known.id

    def submit(self, spec: ExperimentSpec, request_id: str | None = None, owner: str | None = None) -> str:
        """Store a new experiment and queue its first learn job; returns its id.

        Args:
            spec: The experiment.
            request_id: The client's id of this submit: a retried submit (its reply was lost) gets the
                experiment the first one created instead of a second one; ids are ``owner``'s own, and
                the same id with another spec is refused (:meth:`submitted_before`).
            owner: The bus identity submitting (from its key); only it may cancel the experiment
                (``None``: in-process callers, anyone may).
        """
        if request_id is not None and (known := self.submitted_before(request_id, owner, spec)) is not None:
            return known
        if self.storage_full:  # nothing new while the disk is full (its reserve is for requeues)
            raise StorageFullError("the orchestrator's disk is full: nothing was submitted; submit again when space "
                                   "returns")
        running = len(self.ledger.index.specs)
        if running >= self.limits.max_running_experiments:
            raise BusyError(f"{running} experiments are running, the bound of this lab "
                            f"(--max-running-experiments); submit again when one has finished")
        pin = self.models.admit(spec)  # before anything is stored: a refusal leaves the index as it was
        now = self.clock()
        seq = self.store.next_seq()
        exp_id = f"{spec.name[:40]}-{seq:04d}-{uuid.uuid4().hex[:6]}"
        self.ledger.add_experiment(exp_id, seq, spec, now, request_id, owner)
        self.models.record(exp_id, spec, pin, now)
        self.ledger.event(exp_id, "submitted", message=f"{spec.algorithm.kind} on {spec.robot.name}/{spec.task.name}")
        course.plan(self.ledger, exp_id)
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
        course.finish(self.ledger, exp_id, "cancelled",
                      "cancelled by user" if identity is None else f"cancelled by {identity}")

    # ------------------------------------------------------------------ leases
    def lease(self, req: LeaseRequest, identity: str | None = None) -> Lease | None:
        """The next job for this worker (fair share between experiments), or ``None`` when nothing is queued.

        ``identity``: the bus identity asking (from its key); the lease is bound to it, and only it may
        renew and complete the lease (``None``: in-process callers, bound to nobody).

        Raises:
            ForbiddenError: ``identity``'s role (the lab's access rules) does not take this kind of job, or
                another identity registered the worker id.
            SpecError: a sim worker names no robot.
        """
        now = self.clock()
        w = req.worker
        if w.role == "sim" and not w.robot:
            raise SpecError("worker.robot: a sim worker must name its robot")
        self.workers.check_role(w, identity)  # before anything is registered: the certificate's role decides
        self.workers.see(w, now, identity)
        if self.storage_full:  # a trial's result could not be stored: hand out no work until space returns
            return None
        ledger = self.ledger
        cap = capability(w)
        exp_id = scheduler.choose_experiment(ledger.index.candidates(cap))
        if exp_id is None:
            return None
        job, lease_id = ledger.lease_next(cap, exp_id, w.worker_id, now, identity)
        spec = ledger.spec(exp_id)
        payload: RolloutJob | LearnJob
        if job.kind == "rollout":
            assert job.trial_idx is not None
            ledger.move_trial(exp_id, job.trial_idx, "queued", "running", worker_id=w.worker_id, attempts=job.attempt)
            trow = self.store.trial(exp_id, job.trial_idx)
            assert trow is not None
            trial = codec.trial_spec(trow)
            payload = RolloutJob(experiment_id=exp_id, trial_index=job.trial_idx, robot=spec.robot_for(trial.variant),
                                 task=spec.task, trial=trial, record_mode=spec.record)
        else:
            stats = ledger.index.stats[exp_id]
            first = stats.seen_by_learner
            payload = LearnJob(experiment_id=exp_id, iteration=int(job.iteration or 0), spec=spec,
                               trials=self.queries.trial_records(exp_id, since=first), first_trial=first,
                               parallelism=max(1, self.census().count("sim", spec.robot.name).alive),
                               remaining_trials=max(0, spec.budget.max_trials - stats.created),
                               base_model=self.models.pin(exp_id))
        return Lease(lease_id=lease_id, job_id=job.id, attempt=job.attempt, ttl_s=self.lease_ttl_s, job=payload)

    def has_work(self, cap: str) -> bool:
        return self.ledger.index.has_work(cap)

    def renew(self, req: RenewRequest, identity: str | None = None) -> RenewReply:
        """Extend a live lease; a lease whose experiment was cancelled answers ``cancelled``.

        Raises:
            StaleLeaseError: the lease is not live, not this worker's, or another identity took it.
        """
        live = self.ledger.index.leases.get(req.lease_id)
        if live is not None and identity is not None:
            self.workers.check_holder(live.holder, identity, req.lease_id, "renewal")
        if live is None or live.worker_id != req.worker_id:
            job = self.store.job_by_lease(req.lease_id)
            if job is not None and job.state == "cancelled":
                return RenewReply(ttl_s=0.0, cancelled=True)
            raise StaleLeaseError(f"lease {req.lease_id} is no longer current")
        self.ledger.renew_lease(live)
        if live.holder is None and identity is not None:  # taken before version 4: bound by this renewal
            self.ledger.bind_holder(live.job_id, identity, live)
        return RenewReply(ttl_s=self.lease_ttl_s)

    def expire_leases(self) -> int:
        """Fail (and requeue, while attempts remain) every lease past its deadline; returns how many."""
        overdue = self.ledger.index.overdue(self.ledger.monotonic())
        for lid in overdue:
            job = self.store.job_by_lease(lid)
            live = self.ledger.index.leases.get(lid)
            assert job is not None
            why = (f"no renewal from {job.worker_id} since the orchestrator restarted: its restart grace of "
                   f"{self.ledger.restart_grace_s:g} s ran out" if live is not None and live.graced else
                   f"no renewal from {job.worker_id} for {self.lease_ttl_s:g} s")
            course.fail_attempt(self.ledger, job, f"lease expired ({why})", retryable=True)
        return len(overdue)

    def next_deadline(self) -> float | None:
        """The earliest lease deadline (monotonic seconds), or ``None`` without leases."""
        return self.ledger.index.next_deadline()

    # ------------------------------------------------------------------ workers
    def worker_alive(self, worker_id: str, identity: str | None = None) -> None:
        """A worker's liveliness token appeared (see :meth:`WorkerRegistry.worker_alive`). A lease of it still
        in its restart grace then lives the TTL from now: its worker is back on the bus and renews within a
        third of it, as always; one that has stopped since is requeued at the TTL, not at the grace's end."""
        if not self.workers.worker_alive(worker_id, identity):
            return
        until = self.ledger.monotonic() + self.lease_ttl_s
        for live in self.ledger.index.leases.values():
            if live.graced and live.worker_id == worker_id and live.holder in (None, identity):
                live.deadline, live.graced = min(live.deadline, until), False
                self.store.renew_job(live.job_id, self.clock() + (live.deadline - self.ledger.monotonic()),
                                     live.deadline)

    def worker_lost(self, worker_id: str, identity: str | None = None) -> int:
        """Requeue every lease of a worker whose liveliness token disappeared; returns how many. A token
        under another identity than the one that registered the worker id is not heeded (0)."""
        lost = self.workers.worker_lost(worker_id, identity, self.ledger.index.leases)
        for lid in lost:
            job = self.store.job_by_lease(lid)
            assert job is not None
            course.fail_attempt(self.ledger, job, f"worker {worker_id} was lost", True)  # retryable
        return len(lost)

    def expire_workers(self) -> int:
        """Forget worker rows not alive and not seen for ``limits.worker_ttl_s``; returns how many."""
        return self.workers.expire_workers()

    # ------------------------------------------------------------------ completions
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
            self.workers.check_holder(job.holder, identity, c.lease_id, "completion")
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
            self.ledger.bind_holder(job.id, identity)
        if c.outcome == "failed":
            course.fail_attempt(self.ledger, job, c.failure_reason or "worker reported a failure", c.retryable)
        elif job.kind == "rollout":
            self._complete_rollout(job, c, incoming)
        else:
            self._complete_learn(job, c)
        return CompletionReply(accepted=True)

    def _complete_rollout(self, job: JobRow, c: Completion, incoming: Incoming | None = None) -> None:
        """Put the rollout's trial file in place (before the commit), then record its result."""
        if c.result is None:
            raise SpecError("result: a rollout completion with outcome 'done' must carry a TrialResult")
        assert job.trial_idx is not None
        idx = job.trial_idx
        path: Path | None = None
        size: int | None = None
        digest: str | None = None
        if incoming is not None:
            path = self._write(lambda: self.artifacts.adopt_trial(job.experiment_id, idx, incoming), fresh=False)
            size, digest = incoming.size, incoming.sha256
        elif c.mcap_b64 is not None:
            data = codec.decode_b64(c.mcap_b64, "mcap_b64")
            path = self._write(lambda: self.artifacts.write_trial(job.experiment_id, idx, data))
            size, digest = len(data), hashlib.sha256(data).hexdigest()
        course.rollout_done(self.ledger, job, c.result, c.worker_id, path, size, digest)

    def _complete_learn(self, job: JobRow, c: Completion) -> None:
        """Check the proposal, store its model artifact (before the commit), then create its trials."""
        p = course.check_proposal(self.ledger, job, c.proposal, self.limits.max_proposal_trials)
        now = self.clock()
        stats = self.ledger.index.stats[job.experiment_id]
        stats.seen_by_learner = stats.created  # the next learn job sends the trials from here on
        p = self._store_model(job.experiment_id, int(job.iteration or 0), p)
        course.proposal_done(self.ledger, job, p, now)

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
            self.models.artifact_stored(exp_id, self.ledger.spec(exp_id), iteration, digest, len(data), self.clock())
        return p.model_copy(update={"model_b64": None})

    def _write(self, write: Callable[[], Path], fresh: bool = True) -> Path:
        """Run a durable file write (before the commit); a full disk becomes :class:`StorageFullError`.

        While the disk is full a ``fresh`` write (new bytes; not the rename of a received file) is refused
        without trying: the space it could find is the reserve's, freed for requeues."""
        if fresh and self.storage_full:
            raise StorageFullError("the orchestrator's disk is full: nothing was stored; retry when space returns "
                                   "(leasing is paused until then)")
        try:
            return write()
        except OSError as e:
            if disk_full(e):
                self.storage_full = True
                raise StorageFullError("the orchestrator's disk is full: nothing was stored; retry when space "
                                       "returns (leasing is paused until then)") from None
            raise

    # ------------------------------------------------------------------ reads (the handlers use self.queries)
    def status(self, exp_id: str | None = None) -> list[ExperimentStatus]:
        return self.queries.status(exp_id)

    def trial_records(self, exp_id: str) -> list[TrialRecord]:
        return self.queries.trial_records(exp_id)

    def trial_data(self, exp_id: str, index: int) -> bytes:
        return self.queries.trial_data(exp_id, index)
