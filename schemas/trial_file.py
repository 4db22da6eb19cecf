"""The check of a trial's MCAP file against the contract, shared by the orchestrator and the learner.

Where it sits: between step 4 of the loop (a sim worker sends a trial file with its completion) and step 5
(the learner reads it back). The orchestrator's file receiver runs :func:`check_trial_file` on every file
before it stores it, off the engine thread, and refuses a file with a reason; the learner's data loader
(``workers.learner.strategies.screening``) runs the same check on every file it fetches and quarantines a
trial whose file fails (a store written before this check). It lives in the contract because both sides
import it (the workers may not import the daemon side, the daemon side may not import the workers).

A file passes when it is a finished (indexed) MCAP file whose records are those of :mod:`schemas.records`:
the ``gplab`` metadata parses; every ``/trial/step`` record decodes as a :class:`~schemas.records.StepRecord`
(every number finite and within the caps of :mod:`schemas.magnitudes`); the steps are ``0..T``, each once,
with states of the metadata's state dimension, actions of its action dimension at ``k < T`` and none at
``T``, a cost at every ``k >= 1`` and none at ``0``; exactly one ``/trial/summary`` record whose trial is the
metadata's; and the records agree with the result the completion carries (the values the engine checked): the
summary's result is that result, ``T = result.steps`` and the step costs sum to ``result.total_cost``. The
bytes the chunks claim to decompress to are bounded before anything is decompressed
(:data:`MAX_UNCOMPRESSED_BYTES`).

A summary file (``record: summary`` in its metadata, ``ExperimentSpec.record``) holds ``/trial/sample`` records
instead of steps: it passes when its stride is the one of the task's step count
(:func:`~schemas.records.summary_stride`), its samples are exactly the states
:func:`~schemas.records.summary_steps` keeps of ``T = result.steps`` (each once, of the state dimension, at
``t = k dt``), and its one summary agrees as above (it has no step costs to sum).

Times. Every record's publish time is its simulated time (:func:`~schemas.records.sim_ns` of its ``t``; the
summary's is not before the last record's) and its log time is the file's one wall-clock start plus it: the
start is the same for every record, and lies in 2020-2100 (:data:`~schemas.records.MIN_WALL_START_NS`) or is 0
(a file written before log times were on the wall clock). So log times are monotonic dates and the intervals
are the simulation's. The ``gplab.robot_card`` record (:class:`~schemas.records.CardRecord`), where a file has
one (a file written before it was recorded has none), must parse and describe the metadata's robot: the same
state and action names and control period, and the model hash the robot config carries, if any.
"""

from __future__ import annotations

import io
import json
import math
from typing import Any

from mcap.reader import make_reader
from pydantic import ValidationError

from schemas.messages import TrialResult
from schemas.records import (
    CARD_NAME,
    MAX_WALL_START_NS,
    METADATA_NAME,
    MIN_WALL_START_NS,
    SAMPLE_TOPIC,
    STEP_TOPIC,
    SUMMARY_TOPIC,
    CardRecord,
    SampleRecord,
    StepRecord,
    TrialMetadata,
    TrialSummaryRecord,
    sim_ns,
    summary_steps,
    summary_stride,
)

#: Most bytes a trial file's chunks may decompress to (600 s at 1 ms is about 120 MB of step records).
MAX_UNCOMPRESSED_BYTES = 256 * 1024 * 1024
#: Most reasons one refusal lists (the first ones found).
MAX_REASONS = 8
#: Relative tolerance of the step costs' sum against ``result.total_cost`` (a float64 sum in another order).
COST_RTOL = 1e-9


def _where(err: dict[str, Any]) -> str:
    """A pydantic error's location as a field path: ``state[2]``, ``info.plan_ms``, ``result.total_cost``."""
    out = ""
    for part in err["loc"]:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "record"


def _invalid(what: str, e: ValidationError) -> str:
    """One reason naming the record and each offending field (the first three)."""
    errors = e.errors()
    fields = "; ".join(f"{_where(dict(err))}: {err['msg']}" for err in errors[:3])
    more = f" ({len(errors) - 3} more)" if len(errors) > 3 else ""
    return f"{what}: {fields}{more}"


def _step_number(payload: bytes) -> str:
    """The ``step`` a record claims, for the refusal of one that does not decode (``?`` if unreadable)."""
    try:
        value = json.loads(payload).get("step")
    except (ValueError, AttributeError):
        return "?"
    return str(value) if isinstance(value, int) else "?"


def check_trial_file(data: bytes, result: TrialResult | None, *, same_summary: bool = True) -> list[str]:
    """Check a trial file's records (see the module docstring).

    Args:
        data: The file's bytes.
        result: The result the completion carries (what the engine checks and stores), or ``None`` to check
            the file on its own (its records against its own summary).
        same_summary: Whether the file's summary must equal ``result`` (at the orchestrator). The learner
            checks a stored file against the stored result with ``False``: the step count and the cost
            sum must still agree with it, what it learns from.

    Returns:
        The reasons it is refused, each naming the record and the field (at most :data:`MAX_REASONS`);
        empty when the file passes.
    """
    try:
        reader = make_reader(io.BytesIO(data))
        summary = reader.get_summary()
    except Exception as e:
        return [f"not a readable MCAP file ({type(e).__name__}: {e})"]
    if summary is None:
        return ["not a finished MCAP file: it has no summary section (a trial file is sent once it is complete)"]
    claimed = sum(ci.uncompressed_size for ci in summary.chunk_indexes)
    if claimed > MAX_UNCOMPRESSED_BYTES:
        return [f"its chunks decompress to {claimed} bytes, more than the {MAX_UNCOMPRESSED_BYTES} a trial file may"]
    try:
        return _check_records(reader, result, same_summary)
    except Exception as e:  # a damaged chunk, a bad index: the file does not decode
        return [f"the file's records do not decode ({type(e).__name__}: {e})"]


def _check_records(reader: Any, result: TrialResult | None, same_summary: bool) -> list[str]:
    reasons: list[str] = []
    meta: TrialMetadata | None = None
    card: dict[str, str] | None = None
    for record in reader.iter_metadata():
        if record.name == METADATA_NAME:
            try:
                meta = TrialMetadata.from_mcap(dict(record.metadata))
            except ValidationError as e:
                return [_invalid(f"metadata {METADATA_NAME}", e)]
            except (KeyError, ValueError) as e:
                return [f"metadata {METADATA_NAME}: cannot be read ({type(e).__name__}: {e})"]
        elif record.name == CARD_NAME:
            card = dict(record.metadata)
    if meta is None:
        return [f"no {METADATA_NAME!r} metadata record (what the trial ran)"]
    if card is not None and (problem := _card_problem(meta, card)) is not None:
        return [problem]
    starts: set[int] = set()  # log time - publish time of every message: one wall-clock start per file
    last_ns = summary_ns = 0  # the latest publish time of a data record; the summary's may not be before it
    summary_file = meta.record == "summary"
    data_topic, data_model = (SAMPLE_TOPIC, SampleRecord) if summary_file else (STEP_TOPIC, StepRecord)
    records: dict[int, Any] = {}  # the data topic's records by step: samples of a summary file, else steps
    summaries: list[TrialSummaryRecord] = []
    for n, (_, channel, message) in enumerate(reader.iter_messages(log_time_order=False)):
        if len(reasons) >= MAX_REASONS:
            break
        starts.add(message.log_time - message.publish_time)
        if channel.topic == data_topic:
            try:
                record = data_model.model_validate_json(message.data)
            except ValidationError as e:
                reasons.append(_invalid(f"{data_topic} record {n} (step {_step_number(message.data)})", e))
                continue
            if record.step in records:
                reasons.append(f"{data_topic} record {n}: step {record.step} appears twice")
            records[record.step] = record
            if message.publish_time != sim_ns(record.t):
                reasons.append(f"{data_topic} record {n} (step {record.step}): publish time {message.publish_time} "
                               f"ns, its t is {record.t!r} s (publish times are sim time)")
            last_ns = max(last_ns, message.publish_time)
        elif channel.topic == SUMMARY_TOPIC:
            try:
                summaries.append(TrialSummaryRecord.model_validate_json(message.data))
            except ValidationError as e:
                reasons.append(_invalid(f"{SUMMARY_TOPIC} record {n}", e))
            summary_ns = message.publish_time
        else:
            reasons.append(f"record {n}: topic {channel.topic!r} is not one of a {meta.record} trial file's "
                           f"({data_topic}, {SUMMARY_TOPIC})")
    if summaries and summary_ns < last_ns:
        reasons.append(f"{SUMMARY_TOPIC}: publish time {summary_ns} ns, before the last record's ({last_ns} ns)")
    reasons += _start_problems(starts)
    if reasons:
        return reasons[:MAX_REASONS]
    if summary_file:
        return _check_samples(meta, records, summaries, result, same_summary)[:MAX_REASONS]
    return _check_consistency(meta, records, summaries, result, same_summary)[:MAX_REASONS]


def _start_problems(starts: set[int]) -> list[str]:
    """What is wrong with a file's wall-clock starts (log time minus publish time of each message)."""
    if len(starts) > 1:
        return [f"log times: {len(starts)} different wall-clock starts (log time - publish time), a file has one "
                f"(first {sorted(starts)[:2]})"]
    start = next(iter(starts), 0)
    if start != 0 and not MIN_WALL_START_NS <= start < MAX_WALL_START_NS:
        return [f"log times: the wall-clock start {start} ns is not a date in 2020-2100 (log time = the trial's "
                "wall-clock start + sim time)"]
    return []


def _card_problem(meta: TrialMetadata, raw: dict[str, str]) -> str | None:
    """Why the ``gplab.robot_card`` record does not describe the metadata's robot (``None``: it does)."""
    try:
        record = CardRecord.from_mcap(raw)
    except ValidationError as e:
        return _invalid(f"metadata {CARD_NAME}", e)
    except (KeyError, ValueError) as e:
        return f"metadata {CARD_NAME}: cannot be read ({type(e).__name__}: {e})"
    card = record.card
    if list(card.state_names) != meta.state_names or list(card.action_names) != meta.action_names:
        return (f"metadata {CARD_NAME}: the card's states {list(card.state_names)} and actions "
                f"{list(card.action_names)} are not the metadata's {meta.state_names} and {meta.action_names}")
    if not math.isclose(card.dt, meta.dt, rel_tol=1e-12):
        return f"metadata {CARD_NAME}: the card's dt {card.dt!r} is not the metadata's {meta.dt!r}"
    sha = getattr(meta.robot, "sha256", None)
    if sha is not None and record.model_sha256 != sha:
        return f"metadata {CARD_NAME}: model_sha256 {record.model_sha256!r}, the robot config's model is {sha!r}"
    return None


def _check_summary(meta: TrialMetadata, summaries: list[TrialSummaryRecord], result: TrialResult | None,
                   same_summary: bool) -> tuple[list[str], TrialResult | None]:
    """The one summary against the metadata and the completion's result; the result to check the rest by."""
    if len(summaries) != 1:
        return [f"{SUMMARY_TOPIC}: {len(summaries)} records, a finished trial file has exactly one"], None
    (summary,) = summaries
    reasons: list[str] = []
    if (summary.experiment_id, summary.trial_index) != (meta.experiment_id, meta.trial_index):
        reasons.append(f"{SUMMARY_TOPIC}: trial {summary.trial_index} of {summary.experiment_id}, the metadata says "
                       f"trial {meta.trial_index} of {meta.experiment_id}")
    if same_summary and result is not None and summary.result != result:
        reasons.append(f"{SUMMARY_TOPIC}.result differs from the completion's result")
    return reasons, result if result is not None else summary.result


def _check_samples(meta: TrialMetadata, samples: dict[int, SampleRecord], summaries: list[TrialSummaryRecord],
                   result: TrialResult | None, same_summary: bool) -> list[str]:
    """A summary file's samples against its metadata, its summary and the completion's result."""
    reasons, expected = _check_summary(meta, summaries, result, same_summary)
    if expected is None:
        return reasons
    if meta.stride != summary_stride(meta.steps):
        return [*reasons, f"metadata {METADATA_NAME}: stride {meta.stride}, a summary file of a {meta.steps}-step "
                          f"task has stride {summary_stride(meta.steps)}"]
    if expected.steps > meta.steps:
        return [*reasons, f"result.steps is {expected.steps}, more than the {meta.steps} the task asks for"]
    kept = summary_steps(expected.steps, meta.stride)
    if sorted(samples) != kept:
        return [*reasons, f"{SAMPLE_TOPIC}: the sampled steps must be {kept[:4]}...{kept[-1:]} (every "
                          f"{meta.stride}-th of {expected.steps} and the last), got {sorted(samples)[:6]}"]
    s_dim = len(meta.state_names)
    for k in kept:
        r, where = samples[k], f"{SAMPLE_TOPIC} step {k}"
        if len(r.state) != s_dim:
            reasons.append(f"{where}: state has {len(r.state)} entries, the robot has {s_dim}")
        if not math.isclose(r.t, k * meta.dt, rel_tol=1e-9, abs_tol=1e-9):
            reasons.append(f"{where}: t = {r.t!r}, expected {k} * dt = {k * meta.dt!r}")
    return reasons


def _check_consistency(meta: TrialMetadata, steps: dict[int, StepRecord], summaries: list[TrialSummaryRecord],
                       result: TrialResult | None, same_summary: bool) -> list[str]:
    """The steps against the metadata, the summary and the completion's result."""
    reasons, expected = _check_summary(meta, summaries, result, same_summary)
    if expected is None:
        return reasons
    last = len(steps) - 1
    if sorted(steps) != list(range(len(steps))):
        missing = sorted(set(range(max(steps, default=-1) + 1)) - set(steps))
        return [*reasons, f"{STEP_TOPIC}: steps must be 0..T each once; missing {missing[:5]}"]
    if last != expected.steps:
        reasons.append(f"{STEP_TOPIC}: the file holds {last} control step(s), result.steps is {expected.steps}")
    if last > meta.steps:
        reasons.append(f"{STEP_TOPIC}: {last} control step(s), more than the {meta.steps} the task asks for")
    s_dim, u_dim = len(meta.state_names), len(meta.action_names)
    for k in range(len(steps)):
        r = steps[k]
        where = f"{STEP_TOPIC} step {k}"
        if len(r.state) != s_dim:
            reasons.append(f"{where}: state has {len(r.state)} entries, the robot has {s_dim}")
        if k < last and (r.action is None or len(r.action) != u_dim):
            got = None if r.action is None else len(r.action)
            reasons.append(f"{where}: action must have {u_dim} entries, got {got}")
        if k == last and r.action is not None:
            reasons.append(f"{where}: the last step holds no action")
        if (k == 0) != (r.cost is None):
            reasons.append(f"{where}: cost must be {'absent at step 0' if k == 0 else 'present'}")
        if not math.isclose(r.t, k * meta.dt, rel_tol=1e-9, abs_tol=1e-9):
            reasons.append(f"{where}: t = {r.t!r}, expected {k} * dt = {k * meta.dt!r}")
        if len(reasons) >= MAX_REASONS:
            return reasons
    total = math.fsum(steps[k].cost or 0.0 for k in range(1, len(steps)))
    scale = math.fsum(abs(steps[k].cost or 0.0) for k in range(1, len(steps)))
    if abs(total - expected.total_cost) > COST_RTOL * max(1.0, scale):
        reasons.append(f"{STEP_TOPIC}: the step costs sum to {total!r}, result.total_cost is {expected.total_cost!r}")
    return reasons
