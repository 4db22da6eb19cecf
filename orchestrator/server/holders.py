"""Who calls: the identity in a lease endpoint's key, and the rule that a lease is its taker's (steps 3-4).

Where it sits: between the daemon's queryables and the engine. A worker leases, renews and completes
on ``gplab/<lab>/orch/<endpoint>/<identity>`` (:func:`schemas.keys.orch_as`), where ``<identity>`` is
its certificate's CN or its ``usrpwd`` user (``anonymous`` without credentials). A query carries no
verified sender; the lab's access rules (``gplab acl``) are what stop one identity from querying
another's key, and the lease's holder is what makes the key mean something: the engine records the
identity that took each lease in the job's row (``jobs.holder``, so it survives a restart) and
refuses a renewal or completion from any other identity with :func:`check_holder`, before anything
changes (so the holder's own completion still counts). A lease taken before the store had that
column (version 4) is bound by its first accepted renewal or completion.
"""

from __future__ import annotations

from dataclasses import dataclass

import zenoh

from schemas import keys
from schemas.errors import SpecError, StaleLeaseError
from schemas.messages import ErrorReply, LeaseRequest


@dataclass
class Parked:
    """A lease request that found no work, answered when work is queued or at ``until``; ``identity`` takes it."""

    query: zenoh.Query
    request: LeaseRequest
    capability: str
    until: float
    identity: str


class Callers:
    """The checks of a lease endpoint's key, and the identity it names.

    Args:
        lab: The lab whose keys are checked.
    """

    def __init__(self, lab: str) -> None:
        self.lab = lab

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


def check_holder(holder: str | None, identity: str, lease_id: str, what: str) -> None:
    """Refuse a renewal or completion (``what``) by ``identity`` of a lease that ``holder`` took.

    ``holder`` ``None``: the lease was taken before identities were recorded, or in-process; allowed.

    Raises:
        StaleLeaseError: another identity took the lease; the caller changes nothing.
    """
    if holder is not None and holder != identity:
        raise StaleLeaseError(f"lease {lease_id} was taken by identity {holder!r}, not {identity!r}: its {what} is "
                              "refused and nothing changed (each identity renews and completes its own leases only)")
