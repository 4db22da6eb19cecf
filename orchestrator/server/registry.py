"""The worker registry: liveliness, worker rows, and who may act under a worker id and on a lease.

Where it sits: the engine (:mod:`orchestrator.server.engine`) holds one. The daemon's liveliness changes
reach :meth:`WorkerRegistry.worker_alive` and :meth:`WorkerRegistry.worker_lost` through the engine (step 3
of the loop): a lost worker's leases are *returned*, and the engine fails each one's attempt (requeued while
attempts remain); :meth:`WorkerRegistry.expire_workers` runs on the daemon's timer; a lease request
registers its worker's descriptor (:meth:`WorkerRegistry.see`). The presence itself (who is alive, their
descriptors, the identity that registered each worker id) is :class:`~orchestrator.server.index.Presence`,
in memory; the rows are in the store.

Identities. A worker leases, renews and completes on ``gplab/<lab>/orch/<endpoint>/<identity>``
(:func:`schemas.keys.orch_as`), where ``<identity>`` is its certificate's CN or its ``usrpwd`` user
(``anonymous`` without credentials); the daemon reads it from the key (:mod:`orchestrator.server.callers`).
A query carries no verified sender: the lab's access rules (``gplab acl``) stop one identity from querying
another's key, and the records here make the key mean something. The first identity to lease under a
worker id owns it: a lease or a liveliness token under another identity is refused or not heeded, and
counted. The identity that took each lease is recorded in its job's row (``jobs.holder``, so it survives
a restart) and :meth:`WorkerRegistry.check_holder` refuses a renewal or completion from any other
identity before anything changes (so the holder's own completion still counts). A lease taken before
the store had that column (version 4) is bound by its first accepted renewal or completion.

Roles. With the lab's access rules (``--acl``) the registry knows each named identity's role (its
certificate's, :func:`orchestrator.security.acl.acl_file_roles`), and :meth:`WorkerRegistry.check_role`
binds the kind of job to it before a lease registers anything: a ``worker`` identity leases as a sim
worker only (rollouts), a ``learner`` identity as a learner only (learn jobs, which choose the trials),
the ``orchestrator`` as either; a ``user`` or ``router`` identity leases nothing. An identity the rules do
not name (a loopback tool when loopback is trusted, ``anonymous``, every caller of a lab without rules)
leases as its descriptor says.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

from orchestrator.server import codec
from orchestrator.server.index import Census, LiveLease, Presence
from orchestrator.server.limits import Limits
from orchestrator.server.store import Store
from schemas.errors import BusyError, ForbiddenError, StaleLeaseError
from schemas.messages import WorkerDescriptor

#: The descriptor role each certificate role leases as (the ``orchestrator`` may lease as either; the
#: other roles take no jobs).
JOB_ROLES: dict[str, str] = {"worker": "sim", "learner": "learner"}


class WorkerRegistry:
    """Worker presence and identities over one database.

    Args:
        store: The database (the engine groups the calls in its transactions).
        limits: The bounds on worker rows and their time to live.
        clock: Wall-clock seconds (last seen).
        presence: Who is alive, as reloaded at start-up (:func:`orchestrator.server.startup.resume`).
        roles: Identity -> role (``worker``, ``learner``, ...) from the lab's access rules; an identity not
            in it leases as its descriptor says.
    """

    def __init__(self, store: Store, limits: Limits, clock: Callable[[], float], presence: Presence,
                 roles: Mapping[str, str] | None = None) -> None:
        self.store = store
        #: Identity -> role of the identities the lab's access rules name (empty: none known).
        self.roles: Mapping[str, str] = dict(roles or {})
        #: Leases refused because the descriptor's role is not the one the identity's role allows.
        self.refused_role = 0
        self.limits = limits
        self.clock = clock
        self.presence = presence
        #: Renewals, completions and leases refused because another bus identity took the lease or the worker id.
        self.refused_identity = 0
        #: Liveliness tokens not heeded: under another identity than the one that registered the worker id.
        self.ignored_tokens = 0

    def census(self, leases: Mapping[str, LiveLease]) -> Census:
        """Who is alive and busy now, holding ``leases`` (the index's live leases)."""
        return self.presence.census(leases)

    def worker_alive(self, worker_id: str, identity: str | None = None) -> bool:
        """A worker's liveliness token appeared (under ``identity``'s key: heeded only if that identity
        registered the worker id, or nobody did yet); returns whether it was heeded."""
        if self._foreign_token(worker_id, identity):
            return False
        self._set_alive(worker_id, True)
        return True

    def worker_lost(self, worker_id: str, identity: str | None, leases: Mapping[str, LiveLease]) -> list[str]:
        """A worker's liveliness token disappeared: the ids of its ``leases`` (the index's live leases), for the
        caller to fail and requeue. None for a token under another identity than the one that registered the
        worker id: it is not heeded."""
        if self._foreign_token(worker_id, identity):
            return []
        self._set_alive(worker_id, False)
        return [lid for lid, live in leases.items() if live.worker_id == worker_id]

    def expire_workers(self) -> int:
        """Forget worker rows that are not alive and were not seen for ``limits.worker_ttl_s``; returns how many."""
        cutoff = self.clock() - self.limits.worker_ttl_s
        gone = [r.id for r in self.store.workers() if r.id not in self.presence.alive and r.last_seen < cutoff]
        for wid in gone:
            self.store.delete_worker(wid)
            self.presence.descriptors.pop(wid, None)
            self.presence.identities.pop(wid, None)
        return len(gone)

    def see(self, w: WorkerDescriptor, now: float, identity: str | None = None) -> None:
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
            self.store.upsert_worker(w.worker_id, codec.descriptor_json(w), w.worker_id in self.presence.alive, now,
                                     identity)
            if identity is not None:
                self.presence.identities[w.worker_id] = identity

    def check_role(self, w: WorkerDescriptor, identity: str | None) -> None:
        """Refuse (and count) a lease by ``identity`` whose descriptor's role its role does not allow.

        Raises:
            ForbiddenError: ``identity`` is named with a role that takes other jobs, or none; nothing changes.
        """
        role = self.roles.get(identity) if identity is not None else None
        if role is None or role == "orchestrator" or JOB_ROLES.get(role) == w.role:
            return
        self.refused_role += 1
        allowed = JOB_ROLES.get(role)
        takes = f"it leases as a {allowed} worker only" if allowed else "it takes no jobs"
        raise ForbiddenError(f"identity {identity!r} holds a {role} certificate: {takes}, not as a {w.role} "
                             f"(worker id {w.worker_id!r}); a job's kind follows the certificate's role, not the "
                             "descriptor; nothing was leased")

    def check_holder(self, holder: str | None, identity: str, lease_id: str, what: str) -> None:
        """Refuse (and count) a renewal or completion (``what``) by ``identity`` of a lease that ``holder`` took.

        ``holder`` ``None``: the lease was taken before identities were recorded, or in-process; allowed.

        Raises:
            StaleLeaseError: another identity took the lease; the caller changes nothing.
        """
        if holder is not None and holder != identity:
            self.refused_identity += 1
            raise StaleLeaseError(f"lease {lease_id} was taken by identity {holder!r}, not {identity!r}: its {what} "
                                  "is refused and nothing changed (each identity renews and completes its own leases "
                                  "only)")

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
