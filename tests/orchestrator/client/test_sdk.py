"""The SDK against a scripted orchestrator on real Zenoh (in this process): what each call sends and returns."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from orchestrator.client.bus import Client
from orchestrator.client.sdk import Lab
from schemas import keys
from schemas.endpoints import CANCEL, MODELS, STATUS, SUBMIT, TRIAL_DATA, TRIALS, WORKERS, encode
from schemas.errors import ConflictError, NotFoundError, SpecError
from schemas.messages import (
    ErrorReply,
    ModelsReply,
    ProgressEvent,
    StatusReply,
    SubmitReply,
    TrialsReply,
    WorkerDescriptor,
    WorkersReply,
    WorkerStatus,
)
from schemas.specs import RandomPolicySpec, TrialSpec
from schemas.user_robots import DEFAULT_MJCF
from tests.helpers.procs import ROOT
from tests.helpers.stub import EXP, Stub, event, named, status, trial


@pytest.fixture
def lab(endpoint: str) -> Iterator[tuple[Stub, Lab]]:
    s = Stub(endpoint)
    lab = Lab(Client.connect(endpoint, timeout=3.0))
    try:
        yield s, lab
    finally:
        lab.close()
        s.close()


def test_submit_sends_the_spec_and_returns_a_handle(lab: tuple[Stub, Lab]) -> None:
    s, lb = lab
    s.answers[SUBMIT.name] = lambda data: (encode(SubmitReply(experiment_id=EXP)), None)
    exp = lb.submit(ROOT / "examples/cartpole-random-balance.yaml")
    assert exp.id == EXP and repr(exp) == f"Experiment({EXP!r})"
    assert SUBMIT.decode_request(s.seen[-1][1]).spec.name == "cartpole-random-balance"
    s.answers[SUBMIT.name] = lambda data: (None, encode(ErrorReply(code="invalid", message="task.name: no")))
    with pytest.raises(SpecError, match=r"task\.name"):
        lb.submit(ROOT / "examples/cartpole-random-balance.yaml")


def test_a_bad_spec_file_is_refused_before_anything_is_sent(lab: tuple[Stub, Lab], tmp_path: Path) -> None:
    s, lb = lab
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nrobot: {name: toaster}\n")
    with pytest.raises(SpecError, match="robot"):
        lb.submit(bad)
    assert s.seen == []


def test_an_mjcf_model_that_does_not_compile_is_refused_before_anything_is_sent(lab: tuple[Stub, Lab],
                                                                               tmp_path: Path) -> None:
    s, lb = lab
    (tmp_path / "rig.xml").write_text(DEFAULT_MJCF.replace('joint="hinge" ctrlrange', 'joint="nowhere" ctrlrange'))
    spec = tmp_path / "rig.yaml"
    spec.write_text("name: own\nrobot: {name: mjcf, model: rig.xml}\ntask: {name: swingup}\n"
                    "algorithm: {kind: random, bounds: [[-1, 1], [-1, 1]]}\n")
    with pytest.raises(SpecError, match=r"robot.xml: MuJoCo cannot compile the model rig.xml: .*nowhere"):
        lb.submit(spec)  # the card's names match the model: only MuJoCo finds the motor's joint missing
    assert s.seen == []


def test_reads_status_trials_best_data_and_workers(lab: tuple[Stub, Lab]) -> None:
    s, lb = lab
    s.answers[STATUS.name] = lambda data: (encode(StatusReply(experiments=[status()])), None)
    trials = [trial(0, 3.0), trial(1, 1.0, failure="diverged"), trial(2, 2.0), trial(3, None, "running")]
    s.answers[TRIALS.name] = lambda data: (encode(TrialsReply(trials=trials)), None)
    s.answers[TRIAL_DATA.name] = lambda data: (b"mcap-bytes-" + TRIAL_DATA.decode_request(data).model_dump_json()
                                               .encode(), None)
    w = WorkerStatus(descriptor=WorkerDescriptor(worker_id="w", role="sim", robot="cartpole"), alive=True,
                     busy=False, leases=0, last_seen=1.0, jobs_done=3)
    s.answers[WORKERS.name] = lambda data: (encode(WorkersReply(workers=[w])), None)
    exp = lb.experiment(EXP)
    assert lb.experiments() == [status()] and exp.status() == status()
    assert STATUS.decode_request(s.seen[-1][1]).experiment_id == EXP
    assert [t.index for t in exp.trials()] == [0, 1, 2, 3] and exp.proposals() == []
    best = exp.best()
    assert best is not None and best.index == 2  # trial 1 is cheaper but failed: never the best
    assert exp.trial_data(2) == b'mcap-bytes-{"experiment_id":"t-0001-abcdef","index":2}'
    assert lb.workers() == [w]


def test_cancel_returns_the_final_status_or_the_conflict(lab: tuple[Stub, Lab]) -> None:
    s, lb = lab
    s.answers[CANCEL.name] = lambda data: (encode(StatusReply(experiments=[status("cancelled")])), None)
    assert lb.experiment(EXP).cancel().state == "cancelled"
    s.answers[CANCEL.name] = lambda data: (None, encode(ErrorReply(code="conflict", message="already done")))
    with pytest.raises(ConflictError, match="already done"):
        lb.experiment(EXP).cancel()


def test_wait_follows_events_until_the_experiment_ends(lab: tuple[Stub, Lab]) -> None:
    s, lb = lab
    state = {"now": status()}
    s.answers[STATUS.name] = lambda data: (encode(StatusReply(experiments=[state["now"]])), None)
    key = keys.events(lb.lab, EXP)

    def publish() -> None:
        time.sleep(0.5)
        s.session.put(key, b"not an event")  # ignored, not fatal
        s.session.put(key, encode(event("trial_done", 1, total_cost=2.0, message="trial 0")))
        time.sleep(0.2)
        state["now"] = status("done", 1)
        s.session.put(key, encode(event("finished", 1, state="done", message="budget spent")))

    th = threading.Thread(target=publish)
    th.start()
    seen: list[ProgressEvent] = []
    final = lb.experiment(EXP).wait(on_event=seen.append, timeout=20, poll_s=5.0)
    th.join()
    assert final.state == "done" and [e.kind for e in seen] == ["trial_done", "finished"]


def test_wait_times_out_while_the_experiment_runs(lab: tuple[Stub, Lab]) -> None:
    s, lb = lab
    s.answers[STATUS.name] = lambda data: (encode(StatusReply(experiments=[status()])), None)
    t0 = time.monotonic()
    with pytest.raises(TimeoutError, match="still running"):
        lb.experiment(EXP).wait(timeout=0.6, poll_s=0.2)
    assert time.monotonic() - t0 < 5


def test_a_submit_whose_reply_was_lost_is_retried_with_the_same_request_id(lab: tuple[Stub, Lab]) -> None:
    s, lb = lab
    replies = iter([(None, encode(ErrorReply(code="internal", message="could not commit; retry"))),
                    (None, encode(ErrorReply(code="busy", message="inbox full"))),
                    (encode(SubmitReply(experiment_id=EXP, existing=True)), None)])
    s.answers[SUBMIT.name] = lambda data: next(replies, (encode(SubmitReply(experiment_id=EXP)), None))
    assert lb.submit(ROOT / "examples/cartpole-random-balance.yaml").id == EXP
    ids = [SUBMIT.decode_request(data).request_id for name, data in s.seen if name == "submit"]
    assert len(ids) == 3 and len(set(ids)) == 1 and ids[0] is not None
    lb.submit(ROOT / "examples/cartpole-random-balance.yaml")  # a new call is a new request
    assert SUBMIT.decode_request(s.seen[-1][1]).request_id != ids[0]


def test_models_lists_the_named_models_or_one(lab: tuple[Stub, Lab]) -> None:
    s, lb = lab
    s.answers[MODELS.name] = lambda data: (
        (encode(ModelsReply(models=[named()])), None) if MODELS.decode_request(data).name in (None, "cp-meta")
        else (None, encode(ErrorReply(code="not_found", message="no model named 'x'; known: cp-meta"))))
    assert lb.models() == [named()]
    assert MODELS.decode_request(s.seen[-1][1]).name is None
    assert lb.models("cp-meta")[0].ref() is not None
    with pytest.raises(NotFoundError, match="known: cp-meta"):
        lb.models("x")


def test_trials_of_a_variant_say_what_it_overrides(lab: tuple[Stub, Lab]) -> None:
    s, lb = lab
    t = trial(0, 1.0).model_copy(update={"spec": TrialSpec(policy=RandomPolicySpec(), seed=0, variant=1),
                                         "variant_overrides": {"pole_mass": 0.8}})
    s.answers[TRIALS.name] = lambda data: (encode(TrialsReply(trials=[t])), None)
    (got,) = lb.experiment(EXP).trials()
    assert got.spec.variant == 1 and got.variant_overrides == {"pole_mass": 0.8}
