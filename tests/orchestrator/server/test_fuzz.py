"""Fuzzing an in-process daemon on real Zenoh and SQLite: every broken message is answered or refused alone.

The messages come from ``benchmarks/fuzzing/`` (valid examples with the daemon's real ids, mutated by
Hypothesis): each must get a reply of its endpoint's type or a refusal with a clear code, the engine
thread must live on, and the database must reopen cleanly afterwards. Every length and number bound of
every message (read from the pydantic models: :mod:`benchmarks.fuzzing.bounds`) is tried at the bound
and just beyond it, on the models (each request, each reply the daemon gave, the predictions, robot cards
and trial records) and through the daemon. The spec alone is fuzzed too:
``spec_from_data`` / ``parse_spec`` validate or raise ``SpecError``, and a valid spec survives a JSON
round trip with every float finite. The regression tests at the end keep the inputs that found bugs.
Hypothesis runs derandomized (the same messages on every run, in CI too).
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from benchmarks.fuzzing import (
    SLOW,
    Answer,
    Bound,
    Payload,
    Target,
    at_bound,
    bound_errors,
    bounded,
    bounds,
    dumps,
    fuzz_one,
    get,
    mutated,
    oversize,
    possible,
    reopen_problems,
    request_model,
    spec_docs,
    status_answers,
)
from orchestrator.client.bus import Client, wait_ready
from orchestrator.server.daemon import Orchestrator
from orchestrator.server.limits import Limits
from robots.cards import default_card, parse_spec, robot_names, spec_from_data
from schemas.endpoints import ENDPOINTS, SUBMIT
from schemas.errors import SpecError
from schemas.messages import LearnJob, ModelsReply, Proposal, SubmitRequest, TrialResult
from schemas.predictions import BOPredictions, FirstPlan, LatentPlan, PolicyPrediction, SearchPredictions
from schemas.records import StepRecord, TrialMetadata, TrialSummaryRecord
from schemas.robots import RobotCard
from schemas.specs import ExperimentSpec
from tests.helpers.ports import free_port

FUZZ = settings(max_examples=40, derandomize=True, database=None, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                       HealthCheck.data_too_large])
SPECS = settings(max_examples=300, derandomize=True, database=None, deadline=None,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@dataclass
class Lab:
    orch: Orchestrator
    client: Client
    target: Target
    data_dir: Path
    closed: bool = False

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.client.close()
            self.orch.close()


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    switch = sys.getswitchinterval()
    data_dir = tmp_path_factory.mktemp("fuzz") / "data"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    orch = Orchestrator(data_dir, listen=[endpoint], monitor=False, lease_ttl_s=30.0,
                        limits=Limits(max_running_experiments=10_000)).start()
    client = Client.connect(endpoint, timeout=15.0)
    lab = Lab(orch, client, Target(client.session, client.lab, lease_ttl_s=30.0), data_dir)
    try:
        wait_ready(client.session, client.lab)
        lab.target.setup()
        yield lab
    finally:
        lab.close()
        sys.setswitchinterval(switch)


def send(lab: Lab, name: str, payload: Payload) -> Answer:
    assert not lab.closed
    answer = lab.target.send(name, payload)
    assert lab.orch.crashed is None, f"the engine thread died on {answer.describe()}"
    return answer


def test_every_valid_example_is_answered(lab: Lab) -> None:
    for name in ENDPOINTS:
        for variant in lab.target.variants(name):
            answer = send(lab, name, Payload("the valid example", dumps(lab.target.example(name, variant))))
            lab.target.observe(name, variant, answer)
            assert answer.kind == "reply", answer.describe()


@pytest.mark.parametrize("name", list(ENDPOINTS))
@FUZZ
@given(data=st.data())
def test_fuzzed_messages_are_answered_or_refused(lab: Lab, name: str, data: st.DataObject) -> None:
    answer = fuzz_one(lab.target, data.draw, name)
    assert lab.orch.crashed is None, f"the engine thread died on {answer.describe()}"
    assert answer.ok, answer.describe()


@FUZZ
@given(data=st.data())
def test_fuzzed_messages_to_any_endpoint(lab: Lab, data: st.DataObject) -> None:
    answer = fuzz_one(lab.target, data.draw)
    assert lab.orch.crashed is None, f"the engine thread died on {answer.describe()}"
    assert answer.ok, answer.describe()


# ------------------------------------------------------------------------------------- at the bounds

PLAN = {"means": [[0.0, 0.0], [0.1, -0.2]], "covs": [[[0.01, 0.0], [0.0, 0.02]]] * 2, "stds": [[0.1, 0.1]] * 2,
        "expected_costs": [0.9], "dt": 0.1, "state_names": ["x", "theta"], "controls": [[1.0]], "feasible": True}
SLICES = {"incumbent": [0.0], "incumbent_mean_cost": 1.2, "points": 2,
          "dims": [{"index": 0, "low": -1.0, "high": 1.0, "x": [-1.0, 1.0], "mean_cost": [2.0, None],
                    "std_cost": [0.1, 0.2], "acquisition": [None, 0.5]}], "error": "none"}
INCUMBENT = {"trial_index": 2, "trial_indices": [2, 5], "params": [0.5], "cost": 3.0, "starts": 2,
             "posterior_mean_cost": 1.0}
#: Valid documents of the models no request or reply of the fuzz lab holds in full.
DOCUMENTS: list[tuple[type[Any], dict[str, Any]]] = [
    (PolicyPrediction, {k: v for k, v in PLAN.items() if k not in ("controls", "feasible")}),
    (FirstPlan, PLAN),
    (LatentPlan, {**PLAN, "latents": {"means": [[0.1, 0.2]], "vars": [[0.01, 0.02]], "labels": ["pole_mass=0.4"],
                                      "solved": [True]}}),
    (SearchPredictions, {"incumbent": INCUMBENT, "candidates": [[0.1]], "confirm": [[0.5]]}),
    (BOPredictions, {"incumbent": INCUMBENT, "acquisition": "qlognei", "candidates": [[0.4]],
                     "posterior_mean_cost": [0.9], "posterior_std_cost": [0.3], "posterior_mean_survival": [0.8],
                     "slices": SLICES}),
    (StepRecord, {"step": 1, "t": 0.1, "state": [0.0, 1.0], "action": [0.5], "cost": 0.2, "info": {"plan_ms": 1.0}}),
    (TrialSummaryRecord, {"experiment_id": "e-1", "trial_index": 0, "result": {
        "total_cost": 1.0, "success": True, "steps": 10, "interaction_s": 1.0, "failure_reason": "none"}}),
    (TrialMetadata, {"experiment_id": "e-1", "trial_index": 0, "robot": {"name": "cartpole"},
                     "task": {"name": "balance"}, "trial": {"policy": {"kind": "random"}, "seed": 1}, "dt": 0.1,
                     "steps": 10, "state_names": ["x", "v"], "action_names": ["u"]}),
    *[(RobotCard, default_card(name).model_dump(mode="json")) for name in robot_names()],
    (RobotCard, {**default_card("cartpole").model_dump(mode="json"), "display": {"plotted": ["x"]}}),
    (RobotCard, {**(mjcf := default_card("mjcf").model_dump(mode="json")),  # a task with a state constraint
                 "tasks": [{**mjcf["tasks"][0], "constraints": [{"coeffs": [1.0, 0.0], "upper": 3.0}]}]}),
    (LearnJob, {"experiment_id": "e-1", "iteration": 1, "spec": spec_docs()["random"], "remaining_trials": 3,
                "trials": [{"index": 0, "state": "done", "spec": {"policy": {"kind": "random"}, "seed": 0}}]}),
    (ModelsReply, {"models": [{"name": "m", "experiment_id": "e-1", "iteration": 1, "sha256": "0" * 64, "size": 1,
                               "robot": "cartpole", "algorithm": "gpmpc", "created_at": 1.0, "updated_at": 2.0}]}),
    (Proposal, {"iteration": 1, "trials": [], "diagnostics": {"nll": 1.5}}),
]


def _full(model: type[Any], doc: Any) -> Any:
    """The document with every field the model fills in (so the bounds of fields left at a default are tried)."""
    return model.model_validate_json(dumps(doc)).model_dump(mode="json")


def _messages(lab: Lab) -> list[tuple[type[Any], Any]]:
    """Every example request of every endpoint, the reply the daemon gave to it, and :data:`DOCUMENTS`."""
    out: list[tuple[type[Any], Any]] = []
    for name in ENDPOINTS:
        for variant in lab.target.variants(name):
            doc = lab.target.example(name, variant)
            out.append((request_model(name, variant), doc))
            answer = send(lab, name, Payload("the valid example", dumps(doc)))
            lab.target.observe(name, variant, answer)
            if answer.kind == "reply" and not isinstance(answer.reply, bytes):
                out.append((type(answer.reply), answer.reply.model_dump(mode="json")))
    return out + DOCUMENTS


def _check_bound(model: type[Any], doc: Any, b: Bound) -> str:
    """At the bound the bound never refuses; just beyond it the model refuses naming the field (a text is cut)."""
    outcome = []
    for side in ("at", "beyond"):
        if not possible(doc, b, side):  # type: ignore[arg-type]  # a Side
            continue
        try:
            value = model.model_validate_json(json.dumps(at_bound(doc, b, side)))  # type: ignore[arg-type]
        except ValidationError as e:
            errors = bound_errors(e, b)
            if side == "at":
                assert not errors, f"{b.describe('at')}: refused by its own bound: {errors}"
                outcome.append("at: another rule refused")
            else:
                assert errors, f"{b.describe('beyond')}: not refused by the bound ({e.errors()[:2]})"
                outcome.append("beyond: refused")
            continue
        if side == "beyond":  # a text is cut at its cap rather than refused
            kept = get(value.model_dump(mode="json"), b.path)
            assert b.limit == "max_length" and isinstance(kept, str) and len(kept) <= b.value, b.describe("beyond")
            outcome.append("beyond: cut")
        else:
            outcome.append("at: valid")
    return ", ".join(outcome)


def test_every_bound_of_every_message_at_and_just_beyond(lab: Lab) -> None:
    seen: dict[tuple[str, str], str] = {}
    models: set[str] = set()
    for model, doc in _messages(lab):
        full = _full(model, doc)
        models.add(model.__name__)
        for b in bounds(model, full):
            key = (b.field, b.limit)
            if not seen.get(key):  # tried once (where the example lets it be: a list to copy an entry of)
                seen[key] = _check_bound(model, full, b)
    assert {"ExperimentSpec", "SubmitRequest", "Completion", "LeaseRequest", "LeaseReply", "TrialsReply",
            "StatusReply", "WorkersReply", "RobotCard", "LatentPlan", "StepRecord"} <= models, models
    valid = sum("at: valid" in v for v in seen.values())
    print(f"{len(seen)} bounds of {len(models)} models, {valid} valid at the bound")
    untried = [k for k, v in seen.items() if "beyond" not in v and k[1] != "min_length"]
    assert len(seen) > 300 and not untried, untried
    assert valid > len(seen) * 0.8, (len(seen), valid)  # at most bounds the whole message validates


@pytest.mark.parametrize("name", [n for n in ENDPOINTS if n not in ("models", "workers")])  # no bounded field
@FUZZ
@given(data=st.data())
def test_fuzzed_bounds_through_the_daemon(lab: Lab, name: str, data: st.DataObject) -> None:
    """Through the daemon: a request at a bound is answered or refused by another rule; one just beyond a bound
    is refused ``invalid`` with the field named (a text beyond its cap is cut and taken)."""
    variant = data.draw(st.sampled_from(lab.target.variants(name)))
    model = request_model(name, variant)
    doc = lab.target.example(name, variant)
    payload = data.draw(bounded(model, doc, SLOW))  # a lease at its longest wait: tried on the model above
    try:
        model.model_validate_json(payload.data)
        refused = None
    except ValidationError as e:
        refused = e
    answer = send(lab, name, payload)
    lab.target.observe(name, variant, answer)
    assert answer.ok, answer.describe()
    if refused is not None and "beyond" in payload.label:
        assert (answer.kind, answer.code) in (("refusal", "invalid"), ("refusal", "too_large")), answer.describe()
        field = payload.label.split(" (")[1].split(".")[1].split(")")[0].rstrip("[]{}")
        assert field in answer.message, (field, answer.describe())


def test_a_payload_over_the_size_bound_is_refused(lab: Lab) -> None:
    answer = send(lab, "complete", oversize(lab.target.example("complete", "rollout-done")))
    assert (answer.kind, answer.code) == ("refusal", "too_large"), answer.describe()
    assert status_answers(lab.client.session) is None


# ------------------------------------------------------------------------------------- the spec alone


def _floats(value: Any) -> Iterator[float]:
    if isinstance(value, float):
        yield value
    elif isinstance(value, dict):
        for v in value.values():
            yield from _floats(v)
    elif isinstance(value, list | tuple):
        for v in value:
            yield from _floats(v)


def _valid_or_spec_error(load: Any, arg: Any) -> None:
    try:
        spec = load(arg)
    except SpecError as e:
        assert str(e)
        return
    assert isinstance(spec, ExperimentSpec)
    assert ExperimentSpec.model_validate_json(spec.model_dump_json()) == spec
    assert all(math.isfinite(f) for f in _floats(spec.model_dump())), spec


@SPECS
@given(payload=st.sampled_from(sorted(spec_docs())).flatmap(lambda alg: mutated(spec_docs()[alg])))
def test_spec_documents_validate_or_raise_spec_error(payload: Payload) -> None:
    _valid_or_spec_error(parse_spec, payload.data)
    try:
        data = json.loads(payload.data)
    except (ValueError, RecursionError):  # Python's own JSON refuses it: nothing of ours to test
        return
    _valid_or_spec_error(spec_from_data, data)


def test_every_spec_example_validates() -> None:
    for doc in spec_docs().values():
        _valid_or_spec_error(spec_from_data, doc)
        spec_from_data(doc)


# ------------------------------------------------------------------------------------- regressions


def test_regression_a_number_of_5000_digits_in_a_submit_is_refused(lab: Lab) -> None:
    """Found by the fuzzer: Python's json refuses integers of more than 4300 digits with a ValueError, which
    decode_json did not catch: the submit was answered "error" instead of "invalid"."""
    doc = spec_docs()["random"]
    for payload in (b'{"spec": 1' + b"0" * 5000 + b"}",
                    dumps(doc).replace(b'"seed": 3', b'"seed": 1' + b"0" * 5000)):
        answer = send(lab, "submit", Payload("5000 digits", payload))
        assert (answer.kind, answer.code) == ("refusal", "invalid"), answer.describe()


@pytest.mark.parametrize("name,field", [("trial-data", "index"), ("model-data", "iteration")])
def test_regression_a_huge_index_of_trial_or_model_data_is_refused(lab: Lab, name: str, field: str) -> None:
    """Found by the fuzzer: an index of 10**300 (of a real experiment) made a file name longer than the file
    system allows; the OSError came back as "error"."""
    doc = lab.target.example(name, "home") | {field: 10**300}
    answer = send(lab, name, Payload("10**300", dumps(doc)))
    assert (answer.kind, answer.code) == ("refusal", "invalid"), answer.describe()
    answer = send(lab, name, Payload("2**63 - 1", dumps(doc | {field: 2**63 - 1})))
    assert (answer.kind, answer.code) == ("refusal", "not_found"), answer.describe()


def test_regression_interaction_seconds_that_overflow_the_sum(lab: Lab) -> None:
    """Found by fuzzing a rollout's result: two accepted trials of 1e308 s made the experiment's
    interaction seconds (a SQL SUM) infinite, and from then on every status request (of that experiment
    or of all) failed "error", also after a restart. A trial's interaction is now at most a day."""
    for _ in range(2):
        doc = lab.target.example("complete", "rollout-done")
        doc["result"]["interaction_s"] = 1e308
        answer = send(lab, "complete", Payload("interaction_s 1e308", dumps(doc)))
        lab.target.observe("complete", "rollout-done", answer)
        assert (answer.kind, answer.code) == ("refusal", "invalid"), answer.describe()
        assert "interaction_s" in answer.message
    assert status_answers(lab.client.session) is None
    TrialResult(total_cost=1.0, success=True, steps=6000, interaction_s=600.0)  # the longest task still fits


@pytest.mark.parametrize("text", ["[" * 1000 + "]" * 1000, '{"name": ' + "[" * 5000 + "]" * 5000 + "}",
                                  '{"name": 1' + "0" * 5000 + "}"])
def test_regression_parse_spec_refuses_deep_nesting_and_huge_numbers(text: str) -> None:
    """Found by the spec fuzzer: YAML nested 1000 deep raised RecursionError and a 5000-digit number
    ValueError out of parse_spec instead of SpecError."""
    with pytest.raises(SpecError, match="not valid YAML/JSON"):
        parse_spec(text)


# ------------------------------------------------------------------------------------- after it all


def test_the_lab_survives_and_its_database_restarts_cleanly(lab: Lab) -> None:
    """Last in this file: the daemon still serves, then closes, and its database reopens with nothing
    quarantined and every experiment readable."""
    assert lab.orch.crashed is None
    assert status_answers(lab.client.session) is None
    spec = spec_from_data(spec_docs()["pilco"])
    assert lab.client.call(SUBMIT, SubmitRequest(spec=spec, request_id="fuzz-after-all")).experiment_id
    lab.close()
    assert lab.orch.crashed is None
    assert reopen_problems(lab.data_dir) == []

