"""Records of one trial as written to its MCAP file (step 4 of the loop, read back in step 5).

A sim worker writes one MCAP file per trial (``workers.recording``); the orchestrator stores it
and serves it to the learner. The file holds:

==================  ==========================  ================================================
topic / record      model                       content
==================  ==========================  ================================================
``/trial/step``     :class:`StepRecord`         one per time step ``k = 0..T``: state, action
                                                held from ``t_k``, cost of the state (JSON)
``/trial/sample``   :class:`SampleRecord`       a summary file's states only: every ``stride``-th state and
                                                the last (at most :data:`MAX_SUMMARY_STATES`), instead of steps
``/trial/summary``  :class:`TrialSummaryRecord` once, at ``t_T``: the :class:`TrialResult` (JSON)
metadata ``gplab``  :class:`TrialMetadata`      experiment id, trial index, schema version, robot /
                                                task / trial spec (each value a string)
metadata            :class:`CardRecord`         ``gplab.robot_card``: the robot's card (JSON) and, for
                                                a robot given as a model file, its ``model_sha256``
==================  ==========================  ================================================

Messages are JSON with JSON-Schema channels generated from these models, so files open in Foxglove.
A file is of one of two kinds (``ExperimentSpec.record``): ``steps`` (the default: every step) or ``summary``
(the result with its descriptor and the sampled states, for maps of 10^4-10^5 trials); a summary file says so
in its metadata (``record: summary`` and its ``stride``), and a file without the key is a steps file.
Publish times are nanoseconds of simulated time since the start of the trial (:func:`sim_ns` of the record's
``t``; the summary's is ``T dt``). Log times are on the wall clock: the trial's wall-clock start (ns since the
Unix epoch, when the rollout began) plus the publish time. So a file opens in Foxglove (which plays log time) at
the date the trial ran, its log times are monotonic, and their intervals are the simulation's control periods
(not the worker's pace, which may be many times real time); a reader that needs sim time takes the publish time
or the payload's ``step`` and ``t``. A file written before log times were on the wall clock has log time equal to
publish time (a start of 0), and one written before the card record has none: both are still read and accepted.
"""

from __future__ import annotations

import json
from typing import Literal

from pydantic import Field

from schemas.base import MAX_DIM, Ident, Model, Name
from schemas.magnitudes import InfoValue, StateValue, StepCost
from schemas.messages import TrialResult
from schemas.robots import RobotCard, RobotConfig
from schemas.specs import TaskConfig, TrialSpec

#: Topic of the per-step records.
STEP_TOPIC = "/trial/step"
#: Topic of the trial summary.
SUMMARY_TOPIC = "/trial/summary"
#: Topic of a summary file's sampled states.
SAMPLE_TOPIC = "/trial/sample"
#: The most states a summary file keeps (every ``stride``-th one and the last).
MAX_SUMMARY_STATES = 26
#: Name of the MCAP metadata record describing the trial.
METADATA_NAME = "gplab"
#: Name of the MCAP metadata record holding the robot's card (:class:`CardRecord`).
CARD_NAME = "gplab.robot_card"
#: MCAP profile of gplab trial files (free-form; no ROS semantics).
MCAP_PROFILE = "gplab"
#: The earliest wall-clock start a trial file's log times may have: 2020-01-01T00:00:00Z (ns since the epoch).
MIN_WALL_START_NS = 1_577_836_800 * 10**9
#: The latest: 2100-01-01T00:00:00Z (a later start is a broken clock, not a trial).
MAX_WALL_START_NS = 4_102_444_800 * 10**9


def sim_ns(seconds: float) -> int:
    """Simulated time (s) to an MCAP publish time (integer ns)."""
    return round(seconds * 1e9)


class StepRecord(Model):
    """The robot at time step ``k``.

    ``state`` is the observation at ``t = k dt``; ``action`` the (clipped) action held over
    ``[t, t + dt)`` (absent at the last step ``k = T``); ``cost`` the task cost of ``state`` (absent at
    ``k = 0``: the initial state is not charged, so the trial's total cost is the sum over ``k >= 1``).
    Magnitudes are capped (:mod:`schemas.magnitudes`): ``|state|``, ``|action|`` entries at most ``1e9``,
    ``|cost|`` at most ``1e9``, each ``info`` value at most ``1e12``.
    """

    step: int = Field(ge=0, le=1_000_000)
    t: float = Field(ge=0, le=86_400, description="simulated time, s")
    state: list[StateValue] = Field(max_length=MAX_DIM)
    action: list[StateValue] | None = Field(None, max_length=MAX_DIM)
    cost: StepCost | None = None
    info: dict[Name, InfoValue] | None = Field(
        None, max_length=MAX_DIM,
        description="what the controller reported for this step (GP-MPC: planning time, expected cost)")


class SampleRecord(Model):
    """One sampled state of a summary file: the observation at step ``step`` (``t = step dt``), its entries
    capped as a :class:`StepRecord`'s."""

    step: int = Field(ge=0, le=1_000_000)
    t: float = Field(ge=0, le=86_400, description="simulated time, s")
    state: list[StateValue] = Field(max_length=MAX_DIM)


def summary_stride(steps: int) -> int:
    """The stride ``k`` of a summary file of a ``steps``-step trial: states ``0, k, 2k, ...`` and the last one
    make at most :data:`MAX_SUMMARY_STATES`."""
    if steps < 0:
        raise ValueError(f"expected a step count >= 0, got {steps}")
    return max(1, -(-steps // (MAX_SUMMARY_STATES - 1)))


def summary_steps(steps: int, stride: int | None = None) -> list[int]:
    """The steps a summary file of a ``steps``-step trial keeps the state of, in order (always 0 and ``steps``):
    every ``stride``-th (default :func:`summary_stride` of ``steps``; a file uses the stride of the task's step
    count, its metadata's, so a trial that ends early keeps fewer)."""
    stride = summary_stride(steps) if stride is None else stride
    if stride < 1:
        raise ValueError(f"expected a stride >= 1, got {stride}")
    kept = list(range(0, steps + 1, stride))
    return kept if kept[-1] == steps else [*kept, steps]


class TrialSummaryRecord(Model):
    """The result of the trial, written once after its last step."""

    experiment_id: Ident
    trial_index: int
    result: TrialResult
    cancelled: bool = False


class TrialMetadata(Model):
    """What the trial ran, stored as the MCAP metadata record :data:`METADATA_NAME`.

    MCAP metadata maps strings to strings: :meth:`to_mcap` writes the scalar fields as text and the
    structured ones (specs, names) as JSON; :meth:`from_mcap` reverses it.
    """

    schema_version: Literal[1] = 1
    experiment_id: Ident
    trial_index: int
    robot: RobotConfig
    task: TaskConfig
    trial: TrialSpec
    dt: float = Field(gt=0)
    steps: int = Field(ge=0, description="control steps the task asks for")
    state_names: list[Name] = Field(max_length=MAX_DIM)
    action_names: list[Name] = Field(max_length=MAX_DIM)
    record: Literal["steps", "summary"] = Field("steps", description="the file's kind (ExperimentSpec.record)")
    stride: int = Field(1, ge=1, le=2**31, description="a summary file's state stride (steps: 1)")

    def to_mcap(self) -> dict[str, str]:
        """The metadata as MCAP's ``dict[str, str]`` (a steps file writes no ``record``/``stride``, as before)."""
        kind = {"record": self.record, "stride": str(self.stride)} if self.record == "summary" else {}
        return kind | {
            "schema_version": str(self.schema_version),
            "experiment_id": self.experiment_id,
            "trial_index": str(self.trial_index),
            "robot_name": self.robot.name,
            "task_name": self.task.name,
            "robot": self.robot.model_dump_json(),
            "task": self.task.model_dump_json(),
            "trial": self.trial.model_dump_json(),
            "dt": repr(self.dt),
            "steps": str(self.steps),
            "state_names": json.dumps(self.state_names),
            "action_names": json.dumps(self.action_names),
        }

    @classmethod
    def from_mcap(cls, data: dict[str, str]) -> TrialMetadata:
        """Parse the MCAP metadata record written by :meth:`to_mcap`.

        Args:
            data: The record's string map (``robot_name`` and ``task_name`` are informative only).

        Raises:
            KeyError: if a field is missing.
            pydantic.ValidationError: if a value does not validate.
        """
        return cls.model_validate({
            "schema_version": int(data["schema_version"]),
            "experiment_id": data["experiment_id"],
            "trial_index": int(data["trial_index"]),
            "robot": json.loads(data["robot"]),
            "task": json.loads(data["task"]),
            "trial": json.loads(data["trial"]),
            "dt": float(data["dt"]),
            "steps": int(data["steps"]),
            "state_names": json.loads(data["state_names"]),
            "action_names": json.loads(data["action_names"]),
            "record": data.get("record", "steps"),
            "stride": int(data.get("stride", "1")),
        })


class CardRecord(Model):
    """The robot a trial ran on, stored as the MCAP metadata record :data:`CARD_NAME`: its card (what the lab knew
    of it: names, bounds, tasks) and, for a robot given as a model file, the SHA-256 of the model's bytes."""

    card: RobotCard
    model_sha256: str | None = Field(None, max_length=64, pattern=r"^[0-9a-f]{64}$",
                                     description="SHA-256 (hex) of the robot's model file, if it was given as one")

    def to_mcap(self) -> dict[str, str]:
        """The record as MCAP's ``dict[str, str]``: ``card`` (JSON) and, when there is one, ``model_sha256``."""
        sha = {"model_sha256": self.model_sha256} if self.model_sha256 is not None else {}
        return {"card": self.card.model_dump_json()} | sha

    @classmethod
    def from_mcap(cls, data: dict[str, str]) -> CardRecord:
        """Parse the record written by :meth:`to_mcap`.

        Raises:
            KeyError: if ``card`` is missing.
            pydantic.ValidationError: if the card or the hash does not validate.
        """
        return cls.model_validate({"card": json.loads(data["card"]), "model_sha256": data.get("model_sha256")})


def json_schema(model: type[Model]) -> bytes:
    """The JSON-Schema of a record model, as bytes for an MCAP ``jsonschema`` schema record."""
    return json.dumps(model.model_json_schema(), separators=(",", ":")).encode()
