"""Trial data and trial files: the one :class:`Trajectory` and its MCAP recording (steps 4 and 5 of the loop).

The sim worker's rollout (``workers.sim.rollout``) produces a :class:`Trajectory`; the worker calls
:func:`write_trial_mcap` and sends the bytes with its completion; the orchestrator stores them as
``trials/<n>.mcap``; the learner (PILCO's dynamics data), ``gplab replay`` and ``gplab report`` read
them back with :func:`read_trial_mcap`, which returns the same :class:`Trajectory` inside a
:class:`RecordedTrial`. The layout (topics ``/trial/step`` and ``/trial/summary``, metadata records
``gplab`` and ``gplab.robot_card``) is the contract in :mod:`schemas.records`: publish times are sim time, log
times the trial's wall-clock start (:attr:`Trajectory.wall_start_ns`, stamped by the rollout) plus sim time, so
the file opens in Foxglove at the date it ran; the card record holds the robot's card
(:func:`robots.cards.card_for`) and, for a robot given as a model file, the model's SHA-256.
:class:`TrialRecorder` writes the same file incrementally to any binary stream, so a worker can also record
while it runs; :func:`read_trial_mcap` reads a finished file with the indexed reader and falls back to a
linear scan (``NonSeekingReader``) that recovers what an unfinished or truncated file holds. A job with
``record_mode: summary`` (``ExperimentSpec.record``) gets a summary file instead: the metadata (saying
``record: summary``), the sampled states (``/trial/sample``, every ``stride``-th and the last) and the
summary, no steps; :func:`read_trial_mcap` reads both kinds (:attr:`RecordedTrial.record` says which).
"""

from __future__ import annotations

import io
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import IO, Any

import numpy as np
from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import CompressionType, Writer

from robots.cards import card_for, robot_config
from schemas.messages import RolloutJob, TrialResult
from schemas.records import (
    CARD_NAME,
    MCAP_PROFILE,
    METADATA_NAME,
    SAMPLE_TOPIC,
    STEP_TOPIC,
    SUMMARY_TOPIC,
    CardRecord,
    SampleRecord,
    StepRecord,
    TrialMetadata,
    TrialSummaryRecord,
    json_schema,
    sim_ns,
    summary_steps,
    summary_stride,
)
from schemas.robots import RobotCard, RobotConfig

LIBRARY = "gplab"


@dataclass
class Trajectory:
    """The data of one trial, as a rollout produced it or a trial file holds it.

    Attributes:
        states: ``(T + 1, S)`` observed states, ``states[0]`` the initial one.
        actions: ``(T, U)`` applied (clipped) actions; ``actions[k]`` is held over ``[t_k, t_k+1)``.
        costs: ``(T,)`` step costs, ``costs[k]`` of the step to ``states[k + 1]``.
        times: ``(T + 1,)`` times of the states, ``k * dt`` (s).
        result: The summary the worker reports (``None`` for a file that was never finished).
        dt: Control period (s).
        state_names: One name per state dimension.
        cancelled: Whether the trial was abandoned (lease cancelled or lost).
        step_info: ``T`` maps of what the controller reported at each step (GP-MPC: ``plan_ms``,
            ``expected_cost``, ...), or ``None`` for a policy that reports nothing.
        wall_start_ns: When the trial began on the wall clock (ns since the Unix epoch): the rollout stamps it,
            a trial file's log times are it plus sim time; ``None`` when unknown (a synthetic trajectory, a file
            written before log times were on the wall clock).
    """

    states: np.ndarray
    actions: np.ndarray
    costs: np.ndarray
    times: np.ndarray
    result: TrialResult | None
    dt: float
    state_names: tuple[str, ...] = ()
    cancelled: bool = False
    step_info: list[dict[str, float]] | None = None
    wall_start_ns: int | None = None

    @property
    def steps(self) -> int:
        """Number of control steps done ``T``."""
        return int(self.actions.shape[0])


#: Simulated time (s) to an MCAP publish time (integer ns): :func:`schemas.records.sim_ns`.
to_ns = sim_ns


def card_record(robot: RobotConfig) -> CardRecord:
    """The ``gplab.robot_card`` record of a robot config: its card, and the model's hash when the config has one
    (a robot given as a model file carries ``sha256``)."""
    sha = getattr(robot_config(robot), "sha256", None)
    return CardRecord(card=card_for(robot), model_sha256=sha)


def metadata_for_job(job: RolloutJob) -> TrialMetadata:
    """The ``gplab`` metadata record describing a rollout job (a summary job's says so, with its stride)."""
    robot = card_for(job.robot)
    steps = job.task.steps(robot.dt)
    return TrialMetadata(
        record=job.record_mode, stride=summary_stride(steps) if job.record_mode == "summary" else 1,
        experiment_id=job.experiment_id,
        trial_index=job.trial_index,
        robot=job.robot,
        task=job.task,
        trial=job.trial,
        dt=robot.dt,
        steps=steps,
        state_names=list(robot.state_names),
        action_names=list(robot.action_names),
    )


class TrialRecorder:
    """Writes one trial's MCAP file to a binary stream, step by step.

    The metadata records go out first, so even a file that is never finished says what it holds. Every message's
    publish time is its simulated time and its log time ``start_ns`` plus that, so the same inputs with the same
    ``start_ns`` give the same bytes.

    Args:
        output: Writable binary stream (file or ``io.BytesIO``); it is not closed.
        metadata: The trial's ``gplab`` metadata.
        chunk_size: MCAP chunk size in bytes (smaller: less lost when a run dies before finishing).
        start_ns: The trial's wall-clock start (ns since the Unix epoch; default: now).
        card: The ``gplab.robot_card`` record (default: :func:`card_record` of the metadata's robot).
    """

    def __init__(self, output: IO[bytes], metadata: TrialMetadata, *, chunk_size: int = 256 * 1024,
                 start_ns: int | None = None, card: CardRecord | None = None) -> None:
        self.metadata = metadata
        self.start_ns = time.time_ns() if start_ns is None else int(start_ns)
        self._writer = Writer(output, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=MCAP_PROFILE, library=LIBRARY)
        self._writer.add_metadata(METADATA_NAME, metadata.to_mcap())
        self._writer.add_metadata(CARD_NAME, (card or card_record(metadata.robot)).to_mcap())
        if metadata.record == "summary":
            self._sample_channel = self._channel(SAMPLE_TOPIC, SampleRecord)
        else:
            self._step_channel = self._channel(STEP_TOPIC, StepRecord)
        self._summary_channel = self._channel(SUMMARY_TOPIC, TrialSummaryRecord)
        self._sequence = 0
        self.finished = False

    def _channel(self, topic: str, model: type[Any]) -> int:
        schema_id = self._writer.register_schema(f"gplab.{model.__name__}", "jsonschema", json_schema(model))
        return self._writer.register_channel(topic, "json", schema_id)

    def _add(self, channel: int, t: float, payload: str) -> None:
        ns = sim_ns(t)
        self._writer.add_message(channel, log_time=self.start_ns + ns, data=payload.encode(), publish_time=ns,
                                 sequence=self._sequence)
        self._sequence += 1

    def add_step(self, record: StepRecord) -> None:
        """Append one ``/trial/step`` message (publish time ``record.t``, log time the start plus it)."""
        self._add(self._step_channel, record.t, record.model_dump_json())

    def add_sample(self, record: SampleRecord) -> None:
        """Append one ``/trial/sample`` message of a summary file (times as :meth:`add_step`'s)."""
        self._add(self._sample_channel, record.t, record.model_dump_json())

    def add_summary(self, record: TrialSummaryRecord, t: float) -> None:
        """Append the ``/trial/summary`` message at simulated time ``t`` (s)."""
        self._add(self._summary_channel, t, record.model_dump_json())

    def flush(self) -> None:
        """Write out the chunk in progress (the data so far becomes recoverable)."""
        self._writer.flush()  # type: ignore[no-untyped-call]

    def finish(self) -> None:
        """Write the summary section and footer; the file is complete and indexed."""
        if not self.finished:
            self._writer.finish()  # type: ignore[no-untyped-call]
            self.finished = True


def step_records(trajectory: Trajectory) -> Iterator[StepRecord]:
    """The ``/trial/step`` records of a trajectory, ``k = 0..T``."""
    n = trajectory.steps
    for k in range(n + 1):
        yield StepRecord(
            step=k,
            t=float(k * trajectory.dt),
            state=trajectory.states[k].tolist(),
            action=trajectory.actions[k].tolist() if k < n else None,
            cost=float(trajectory.costs[k - 1]) if k > 0 else None,
            info=trajectory.step_info[k] if trajectory.step_info is not None and k < n else None,
        )


def sample_records(trajectory: Trajectory, stride: int) -> Iterator[SampleRecord]:
    """A summary file's ``/trial/sample`` records: the states of :func:`schemas.records.summary_steps`."""
    for k in summary_steps(trajectory.steps, stride):
        yield SampleRecord(step=k, t=float(k * trajectory.dt), state=trajectory.states[k].tolist())


def write_trial_mcap(job: RolloutJob, trajectory: Trajectory, *, start_ns: int | None = None) -> bytes:
    """Record a finished rollout as a complete MCAP file in memory: every step, or for a job with
    ``record_mode: summary`` the sampled states only.

    Args:
        job: The job the trajectory ran (for the metadata and the robot's card).
        trajectory: The rollout's data and result.
        start_ns: The trial's wall-clock start, the log time of step 0 (default: the trajectory's
            :attr:`~Trajectory.wall_start_ns`, else now). The same job, trajectory and start give the same bytes.

    Returns:
        The MCAP file's bytes.
    """
    buffer = io.BytesIO()
    recorder = TrialRecorder(buffer, metadata_for_job(job),
                             start_ns=start_ns if start_ns is not None else trajectory.wall_start_ns)
    if job.record_mode == "summary":
        for sample in sample_records(trajectory, recorder.metadata.stride):
            recorder.add_sample(sample)
    else:
        for record in step_records(trajectory):
            recorder.add_step(record)
    if trajectory.result is None:
        raise ValueError("a trial file needs the trial's result (the trajectory has none)")
    summary = TrialSummaryRecord(experiment_id=job.experiment_id, trial_index=job.trial_index,
                                 result=trajectory.result, cancelled=trajectory.cancelled)
    recorder.add_summary(summary, trajectory.steps * trajectory.dt)
    recorder.finish()
    return buffer.getvalue()


# ------------------------------------------------------------------------------------------ reading


@dataclass
class RecordedTrial:
    """What a trial's MCAP file holds.

    Attributes:
        trajectory: The steps up to the first gap, with the result from the summary (``None`` if the
            file has none: unfinished), ``dt`` and ``state_names`` from the metadata and the wall-clock start
            from the log times.
        metadata: The raw ``gplab`` metadata map (empty if missing).
        info: The parsed metadata, or ``None`` if missing or invalid.
        recovered: Whether the file was unfinished or damaged and read by a linear scan.
        summary: The whole ``/trial/summary`` record (result, cancelled flag), or ``None``.
        card_record: The ``gplab.robot_card`` record (card and model hash), or ``None`` (missing or invalid: a file
            written before it was recorded).

    A summary file's trajectory holds its sampled states at their times (``states[i]`` at ``times[i]``, the
    steps :func:`schemas.records.summary_steps`), and no actions, costs or step info.
    """

    trajectory: Trajectory
    metadata: dict[str, str] = field(default_factory=dict)
    info: TrialMetadata | None = None
    recovered: bool = False
    summary: TrialSummaryRecord | None = None
    card_record: CardRecord | None = None

    @property
    def result(self) -> TrialResult | None:
        """The trial's result from the summary (``None`` when the file was never finished)."""
        return self.trajectory.result

    @property
    def record(self) -> str:
        """The file's kind: ``"summary"`` when its metadata says so, else ``"steps"``."""
        return "summary" if self.metadata.get("record") == "summary" else "steps"

    @property
    def card(self) -> RobotCard | None:
        """The robot's card as the trial recorded it (``None`` for a file without one)."""
        return self.card_record.card if self.card_record is not None else None

    @property
    def model_sha256(self) -> str | None:
        """The SHA-256 of the robot's model file, for a robot given as one (else ``None``)."""
        return self.card_record.model_sha256 if self.card_record is not None else None

    @property
    def wall_start_ns(self) -> int | None:
        """When the trial began on the wall clock (ns since the epoch), from the log times; ``None`` if unknown."""
        return self.trajectory.wall_start_ns


@dataclass
class _Contents:
    """The records read from a file: ``(topic, payload, log_time - publish_time)`` per message, the metadata
    records by name."""

    messages: list[tuple[str, bytes, int]] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)


def _read_indexed(data: bytes) -> _Contents:
    reader = make_reader(io.BytesIO(data))
    if reader.get_summary() is None:
        raise ValueError("no summary section")
    out = _Contents([(ch.topic, msg.data, msg.log_time - msg.publish_time)
                     for _, ch, msg in reader.iter_messages(log_time_order=True)])
    for record in reader.iter_metadata():
        out.metadata[record.name] = dict(record.metadata)
    return out


def _read_scan(data: bytes) -> _Contents:
    out = _Contents()
    try:
        for _, ch, msg in NonSeekingReader(io.BytesIO(data)).iter_messages(log_time_order=False):
            out.messages.append((ch.topic, msg.data, msg.log_time - msg.publish_time))
    except Exception:  # a truncated record or chunk ends the scan; keep what came before it
        pass
    try:
        for record in NonSeekingReader(io.BytesIO(data)).iter_metadata():
            out.metadata[record.name] = dict(record.metadata)
    except Exception:
        pass
    return out


def _card(contents: _Contents) -> CardRecord | None:
    """The file's card record, or ``None`` where it has none or it does not parse (the reader is lenient)."""
    raw = contents.metadata.get(CARD_NAME)
    if raw is None:
        return None
    try:
        return CardRecord.from_mcap(raw)
    except (KeyError, ValueError):
        return None


def _wall_start(contents: _Contents) -> int | None:
    """The wall-clock start the log times give (the first message's log minus publish time); ``None`` for a file
    without messages or one whose log times are sim time (written before they were on the wall clock)."""
    offsets = [offset for _, _, offset in contents.messages]
    return offsets[0] if offsets and offsets[0] > 0 else None


def read_trial_mcap(source: bytes | bytearray | memoryview | str | os.PathLike[str]) -> RecordedTrial:
    """Read a trial's MCAP file, recovering what it can from an unfinished one.

    Args:
        source: The file's bytes, or a path to it.

    Returns:
        The trial's trajectory and metadata. Steps are kept up to the first gap; a recovered file's
        last step loses its action (its cost-bearing successor state is missing).
    """
    if isinstance(source, bytes | bytearray | memoryview):
        data = bytes(source)
    else:
        with open(source, "rb") as f:
            data = f.read()
    recovered = False
    try:
        contents = _read_indexed(data)
    except Exception:  # no footer/summary (unfinished), bad index, truncation: scan linearly
        contents = _read_scan(data)
        recovered = True
    meta = contents.metadata.get(METADATA_NAME, {})
    card, wall_start = _card(contents), _wall_start(contents)

    steps: dict[int, StepRecord] = {}
    samples: dict[int, SampleRecord] = {}
    summary: TrialSummaryRecord | None = None
    for topic, payload, _ in contents.messages:
        if topic == STEP_TOPIC:
            record = StepRecord.model_validate_json(payload)
            steps[record.step] = record
        elif topic == SAMPLE_TOPIC:
            sample = SampleRecord.model_validate_json(payload)
            samples[sample.step] = sample
        elif topic == SUMMARY_TOPIC:
            summary = TrialSummaryRecord.model_validate_json(payload)
    if meta.get("record") == "summary":
        out = _summary_trial(samples, summary, meta, recovered)
        out.card_record, out.trajectory.wall_start_ns = card, wall_start
        return out
    ordered: list[StepRecord] = []
    while len(ordered) in steps:
        ordered.append(steps[len(ordered)])

    n = max(len(ordered) - 1, 0)
    s_dim = len(ordered[0].state) if ordered else 0
    u_dim = len(ordered[0].action or []) if ordered else 0
    info = None
    if meta:
        try:
            info = TrialMetadata.from_mcap(meta)
            s_dim, u_dim = len(info.state_names), len(info.action_names)
        except (KeyError, ValueError):
            info = None
    states = np.array([r.state for r in ordered], dtype=np.float64).reshape(len(ordered), s_dim)
    actions = np.array([r.action for r in ordered[:n]], dtype=np.float64).reshape(n, u_dim)
    costs = np.array([r.cost for r in ordered[1:]], dtype=np.float64).reshape(n)
    times = np.array([r.t for r in ordered], dtype=np.float64)
    if info is not None:
        dt, names = info.dt, tuple(info.state_names)
    else:
        dt, names = (float(times[1] - times[0]) if len(times) > 1 else 0.0), ()
    step_info = [r.info or {} for r in ordered[:n]] if any(r.info is not None for r in ordered[:n]) else None
    trajectory = Trajectory(states=states, actions=actions, costs=costs, times=times,
                            result=summary.result if summary else None, dt=dt, state_names=names,
                            cancelled=bool(summary and summary.cancelled), step_info=step_info,
                            wall_start_ns=wall_start)
    return RecordedTrial(trajectory=trajectory, metadata=meta, info=info, recovered=recovered, summary=summary,
                         card_record=card)


def _summary_trial(samples: dict[int, SampleRecord], summary: TrialSummaryRecord | None, meta: dict[str, str],
                   recovered: bool) -> RecordedTrial:
    """The :class:`RecordedTrial` of a summary file: its sampled states in step order, no steps."""
    try:
        info: TrialMetadata | None = TrialMetadata.from_mcap(meta)
    except (KeyError, ValueError):
        info = None
    ordered = [samples[k] for k in sorted(samples)]
    s_dim = len(info.state_names) if info is not None else (len(ordered[0].state) if ordered else 0)
    u_dim = len(info.action_names) if info is not None else 0
    if any(len(r.state) != s_dim for r in ordered):
        raise ValueError(f"a summary file's sampled states must each have {s_dim} values")
    states = np.array([r.state for r in ordered], dtype=np.float64).reshape(len(ordered), s_dim)
    trajectory = Trajectory(states=states, actions=np.zeros((0, u_dim)), costs=np.zeros(0),
                            times=np.array([r.t for r in ordered], dtype=np.float64),
                            result=summary.result if summary else None, dt=info.dt if info is not None else 0.0,
                            state_names=tuple(info.state_names) if info is not None else (),
                            cancelled=bool(summary and summary.cancelled))
    return RecordedTrial(trajectory=trajectory, metadata=meta, info=info, recovered=recovered, summary=summary)
