"""The whole Zenoh key space of gplab, in one place.

Every key starts with ``gplab/<lab>/``. The orchestrator serves the ``orch/*`` queryables, workers
declare liveliness tokens under ``alive/``, and progress events are published under ``events/``.

The three endpoints of a lease and the two that act on an experiment as its owner (:data:`BOUND_ENDPOINTS`)
end in the caller's bus **identity**, the name the lab's access rules know it by (its certificate's CN,
or its ``usrpwd`` user; :data:`ANONYMOUS` without credentials): the orchestrator binds a lease to the
identity in the key that took it and an experiment to the identity that submitted it (only that one
cancels it), and the rules of ``gplab acl`` let each identity query only its own keys. A query carries
no verified sender, so the key is where the identity lives. The bare key (``orch/lease``) is the anonymous one. Every
other endpoint is answered on its exact key only: a wildcard query would slip past the access rules,
which match the keys they name, so the orchestrator refuses it (:func:`caller`).

==========================================  =========  ==========================================
key                                         kind       payload
==========================================  =========  ==========================================
gplab/<lab>/orch/submit/<identity>          queryable  SubmitRequest -> SubmitReply
gplab/<lab>/orch/status                     queryable  StatusRequest -> StatusReply
gplab/<lab>/orch/trials                     queryable  TrialsRequest -> TrialsReply
gplab/<lab>/orch/cancel/<identity>          queryable  CancelRequest -> StatusReply
gplab/<lab>/orch/workers                    queryable  WorkersRequest -> WorkersReply
gplab/<lab>/orch/lease/<identity>           queryable  LeaseRequest -> LeaseReply (long poll)
gplab/<lab>/orch/renew/<identity>           queryable  RenewRequest -> RenewReply
gplab/<lab>/orch/complete/<identity>        queryable  Completion -> CompletionReply
gplab/<lab>/orch/trial-data                 queryable  TrialDataRequest -> raw MCAP bytes
gplab/<lab>/orch/model-data                 queryable  ModelDataRequest -> raw model artifact bytes
gplab/<lab>/orch/models                     queryable  ModelsRequest -> ModelsReply (named models)
gplab/<lab>/alive/<identity>/<worker_id>    liveness   (token; presence of a worker)
gplab/<lab>/events/<experiment_id>          pub/sub    ProgressEvent
==========================================  =========  ==========================================
"""

from __future__ import annotations

from schemas.base import check_name as check_name  # the rule of every key chunk (defined below the messages)
from schemas.endpoints import ENDPOINTS

PREFIX = "gplab"
DEFAULT_LAB = "default"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

#: The name of every orchestrator endpoint, in the order of the endpoint table (:data:`schemas.endpoints.ENDPOINTS`,
#: where each endpoint is named once).
ORCH_ENDPOINTS = tuple(ENDPOINTS)

#: The endpoints of a lease: a lease is bound to the identity that took it.
LEASE_ENDPOINTS = tuple(name for name, e in ENDPOINTS.items() if e.binding == "lease")
#: The endpoints that act on an experiment as its owner: the identity that submits one owns it, only it cancels.
OWNER_ENDPOINTS = tuple(name for name, e in ENDPOINTS.items() if e.binding == "owner")
#: The endpoints whose key ends in the caller's identity, ``orch/<endpoint>/<identity>``.
BOUND_ENDPOINTS = LEASE_ENDPOINTS + OWNER_ENDPOINTS
#: The identity of a caller without credentials (loopback, ``--insecure``); the bare key means it too.
ANONYMOUS = "anonymous"


def root(lab: str = DEFAULT_LAB) -> str:
    return f"{PREFIX}/{check_name(lab, 'lab')}"


def orch(lab: str, endpoint: str) -> str:
    """Key of one orchestrator queryable (``endpoint`` is one of :data:`ORCH_ENDPOINTS`)."""
    if endpoint not in ORCH_ENDPOINTS:
        raise ValueError(f"unknown orchestrator endpoint {endpoint!r}; expected one of {ORCH_ENDPOINTS}")
    return f"{root(lab)}/orch/{endpoint}"


def orch_as(lab: str, endpoint: str, identity: str = ANONYMOUS) -> str:
    """The key a caller with bus identity ``identity`` queries ``endpoint`` on (its own key for a lease's)."""
    key = orch(lab, endpoint)
    return f"{key}/{check_name(identity, 'identity')}" if endpoint in BOUND_ENDPOINTS else key


def orch_served(lab: str, endpoint: str) -> str:
    """The key expression the orchestrator declares for ``endpoint``: a lease's endpoint with every key below it."""
    key = orch(lab, endpoint)
    return f"{key}/**" if endpoint in BOUND_ENDPOINTS else key


def caller(lab: str, endpoint: str, key: str) -> str:
    """The identity a query's key names: its last chunk for a lease's endpoint (:data:`ANONYMOUS` for the bare
    key), ``""`` for any other endpoint.

    Raises:
        ValueError: with the reason: a key that is not the endpoint's own (a wildcard or another chunk, which
            the access rules do not see), or an identity that is empty, too long or outside the name rules.
    """
    own = orch(lab, endpoint)
    if key == own:
        return ANONYMOUS if endpoint in BOUND_ENDPOINTS else ""
    if endpoint not in BOUND_ENDPOINTS or not key.startswith(own + "/"):
        tail = f"{own}/<identity>" if endpoint in BOUND_ENDPOINTS else own
        raise ValueError(f"{key} is not a key of endpoint {endpoint}: query {tail} itself (wildcards are refused, "
                         "the lab's access rules see exact keys only)")
    identity = key[len(own) + 1:]
    if "/" in identity:
        raise ValueError(f"identity {identity!r} in {key} is not allowed: one chunk after {own}/, your bus identity")
    return check_name(identity, "identity")


def alive(lab: str, worker_id: str, identity: str = ANONYMOUS) -> str:
    """The liveliness key of a worker: under its bus identity, so the access rules keep one identity from
    declaring (or dropping) another's workers' presence, and the orchestrator heeds a worker's token only
    under the identity that registered it."""
    return f"{root(lab)}/alive/{check_name(identity, 'identity')}/{check_name(worker_id, 'worker id')}"


def alive_all(lab: str) -> str:
    return f"{root(lab)}/alive/*/*"


def worker_from_alive(key: str) -> tuple[str, str]:
    """``(identity, worker id)`` of a liveliness key built by :func:`alive`."""
    identity, worker_id = key.rsplit("/", 2)[-2:]
    return identity, worker_id


def events(lab: str, experiment_id: str) -> str:
    return f"{root(lab)}/events/{check_name(experiment_id, 'experiment id')}"


def events_all(lab: str) -> str:
    return f"{root(lab)}/events/*"
