"""The contract: specs load from YAML/JSON, bad specs are refused naming the field, keys are safe."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from robots.cards import load_spec, parse_spec  # the spec loaders with the robot-card checks
from schemas import keys
from schemas.errors import SpecError, StaleLeaseError, error_from_code
from schemas.messages import Completion, Lease, LeaseReply, RolloutJob
from schemas.specs import ExperimentSpec, LinearPolicySpec, TrialSpec, dump_spec

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = sorted((ROOT / "examples").glob("*.yaml"))


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.name for p in EXAMPLES])
def test_examples_load_and_round_trip_through_json(path: Path) -> None:
    spec = load_spec(path)
    again = parse_spec(dump_spec(spec))
    assert again == spec
    assert spec.schema_version == 1


def test_example_set_is_complete() -> None:
    names = {p.name for p in EXAMPLES}
    assert {"cartpole-bo-balance.yaml", "cartpole-random-balance.yaml"} <= names


ARM = ("name: t\nrobot: {{name: arm, link_lengths: [0.6, 0.4], joint_limit: 2.5, target: {target}}}\n"
       "task: {{name: reach}}\nalgorithm: {{kind: pilco}}\n")
BASE = ("name: t\nrobot: {name: cartpole}\ntask: {name: balance}\n"
        "algorithm: {kind: random, bounds: [[0,1],[0,1],[0,1],[0,1]]}\n")


@pytest.mark.parametrize(
    ("text", "field", "expect"),
    [
        (BASE.replace("name: t\n", "name: 'bad name!'\n"), "name", "not allowed"),
        (BASE.replace("{name: cartpole}", "{name: cartpole, pole_length: -1}"), "robot.cartpole.pole_length",
         "greater than"),
        (BASE.replace("{name: cartpole}", "{name: unicycle}"), "robot", "cartpole"),
        (BASE.replace("{name: balance}", "{name: fly}"), "task.name", "expected one of ('swingup', 'balance')"),
        (BASE.replace("{name: balance}", "{name: 'fly away'}"), "task.name", "should match pattern"),
        (BASE.replace("kind: random", "kind: ppo"), "algorithm", "random"),
        (BASE.replace("[[0,1],[0,1],[0,1],[0,1]]", "[[0,1]]"), "", "1 entries"),
        (BASE.replace("[[0,1],[0,1],[0,1],[0,1]]", "[[1,0],[0,1],[0,1],[0,1]]"), "algorithm.random.bounds",
         "lower < upper"),
        (BASE + "budget: {max_trials: 0}\n", "budget.max_trials", "greater than or equal to 1"),
        (BASE + "colour: blue\n", "colour", "Extra inputs are not permitted"),
        (BASE + "schema_version: 2\n", "schema_version", "1"),
        (ARM.format(target="[1.2, 0.0]"), "robot.arm", "out of reach"),
        (ARM.format(target="[0.1, 0.0]"), "robot.arm", "too close to the shoulder"),
        (ARM.format(target="[0.25, 0.0]"), "robot.arm", "beyond joint_limit"),
    ],
)
def test_bad_specs_name_the_field(text: str, field: str, expect: str) -> None:
    with pytest.raises(SpecError) as info:
        parse_spec(text)
    msg = str(info.value)
    assert field in msg and expect in msg, msg


@pytest.mark.parametrize("text", ["", "- a\n- b\n", "{{{", "42"])
def test_not_a_mapping_or_not_yaml(text: str) -> None:
    with pytest.raises(SpecError):
        parse_spec(text)


def test_missing_file_is_a_spec_error(tmp_path: Path) -> None:
    with pytest.raises(SpecError, match="cannot read spec"):
        load_spec(tmp_path / "nope.yaml")


def test_linear_policy_shape_checks() -> None:
    with pytest.raises(ValueError, match="equal length"):
        LinearPolicySpec(weights=[[1.0, 2.0], [1.0]])
    with pytest.raises(ValueError, match="bias must have 1"):
        LinearPolicySpec(weights=[[1.0, 2.0]], bias=[0.0, 0.0])


def test_messages_round_trip() -> None:
    spec = parse_spec(BASE)
    job = RolloutJob(experiment_id="t-0001-abc", trial_index=3, robot=spec.robot, task=spec.task,
                     trial=TrialSpec(policy=LinearPolicySpec(weights=[[1, 2, 3, 4]]), seed=7))
    reply = LeaseReply(lease=Lease(lease_id="x", job_id=1, attempt=1, ttl_s=3.0, job=job))
    assert LeaseReply.model_validate_json(reply.model_dump_json()) == reply
    with pytest.raises(ValueError):
        Completion.model_validate_json(json.dumps({"lease_id": "x", "worker_id": "w", "outcome": "maybe"}))
    assert isinstance(ExperimentSpec.model_json_schema(), dict)


def test_keys_are_all_under_the_lab_prefix() -> None:
    for ep in keys.ORCH_ENDPOINTS:
        assert keys.orch("lab1", ep) == f"gplab/lab1/orch/{ep}"
    assert keys.alive("default", "w-1") == "gplab/default/alive/anonymous/w-1"
    assert keys.alive("default", "w-1", "host3") == "gplab/default/alive/host3/w-1"
    assert keys.worker_from_alive(keys.alive("default", "w-1", "host3")) == ("host3", "w-1")
    assert keys.events("default", "e-1").startswith("gplab/default/events/")
    for bad in ("a/b", "*", "", "x" * 65, "a b", "$x"):
        with pytest.raises(ValueError):
            keys.check_name(bad)
    with pytest.raises(ValueError):
        keys.orch("default", "nope")


def test_error_codes_round_trip() -> None:
    assert isinstance(error_from_code("stale_lease", "m"), StaleLeaseError)
    assert type(error_from_code("whatever", "m")).__name__ == "GplabError"
