"""The engine's changes: each kind of change to the store and the in-memory index together, and its events.

Where it sits: :class:`~orchestrator.server.engine.Engine` makes every state transition out of these
functions (``_queue_job``, ``_lease_next``, ``_requeue_job``, ``_close_job``, ``_move_trial``, ...). Each
updates the database row and the :class:`~orchestrator.server.index.Index` in one place, so the two cannot
drift apart; the caller's transaction makes them durable, and the index is rebuilt from the database after
any unexpected error. Progress events are collected here (``_event``) and taken by the daemon after the
commit (:meth:`Changes.take_events`).
"""

from __future__ import annotations

import uuid
from collections.abc import Callable
from pathlib import Path

from orchestrator.server.index import Index, LiveLease
from orchestrator.server.store import JobRow, Store
from schemas.messages import JobKind, ProgressEvent, Proposal, TrialResult, TrialState
from schemas.specs import ExperimentSpec, TrialSpec


class Changes:
    """The store and the index changed together (the engine's base; it sets the attributes)."""

    store: Store
    index: Index
    clock: Callable[[], float]
    monotonic: Callable[[], float]
    lease_ttl_s: float
    events: list[ProgressEvent]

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
