"""The bounds of the orchestrator's resources: beyond one, the answer is a clear "busy", never more memory.

Where it sits: the daemon (inbox, parked long polls, the bytes in flight) and the engine (running
experiments, worker rows, proposal size) read one :class:`Limits`; ``gplab orchestrator --max-...``
options set them. Artifact sizes are bounded by :data:`schemas.messages.MAX_ARTIFACT_BYTES` and
:data:`schemas.gpmpc.MAX_MODEL_BYTES`, message sizes by :data:`schemas.messages.MAX_MESSAGE_BYTES`, each
string and list of a message by its field's cap (:mod:`schemas.base`).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Limits:
    """Bounds of the orchestrator's resources.

    Attributes:
        max_inbox: Requests waiting for the engine thread; beyond, new requests are refused "busy" at once.
        max_parked: Long polls parked at once (each worker holds at most one: a new poll answers its old one).
        max_running_experiments: Experiments running at once; a submit beyond is refused "busy".
        max_workers: Worker rows kept; a lease from a new worker id beyond is refused "busy".
        worker_ttl_s: A worker row not alive and not seen for this long is forgotten.
        max_proposal_trials: Trials one proposal may carry (besides: never more than the experiment asked for).
        max_inflight_bytes: Payload bytes of the requests held between their arrival and their answer (queued,
            being decoded, waiting for the engine); a request beyond is refused "busy" at once. One request is
            always let in when none is held, so the largest message the contract allows still passes.
    """

    max_inbox: int = 10_000
    max_parked: int = 1_000
    max_running_experiments: int = 100
    max_workers: int = 10_000
    worker_ttl_s: float = 7 * 24 * 3600.0
    max_proposal_trials: int = 1_024
    max_inflight_bytes: int = 256 * 2**20

    def __post_init__(self) -> None:
        for name in ("max_inbox", "max_parked", "max_running_experiments", "max_workers", "max_proposal_trials",
                     "max_inflight_bytes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.worker_ttl_s <= 0:
            raise ValueError(f"worker_ttl_s must be positive, got {self.worker_ttl_s}")
