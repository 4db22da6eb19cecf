"""The orchestrator's engine: every state transition of experiments, trials, jobs and leases.

Where it sits: the daemon (:mod:`orchestrator.server.daemon`) decodes a request from the bus and calls
one transition inside a SAVEPOINT of a group commit: :meth:`Engine.submit` and :meth:`Engine.cancel`
(step 1 of the loop), :meth:`Engine.lease` and :meth:`Engine.renew` (step 3), :meth:`Engine.complete`
(steps 4 and 5), and on liveliness changes and lease deadlines :meth:`Engine.worker_alive`,
:meth:`Engine.worker_lost` and :meth:`Engine.expire_leases`. The engine asks the pure
:mod:`orchestrator.server.scheduler` what to do and carries the answer out in the
:class:`~orchestrator.server.store.Store` and the in-memory :class:`~orchestrator.server.index.Index`
together: each kind of change has one private function below (``_queue_job``, ``_lease_next``,
``_requeue_job``, ``_close_job``, ``_move_trial``, ...) that updates both, so they cannot drift apart;
the index is rebuilt from the database at start-up and after any unexpected error. Reads that become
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

from pydantic import ValidationError

from orchestrator.server import scheduler
from orchestrator.server.artifacts import ArtifactStore, Incoming, disk_full
from orchestrator.server.holders import check_holder
from orchestrator.server.index import LEARNER, Census, Index, LiveLease, Presence, capability
from orchestrator.server.limits import Limits
from orchestrator.server.models import NamedModels, checked_model
from orchestrator.server.queries import Queries
from orchestrator.server.store import JobRow, Store
from schemas.errors import BusyError, ConflictError, ForbiddenError, SpecError, StaleLeaseError, StorageFullError
from schemas.messages import (
    Completion,
    CompletionReply,
    ExperimentStatus,
    JobKind,
    LearnJob,
    Lease,
    LeaseRequest,
    ProgressEvent,
    Proposal,
    RenewReply,
    RenewRequest,
    RolloutJob,
    TrialRecord,
    TrialResult,
    TrialState,
    WorkerDescriptor,
)
from schemas.specs import ExperimentSpec, TrialSpec


class Engine:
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
        #: Renewals, completions and leases refused because another bus identity took the lease or the worker id.
        self.refused_identity = 0
        #: Liveliness tokens not heeded: under another identity than the one that registered the worker id.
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

    # ------------------------------------------------------------------ start-up
    def _quarantine_unreadable(self) -> list[tuple[str, str]]:
        """Set aside every running experiment whose stored rows no longer validate (a damaged or hand-edited
        database): state ``quarantined`` with the reason, its open jobs cancelled; the rest of the lab starts.

        Returns:
            ``(experiment id, reason)`` of each one quarantined.
        """
        out = []
        for row in self.store.experiments("running"):
            why = self.queries.unreadable(row.id)
            if why is None:
                continue
            now = self.clock()
            for job in self.store.jobs_of(row.id, ("queued", "leased")):
                self.store.finish_job(job.id, "cancelled", now, "experiment quarantined")
            reason = f"quarantined at start-up, its stored rows cannot be read: {why}"
            self.store.finish_experiment(row.id, "quarantined", reason, now)
            out.append((row.id, reason))
        return out

    def _resume(self, grace_s: float) -> None:
        """Give leases that were live when the orchestrator stopped a fresh deadline; no worker is alive yet."""
        deadline = self.clock() + grace_s
        for job in self.store.jobs_in_state("leased"):
            self.store.renew_job(job.id, deadline)
        for row in self.store.workers():
            try:
                self.presence.descriptors[row.id] = WorkerDescriptor.model_validate_json(row.descriptor)
            except ValidationError:  # an unreadable worker row: forget it (the worker registers again)
                self.store.delete_worker(row.id)
                continue
            if row.identity is not None:
                self.presence.identities[row.id] = row.identity
            self.store.set_worker_alive(row.id, False, row.last_seen)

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

    def census(self) -> Census:
        """Who is alive and busy now: the one count behind ``workers``, the lab rows and a learn job's parallelism."""
        return self.presence.census(self.index.leases)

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

    # ------------------------------------------------------------------ failures and presence
    def worker_alive(self, worker_id: str, identity: str | None = None) -> None:
        """A worker's liveliness token appeared (under ``identity``'s key: heeded only if that identity
        registered the worker id, or nobody did yet)."""
        if self._foreign_token(worker_id, identity):
            return
        self._set_alive(worker_id, True)

    def worker_lost(self, worker_id: str, identity: str | None = None) -> int:
        """Requeue every lease of a worker whose liveliness token disappeared; returns how many. A token
        under another identity than the one that registered the worker id is not heeded (0)."""
        if self._foreign_token(worker_id, identity):
            return 0
        self._set_alive(worker_id, False)
        lost = self.index.leases_of(worker_id)
        for lid in lost:
            job = self.store.job_by_lease(lid)
            assert job is not None
            self._fail_attempt(job, f"worker {worker_id} was lost", retryable=True)
        return len(lost)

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

    # ------------------------------------------------------------------ changes: the store and the index together
    def _add_experiment(self, exp_id: str, seq: int, spec: ExperimentSpec, now: float,
                        request_id: str | None = None, owner: str | None = None) -> None:
        self.store.insert_experiment(exp_id, seq, spec.name, spec.model_dump_json(), spec.robot.name,
                                     spec.algorithm.kind, spec.priority, now, request_id, owner)
        self.index.add_experiment(exp_id, spec, seq)

    def _close_experiment(self, exp_id: str, state: str, reason: str, now: float) -> None:
        self.store.finish_experiment(exp_id, state, reason, now)
        self.index.drop_experiment(exp_id)

    def _add_trial(self, exp_id: str, idx: int, trial: TrialSpec, iteration: int) -> None:
        self.store.insert_trial(exp_id, idx, trial.model_dump_json(), iteration)
        self.index.stats[exp_id].move(None, "queued")

    def _move_trial(self, exp_id: str, idx: int, old: TrialState, new: TrialState, *, worker_id: str | None = None,
                    attempts: int | None = None, reason: str | None = None) -> None:
        self.store.set_trial_state(exp_id, idx, new, worker_id=worker_id, attempts=attempts, reason=reason)
        self.index.stats[exp_id].move(old, new)

    def _trial_done(self, exp_id: str, idx: int, result: TrialResult, mcap: Path | None, worker_id: str,
                    size: int | None = None, digest: str | None = None) -> None:
        self.store.complete_trial(exp_id, idx, result.model_dump(mode="json"), str(mcap) if mcap else None, worker_id,
                                  size, digest)
        stats = self.index.stats[exp_id]
        stats.move("running", "done")
        stats.add_result(idx, result)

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

    def _record_proposal(self, exp_id: str, body: Proposal, now: float) -> None:
        """Store a proposal and move the experiment to the next iteration."""
        self.store.insert_proposal(exp_id, body.iteration, body.model_dump_json(), now)
        self.store.set_iteration(exp_id, body.iteration + 1, body.stop)
        stats = self.index.stats[exp_id]
        stats.iteration, stats.strategy_stop = body.iteration + 1, body.stop

    def _queue_job(self, exp_id: str, kind: JobKind, cap: str, trial_idx: int | None, iteration: int,
                   now: float) -> None:
        job_id = self.store.insert_job(exp_id, kind, cap, trial_idx, iteration, now)
        self.index.queue(cap, exp_id, job_id)
        if kind == "learn":
            self.index.stats[exp_id].learn_open += 1

    def _lease_next(self, cap: str, exp_id: str, worker_id: str, now: float,
                    identity: str | None) -> tuple[JobRow, str]:
        """Lease the next queued job of ``exp_id`` for ``cap``; returns the job (as it was queued) and the lease id."""
        job = self.store.job(self.index.take(cap, exp_id))
        assert job is not None and job.state == "queued", job
        self.index.served(cap, exp_id)
        lease_id = uuid.uuid4().hex
        self.store.lease_job(job.id, lease_id, worker_id, now + self.lease_ttl_s, now, identity)
        self.index.add_lease(lease_id, LiveLease(job.id, exp_id, worker_id, self.monotonic() + self.lease_ttl_s,
                                                 identity))
        return job, lease_id

    def _check_holder(self, holder: str | None, identity: str, lease_id: str, what: str) -> None:
        """Refuse (and count) a renewal or completion of a lease that another identity took."""
        try:
            check_holder(holder, identity, lease_id, what)
        except StaleLeaseError:
            self.refused_identity += 1
            raise

    def _renew_lease(self, live: LiveLease) -> None:
        live.deadline = self.monotonic() + self.lease_ttl_s
        self.store.renew_job(live.job_id, self.clock() + self.lease_ttl_s)

    def _requeue_job(self, job: JobRow, now: float) -> None:
        """Put a failed attempt's job back at the front of its queue, as attempt + 1."""
        self.index.drop_lease(job.lease_id)
        self.store.requeue_job(job.id, job.attempt + 1, now)
        self.index.queue(job.capability, job.experiment_id, job.id, front=True)

    def _close_job(self, job: JobRow, state: str, now: float, reason: str | None = None) -> None:
        """Close a job for good (``done``, ``failed`` or ``cancelled``); a done job counts for its worker."""
        self.index.drop_lease(job.lease_id)
        self.store.finish_job(job.id, state, now, reason)
        if state == "done" and job.worker_id is not None:
            self.store.count_worker_job(job.worker_id)
        if job.kind == "learn" and (stats := self.index.stats.get(job.experiment_id)) is not None:
            stats.learn_open -= 1

    def expire_workers(self) -> int:
        """Forget worker rows that are not alive and were not seen for ``limits.worker_ttl_s``; returns how many."""
        cutoff = self.clock() - self.limits.worker_ttl_s
        gone = [r.id for r in self.store.workers() if r.id not in self.presence.alive and r.last_seen < cutoff]
        for wid in gone:
            self.store.delete_worker(wid)
            self.presence.descriptors.pop(wid, None)
            self.presence.identities.pop(wid, None)
        return len(gone)

    def _see_worker(self, w: WorkerDescriptor, now: float, identity: str | None = None) -> None:
        """Register a worker's descriptor; the first identity to lease under a worker id owns that id.

        Raises:
            ForbiddenError: another identity registered this worker id.
            BusyError: the lab's bound on worker rows is reached.
        """
        bound = self.presence.identities.get(w.worker_id)
        if identity is not None and bound is not None and bound != identity:
            self.refused_identity += 1
            raise ForbiddenError(f"worker id {w.worker_id!r} is registered by identity {bound!r}, not {identity!r}: "
                                 "give this worker another --id")
        if w.worker_id not in self.presence.descriptors and len(self.presence.descriptors) >= self.limits.max_workers:
            raise BusyError(f"{len(self.presence.descriptors)} workers are registered, the bound of this lab "
                            "(--max-workers)")
        if self.presence.see(w) or (identity is not None and bound is None):
            self.store.upsert_worker(w.worker_id, w.model_dump_json(), w.worker_id in self.presence.alive, now,
                                     identity)
            if identity is not None:
                self.presence.identities[w.worker_id] = identity

    def _foreign_token(self, worker_id: str, identity: str | None) -> bool:
        """A liveliness token for ``worker_id`` under an identity that did not register it (counted)."""
        bound = self.presence.identities.get(worker_id)
        if identity is None or bound is None or bound == identity:
            return False
        self.ignored_tokens += 1
        return True

    def _set_alive(self, worker_id: str, alive: bool) -> None:
        if alive and worker_id not in self.presence.alive and len(self.presence.alive) >= self.limits.max_workers:
            return  # a flood of liveliness tokens: the bound holds (a real worker registers when it leases)
        if self.presence.set_alive(worker_id, alive):
            self.store.set_worker_alive(worker_id, alive, self.clock())

    # ------------------------------------------------------------------ reads (the daemon uses self.queries)
    def status(self, exp_id: str | None = None) -> list[ExperimentStatus]:
        return self.queries.status(exp_id)

    def trial_records(self, exp_id: str) -> list[TrialRecord]:
        return self.queries.trial_records(exp_id)

    def trial_data(self, exp_id: str, index: int) -> bytes:
        return self.queries.trial_data(exp_id, index)

    # ------------------------------------------------------------------ events
    def _event(self, exp_id: str, kind: str, **kw: object) -> None:
        spec_seq = self.index.specs.get(exp_id)
        stats = self.index.stats.get(exp_id)
        done = stats.counts["done"] if stats else self.store.trial_counts(exp_id).get("done", 0)
        self.events.append(ProgressEvent.model_validate(dict(
            experiment_id=exp_id, kind=kind, time=self.clock(), trials_done=done,
            max_trials=spec_seq[0].budget.max_trials if spec_seq else 0, **kw)))

    def take_events(self) -> list[ProgressEvent]:
        ev, self.events = self.events, []
        return ev
