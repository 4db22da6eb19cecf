"""The engine's worker registry: liveliness, worker rows and the identity that owns each worker id.

Where it sits: :class:`~orchestrator.server.engine.Engine` inherits these transitions. The daemon calls
:meth:`WorkerRegistry.worker_alive` and :meth:`WorkerRegistry.worker_lost` when a worker's liveliness token
appears or goes (step 3 of the loop: a lost worker's leases are requeued), and
:meth:`WorkerRegistry.expire_workers` on its timer; a lease request registers its worker's descriptor
(``_see_worker``). The first bus identity to lease under a worker id owns it: a token or a lease under
another identity is not heeded and is counted. The presence itself (who is alive, their descriptors) is
:class:`~orchestrator.server.index.Presence`, in memory; the rows are in the store.
"""

from __future__ import annotations

from collections.abc import Callable

from orchestrator.server.index import Census, Index, Presence
from orchestrator.server.limits import Limits
from orchestrator.server.store import JobRow, Store
from schemas.errors import BusyError, ForbiddenError
from schemas.messages import WorkerDescriptor


class WorkerRegistry:
    """Worker presence and identities over the engine's store, index and limits (a mixin of the engine)."""

    store: Store
    index: Index
    presence: Presence
    limits: Limits
    clock: Callable[[], float]
    #: Renewals, completions and leases refused because another bus identity took the lease or the worker id.
    refused_identity: int
    #: Liveliness tokens not heeded: under another identity than the one that registered the worker id.
    ignored_tokens: int

    #: The engine's: fail (or requeue) one attempt of a job.
    _fail_attempt: Callable[[JobRow, str, bool], None]

    def census(self) -> Census:
        """Who is alive and busy now: the one count behind ``workers``, the lab rows and a learn job's parallelism."""
        return self.presence.census(self.index.leases)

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
            self._fail_attempt(job, f"worker {worker_id} was lost", True)  # retryable
        return len(lost)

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
