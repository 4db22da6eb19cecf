"""Who calls and who waits, on the daemon side: the identity in a query's key, and the parked long polls.

Where it sits: between the daemon's queryables (:mod:`orchestrator.server.daemon`) and the handlers
(:mod:`orchestrator.server.handlers`); the only modules here that hold a ``zenoh.Query``, so the state
machine under them imports no bus. A worker leases, renews and completes on
``gplab/<lab>/orch/<endpoint>/<identity>`` (:func:`schemas.keys.orch_as`), and a user submits and cancels
on such a key too; :class:`Callers` checks each query's key when it arrives (a wildcard, a malformed
identity is refused before it is queued) and reads the identity it names, which the engine binds the
lease or the experiment to (the rules are :mod:`orchestrator.server.registry`'s). A lease request that
finds no work waits in :class:`LongPolls` (step 3 of the loop) until work of its capability is queued or
its ``wait_s`` runs out; one worker has one waiting poll, its newer one replacing it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import zenoh
from pydantic import BaseModel

from orchestrator.server.engine import Engine
from orchestrator.server.index import capability
from orchestrator.server.receiver import send_reply
from schemas import keys
from schemas.errors import BusyError, SpecError
from schemas.messages import ErrorReply, LeaseReply, LeaseRequest

#: A query and what answers it: a reply message, raw bytes (a trial file) or an :class:`ErrorReply`.
Reply = tuple[zenoh.Query, BaseModel | bytes]


class Callers:
    """The checks of an endpoint's key, and the identity it names.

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
        """The identity in a query's key (checked when it arrived: see :meth:`refusal`); ``""`` for an endpoint
        whose key names none."""
        try:
            return keys.caller(self.lab, endpoint, str(query.key_expr))
        except ValueError as e:
            raise SpecError(str(e)) from None


@dataclass
class Parked:
    """A lease request that found no work, answered when work is queued or at ``until``; ``identity`` takes it."""

    query: zenoh.Query
    request: LeaseRequest
    capability: str
    until: float
    identity: str


@dataclass
class LongPolls:
    """The parked lease requests of the daemon (engine thread only).

    Attributes:
        max_parked: How many may wait at once (``--max-parked``); one more is refused busy.
        parked: The waiting requests, oldest first.
    """

    max_parked: int
    parked: list[Parked] = field(default_factory=list)

    def park(self, query: zenoh.Query, req: LeaseRequest, identity: str) -> None:
        """Let a lease request wait ``req.wait_s`` for work (the worker's older waiting poll is answered empty).

        Raises:
            BusyError: :attr:`max_parked` requests are waiting already.
        """
        wid = req.worker.worker_id
        for old in [p for p in self.parked if p.request.worker.worker_id == wid]:
            self.parked.remove(old)  # one long poll per worker: its newer one replaces it
            send_reply(old.query, LeaseReply())
        if len(self.parked) >= self.max_parked:
            raise BusyError(f"{self.max_parked} lease requests are waiting already; poll again shortly")
        self.parked.append(Parked(query, req, capability(req.worker), time.monotonic() + req.wait_s, identity))

    def serve(self, engine: Engine) -> list[Reply]:
        """Lease to the waiting requests whose capability has work (each in its own SAVEPOINT), answer those
        whose wait ran out; returns the replies (sent after the commit)."""
        if not self.parked:
            return []
        now = time.monotonic()
        out: list[Reply] = []
        keep: list[Parked] = []
        for p in self.parked:
            lease = None
            if engine.has_work(p.capability):
                try:
                    with engine.store.savepoint():
                        lease = engine.lease(p.request, p.identity)
                except Exception as e:
                    out.append((p.query, ErrorReply(code="internal", message=str(e))))
                    engine.rebuild_index()
                    continue
            if lease is not None or now >= p.until:
                out.append((p.query, LeaseReply(lease=lease)))
            else:
                keep.append(p)
        self.parked = keep
        return out

    def deadlines(self) -> list[float]:
        """When each waiting request's wait runs out (monotonic seconds)."""
        return [p.until for p in self.parked]

    def reply_empty(self) -> None:
        """Answer every waiting request with no lease (the daemon is stopping)."""
        for p in self.parked:
            send_reply(p.query, LeaseReply())
        self.parked = []
