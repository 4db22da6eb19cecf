"""Real trial files for the tests: written by the real recorder from real or synthetic trajectories, and poisoned.

:func:`rollout_file` runs a real cart-pole rollout and records it; :func:`sized_file` records a synthetic
trajectory of at least some bytes whose result agrees with its records (what the orchestrator's check asks),
:func:`file_for` one that agrees with a given result;
:func:`poisoned` writes a trajectory's file with the real :class:`~workers.recording.TrialRecorder` but with
one field of one ``/trial/step`` record replaced by raw JSON text (``Infinity``, ``1e308``): what a hostile
or broken worker could send, and what a store written before the check may hold. :func:`rewritten` copies a
file's records into a new file with other log or publish times or metadata records, and :func:`legacy` gives the
file as the recorder wrote it before log times were on the wall clock (log time = sim time, no card record).
"""

from __future__ import annotations

import base64
import io
import json
from collections.abc import Callable
from typing import Any

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from schemas.messages import RolloutJob, TrialResult
from schemas.records import CARD_NAME, MCAP_PROFILE, TrialSummaryRecord
from schemas.robots import CartPoleConfig
from schemas.specs import RandomPolicySpec, TaskConfig, TrialSpec
from workers.recording import Trajectory, TrialRecorder, metadata_for_job, step_records, write_trial_mcap
from workers.sim.rollout import run_rollout


def rollout_job(experiment_id: str = "exp-poison", index: int = 0, seed: int = 0, duration_s: float = 2.0,
                trial: TrialSpec | None = None) -> RolloutJob:
    return RolloutJob(experiment_id=experiment_id, trial_index=index, robot=CartPoleConfig(),
                      task=TaskConfig(name="swingup", duration_s=duration_s),
                      trial=trial or TrialSpec(policy=RandomPolicySpec(), seed=seed))


def rollout_file(experiment_id: str = "exp-poison", index: int = 0, seed: int = 0,
                 trial: TrialSpec | None = None) -> tuple[RolloutJob, Trajectory, bytes]:
    """A real cart-pole rollout, its trajectory and its trial file."""
    job = rollout_job(experiment_id, index, seed, trial=trial)
    traj = run_rollout(job)
    return job, traj, write_trial_mcap(job, traj)


def sized_file(min_bytes: int = 0, experiment_id: str = "exp-sized", seed: int = 0,
               info_values: int = 32) -> tuple[TrialResult, bytes]:
    """A synthetic cart-pole trial file of at least ``min_bytes`` bytes and the result its records sum to.

    Each step carries ``info_values`` random values a controller could report, so a big file has few records
    (checking and reading a file costs mostly per record)."""
    rng = np.random.default_rng(seed)
    steps, dt = 8, 0.01
    while True:
        costs = rng.random(steps)
        result = TrialResult(total_cost=float(np.sum(costs)), success=False, steps=steps, interaction_s=steps * dt)
        info = [{f"v{j}": float(v) for j, v in enumerate(rng.standard_normal(info_values))} for _ in range(steps)]
        traj = Trajectory(states=rng.standard_normal((steps + 1, 4)), actions=rng.standard_normal((steps, 1)),
                          costs=costs, times=np.arange(steps + 1) * dt, result=result, dt=dt,
                          step_info=info if info_values else None)
        job = RolloutJob(experiment_id=experiment_id, trial_index=0, robot=CartPoleConfig(dt=dt),
                         task=TaskConfig(name="balance", duration_s=steps * dt),
                         trial=TrialSpec(policy=RandomPolicySpec(), seed=seed))
        data = write_trial_mcap(job, traj)
        if len(data) >= min_bytes:
            return result, data
        steps = max(steps + 1, int(steps * 1.1 * min_bytes / len(data)))


#: The wall-clock start of every :func:`file_for` file (2025-01-01T00:00:00Z), so that files compare byte for byte.
FIXED_START_NS = 1_735_689_600 * 10**9


def file_for(result: TrialResult, seed: int = 0, experiment_id: str = "exp-any") -> bytes:
    """A synthetic cart-pole trial file whose records agree with ``result`` (its steps, its total cost spread
    evenly over them); ``seed`` draws the states, so two seeds give two different files."""
    if result.steps == 0 and result.total_cost != 0:
        raise ValueError("a trial of no steps costs nothing")
    rng = np.random.default_rng(seed)
    n, dt = result.steps, 0.1
    costs = np.full(n, result.total_cost / n) if n else np.zeros(0)
    traj = Trajectory(states=rng.standard_normal((n + 1, 4)), actions=rng.standard_normal((n, 1)), costs=costs,
                      times=np.arange(n + 1) * dt, result=result, dt=dt)
    job = RolloutJob(experiment_id=experiment_id, trial_index=0, robot=CartPoleConfig(dt=dt),
                     task=TaskConfig(name="balance", duration_s=max(n, 1) * dt),
                     trial=TrialSpec(policy=RandomPolicySpec(), seed=seed))
    return write_trial_mcap(job, traj, start_ns=FIXED_START_NS)  # a fixed date: the same arguments, the same bytes


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def poisoned(job: RolloutJob, traj: Trajectory, step: int | set[int], field: str, raw: str,
             entry: int | None = None) -> bytes:
    """The trial file of ``traj`` with ``field`` (``entry`` of it, for a list) of step ``step`` set to ``raw`` JSON.

    Args:
        job: The rollout job (for the metadata).
        traj: The trajectory (its result goes into the summary unchanged).
        step: The step record to poison (or a set of them).
        field: ``cost``, ``state``, ``action``, ``t``.
        raw: The JSON text that replaces the value (``Infinity``, ``1e308``, ``-1e400``).
        entry: For ``state`` and ``action``: which entry.
    """
    buffer = io.BytesIO()
    recorder = TrialRecorder(buffer, metadata_for_job(job))
    for record in step_records(traj):
        payload = record.model_dump_json()
        if record.step in (step if isinstance(step, set) else {step}):
            body = json.loads(payload)
            if entry is None:
                body[field] = "@POISON@"
            else:
                body[field][entry] = "@POISON@"
            payload = json.dumps(body).replace('"@POISON@"', raw)
        recorder._add(recorder._step_channel, record.t, payload)  # the recorder's own write, of the raw text
    assert traj.result is not None
    recorder.add_summary(TrialSummaryRecord(experiment_id=job.experiment_id, trial_index=job.trial_index,
                                            result=traj.result), traj.steps * traj.dt)
    recorder.finish()
    return buffer.getvalue()


def rewritten(data: bytes, *, log_time: Callable[[int, Any], int] | None = None,
              publish_time: Callable[[int, Any], int] | None = None,
              metadata: Callable[[dict[str, dict[str, str]]], dict[str, dict[str, str]]] | None = None) -> bytes:
    """A finished trial file's records in a new file: message ``n``'s log and publish times are
    ``log_time(n, message)`` and ``publish_time(n, message)`` (default: unchanged), the metadata records
    ``metadata(records by name)`` (default: unchanged)."""
    reader = make_reader(io.BytesIO(data))
    summary = reader.get_summary()
    assert summary is not None, "rewritten() takes a finished file"
    records = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    out = io.BytesIO()
    writer = Writer(out, compression=CompressionType.ZSTD)
    writer.start(profile=MCAP_PROFILE, library="gplab")
    for name, values in (metadata(records) if metadata is not None else records).items():
        writer.add_metadata(name, values)
    schemas = {sid: writer.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
    channels = {cid: writer.register_channel(c.topic, c.message_encoding, schemas[c.schema_id])
                for cid, c in summary.channels.items()}
    for n, (_, channel, message) in enumerate(reader.iter_messages(log_time_order=False)):
        writer.add_message(channels[channel.id], data=message.data, sequence=message.sequence,
                           log_time=log_time(n, message) if log_time is not None else message.log_time,
                           publish_time=publish_time(n, message) if publish_time is not None else message.publish_time)
    writer.finish()  # type: ignore[no-untyped-call]
    return out.getvalue()


def legacy(data: bytes) -> bytes:
    """The file as the recorder wrote it before log times were on the wall clock: log time = publish time (sim
    time), no ``gplab.robot_card`` record."""
    return rewritten(data, log_time=lambda _, m: int(m.publish_time),
                     metadata=lambda records: {k: v for k, v in records.items() if k != CARD_NAME})
