"""Experiment specs: what a user submits (step 1 of the loop) and what each trial runs.

An :class:`ExperimentSpec` names a robot with its physical parameters, a task, an algorithm config
(a union discriminated on ``kind``), a budget, a seed and a priority. For meta-learning it may span
several configurations of its robot (``robot_variants``: each overrides some parameters of ``robot``;
a trial names its variant, :meth:`ExperimentSpec.robot_for` gives the config it runs) and name its
model artifacts (``model``: register them under a name, or start from a named one). Specs load from YAML or JSON
with :func:`load_spec` / :func:`parse_spec`; a bad spec raises :class:`schemas.errors.SpecError` whose
message names each offending field and what was expected.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from annotated_types import MaxLen
from pydantic import (
    Field,
    StrictFloat,
    StrictInt,
    StringConstraints,
    ValidationError,
    ValidatorFunctionWrapHandler,
    field_validator,
    model_validator,
)

from schemas.algorithms import (
    AlgorithmConfig,
    BOConfig,
    RandomSearchConfig,
)
from schemas.base import MAX_DIM, Matrix, Model, Name, Vector, check_name
from schemas.errors import SpecError
from schemas.gpmpc import GPMPCPolicySpec, MetaGPMPCConfig
from schemas.magnitudes import check_magnitudes
from schemas.policy_params import REQUIRED_KEYS, PilcoParams
from schemas.robots import RobotConfig

#: Parameters of the biped's finite-state-machine gait controller (see robots/biped).
GAIT_PARAMS = 8
#: Most robot configurations (``robot_variants``) one experiment spans.
MAX_ROBOT_VARIANTS = 32

#: One robot variant: parameters of the spec's robot config and the values that replace them there
#: (numbers only: a bool or a string is refused, not read as one).
RobotVariant = Annotated[dict[Annotated[str, StringConstraints(min_length=1, max_length=64)], StrictFloat | StrictInt],
                         MaxLen(MAX_DIM)]


class TaskConfig(Model):
    """The task on the robot: which one, how long a trial lasts, and the cost width."""

    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z][A-Za-z0-9_]*$",
                      description="one of the robot's tasks (its card's: swingup, balance, reach, walk, or a lab "
                                  "robot's own)")
    duration_s: float = Field(3.0, gt=0, le=600, description="seconds of interaction per trial")
    cost_width: float = Field(0.25, gt=0, le=10, description="width of the saturating cost, m")
    wall_x: float | None = Field(
        None, ge=-10, le=10,
        description="cart-pole only: a wall on the track at x = wall_x (m); a trial whose cart reaches it "
                    "ends there as a violation, its remaining steps charged at the maximum step cost")

    @field_validator("wall_x")
    @classmethod
    def _wall_off_the_start(cls, v: float | None) -> float | None:
        if v is not None and abs(v) < 0.05:
            raise ValueError("wall_x must be at least 0.05 m from the track origin, where trials start")
        return v

    def steps(self, dt: float) -> int:
        """Control steps of one full trial at control period ``dt``: ``round(duration_s / dt)``."""
        return round(self.duration_s / dt)


# ------------------------------------------------------------------------------------------- policies


class RandomPolicySpec(Model):
    """Actions drawn uniformly within the action bounds, from the trial's seed."""

    kind: Literal["random"] = "random"
    wall_guard: bool = Field(
        True, description="with a wall on the track (task.wall_x), push away from it at full force whenever the "
        "cart could no longer stop before it (braking distance at half the most force over the total mass, plus a "
        "step and 0.15 m): exploration keeps off a wall it knows of")


class LinearPolicySpec(Model):
    """``u = sat(W (s - s_ref) + b)``; ``s_ref`` is the task target (angle errors wrapped) or zero.

    Each gain and offset is finite and within ``+-MAX_PARAM`` (1e6, :mod:`schemas.magnitudes`).
    """

    kind: Literal["linear"] = "linear"
    weights: Matrix = Field(description="U x S gain matrix")
    bias: Vector | None = None
    reference: Literal["target", "zero"] = "target"
    saturation: Literal["clip", "sin"] = "clip"

    @model_validator(mode="after")
    def _shapes(self) -> LinearPolicySpec:
        if not self.weights or any(len(r) != len(self.weights[0]) for r in self.weights):
            raise ValueError("weights must be a non-empty U x S matrix with rows of equal length")
        if self.bias is not None and len(self.bias) != len(self.weights):
            raise ValueError(f"bias must have {len(self.weights)} entries (one per action)")
        if not all(math.isfinite(v) for r in self.weights for v in r):
            raise ValueError("weights must be finite")
        check_magnitudes(self.weights, "weights")
        check_magnitudes(self.bias or [], "bias")
        return self


class PilcoPolicySpec(Model):
    """A PILCO policy (RBF network or linear, through the sine squash) as shipped by the learner.

    ``params`` is one of :data:`schemas.policy_params.PilcoParams` (the JSON form of
    ``workers/algorithms/pilco/policies.py``, ``to_dict()``), its shapes and finite values checked here. The
    worker rebuilds the policy with the same code the learner optimised.
    """

    kind: Literal["pilco"] = "pilco"
    params: PilcoParams

    @field_validator("params", mode="wrap")
    @classmethod
    def _params(cls, v: Any, handler: ValidatorFunctionWrapHandler) -> PilcoParams:
        kind = v.get("type") if isinstance(v, dict) else getattr(v, "type", None)
        if not isinstance(kind, str) or kind not in REQUIRED_KEYS:
            raise ValueError(f"params.type must be 'rbf' or 'linear', got {kind!r}")
        missing = [k for k in REQUIRED_KEYS[kind] if k not in v] if isinstance(v, dict) else []
        if missing:
            raise ValueError(f"pilco policy params of type {kind!r} lacks keys {missing}")
        try:
            return handler(v)  # type: ignore[no-any-return]
        except ValidationError as e:
            errors = e.errors()
            reasons = "; ".join(".".join(str(p) for p in err["loc"][1:]) + (": " if len(err["loc"]) > 1 else "")
                                + err["msg"].removeprefix("Value error, ") for err in errors[:3])
            more = f" ({len(errors) - 3} more)" if len(errors) > 3 else ""
            raise ValueError(f"pilco policy params are invalid: {reasons}{more}") from None


class GaitPolicySpec(Model):
    """The biped's finite-state-machine gait controller with its 8 parameters (see robots/biped), each
    finite and within ``+-MAX_PARAM`` (1e6, :mod:`schemas.magnitudes`)."""

    kind: Literal["gait"] = "gait"
    params: list[float] = Field(min_length=GAIT_PARAMS, max_length=GAIT_PARAMS)

    @field_validator("params")
    @classmethod
    def _finite(cls, v: list[float]) -> list[float]:
        if not all(math.isfinite(x) for x in v):
            raise ValueError("gait parameters must be finite")
        check_magnitudes(v, "params")
        return v


PolicySpec = Annotated[RandomPolicySpec | LinearPolicySpec | PilcoPolicySpec | GaitPolicySpec | GPMPCPolicySpec,
                       Field(discriminator="kind")]


class TrialSpec(Model):
    """What one trial runs: a policy, the seed of its initial state and noise, and the iteration
    (proposal number) that produced it."""

    policy: PolicySpec
    seed: int = Field(ge=0, lt=2**63)
    iteration: int = Field(0, ge=0)
    variant: int | None = Field(
        None, ge=0, lt=2**63,
        description="the robot configuration the trial runs: an index into the spec's robot_variants "
                    "(None: spec.robot itself)")


class Budget(Model):
    max_trials: int = Field(20, ge=1, le=100_000)
    max_interaction_s: float | None = Field(None, gt=0)
    stop_on_success: bool = False


class ModelSource(Model):
    """Named model artifacts (meta-RL): register what this experiment's learner ships, or start from one.

    Names follow the lab's name rules (:func:`schemas.keys.check_name`). At submit the orchestrator
    pins ``meta`` to the named model's current artifact (experiment, iteration, sha256, size), so a
    rerun of the spec starts from the same bytes; the learn jobs carry that pin
    (``LearnJob.base_model``). A ``save_as`` name is held by the experiment that took it first; each
    model artifact its learner ships moves the name to that newest one.
    """

    save_as: Name | None = Field(None, description="register this experiment's model artifacts under this name")
    meta: Name | None = Field(None, description="start from the model registered under this name")

    @field_validator("save_as", "meta")
    @classmethod
    def _name(cls, v: str | None) -> str | None:
        return None if v is None else check_name(v, "model name")

    @model_validator(mode="after")
    def _something(self) -> ModelSource:
        if self.save_as is None and self.meta is None:
            raise ValueError("set save_as (register this experiment's models under a name), "
                             "meta (start from a named model), or both")
        return self


def format_overrides(overrides: Mapping[str, float | int]) -> str:
    """A robot variant's overridden parameters, compact: ``pole_mass=0.4,pole_length=0.6`` (``base``: none)."""
    return ",".join(f"{k}={v}" for k, v in overrides.items()) or "base"


def _merge(robot: RobotConfig, overrides: Mapping[str, float | int]) -> RobotConfig:
    """``robot`` with ``overrides`` in place of its fields, validated as a config of that robot.

    Raises:
        ValidationError: the merged config is not a valid config of the robot.
    """
    return type(robot).model_validate({**robot.model_dump(), **overrides})


def _check_variant(robot: RobotConfig, i: int, overrides: Mapping[str, float | int]) -> None:
    """Refuse robot variant ``i`` unless it overrides only parameters of ``robot`` into a valid config."""
    params = [f for f in type(robot).model_fields if f != "name"]
    for key in overrides:
        if key == "name":
            raise ValueError(f"robot_variants[{i}].name: a variant changes parameters of {robot.name}, not the "
                             "robot itself")
        if key not in params:
            raise ValueError(f"robot_variants[{i}]: unknown parameter {key!r} of {robot.name}; expected some of "
                             f"{', '.join(params)}")
    try:
        _merge(robot, overrides)
    except ValidationError as e:
        lines = []
        for err in e.errors():
            loc = ".".join(str(p) for p in err["loc"])
            msg = err["msg"].removeprefix("Value error, ")
            got = "" if isinstance(err.get("input"), dict) else f" (got {err.get('input')!r})"
            lines.append(f"robot_variants[{i}]{'.' + loc if loc else ''}: {msg}{got}")
        raise ValueError("; ".join(lines)) from None


#: Algorithms whose learner reads every step of the trial files (``record: summary`` is refused for them).
STEP_DATA_ALGORITHMS = ("pilco", "gpmpc", "gpmpc_meta")


class ExperimentSpec(Model):
    """Everything the orchestrator needs to run one experiment."""

    schema_version: Literal[1] = 1
    name: Name
    robot: RobotConfig
    task: TaskConfig
    algorithm: AlgorithmConfig
    budget: Budget = Field(default_factory=Budget)
    seed: int = Field(0, ge=0, lt=2**63)
    priority: int = Field(0, ge=-10, le=10, description="higher runs first; equal shares fairly")
    max_attempts: int = Field(3, ge=1, le=20, description="tries per job before it fails for good")
    robot_variants: list[RobotVariant] | None = Field(
        None, min_length=1, max_length=MAX_ROBOT_VARIANTS,
        description="robot configurations the experiment spans: each entry overrides parameters of robot "
                    "(e.g. {pole_mass: 0.4, pole_length: 0.6}; {} is robot itself); a trial names its "
                    "entry by index (TrialSpec.variant)")
    model: ModelSource | None = Field(None, description="named model artifacts: register them, or start from one")
    record: Literal["steps", "summary"] = Field(
        "steps", description="what each trial's file holds: every step (MCAP, the default), or a summary: the "
                             "result, the descriptor and every k-th state (at most schemas.records."
                             "MAX_SUMMARY_STATES), for maps of 10^4-10^5 trials; strategies that learn from "
                             "the steps (pilco, gpmpc, gpmpc_meta) refuse it")

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        return check_name(v, "experiment name")

    @model_validator(mode="after")
    def _consistent(self) -> ExperimentSpec:
        # What depends on the robot (its tasks, its track, its policy layouts and state length) is checked
        # against its card: robots.cards.check_spec, wherever a spec is accepted.
        alg = self.algorithm
        if isinstance(alg, RandomSearchConfig | BOConfig):
            if alg.replicate == "survivors" and alg.starts_per_evaluation < 2:
                raise ValueError("algorithm.replicate 'survivors' re-runs candidates up to starts_per_evaluation "
                                 f"starts; it needs starts_per_evaluation >= 2, got {alg.starts_per_evaluation}")
            if alg.starts_per_evaluation > self.budget.max_trials:
                raise ValueError(f"algorithm.starts_per_evaluation is {alg.starts_per_evaluation}, but "
                                 f"budget.max_trials ({self.budget.max_trials}) counts every start: not one "
                                 "candidate could be evaluated from all its starts")
        from_model = self.model is not None and self.model.meta is not None
        if isinstance(alg, MetaGPMPCConfig) and from_model and alg.mode == "independent":
            raise ValueError("model.meta: the independent baseline learns each configuration from scratch; start from "
                             "a named model with mode meta (or aggregated)")
        if self.record == "summary" and alg.kind in STEP_DATA_ALGORITHMS:
            raise ValueError(f"record 'summary' keeps no steps, but algorithm {alg.kind!r} learns from the trials' "
                             "steps (its dynamics data); use record 'steps' (the default), or a strategy that reads "
                             "only the trial results (random, bo, map_elites, ite)")
        for i, overrides in enumerate(self.robot_variants or ()):
            _check_variant(self.robot, i, overrides)
        return self

    def check_variant(self, variant: int | None) -> None:
        """Refuse a trial's ``variant`` that names no entry of :attr:`robot_variants` (``None`` always fits).

        Raises:
            ValueError: saying how many variants the experiment has.
        """
        if variant is None:
            return
        n = len(self.robot_variants or ())
        if n == 0:
            raise ValueError(f"variant {variant}: the experiment has no robot_variants (a trial names none)")
        if variant >= n:
            raise ValueError(f"variant {variant} is out of range: the experiment has {n} robot variant(s), "
                             f"0 to {n - 1}")

    def robot_for(self, variant: int | None) -> RobotConfig:
        """The robot config a trial of ``variant`` runs: :attr:`robot` with that variant's overrides.

        Args:
            variant: An index into :attr:`robot_variants`, or ``None`` for :attr:`robot` itself.

        Raises:
            ValueError: ``variant`` names no entry (see :meth:`check_variant`).
        """
        self.check_variant(variant)
        if variant is None or self.robot_variants is None:
            return self.robot
        return _merge(self.robot, self.robot_variants[variant])

    def variant_overrides(self, variant: int | None) -> dict[str, float | int] | None:
        """What ``variant`` overrides of :attr:`robot` (``None``: no variant, or none by that index)."""
        if variant is None or not self.robot_variants or variant >= len(self.robot_variants):
            return None
        return dict(self.robot_variants[variant])


# -------------------------------------------------------------------------------------------- loading


def format_validation_error(err: ValidationError) -> str:
    """One line per problem: ``field.path: message (got value)``."""
    lines = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(spec)"
        got = e.get("input")
        got_s = "" if isinstance(got, dict) else f" (got {got!r})"
        lines.append(f"{loc}: {e['msg']}{got_s}")
    return "\n".join(lines)


def spec_from_data(data: Any) -> ExperimentSpec:
    """Validate already-parsed data into a spec, raising :class:`SpecError` with readable lines."""
    if not isinstance(data, dict):
        raise SpecError(f"a spec must be a mapping of fields, got {type(data).__name__}")
    try:
        return ExperimentSpec.model_validate(data)
    except ValidationError as e:
        raise SpecError("invalid experiment spec:\n" + format_validation_error(e)) from None


def parse_spec(text: str | bytes) -> ExperimentSpec:
    """Parse YAML or JSON text (JSON is YAML) into a validated spec."""
    try:
        data = yaml.safe_load(text)
    except (yaml.YAMLError, RecursionError, ValueError) as e:  # nesting too deep, a number of > 4300 digits
        raise SpecError(f"spec is not valid YAML/JSON: {e}") from None
    return spec_from_data(data)


def load_spec(path: str | Path) -> ExperimentSpec:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise SpecError(f"cannot read spec {p}: {e.strerror}") from None
    return parse_spec(text)


def dump_spec(spec: ExperimentSpec) -> str:
    return json.dumps(spec.model_dump(mode="json"), indent=2)
