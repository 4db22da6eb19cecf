"""Every string, list and map of every message on the wire has a length cap (issue 25, item 5).

The walk reads the pydantic models of every schema module: a new field without a cap fails here. The caps
themselves (:mod:`schemas.base`) are tried at and just beyond each bound by the fuzz tests
(``tests/orchestrator/server/test_fuzz.py``).
"""

from __future__ import annotations

import importlib
import pkgutil

import pytest
from pydantic import BaseModel, ValidationError

import schemas
from benchmarks.fuzzing import uncapped
from schemas.base import MAX_DIM, MAX_NAME, MAX_TEXT, Model
from schemas.messages import ErrorReply, WorkerDescriptor
from schemas.robots import CustomRobotConfig


def _models() -> list[type[BaseModel]]:
    out = []
    for info in pkgutil.iter_modules(schemas.__path__):
        module = importlib.import_module(f"schemas.{info.name}")
        out += [v for v in vars(module).values()
                if isinstance(v, type) and issubclass(v, BaseModel) and v.__module__ == module.__name__]
    return out


def test_the_walk_sees_every_schema_module() -> None:
    models = {m.__name__ for m in _models()}
    for name in ("Completion", "ExperimentSpec", "RobotCard", "RBFPolicyParams", "FirstPlan", "StepRecord",
                 "GPMPCPolicySpec", "BOConfig", "WorkerDescriptor"):
        assert name in models


@pytest.mark.parametrize("model", _models(), ids=lambda m: m.__name__)
def test_every_string_list_and_map_field_has_a_length_cap(model: type[BaseModel]) -> None:
    assert uncapped(model) == []


def test_the_walk_finds_an_uncapped_field_at_any_depth() -> None:
    class Inner(Model):
        tags: dict[str, list[int]]

    class Outer(Model):
        name: str
        inner: Inner | None = None
        rows: list[tuple[float, ...]] | None = None

    assert uncapped(Outer) == ["Outer.name", "Inner.tags", "Inner.tags{key}", "Inner.tags{}", "Outer.rows",
                               "Outer.rows[]"]


def test_the_5_mb_robot_name_of_the_issue_is_refused_naming_the_field() -> None:
    with pytest.raises(ValidationError, match=r"robot\n  String should have at most 64 characters"):
        WorkerDescriptor(worker_id="w1", role="sim", robot="x" * 5_000_000)
    assert WorkerDescriptor(worker_id="w1", role="sim", robot="x" * MAX_NAME).robot == "x" * MAX_NAME


def test_text_is_cut_at_its_cap_not_refused() -> None:
    message = ErrorReply(code="internal", message="m" * 10 * MAX_TEXT).message
    assert len(message) <= MAX_TEXT and message.endswith(" ... (cut)")
    assert ErrorReply(code="internal", message="m" * MAX_TEXT).message == "m" * MAX_TEXT


def test_a_custom_robot_s_extra_parameters_are_capped() -> None:
    assert len(CustomRobotConfig.model_validate({"name": "toy", "p": [0.5] * MAX_DIM}).model_extra or {}) == 1
    with pytest.raises(ValidationError, match=f"parameter 'p' holds at most {MAX_DIM} numbers"):
        CustomRobotConfig.model_validate({"name": "toy", "p": [0.5] * (MAX_DIM + 1)})
    many = {f"p{i}": 1.0 for i in range(MAX_DIM + 1)}
    with pytest.raises(ValidationError, match=f"at most {MAX_DIM} parameters"):
        CustomRobotConfig.model_validate({"name": "toy", **many})
    with pytest.raises(ValidationError, match=f"at most {MAX_NAME} characters"):
        CustomRobotConfig.model_validate({"name": "toy", "p" * (MAX_NAME + 1): 1.0})
