"""The ledger: the database and its in-memory index, changed together, one function per kind of change.

Where it sits: under the engine (:mod:`orchestrator.server.engine`) and the course of an experiment
(:mod:`orchestrator.server.course`), which make every state transition out of these functions
(:meth:`Ledger.queue_job`, :meth:`Ledger.lease_next`, :meth:`Ledger.requeue_job`, :meth:`Ledger.close_job`,
:meth:`Ledger.move_trial`, ...). Each updates the database row and the :class:`~orchestrator.server.index.Index`
in one place, so the two cannot drift apart; the caller's transaction makes them durable, and the index is
rebuilt from the database (:meth:`Ledger.rebuild_index`) at start-up and after any unexpected error. What
is stored goes through the row codec (:mod:`orchestrator.server.codec`). Progress events are collected here
(:meth:`Ledger.event`) and taken by the daemon after the commit (:meth:`Ledger.take_events`).
"""

from __future__ import annotations

import uuid
from collections.abc import Callable, Mapping
from pathlib import Path

from orchestrator.server import codec
from orchestrator.server.index import Index, LiveLease
from orchestrator.server.rows import JobRow
from orchestrator.server.store import Store
from schemas.messages import JobKind, ProgressEvent, Proposal, TrialResult, TrialState
from schemas.specs import ExperimentSpec, TrialSpec


class Ledger:
    """The store and the index of one lab, and the clocks and lease length their changes use.

    Args:
        store: The database (the caller groups changes in its transactions).
        clock: Wall-clock seconds, for what is recorded.
        monotonic: Monotonic seconds, for every lease deadline in the index.
        lease_ttl_s: How long a lease lives without renewal.
        restart_grace_s: A lease the index did not know when it was rebuilt gets this long from then.
    """

    def __init__(self, store: Store, clock: Callable[[], float], monotonic: Callable[[], float], lease_ttl_s: float,
                 restart_grace_s: float) -> None:
        self.store = store
        self.clock = clock
        self.monotonic = monotonic
        self.lease_ttl_s = lease_ttl_s
        self.restart_grace_s = restart_grace_s
        self.index = Index()
        self.events: list[ProgressEvent] = []

    # ------------------------------------------------------------------ the index
    def rebuild_index(self, deadlines: Mapping[str, float] | None = None) -> None:
        """Rebuild the in-memory index from the database (``deadlines``: see :meth:`rebuilt_index`)."""
        self.index = self.rebuilt_index(deadlines)

    def deadlines(self) -> dict[str, float]:
        """Every live lease's monotonic deadline now: what a rebuild after a failed commit keeps, also for a
        lease the rolled-back transaction had dropped from the index (an expiry, a completion)."""
        return {lid: live.deadline for lid, live in self.index.leases.items()}

    def rebuilt_index(self, deadlines: Mapping[str, float] | None = None) -> Index:
        """A fresh index of what the database holds. Live leases keep their monotonic deadlines: the index's,
        else ``deadlines``' (taken before a transaction that failed, or at start-up from the store:
        :func:`orchestrator.server.startup.lease_deadlines`); a lease known to neither gets the restart
        grace period from now. The fair-share passes and what each learner has seen are kept (they live in
        memory only: after a restart every experiment starts level, and its next learn job sends the trials
        from the first one still open, :meth:`Index.rebuild <orchestrator.server.index.Index.rebuild>`)."""
        known = {**(deadlines or {}), **self.deadlines()}
        fresh = self.monotonic() + self.restart_grace_s
        idx = Index.rebuild(self.store, lambda job: known.get(job.lease_id or "", fresh))
        idx.passes, idx.floor = self.index.passes, self.index.floor
        for lid, live in idx.leases.items():  # still in its restart grace: kept too
            old_lease = self.index.leases.get(lid)
            live.graced = old_lease is not None and old_lease.graced
        for exp_id, stats in idx.stats.items():  # what the learner has seen: in memory only, kept too
            old = self.index.stats.get(exp_id)
            if old is not None:
                stats.seen_by_learner = old.seen_by_learner
        return idx

    def spec(self, exp_id: str) -> ExperimentSpec:
        """The parsed spec of a running experiment (``KeyError``: it is not running)."""
        return self.index.specs[exp_id][0]

    def running_spec(self, exp_id: str) -> ExperimentSpec | None:
        """The parsed spec of ``exp_id`` if it is running, else ``None`` (the reader parses the row then)."""
        known = self.index.specs.get(exp_id)
        return None if known is None else known[0]

    # ------------------------------------------------------------------ experiments and trials
    def add_experiment(self, exp_id: str, seq: int, spec: ExperimentSpec, now: float,
                       request_id: str | None = None, owner: str | None = None) -> None:
        self.store.insert_experiment(exp_id, seq, spec.name, codec.spec_json(spec), spec.robot.name,
                                     spec.algorithm.kind, spec.priority, now, request_id, owner,
                                     spec.budget.max_trials)
        self.index.add_experiment(exp_id, spec, seq)

    def close_experiment(self, exp_id: str, state: str, reason: str, now: float) -> None:
        self.store.finish_experiment(exp_id, state, reason, now)
        self.index.drop_experiment(exp_id)

    def add_trial(self, exp_id: str, idx: int, trial: TrialSpec, iteration: int) -> None:
        self.store.insert_trial(exp_id, idx, codec.trial_json(trial), iteration)
        self.index.stats[exp_id].move(None, "queued")

    def move_trial(self, exp_id: str, idx: int, old: TrialState, new: TrialState, *, worker_id: str | None = None,
                   attempts: int | None = None, reason: str | None = None) -> None:
        self.store.set_trial_state(exp_id, idx, new, worker_id=worker_id, attempts=attempts, reason=reason)
        self.index.stats[exp_id].move(old, new)

    def trial_done(self, exp_id: str, idx: int, result: TrialResult, mcap: Path | None, worker_id: str,
                   size: int | None = None, digest: str | None = None) -> None:
        self.store.complete_trial(exp_id, idx, codec.result_data(result), str(mcap) if mcap else None, worker_id,
                                  size, digest)
        stats = self.index.stats[exp_id]
        stats.move("running", "done")
        stats.add_result(idx, result)

    def record_proposal(self, exp_id: str, body: Proposal, now: float) -> None:
        """Store a proposal and move the experiment to the next iteration."""
        self.store.insert_proposal(exp_id, body.iteration, codec.proposal_json(body), now)
        self.store.set_iteration(exp_id, body.iteration + 1, body.stop)
        stats = self.index.stats[exp_id]
        stats.iteration, stats.strategy_stop = body.iteration + 1, body.stop

    # ------------------------------------------------------------------ jobs and leases
    def queue_job(self, exp_id: str, kind: JobKind, cap: str, trial_idx: int | None, iteration: int,
                  now: float) -> None:
        job_id = self.store.insert_job(exp_id, kind, cap, trial_idx, iteration, now)
        self.index.queue(cap, exp_id, job_id)
        if kind == "learn":
            self.index.stats[exp_id].learn_open += 1

    def lease_next(self, cap: str, exp_id: str, worker_id: str, now: float,
                   identity: str | None) -> tuple[JobRow, str]:
        """Lease the next queued job of ``exp_id`` for ``cap``; returns the job (as it was queued) and the lease id."""
        job = self.store.job(self.index.take(cap, exp_id))
        assert job is not None and job.state == "queued", job
        self.index.served(cap, exp_id)
        lease_id = uuid.uuid4().hex
        deadline = self.monotonic() + self.lease_ttl_s
        self.store.lease_job(job.id, lease_id, worker_id, now + self.lease_ttl_s, now, identity, deadline)
        self.index.add_lease(lease_id, LiveLease(job.id, exp_id, worker_id, deadline, identity))
        return job, lease_id

    def renew_lease(self, live: LiveLease) -> None:
        """Extend a live lease: the index's deadline first, which alone decides expiry, so a renewal whose
        commit fails (a full disk) still holds (a rebuilt index keeps known deadlines); the database keeps
        the wall-clock deadline for people to read and the monotonic one for a restart."""
        live.deadline = self.monotonic() + self.lease_ttl_s
        live.graced = False
        self.store.renew_job(live.job_id, self.clock() + self.lease_ttl_s, live.deadline)

    def bind_holder(self, job_id: int, identity: str, live: LiveLease | None = None) -> None:
        """Bind a lease taken before version 4 (no holder recorded) to the identity of its first accepted
        renewal or completion."""
        if live is not None:
            live.holder = identity
        self.store.bind_holder(job_id, identity)

    def requeue_job(self, job: JobRow, now: float) -> None:
        """Put a failed attempt's job back at the front of its queue, as attempt + 1."""
        self.index.drop_lease(job.lease_id)
        self.store.requeue_job(job.id, job.attempt + 1, now)
        self.index.queue(job.capability, job.experiment_id, job.id, front=True)

    def close_job(self, job: JobRow, state: str, now: float, reason: str | None = None) -> None:
        """Close a job for good (``done``, ``failed`` or ``cancelled``); a done job counts for its worker."""
        self.index.drop_lease(job.lease_id)
        self.store.finish_job(job.id, state, now, reason)
        if state == "done" and job.worker_id is not None:
            self.store.count_worker_job(job.worker_id)
        if job.kind == "learn" and (stats := self.index.stats.get(job.experiment_id)) is not None:
            stats.learn_open -= 1

    # ------------------------------------------------------------------ events
    def event(self, exp_id: str, kind: str, **kw: object) -> None:
        """Collect a progress event of ``exp_id`` (published by the daemon after the commit)."""
        spec_seq = self.index.specs.get(exp_id)
        stats = self.index.stats.get(exp_id)
        done = stats.counts["done"] if stats else self.store.trial_counts(exp_id).get("done", 0)
        self.events.append(ProgressEvent.model_validate(dict(
            experiment_id=exp_id, kind=kind, time=self.clock(), trials_done=done,
            max_trials=spec_seq[0].budget.max_trials if spec_seq else 0, **kw)))

    def take_events(self) -> list[ProgressEvent]:
        ev, self.events = self.events, []
        return ev

    def events_mark(self) -> int:
        """Where the events of the next transition start (see :meth:`drop_events`)."""
        return len(self.events)

    def drop_events(self, mark: int) -> None:
        """Forget the events collected since ``mark``: their transition rolled back (its SAVEPOINT), so
        nothing of it may be published or logged."""
        del self.events[mark:]
