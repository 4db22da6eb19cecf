"""Messages on the bus and records the orchestrator serves (steps 3-6 of the loop).

A worker sends a :class:`LeaseRequest` (long poll) and receives a :class:`LeaseReply` holding a
:class:`Lease` for a :class:`RolloutJob` or a :class:`LearnJob`. It renews with :class:`RenewRequest`
and finishes with a :class:`Completion` carrying a :class:`TrialResult` (+ MCAP bytes) or a
:class:`Proposal` (its ``predictions`` are one variant of :mod:`schemas.predictions`). Refusals travel
as :class:`ErrorReply`. Named model artifacts (meta-RL) are listed as :class:`NamedModel` records; a
learn job of an experiment that starts from one carries its pin, a :class:`NamedModelRef`.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, StringConstraints, field_validator

from schemas.base import (
    MAX_DIM,
    MAX_RECORDS,
    SCHEMA_VERSION,
    Ident,
    Model,
    Name,
    PathText,
    Text,
    check_name,
    finite_json,
)
from schemas.gpmpc import MAX_MODEL_BYTES
from schemas.magnitudes import TrialCost
from schemas.predictions import NoPredictions, Predictions
from schemas.robots import MAX_DESCRIPTOR_DIMS, RobotConfig
from schemas.specs import ExperimentSpec, TaskConfig, TrialSpec

#: Upper bound of one MCAP artifact sent with a completion (bytes).
MAX_ARTIFACT_BYTES = 64 * 1024 * 1024
#: Upper bound of any JSON message the orchestrator accepts (bytes, before base64 artifacts).
MAX_MESSAGE_BYTES = MAX_ARTIFACT_BYTES * 4 // 3 + 1024 * 1024
#: Longest base64 text of an MCAP artifact (characters).
MAX_ARTIFACT_B64 = 4 * -(-MAX_ARTIFACT_BYTES // 3)
#: Longest base64 text of a model artifact (characters).
MAX_MODEL_B64 = 4 * -(-MAX_MODEL_BYTES // 3)
#: A SHA-256 digest, hex.
Sha256 = Annotated[str, StringConstraints(min_length=64, max_length=64, pattern=r"^[0-9a-f]{64}$")]

#: ``quarantined``: its stored rows could not be read at start-up; the rest of the lab runs, it does not.
ExperimentState = Literal["running", "done", "failed", "cancelled", "quarantined"]
TrialState = Literal["queued", "running", "done", "failed", "cancelled"]
JobKind = Literal["rollout", "learn"]
#: One entry of a behaviour descriptor: finite and bounded (a robot card's descriptor box lies within).
DescriptorValue = Annotated[float, Field(ge=-1e6, le=1e6)]


class ErrorReply(Model):
    code: Name
    message: Text


# ---------------------------------------------------------------------------------------------- work


class TrialResult(Model):
    """Summary of one rollout, reported by the worker."""

    total_cost: TrialCost = Field(description="the sum of the trial's step costs; |total_cost| <= MAX_TRIAL_COST "
                                  "(1e12, schemas.magnitudes)")
    success: bool
    steps: int = Field(ge=0, le=1_000_000, description="control steps done (a task asks for at most 600 s / 1 ms)")
    interaction_s: float = Field(ge=0, le=86_400, description="robot seconds; at most a day (a task lasts at "
                                 "most 600 s), so the sums over an experiment's trials stay finite")
    failure_reason: Text | None = None
    violated: bool = Field(False, description="the trial hit a state constraint of the task (the wall) and ended")
    violation_step: int | None = Field(None, ge=1, description="the control step that reached the violation")
    ended: Literal["terminated", "truncated"] | None = Field(
        None, description="what ended the trial before its last step, other than a violation or a failure: a "
                          "terminal state (the biped fell; a Gymnasium environment's terminated) or a Gymnasium "
                          "environment's truncation (its time limit); None: it ran all its steps")
    descriptor: list[DescriptorValue] | None = Field(
        None, max_length=MAX_DESCRIPTOR_DIMS,
        description="the trial's behaviour descriptor, computed by the worker (names and box: the robot card's "
                    "descriptor); None for a robot without one and in results stored before it existed")


class TrialRecord(Model):
    """One trial as the orchestrator stores it."""

    index: int
    state: TrialState
    spec: TrialSpec
    result: TrialResult | None = None
    attempts: int = 0
    worker_id: Ident | None = None
    mcap_path: PathText | None = None
    failure_reason: Text | None = None
    variant_overrides: dict[Name, float | int] | None = Field(
        None, max_length=MAX_DIM,
        description="what the trial's robot variant (spec.variant) overrides of the experiment's robot; "
                          "None for a trial without a variant")


class NamedModelRef(Model):
    """One named model artifact, exactly: the experiment and learn iteration that stored it, its digest and size.

    An experiment whose spec starts from a named model (``model.meta``) is pinned to this at submit; its
    learn jobs carry it (:attr:`LearnJob.base_model`) and the learner fetches the bytes through
    ``orch/model-data`` (``experiment_id``, ``iteration``) and checks them against ``sha256`` and ``size``.
    """

    name: Name
    experiment_id: Ident
    iteration: int = Field(ge=0, lt=2**63)
    sha256: Sha256
    size: int = Field(gt=0, le=MAX_MODEL_BYTES, description="bytes")

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        return check_name(v, "model name")


class RolloutJob(Model):
    kind: Literal["rollout"] = "rollout"
    experiment_id: Ident
    trial_index: int
    robot: RobotConfig
    task: TaskConfig
    trial: TrialSpec
    record: bool = True
    record_mode: Literal["steps", "summary"] = Field(
        "steps", description="the trial file's kind (ExperimentSpec.record): every step, or a summary")


class LearnJob(Model):
    """Ask the learner for the next trials. An empty ``trials`` list with ``first_trial = 0`` asks for the
    initial batch.

    ``trials`` holds the records with index ``>= first_trial``: those an earlier learn job of the
    experiment did not see. The earlier ones are final; the learner keeps them from that job or fetches
    them (``orch/trials``), so a learn job does not carry the whole history every time.
    """

    kind: Literal["learn"] = "learn"
    experiment_id: Ident
    iteration: int
    spec: ExperimentSpec
    trials: list[TrialRecord] = Field(max_length=MAX_RECORDS)
    first_trial: int = Field(0, ge=0, description="index of the first trial in trials; earlier ones are known")
    parallelism: int = Field(1, ge=1, description="live workers of this robot when the job was queued")
    remaining_trials: int = Field(ge=0)
    base_model: NamedModelRef | None = Field(
        None, description="the named model the experiment starts from (spec.model.meta), as pinned at submit")


Job = Annotated[RolloutJob | LearnJob, Field(discriminator="kind")]


class Proposal(Model):
    """The learner's answer to a learn job: the next trials plus what it predicted and measured."""

    iteration: int
    trials: list[TrialSpec] = Field(max_length=MAX_RECORDS)
    stop: bool = False
    message: Text = ""
    expected_cost_before: TrialCost | None = None
    expected_cost_after: TrialCost | None = None
    diagnostics: dict[Name, float] = Field(default_factory=dict, max_length=MAX_DIM)
    predictions: Predictions = Field(default_factory=NoPredictions, description="what the learner predicted: "
                                     "one variant of schemas.predictions, discriminated on kind")
    model_b64: str | None = Field(
        None, max_length=MAX_MODEL_B64,
        description="a model artifact the proposed trials plan with (safetensors, base64); the "
                          "orchestrator stores it and keeps only its reference in the proposal")

    @field_validator("predictions")
    @classmethod
    def _bounded_predictions(cls, v: Predictions) -> Predictions:
        finite_json(v.model_dump(), "predictions")  # finite numbers (the types say so too), bounded size
        return v


class WorkerDescriptor(Model):
    worker_id: Ident
    role: Literal["sim", "learner"]
    robot: Name | None = None
    host: Annotated[str, StringConstraints(max_length=255)] = ""
    pid: int = 0
    version: int = SCHEMA_VERSION


class LeaseRequest(Model):
    worker: WorkerDescriptor
    wait_s: float = Field(5.0, ge=0, le=60)


class Lease(Model):
    lease_id: Ident
    job_id: int
    attempt: int
    ttl_s: float
    job: Job


class LeaseReply(Model):
    lease: Lease | None = None


class RenewRequest(Model):
    lease_id: Ident
    worker_id: Ident


class RenewReply(Model):
    ttl_s: float
    cancelled: bool = False


class Completion(Model):
    lease_id: Ident
    worker_id: Ident
    outcome: Literal["done", "failed"]
    result: TrialResult | None = None
    proposal: Proposal | None = None
    failure_reason: Text | None = None
    retryable: bool = True
    mcap_b64: str | None = Field(None, max_length=MAX_ARTIFACT_B64, description="the trial's MCAP file, base64")
    next_lease: LeaseRequest | None = Field(
        None, description="ask for the next job in the same round trip; answered without waiting")


class CompletionReply(Model):
    accepted: bool
    duplicate: bool = False
    lease: Lease | None = Field(None, description="the next job, when next_lease asked for one and one was queued")


# --------------------------------------------------------------------------------------- client side


class SubmitRequest(Model):
    """A spec to run, with the client's id of this submit (a retry with the same id creates nothing new)."""

    spec: ExperimentSpec
    request_id: Ident | None = None


class SubmitReply(Model):
    experiment_id: Ident
    existing: bool = Field(False, description="the request id was seen before: this is that experiment")


class ExperimentStatus(Model):
    experiment_id: Ident
    name: Name
    state: ExperimentState
    robot: Name
    algorithm: Name
    trials_done: int
    trials_failed: int
    trials_running: int
    trials_queued: int
    max_trials: int
    iteration: int
    best_cost: float | None = None
    best_trial: int | None = None
    any_success: bool = False
    interaction_s: float = 0.0
    created_at: float
    finished_at: float | None = None
    reason: Text | None = None
    data_dir: PathText | None = None
    owner: Name | None = Field(None, description="the bus identity that submitted it (only it may cancel it)")


class StatusRequest(Model):
    experiment_id: Ident | None = None


class StatusReply(Model):
    experiments: list[ExperimentStatus] = Field(max_length=MAX_RECORDS)
    storage_full: bool = Field(False, description="the orchestrator's disk is full: leasing is paused")


#: The default and the largest trials page of ``orch/trials``.
TRIALS_PAGE, MAX_TRIALS_PAGE = 1000, 5000
#: The default and the largest proposals page of ``orch/trials``.
PROPOSALS_PAGE, MAX_PROPOSALS_PAGE = 10, 100


class TrialsRequest(Model):
    """One page of an experiment's trials (index ``>= since``) and of its proposals (iteration
    ``>= proposals_since``). The cursors are indices, so a trial added between two pages comes in a later one;
    page on with the reply's ``next_since`` / ``next_proposals_since`` until both are ``None``."""

    experiment_id: Ident
    since: int = Field(0, ge=0, lt=2**63, description="the first trial index of the page")
    limit: int = Field(TRIALS_PAGE, ge=0, le=MAX_TRIALS_PAGE, description="the most trials in the page")
    proposals_since: int = Field(0, ge=0, lt=2**63, description="the first learn iteration of the proposals page")
    proposals_limit: int = Field(PROPOSALS_PAGE, ge=0, le=MAX_PROPOSALS_PAGE,
                                 description="the most proposals in the page (0: none)")


class TrialsReply(Model):
    trials: list[TrialRecord] = Field(max_length=MAX_RECORDS)
    proposals: list[Proposal] = Field(default_factory=list, max_length=MAX_RECORDS)
    next_since: int | None = Field(None, ge=0, lt=2**63,
                                   description="the next page's since, or None: no trial remains after this page")
    next_proposals_since: int | None = Field(None, ge=0, lt=2**63,
                                             description="the next proposals_since, or None: no proposal remains")


class CancelRequest(Model):
    experiment_id: Ident


class WorkersRequest(Model):
    pass


class WorkerStatus(Model):
    descriptor: WorkerDescriptor
    alive: bool
    busy: bool
    leases: int
    last_seen: float
    jobs_done: int


class WorkersReply(Model):
    workers: list[WorkerStatus] = Field(max_length=MAX_RECORDS)


class TrialDataRequest(Model):
    experiment_id: Ident
    index: int = Field(ge=0, lt=2**63)


class ModelDataRequest(Model):
    """Ask for the model artifact a learn iteration of an experiment stored (GP-MPC's GP, a named model)."""

    experiment_id: Ident
    iteration: int = Field(ge=0, lt=2**63)


class NamedModel(Model):
    """A model name as the orchestrator keeps it: the experiment that holds it and the artifact it points to.

    The name is held from the submit of the experiment that registers it (``model.save_as``); until that
    experiment's learner ships a model artifact, ``iteration``, ``sha256`` and ``size`` are ``None``.
    """

    name: Name
    experiment_id: Ident
    iteration: int | None = None
    sha256: Sha256 | None = None
    size: int | None = None
    robot: Name
    algorithm: Name
    created_at: float
    updated_at: float

    def ref(self) -> NamedModelRef | None:
        """The artifact the name points to now (``None`` before the first one)."""
        if self.iteration is None or self.sha256 is None or self.size is None:
            return None
        return NamedModelRef(name=self.name, experiment_id=self.experiment_id, iteration=self.iteration,
                             sha256=self.sha256, size=self.size)


class ModelsRequest(Model):
    """List the named models (or the one called ``name``)."""

    name: Name | None = None

    @field_validator("name")
    @classmethod
    def _name(cls, v: str | None) -> str | None:
        return None if v is None else check_name(v, "model name")


class ModelsReply(Model):
    models: list[NamedModel] = Field(max_length=MAX_RECORDS)


EventKind = Literal["submitted", "proposal", "trial_started", "trial_done", "trial_failed", "requeued",
                    "finished"]


class ProgressEvent(Model):
    experiment_id: Ident
    kind: EventKind
    time: float
    trials_done: int
    max_trials: int
    trial_index: int | None = None
    total_cost: float | None = None
    success: bool | None = None
    best_cost: float | None = None
    state: ExperimentState = "running"
    message: Text = ""
    expected_cost_before: float | None = None
    expected_cost_after: float | None = None
