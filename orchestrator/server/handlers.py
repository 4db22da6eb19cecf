"""The daemon's endpoint handlers: one small function per endpoint, bound in one typed table.

Where it sits: the daemon's engine thread (:mod:`orchestrator.server.daemon`) decodes each request through
its :class:`~schemas.endpoints.Endpoint` and calls the handler :data:`HANDLERS` binds to that endpoint,
inside the request's SAVEPOINT. A handler takes the :class:`~orchestrator.server.engine.Engine`
explicitly, with the :class:`Call` (the query, the identity its key names, the daemon's parked long
polls) and the decoded request; it asks the engine for the transition or the read and returns the reply,
or ``None`` when the query was parked (a lease request that found no work: long poll, see
:class:`~orchestrator.server.callers.LongPolls`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh
from pydantic import BaseModel

from orchestrator.server.artifacts import Incoming
from orchestrator.server.callers import LongPolls
from orchestrator.server.engine import Engine
from robots.cards import check_spec
from schemas.endpoints import (
    CANCEL,
    COMPLETE,
    LEASE,
    MODEL_DATA,
    MODELS,
    RENEW,
    STATUS,
    SUBMIT,
    TRIAL_DATA,
    TRIALS,
    WORKERS,
    Endpoint,
)
from schemas.messages import (
    CancelRequest,
    Completion,
    CompletionReply,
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


@dataclass
class Call:
    """One request at its handler, beside its decoded body.

    Attributes:
        query: The query (a parked lease request keeps it, to answer later).
        identity: The identity its key names (``""`` for an endpoint whose key names none).
        polls: The daemon's parked long polls.
        incoming: A completion's trial file, received and synced by the daemon's receiver.
    """

    query: zenoh.Query
    identity: str
    polls: LongPolls
    incoming: Incoming | None = None


def submit(engine: Engine, call: Call, req: SubmitRequest) -> SubmitReply:
    spec = check_spec(req.spec)  # what depends on the robot: against its card
    if req.request_id is not None and (known := engine.submitted_before(req.request_id, call.identity, spec)):
        return SubmitReply(experiment_id=known, existing=True)  # a retried submit: its reply was lost
    exp_id = engine.submit(spec, req.request_id, call.identity)  # logged after the commit, from its event
    return SubmitReply(experiment_id=exp_id)


def status(engine: Engine, call: Call, req: StatusRequest) -> StatusReply:
    return StatusReply(experiments=engine.queries.status(req.experiment_id), storage_full=engine.storage_full)


def trials(engine: Engine, call: Call, req: TrialsRequest) -> TrialsReply:
    return engine.queries.trials_page(req)


def cancel(engine: Engine, call: Call, req: CancelRequest) -> StatusReply:
    engine.cancel(req.experiment_id, call.identity)
    return StatusReply(experiments=engine.queries.status(req.experiment_id))


def workers(engine: Engine, call: Call, req: WorkersRequest) -> WorkersReply:
    return WorkersReply(workers=engine.queries.workers(engine.census()))


def lease(engine: Engine, call: Call, req: LeaseRequest) -> LeaseReply | None:
    """A lease, or none; with nothing queued and ``wait_s`` > 0 the query is parked (long poll)."""
    got = engine.lease(req, call.identity)
    if got is None and req.wait_s > 0:
        call.polls.park(call.query, req, call.identity)
        return None
    return LeaseReply(lease=got)


def renew(engine: Engine, call: Call, req: RenewRequest) -> RenewReply:
    return engine.renew(req, call.identity)


def complete(engine: Engine, call: Call, req: Completion) -> CompletionReply:
    """Complete a lease (the identity that took it only) and, when the worker asked for it, lease its next
    job in the same round trip."""
    ack = engine.complete(req, call.incoming, call.identity)
    if req.next_lease is not None and not ack.duplicate:
        try:  # the completion stands even if the piggybacked lease fails
            with engine.store.savepoint():
                ack.lease = engine.lease(req.next_lease, call.identity)
        except Exception as exc:
            log.warning("piggybacked lease failed: %s", exc)
            engine.rebuild_index()
    return ack


def trial_data(engine: Engine, call: Call, req: TrialDataRequest) -> bytes:
    return engine.queries.trial_data(req.experiment_id, req.index)


def model_data(engine: Engine, call: Call, req: ModelDataRequest) -> bytes:
    return engine.queries.model_data(req.experiment_id, req.iteration)


def models(engine: Engine, call: Call, req: ModelsRequest) -> ModelsReply:
    return ModelsReply(models=engine.models.listing(req.name))


#: The handler of one endpoint: the engine, the call and the decoded request in; the reply out, or ``None``
#: when the query was parked.
Handler = Callable[[Engine, Call, Any], BaseModel | bytes | None]

#: Every endpoint's handler (a test checks that it binds every endpoint of :data:`schemas.endpoints.ENDPOINTS`).
HANDLERS: dict[Endpoint[Any, Any], Handler] = {
    SUBMIT: submit, STATUS: status, TRIALS: trials, CANCEL: cancel, WORKERS: workers, LEASE: lease, RENEW: renew,
    COMPLETE: complete, TRIAL_DATA: trial_data, MODEL_DATA: model_data, MODELS: models,
}
