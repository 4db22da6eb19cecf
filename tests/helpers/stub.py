"""A scripted orchestrator for the client tests: :class:`Stub` answers queries on real Zenoh in the test's
process, and the records it is given to answer with (an experiment's status, trials, events, named models)."""

from __future__ import annotations

import time
from collections.abc import Callable

import zenoh

from orchestrator.client.bus import router_config
from schemas import keys
from schemas.messages import ExperimentStatus, NamedModel, ProgressEvent, TrialRecord, TrialResult
from schemas.specs import RandomPolicySpec, TrialSpec

Answer = Callable[[bytes], tuple[bytes | None, bytes | None]]


class Stub:
    """A router session serving scripted answers on ``gplab/<lab>/orch/**`` (ok bytes, or error bytes), by endpoint."""

    def __init__(self, endpoint: str, lab: str = keys.DEFAULT_LAB) -> None:
        self.session = zenoh.open(router_config([endpoint]))
        self.answers: dict[str, Answer] = {}
        self.hold: set[str] = set()  # endpoints whose queries are kept unanswered (a hung orchestrator)
        self.held: list[zenoh.Query] = []
        self.seen: list[tuple[str, bytes]] = []
        self.queryable = self.session.declare_queryable(f"{keys.root(lab)}/orch/**", self._on)

    def _on(self, q: zenoh.Query) -> None:
        name = str(q.key_expr).split("/orch/", 1)[1].split("/")[0]  # orch/<endpoint>[/<identity>]
        payload = q.payload.to_bytes() if q.payload is not None else b""
        self.seen.append((name, payload))
        if name in self.hold:
            self.held.append(q)
            return
        answer = self.answers.get(name)
        if answer is not None:  # no answer: the query ends without a reply
            ok, err = answer(payload)
            if err is not None:
                q.reply_err(err)
            else:
                q.reply(q.key_expr, ok or b"")
        q.drop()

    def close(self) -> None:
        for q in self.held:
            q.drop()
        self.queryable.undeclare()
        self.session.close()


EXP = "t-0001-abcdef"


def status(state: str = "running", done: int = 0) -> ExperimentStatus:
    return ExperimentStatus(experiment_id=EXP, name="t", state=state, robot="cartpole", algorithm="random",
                            trials_done=done, trials_failed=0, trials_running=0, trials_queued=0, max_trials=4,
                            iteration=1, created_at=1.0)


def trial(i: int, cost: float | None, state: str = "done", failure: str | None = None) -> TrialRecord:
    res = None if cost is None else TrialResult(total_cost=cost, success=False, steps=10, interaction_s=1.0,
                                                failure_reason=failure)
    return TrialRecord(index=i, state=state, spec=TrialSpec(policy=RandomPolicySpec(), seed=i), result=res)


def event(kind: str, done: int, **kw: object) -> ProgressEvent:
    return ProgressEvent(experiment_id=EXP, kind=kind, time=time.time(), trials_done=done, max_trials=4, **kw)


def named(name: str = "cp-meta", iteration: int | None = 2) -> NamedModel:
    return NamedModel(name=name, experiment_id=EXP, iteration=iteration, sha256=None if iteration is None else "a" * 64,
                      size=None if iteration is None else 4096, robot="cartpole", algorithm="gpmpc", created_at=1.0,
                      updated_at=2.0)
