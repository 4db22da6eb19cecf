"""The whole Zenoh key space of gplab, in one place.

Every key starts with ``gplab/<lab>/``. The orchestrator serves the ``orch/*`` queryables, workers
declare liveliness tokens under ``alive/``, and progress events are published under ``events/``.

==========================================  =========  ==========================================
key                                         kind       payload
==========================================  =========  ==========================================
gplab/<lab>/orch/submit                     queryable  ExperimentSpec -> SubmitReply
gplab/<lab>/orch/status                     queryable  StatusRequest -> StatusReply
gplab/<lab>/orch/trials                     queryable  TrialsRequest -> TrialsReply
gplab/<lab>/orch/cancel                     queryable  CancelRequest -> StatusReply
gplab/<lab>/orch/workers                    queryable  WorkersRequest -> WorkersReply
gplab/<lab>/orch/lease                      queryable  LeaseRequest -> LeaseReply (long poll)
gplab/<lab>/orch/renew                      queryable  RenewRequest -> RenewReply
gplab/<lab>/orch/complete                   queryable  Completion -> CompletionReply
gplab/<lab>/orch/trial-data                 queryable  TrialDataRequest -> raw MCAP bytes
gplab/<lab>/orch/model-data                 queryable  ModelDataRequest -> raw model artifact bytes
gplab/<lab>/orch/models                     queryable  ModelsRequest -> ModelsReply (named models)
gplab/<lab>/alive/<worker_id>               liveness   (token; presence of a worker)
gplab/<lab>/events/<experiment_id>          pub/sub    ProgressEvent
==========================================  =========  ==========================================
"""

from __future__ import annotations

import re

PREFIX = "gplab"
DEFAULT_LAB = "default"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

ORCH_ENDPOINTS = ("submit", "status", "trials", "cancel", "workers", "lease", "renew", "complete",
                  "trial-data", "model-data", "models")

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def check_name(value: str, what: str = "name") -> str:
    """Return ``value`` if it is a safe key chunk (letters, digits, ``_.-``, at most 64), else raise."""
    if not _NAME.match(value):
        raise ValueError(
            f"{what} {value!r} is not allowed: use 1-64 letters, digits, '_', '.', '-', "
            "starting with a letter or digit"
        )
    return value


def root(lab: str = DEFAULT_LAB) -> str:
    return f"{PREFIX}/{check_name(lab, 'lab')}"


def orch(lab: str, endpoint: str) -> str:
    """Key of one orchestrator queryable (``endpoint`` is one of :data:`ORCH_ENDPOINTS`)."""
    if endpoint not in ORCH_ENDPOINTS:
        raise ValueError(f"unknown orchestrator endpoint {endpoint!r}; expected one of {ORCH_ENDPOINTS}")
    return f"{root(lab)}/orch/{endpoint}"


def alive(lab: str, worker_id: str) -> str:
    return f"{root(lab)}/alive/{check_name(worker_id, 'worker id')}"


def alive_all(lab: str) -> str:
    return f"{root(lab)}/alive/*"


def worker_from_alive(key: str) -> str:
    """Worker id from a liveliness key built by :func:`alive`."""
    return key.rsplit("/", 1)[-1]


def events(lab: str, experiment_id: str) -> str:
    return f"{root(lab)}/events/{check_name(experiment_id, 'experiment id')}"


def events_all(lab: str) -> str:
    return f"{root(lab)}/events/*"
