"""Specs that span robot configurations (``robot_variants``) and name their models (``model``), and the messages
that carry them: merged configs validate as the robot's, refusals name the field, names follow the lab's rules."""

from __future__ import annotations

import hashlib

import pytest

from schemas.endpoints import MODELS, encode
from schemas.errors import SpecError
from schemas.messages import LearnJob, ModelsReply, ModelsRequest, NamedModel, NamedModelRef, TrialRecord
from schemas.robots import ArmConfig, CartPoleConfig
from schemas.specs import (
    MAX_ROBOT_VARIANTS,
    ModelSource,
    RandomPolicySpec,
    TrialSpec,
    dump_spec,
    format_overrides,
    parse_spec,
)
from tests.helpers.specs import make_spec

VARIANTS = [{"pole_mass": 0.4, "pole_length": 0.6}, {"pole_mass": 0.8}, {}]
ARM = {"robot": {"name": "arm"}, "task": {"name": "reach"},
       "algorithm": {"kind": "random", "bounds": [[-1, 1]] * 8}}


def test_each_variant_overrides_the_robot_and_robot_for_merges_it() -> None:
    spec = make_spec(robot={"name": "cartpole", "cart_mass": 0.7}, robot_variants=VARIANTS)
    assert spec.robot_for(None) == spec.robot
    first = spec.robot_for(0)
    assert isinstance(first, CartPoleConfig)
    assert (first.pole_mass, first.pole_length, first.cart_mass) == (0.4, 0.6, 0.7)  # the rest is spec.robot's
    assert spec.robot_for(1).model_dump() == {**spec.robot.model_dump(), "pole_mass": 0.8}
    assert spec.robot_for(2) == spec.robot  # {} is the robot itself
    assert spec.variant_overrides(0) == VARIANTS[0] and spec.variant_overrides(None) is None
    assert parse_spec(dump_spec(spec)) == spec  # round trips through JSON
    assert isinstance(spec.robot_for(0).substeps, int)  # an int field stays an int


def test_an_int_overrides_a_float_field_and_variants_of_another_robot_validate_as_its_config() -> None:
    spec = make_spec(robot_variants=[{"pole_mass": 1, "substeps": 20}])
    assert spec.robot_for(0).pole_mass == 1.0 and spec.robot_for(0).substeps == 20  # type: ignore[union-attr]
    arm = make_spec(**ARM, robot_variants=[{"damping": 0.2, "max_torque": 3}])
    assert isinstance(arm.robot_for(0), ArmConfig) and arm.robot_for(0).damping == 0.2  # type: ignore[union-attr]


@pytest.mark.parametrize(("variants", "expect"), [
    ([{"pole_mas": 0.4}], "robot_variants[0]: unknown parameter 'pole_mas' of cartpole; expected some of cart_mass"),
    ([{}, {"name": 1}], "robot_variants[1].name: a variant changes parameters of cartpole, not the robot itself"),
    ([{"pole_mass": -1.0}], "robot_variants[0].pole_mass: Input should be greater than 0 (got -1.0)"),
    ([{"pole_length": 50}], "robot_variants[0].pole_length: Input should be less than or equal to 10 (got 50)"),
    ([{"pole_mass": True}], "robot_variants.0.pole_mass"),  # a bool is not a number here
    ([{"pole_mass": "0.4"}], "robot_variants.0.pole_mass"),  # nor is a string
    ([{"pole_mass": float("nan")}], "robot_variants.0.pole_mass"),
    ([], "robot_variants: List should have at least 1 item"),
    ([{}] * (MAX_ROBOT_VARIANTS + 1), f"at most {MAX_ROBOT_VARIANTS} items"),
])
def test_a_bad_variant_is_refused_naming_the_field(variants: list[dict[str, object]], expect: str) -> None:
    with pytest.raises(SpecError) as info:
        make_spec(robot_variants=variants)
    assert expect in str(info.value)


def test_a_variant_that_breaks_a_rule_of_the_whole_config_is_refused() -> None:
    with pytest.raises(SpecError, match=r"robot_variants\[0\]: target \(0.6, 0.4\) needs an elbow angle"):
        make_spec(**ARM, robot_variants=[{"joint_limit": 0.1}])
    with pytest.raises(SpecError, match=r"robot_variants\[0\]\.link_lengths: Input should be a valid tuple"):
        make_spec(**ARM, robot_variants=[{"link_lengths": 0.3}])


def test_robot_for_refuses_a_variant_the_spec_does_not_have() -> None:
    spec = make_spec(robot_variants=VARIANTS)
    with pytest.raises(ValueError, match="variant 3 is out of range: the experiment has 3 robot variant"):
        spec.robot_for(3)
    with pytest.raises(ValueError, match="has no robot_variants"):
        make_spec().robot_for(0)
    assert make_spec().robot_for(None) == make_spec().robot
    spec.check_variant(2)
    spec.check_variant(None)


def test_a_trial_names_its_variant() -> None:
    assert TrialSpec(policy=RandomPolicySpec(), seed=0).variant is None
    assert TrialSpec(policy=RandomPolicySpec(), seed=0, variant=3).variant == 3
    with pytest.raises(ValueError, match="variant"):
        TrialSpec(policy=RandomPolicySpec(), seed=0, variant=-1)


def test_format_overrides_is_compact() -> None:
    assert format_overrides({"pole_mass": 0.4, "pole_length": 0.6}) == "pole_mass=0.4,pole_length=0.6"
    assert format_overrides({"substeps": 20}) == "substeps=20"
    assert format_overrides({}) == "base"


def test_model_source_rules() -> None:
    assert make_spec().model is None
    spec = make_spec(model={"save_as": "cp-meta"})
    assert spec.model == ModelSource(save_as="cp-meta") and spec.model.meta is None
    both = make_spec(model={"save_as": "cp-meta.v2", "meta": "cp-meta"})
    assert both.model is not None and (both.model.save_as, both.model.meta) == ("cp-meta.v2", "cp-meta")
    assert parse_spec(dump_spec(both)) == both
    with pytest.raises(SpecError, match="model: Value error, set save_as"):
        make_spec(model={})
    with pytest.raises(SpecError, match=r"model.meta: .*model name 'a/b' is not allowed"):
        make_spec(model={"meta": "a/b"})
    with pytest.raises(SpecError, match=r"model.save_as: .*at most 64 characters"):  # the length cap refuses first
        make_spec(model={"save_as": "x" * 65})
    with pytest.raises(SpecError, match=r"model.name: Extra inputs"):
        make_spec(model={"save_as": "a", "name": "b"})


def test_named_model_messages() -> None:
    digest = hashlib.sha256(b"m").hexdigest()
    ref = NamedModelRef(name="cp-meta", experiment_id="cp-0001-abc", iteration=2, sha256=digest, size=1)
    job = LearnJob(experiment_id="u-0002-def", iteration=0, spec=make_spec(model={"meta": "cp-meta"}), trials=[],
                   remaining_trials=4, base_model=ref)
    assert LearnJob.model_validate_json(job.model_dump_json()) == job
    assert LearnJob(experiment_id="u-0002-def", iteration=0, spec=make_spec(), trials=[],
                    remaining_trials=1).base_model is None
    for bad in ({"sha256": "xyz"}, {"size": 0}, {"name": "a b"}, {"iteration": -1}):
        with pytest.raises(ValueError):
            NamedModelRef.model_validate(ref.model_dump() | bad)
    listed = NamedModel(name="cp-meta", experiment_id="cp-0001-abc", iteration=2, sha256=digest, size=1,
                        robot="cartpole", algorithm="gpmpc", created_at=1.0, updated_at=2.0)
    assert listed.ref() == ref
    assert listed.model_copy(update={"iteration": None, "sha256": None, "size": None}).ref() is None  # held, no model
    reply = ModelsReply(models=[listed])
    assert MODELS.decode_reply(encode(reply)) == reply
    assert MODELS.decode_request(b"") == ModelsRequest()
    with pytest.raises(SpecError, match="name"):
        MODELS.decode_request(b'{"name": "../etc"}')
    record = TrialRecord(index=0, state="queued", spec=TrialSpec(policy=RandomPolicySpec(), seed=0, variant=1),
                         variant_overrides={"pole_mass": 0.8})
    assert TrialRecord.model_validate_json(record.model_dump_json()) == record
