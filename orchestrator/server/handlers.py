"""The daemon's endpoint handlers: one small method per endpoint, and the parked long polls.

Where it sits: :class:`~orchestrator.server.daemon.Orchestrator` inherits these. Its engine thread decodes
each request through the endpoint table and calls the handler of its endpoint (``_submit``, ``_lease``, ...)
inside the request's SAVEPOINT; a handler asks the :class:`~orchestrator.server.engine.Engine` for the
transition, with the caller's identity from the key (:class:`~orchestrator.server.holders.Callers`), and
returns the reply. A lease request that finds no work is parked (long poll); ``_serve_parked`` answers the
parked ones when work is queued or their wait runs out.
"""

from __future__ import annotations

import logging
import time

import zenoh
from pydantic import BaseModel

from orchestrator.server.artifacts import Incoming
from orchestrator.server.engine import Engine
from orchestrator.server.holders import Callers, Parked
from orchestrator.server.index import capability
from orchestrator.server.limits import Limits
from orchestrator.server.receiver import send_reply as _send
from orchestrator.server.store import Store
from robots.cards import check_spec
from schemas.endpoints import CANCEL, COMPLETE, LEASE, RENEW, SUBMIT
from schemas.errors import BusyError
from schemas.messages import (
    CancelRequest,
    Completion,
    CompletionReply,
    ErrorReply,
    LeaseReply,
    LeaseRequest,
    ModelDataRequest,
    ModelsReply,
    ModelsRequest,
    RenewReply,
    RenewRequest,
    StatusReply,
    StatusRequest,
    SubmitReply,
    SubmitRequest,
    TrialDataRequest,
    TrialsReply,
    TrialsRequest,
    WorkersReply,
    WorkersRequest,
)

log = logging.getLogger("gplab.orchestrator")

#: A query and what answers it: a reply message, raw bytes (a trial file) or an :class:`ErrorReply`.
Reply = tuple[zenoh.Query, BaseModel | bytes]


class Handlers:
    """The endpoint handlers over the daemon's engine, store, callers and parked polls (a mixin of the daemon)."""

    engine: Engine
    store: Store
    callers: Callers
    limits: Limits
    parked: list[Parked]

    def _submit(self, req: SubmitRequest, q: zenoh.Query) -> SubmitReply:
        spec = check_spec(req.spec)  # what depends on the robot: against its card
        if req.request_id is not None and (known := self.engine.submitted_before(req.request_id)) is not None:
            return SubmitReply(experiment_id=known, existing=True)  # a retried submit: its reply was lost
        exp_id = self.engine.submit(spec, req.request_id, self.callers.identity(SUBMIT.name, q))
        log.info("submitted %s (%s on %s)", exp_id, spec.algorithm.kind, spec.robot.name)
        return SubmitReply(experiment_id=exp_id)

    def _status(self, req: StatusRequest, q: zenoh.Query) -> StatusReply:
        return StatusReply(experiments=self.engine.queries.status(req.experiment_id),
                           storage_full=self.engine.storage_full)

    def _trials(self, req: TrialsRequest, q: zenoh.Query) -> TrialsReply:
        reads = self.engine.queries
        return TrialsReply(trials=reads.trial_records(req.experiment_id), proposals=reads.proposals(req.experiment_id))

    def _cancel(self, req: CancelRequest, q: zenoh.Query) -> StatusReply:
        self.engine.cancel(req.experiment_id, self.callers.identity(CANCEL.name, q))
        return StatusReply(experiments=self.engine.queries.status(req.experiment_id))

    def _workers(self, req: WorkersRequest, q: zenoh.Query) -> WorkersReply:
        return WorkersReply(workers=self.engine.queries.workers(self.engine.census()))

    def _lease(self, req: LeaseRequest, q: zenoh.Query) -> LeaseReply | None:
        """A lease, or none; with nothing queued and ``wait_s`` > 0 the query is parked (long poll)."""
        who = self.callers.identity(LEASE.name, q)
        lease = self.engine.lease(req, who)
        if lease is None and req.wait_s > 0:
            wid = req.worker.worker_id
            for old in [p for p in self.parked if p.request.worker.worker_id == wid]:
                self.parked.remove(old)  # one long poll per worker: its newer one replaces it
                _send(old.query, LeaseReply())
            if len(self.parked) >= self.limits.max_parked:
                raise BusyError(f"{self.limits.max_parked} lease requests are waiting already; poll again shortly")
            self.parked.append(Parked(q, req, capability(req.worker), time.monotonic() + req.wait_s, who))
            return None
        return LeaseReply(lease=lease)

    def _renew(self, req: RenewRequest, q: zenoh.Query) -> RenewReply:
        return self.engine.renew(req, self.callers.identity(RENEW.name, q))

    def _complete(self, req: Completion, q: zenoh.Query, incoming: Incoming | None = None) -> CompletionReply:
        """Complete a lease (the identity that took it only) and, when the worker asked for it, lease its next
        job in the same round trip."""
        who = self.callers.identity(COMPLETE.name, q)
        ack = self.engine.complete(req, incoming, who)
        if req.next_lease is not None and not ack.duplicate:
            try:  # the completion stands even if the piggybacked lease fails
                with self.store.savepoint():
                    ack.lease = self.engine.lease(req.next_lease, who)
            except Exception as exc:
                log.warning("piggybacked lease failed: %s", exc)
                self.engine.rebuild_index()
        return ack

    def _trial_data(self, req: TrialDataRequest, q: zenoh.Query) -> bytes:
        return self.engine.queries.trial_data(req.experiment_id, req.index)

    def _model_data(self, req: ModelDataRequest, q: zenoh.Query) -> bytes:
        return self.engine.queries.model_data(req.experiment_id, req.iteration)

    def _models(self, req: ModelsRequest, q: zenoh.Query) -> ModelsReply:
        return ModelsReply(models=self.engine.models.listing(req.name))

    # ------------------------------------------------------------------ parked long polls
    def _serve_parked(self) -> list[Reply]:
        if not self.parked:
            return []
        now = time.monotonic()
        out: list[Reply] = []
        keep: list[Parked] = []
        for p in self.parked:
            lease = None
            if self.engine.has_work(p.capability):
                try:
                    with self.store.savepoint():
                        lease = self.engine.lease(p.request, p.identity)
                except Exception as e:
                    out.append((p.query, ErrorReply(code="internal", message=str(e))))
                    self.engine.rebuild_index()
                    continue
            if lease is not None or now >= p.until:
                out.append((p.query, LeaseReply(lease=lease)))
            else:
                keep.append(p)
        self.parked = keep
        return out

    def _reply_parked_empty(self) -> None:
        for p in self.parked:
            _send(p.query, LeaseReply())
        self.parked = []
