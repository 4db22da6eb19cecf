"""Who holds each lease: a lease is bound to the bus identity that took it (steps 3-4 of the loop).

Where it sits: between the daemon's queryables and the engine. A worker leases, renews and completes
on ``gplab/<lab>/orch/<endpoint>/<identity>`` (:func:`schemas.keys.orch_as`), where ``<identity>`` is
its certificate's CN or its ``usrpwd`` user (``anonymous`` without credentials). A query carries no
verified sender; the lab's access rules (``gplab acl``) are what stop one identity from querying
another's key, and :class:`LeaseHolders` is what makes the key mean something: the identity that took
a lease is recorded, and a renewal or completion from any other identity is refused with a reason,
before the engine sees it (so it changes nothing, and the holder's own completion still counts).

The record is kept in memory. A lease handed out before a restart of the orchestrator has none; the
first renewal or completion the engine accepts for it (worker id and lease id both right) binds it
again. Records of leases that ended are dropped once they outnumber the live ones.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass

import zenoh

from schemas import keys
from schemas.errors import SpecError, StaleLeaseError
from schemas.messages import ErrorReply, Lease, LeaseRequest

#: Records of ended leases kept beyond the live ones (a retried completion of a done lease finds its holder).
SLACK = 4096


@dataclass
class Parked:
    """A lease request that found no work, answered when work is queued or at ``until``; ``identity`` takes it."""

    query: zenoh.Query
    request: LeaseRequest
    capability: str
    until: float
    identity: str


class LeaseHolders:
    """The identity behind each lease, and the checks of a query's key.

    Args:
        lab: The lab whose keys are checked.
    """

    def __init__(self, lab: str) -> None:
        self.lab = lab
        self._holder: dict[str, str] = {}
        #: Renewals and completions refused because another identity took the lease.
        self.refused = 0

    def refusal(self, endpoint: str, query: zenoh.Query) -> ErrorReply | None:
        """Why a query's key is refused before it is queued (a wildcard, a malformed identity), or ``None``."""
        try:
            keys.caller(self.lab, endpoint, str(query.key_expr))
        except ValueError as e:
            return ErrorReply(code=SpecError.code, message=str(e))
        return None

    def identity(self, endpoint: str, query: zenoh.Query) -> str:
        """The identity in a query's key (checked when it arrived: see :meth:`refusal`)."""
        try:
            return keys.caller(self.lab, endpoint, str(query.key_expr))
        except ValueError as e:
            raise SpecError(str(e)) from None

    def took(self, lease: Lease | None, identity: str) -> Lease | None:
        """Record that ``identity`` took ``lease`` (when there is one); returns it."""
        if lease is not None:
            self._holder[lease.lease_id] = identity
        return lease

    def claim(self, lease_id: str, identity: str) -> None:
        """After the engine accepted a renewal or completion: bind the lease if nothing was recorded for it."""
        self._holder.setdefault(lease_id, identity)

    def holder(self, lease_id: str) -> str | None:
        """The identity recorded for a lease, or ``None``."""
        return self._holder.get(lease_id)

    def check(self, lease_id: str, identity: str, what: str) -> None:
        """Refuse a renewal or completion (``what``) of a lease that another identity took.

        Raises:
            StaleLeaseError: the lease was taken by another identity; nothing is changed.
        """
        holder = self._holder.get(lease_id)
        if holder is not None and holder != identity:
            self.refused += 1
            raise StaleLeaseError(f"lease {lease_id} was taken by identity {holder!r}, not {identity!r}: its {what} "
                                  "is refused and nothing changed (each identity renews and completes its own "
                                  "leases only)")

    def prune(self, live: Collection[str]) -> None:
        """Drop the records of leases no longer ``live`` once they outnumber the live ones by :data:`SLACK`."""
        if len(self._holder) > 2 * len(live) + SLACK:
            self._holder = {lid: who for lid, who in self._holder.items() if lid in live}
