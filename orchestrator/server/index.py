"""The engine's in-memory state: queued jobs, live leases, per-experiment aggregates, worker presence.

Where it sits: the engine (:mod:`orchestrator.server.engine`) answers the hot paths of the loop from
here without scanning SQLite: which experiment a free worker serves next (step 3), whether a batch
is complete (step 5), which leases are overdue. :class:`Index` mirrors the database: the ledger
(:mod:`orchestrator.server.ledger`) changes both through one function per kind of change, and
:meth:`Index.rebuild` builds it afresh from the :class:`~orchestrator.server.store.Store` at start-up and
after any unexpected error (a rolled back SAVEPOINT leaves the database right, the index perhaps not).

:class:`Presence` (which workers hold a liveliness token, and what each said it is) is not derived
from the database, so it survives a rebuild. :class:`Census` is the one count of alive and busy
workers: the ``workers`` endpoint, the lab rows in Rerun and a learn job's parallelism all read it.
"""

from __future__ import annotations

from collections import Counter, defaultdict, deque
from collections.abc import Callable, Mapping
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field, replace

from orchestrator.server import codec, scheduler
from orchestrator.server.rows import JobRow
from orchestrator.server.store import Store
from schemas.messages import TrialResult, WorkerDescriptor
from schemas.specs import Budget, ExperimentSpec

#: The capability of learn jobs (rollout jobs have their robot's name).
LEARNER = "learner"


def capability(w: WorkerDescriptor) -> str:
    """The queue a worker leases from: :data:`LEARNER` for a learner, its robot's name for a sim worker."""
    return LEARNER if w.role == "learner" else str(w.robot)


@dataclass
class LiveLease:
    """A leased job: who holds it and until when (the store's ``jobs`` row says the same)."""

    job_id: int
    experiment_id: str
    worker_id: str
    deadline: float
    holder: str | None = None  # the bus identity that took it
    #: Its deadline is the restart grace (:mod:`~orchestrator.server.startup`): not renewed since the orchestrator
    #: started. Its worker's liveliness token coming back holds it to the TTL from then (:meth:`Engine.worker_alive
    #: <orchestrator.server.engine.Engine.worker_alive>`).
    graced: bool = field(default=False, compare=False)


@dataclass
class Stats:
    """Running aggregates of one experiment, so that hot paths never scan its trials.

    Attributes:
        counts: Trials per state (``queued``, ``running``, ``done``, ``failed``, ``cancelled``).
        best: (total cost, trial index) of the best done trial without a failure reason.
        any_success: Whether a done trial met the task's success test.
        interaction_s: Robot time spent by the done trials.
        iteration: The next learn job's iteration.
        strategy_stop: The last proposal said stop.
        learn_open: Learn jobs queued or leased.
        seen_by_learner: Trials that existed at the last completed learn job (the next one sends only the
            rest). After a restart: the trials below the first one still open (they are final), so the next
            learn job of an experiment of 10^5 trials does not carry them all; a learner that lacks them
            pages through ``orch/trials``.
    """

    counts: Counter[str] = field(default_factory=Counter)
    best: tuple[float, int] | None = None
    any_success: bool = False
    interaction_s: float = 0.0
    iteration: int = 0
    strategy_stop: bool = False
    learn_open: int = 0
    seen_by_learner: int = 0

    def move(self, old: str | None, new: str) -> None:
        """Count one trial moving from ``old`` (``None``: a new trial) to ``new``."""
        if old is not None:
            self.counts[old] -= 1
        self.counts[new] += 1

    @property
    def created(self) -> int:
        """Trials created so far, in any state (what the trial budget counts)."""
        return sum(self.counts.values())

    def view(self, budget: Budget) -> scheduler.ExperimentView:
        """What the scheduler's :func:`~orchestrator.server.scheduler.plan` needs to know, under ``budget``."""
        return scheduler.ExperimentView(
            trials_created=self.created, trials_open=self.counts.get("queued", 0) + self.counts.get("running", 0),
            learn_open=self.learn_open > 0, any_success=self.any_success, interaction_s=self.interaction_s,
            max_trials=budget.max_trials, max_interaction_s=budget.max_interaction_s,
            stop_on_success=budget.stop_on_success, strategy_stop=self.strategy_stop)

    def add_result(self, idx: int, r: TrialResult) -> None:
        self.interaction_s += r.interaction_s
        self.any_success = self.any_success or r.success
        if r.failure_reason is None and (self.best is None or (r.total_cost, idx) < self.best):
            self.best = (r.total_cost, idx)


@dataclass
class Index:
    """In-memory mirror of the running experiments, their queued jobs and the live leases.

    Attributes:
        queued: Job ids waiting, per capability (robot name or :data:`LEARNER`) and experiment, in
            the order they are leased.
        running: Live leases per experiment (the scheduler's fair share).
        leases: Live leases by lease id.
        specs: (spec, submission sequence number) of each running experiment.
        stats: Aggregates of each running experiment.
        passes: Fair-share passes per capability and experiment (see :mod:`orchestrator.server.scheduler`).
        floor: The pass at which the last lease of each capability was served.
    """

    queued: dict[str, dict[str, deque[int]]] = field(default_factory=lambda: defaultdict(dict))
    running: Counter[str] = field(default_factory=Counter)
    leases: dict[str, LiveLease] = field(default_factory=dict)
    specs: dict[str, tuple[ExperimentSpec, int]] = field(default_factory=dict)
    stats: dict[str, Stats] = field(default_factory=dict)
    passes: dict[str, dict[str, float]] = field(default_factory=dict)
    floor: dict[str, float] = field(default_factory=dict)

    @classmethod
    def rebuild(cls, store: Store, deadline_of: Callable[[JobRow], float] | None = None) -> Index:
        """The index of what ``store`` holds: its running experiments, queued jobs and leased jobs.

        Queued jobs come back in id order; incrementally, a requeued job goes to the front of its queue.

        Args:
            store: The database.
            deadline_of: The (monotonic) deadline of a leased job; default: the one the database
                records (wall clock, for tests of the structure).
        """
        idx = cls()
        for row in store.experiments("running"):
            idx.specs[row.id] = (codec.experiment_spec(row), row.seq)  # parsed once, kept parsed
            agg = store.trial_aggregates(row.id)
            best = None if agg.best_cost is None or agg.best_trial is None else (agg.best_cost, agg.best_trial)
            idx.stats[row.id] = Stats(
                counts=Counter(store.trial_counts(row.id)), best=best, any_success=agg.any_success,
                interaction_s=agg.interaction_s, iteration=row.iteration, strategy_stop=row.strategy_stop,
                learn_open=store.open_jobs(row.id, "learn"))
            first_open = store.first_open_trial(row.id)
            idx.stats[row.id].seen_by_learner = idx.stats[row.id].created if first_open is None else first_open
        for job in store.jobs_in_state("queued"):
            if job.experiment_id in idx.specs:
                idx.queue(job.capability, job.experiment_id, job.id)
        for job in store.jobs_in_state("leased"):
            assert job.lease_id and job.worker_id and job.deadline is not None
            deadline = job.deadline if deadline_of is None else deadline_of(job)
            idx.add_lease(job.lease_id, LiveLease(job.id, job.experiment_id, job.worker_id, deadline, job.holder))
        return idx

    # ------------------------------------------------------------------ experiments
    def add_experiment(self, exp_id: str, spec: ExperimentSpec, seq: int) -> None:
        self.specs[exp_id] = (spec, seq)
        self.stats[exp_id] = Stats()

    def drop_experiment(self, exp_id: str) -> None:
        """Forget a finished experiment (its leases were dropped first)."""
        for q in self.queued.values():
            q.pop(exp_id, None)
        self.specs.pop(exp_id, None)
        self.stats.pop(exp_id, None)
        self.running.pop(exp_id, None)

    # ------------------------------------------------------------------ queues
    def queue(self, cap: str, exp_id: str, job_id: int, front: bool = False) -> None:
        """Append a queued job (``front``: a requeued job, leased again first)."""
        q = self.queued[cap].setdefault(exp_id, deque())
        if front:
            q.appendleft(job_id)
        else:
            q.append(job_id)

    def has_work(self, cap: str) -> bool:
        return any(self.queued.get(cap, {}).values())

    def candidates(self, cap: str) -> list[scheduler.Candidate]:
        """The experiments with queued work for ``cap``, as the scheduler weighs them."""
        passes, floor = self.passes.get(cap, {}), self.floor.get(cap, 0.0)
        return [scheduler.Candidate(e, self.specs[e][0].priority, self.running[e], self.specs[e][1],
                                    scheduler.effective_pass(passes.get(e), floor))
                for e, q in self.queued.get(cap, {}).items() if q]

    def served(self, cap: str, exp_id: str) -> None:
        """Account one lease of ``cap`` to ``exp_id`` (fair share)."""
        passes = self.passes.setdefault(cap, {})
        passes[exp_id], self.floor[cap] = scheduler.next_pass(passes.get(exp_id), self.floor.get(cap, 0.0))

    def take(self, cap: str, exp_id: str) -> int:
        """Remove and return the next queued job of ``exp_id`` for ``cap``."""
        queues = self.queued[cap]
        job_id = queues[exp_id].popleft()
        if not queues[exp_id]:
            del queues[exp_id]
        return job_id

    # ------------------------------------------------------------------ leases
    def add_lease(self, lease_id: str, live: LiveLease) -> None:
        self.leases[lease_id] = live
        self.running[live.experiment_id] += 1

    def drop_lease(self, lease_id: str | None) -> None:
        """Forget a job's lease if it is live (a closed or requeued job's is not; a new job has none)."""
        live = self.leases.pop(lease_id, None) if lease_id else None
        if live is not None:
            self.running[live.experiment_id] -= 1

    def overdue(self, now: float) -> list[str]:
        return [lid for lid, live in self.leases.items() if scheduler.lease_expired(live.deadline, now)]

    def next_deadline(self) -> float | None:
        return min((live.deadline for live in self.leases.values()), default=None)

    # ------------------------------------------------------------------ comparison
    def snapshot(self) -> dict[str, object]:
        """A canonical plain view, without empty queues or zero counts: two equal indexes have equal snapshots."""
        return {
            "queued": {cap: {e: list(q) for e, q in exps.items() if q}
                       for cap, exps in self.queued.items() if any(exps.values())},
            "running": {e: n for e, n in self.running.items() if n},
            "leases": dict(self.leases),
            "specs": dict(self.specs),
            "stats": {e: replace(s, counts=Counter({k: n for k, n in s.counts.items() if n}))
                      for e, s in self.stats.items()},
        }


@dataclass(frozen=True)
class WorkerCount:
    """How many workers of a kind are alive, and how many of those hold a lease."""

    alive: int
    busy: int

    @property
    def idle(self) -> int:
        return self.alive - self.busy


@dataclass(frozen=True)
class Census:
    """Who is alive and how many leases each worker holds, at one moment (read it at once, keep it not)."""

    alive: AbstractSet[str]
    descriptors: Mapping[str, WorkerDescriptor]
    leases: Counter[str]

    def is_alive(self, worker_id: str) -> bool:
        return worker_id in self.alive

    def leases_of(self, worker_id: str) -> int:
        return self.leases[worker_id]

    def is_busy(self, worker_id: str) -> bool:
        return self.leases[worker_id] > 0

    def count(self, role: str = "sim", robot: str | None = None) -> WorkerCount:
        """Alive workers of ``role`` (and ``robot``, when given) and how many of them are busy."""
        ids = [w for w in self.alive if (d := self.descriptors.get(w)) is not None and d.role == role
               and (robot is None or d.robot == robot)]
        return WorkerCount(len(ids), sum(1 for w in ids if self.is_busy(w)))


@dataclass
class Presence:
    """Workers with a liveliness token (:attr:`alive`), the last descriptor each sent (:attr:`descriptors`) and
    the bus identity that registered each worker id (:attr:`identities`)."""

    alive: set[str] = field(default_factory=set)
    descriptors: dict[str, WorkerDescriptor] = field(default_factory=dict)
    identities: dict[str, str] = field(default_factory=dict)

    def see(self, w: WorkerDescriptor) -> bool:
        """Record a worker's descriptor; ``True`` when it is new or changed (the store should be told)."""
        if self.descriptors.get(w.worker_id) == w:
            return False
        self.descriptors[w.worker_id] = w
        return True

    def set_alive(self, worker_id: str, alive: bool) -> bool:
        """Record a liveliness change; ``True`` when the worker is known (it has a row in the store)."""
        if alive:
            self.alive.add(worker_id)
        else:
            self.alive.discard(worker_id)
        return worker_id in self.descriptors

    def census(self, leases: Mapping[str, LiveLease]) -> Census:
        """The census of these workers holding ``leases`` (the index's live leases)."""
        return Census(self.alive, self.descriptors, Counter(live.worker_id for live in leases.values()))
