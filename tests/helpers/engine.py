"""The engine on a real SQLite file, driven by hand: a settable clock, workers, and the learner's and the
sim's side of a lease (a proposal, a trial result, a proposal that carries a GP-MPC model)."""

from __future__ import annotations

import base64
import hashlib
from pathlib import Path

from orchestrator.server.artifacts import ArtifactStore
from orchestrator.server.engine import Engine
from orchestrator.server.store import Store
from schemas.gpmpc import GPMPCPolicySpec, ModelRef
from schemas.messages import Completion, LeaseRequest, Proposal, TrialResult, WorkerDescriptor
from schemas.specs import RandomPolicySpec, TrialSpec


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def open_engine(tmp: Path, clock: Clock) -> Engine:
    return Engine(Store(tmp / "gplab.db"), ArtifactStore(tmp), lease_ttl_s=3.0, clock=clock, monotonic=clock)


def tx(engine: Engine, fn, *a):  # type: ignore[no-untyped-def]
    with engine.store.transaction():
        return fn(*a)


SIM = WorkerDescriptor(worker_id="sim-1", role="sim", robot="cartpole")
SIM2 = WorkerDescriptor(worker_id="sim-2", role="sim", robot="cartpole")
LEARN = WorkerDescriptor(worker_id="learn-1", role="learner")


def propose(engine: Engine, n: int) -> None:
    lease = tx(engine, engine.lease, LeaseRequest(worker=LEARN))
    assert lease is not None and lease.job.kind == "learn"
    trials = [TrialSpec(policy=RandomPolicySpec(), seed=k) for k in range(n)]
    c = Completion(lease_id=lease.lease_id, worker_id=LEARN.worker_id, outcome="done",
                   proposal=Proposal(iteration=lease.job.iteration, trials=trials))
    assert tx(engine, engine.complete, c).accepted


def result(cost: float = 1.0, success: bool = False) -> TrialResult:
    return TrialResult(total_cost=cost, success=success, steps=10, interaction_s=1.0)


BLOB = b"safetensors-header-and-tensors" * 100


def gpmpc_trial(iteration: int, data: bytes = BLOB, seed: int = 0) -> TrialSpec:
    ref = ModelRef(iteration=iteration, sha256=hashlib.sha256(data).hexdigest(), size=len(data))
    return TrialSpec(policy=GPMPCPolicySpec(model=ref, horizon=10, cost_width=0.25), seed=seed)


def learn(e: Engine, trials: list[TrialSpec], model: bytes | None) -> Completion:
    lease = tx(e, e.lease, LeaseRequest(worker=LEARN))
    assert lease is not None and lease.job.kind == "learn"
    return Completion(lease_id=lease.lease_id, worker_id=LEARN.worker_id, outcome="done",
                      proposal=Proposal(iteration=lease.job.iteration, trials=trials,
                                        model_b64=None if model is None else base64.b64encode(model).decode()))
