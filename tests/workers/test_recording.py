"""MCAP recording: round trip of a real rollout, the file as the mcap library sees it (wall-clock log times, sim-time
publish times, the robot's card), byte determinism for a given start, files from before wall-clock log times,
recovery."""

from __future__ import annotations

import base64
import io
import json
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from robots import cards
from robots.cards import RobotEntry, card_for, register_card, robot_names
from robots.user.cards import mjcf_card
from schemas.messages import Lease, RolloutJob, TrialResult
from schemas.records import (
    CARD_NAME,
    METADATA_NAME,
    STEP_TOPIC,
    SUMMARY_TOPIC,
    CardRecord,
    StepRecord,
    TrialMetadata,
    TrialSummaryRecord,
)
from schemas.robots import CartPoleConfig, MjcfRobotConfig
from schemas.specs import LinearPolicySpec, RandomPolicySpec, TaskConfig, TrialSpec
from schemas.trial_file import check_trial_file
from schemas.user_robots import sha256_text
from tests.helpers.trial_files import legacy, rewritten
from workers.recording import (
    Trajectory,
    TrialRecorder,
    metadata_for_job,
    read_trial_mcap,
    step_records,
    write_trial_mcap,
)
from workers.runtime import JobContext
from workers.sim.rollout import run_rollout
from workers.sim.service import rollout_handler

#: 2026-01-01T00:00:00Z in ns: a wall-clock start the tests pass in.
START_NS = 1_767_225_600 * 10**9


def make_job(noise: float = 0.02) -> RolloutJob:
    return RolloutJob(
        experiment_id="exp-7",
        trial_index=4,
        robot=CartPoleConfig(noise_std=noise),
        task=TaskConfig(name="swingup", duration_s=2.0),
        trial=TrialSpec(policy=RandomPolicySpec(), seed=123, iteration=1),
    )


@pytest.fixture(scope="module")
def recorded() -> tuple[RolloutJob, object, bytes]:
    job = make_job()
    traj = run_rollout(job)
    return job, traj, write_trial_mcap(job, traj)


def test_round_trip(recorded, tmp_path: Path) -> None:
    job, traj, data = recorded
    for source in (data, tmp_path / "4.mcap"):
        if isinstance(source, Path):
            source.write_bytes(data)
        back = read_trial_mcap(source)
        assert not back.recovered
        np.testing.assert_array_equal(back.trajectory.states, traj.states)  # float64 survives JSON exactly
        np.testing.assert_array_equal(back.trajectory.actions, traj.actions)
        np.testing.assert_array_equal(back.trajectory.costs, traj.costs)
        np.testing.assert_allclose(back.trajectory.times, traj.times)
        assert back.result == traj.result
        assert back.info is not None
        assert back.info.robot == job.robot and back.info.task == job.task and back.info.trial == job.trial
        assert back.info.experiment_id == "exp-7" and back.info.trial_index == 4
        assert back.metadata["schema_version"] == "1"


def test_file_as_the_mcap_library_reads_it(recorded) -> None:
    job, traj, data = recorded
    reader = make_reader(io.BytesIO(data))
    summary = reader.get_summary()
    assert summary is not None
    topics = {c.topic: c for c in summary.channels.values()}
    assert set(topics) == {STEP_TOPIC, SUMMARY_TOPIC}
    for channel in topics.values():
        assert channel.message_encoding == "json"
        schema = summary.schemas[channel.schema_id]
        assert schema.encoding == "jsonschema"
        assert json.loads(schema.data)["type"] == "object"
    assert json.loads(summary.schemas[topics[STEP_TOPIC].schema_id].data) == StepRecord.model_json_schema()

    steps = [(m.publish_time, json.loads(m.data)) for _, _, m in reader.iter_messages(topics=[STEP_TOPIC])]
    assert len(steps) == traj.steps + 1
    assert [t for t, _ in steps] == [round(k * 0.1 * 1e9) for k in range(traj.steps + 1)]  # sim time, ns
    assert steps[0][1]["cost"] is None and steps[-1][1]["action"] is None
    assert steps[3][1]["state"] == traj.states[3].tolist()

    (_, _, last), = reader.iter_messages(topics=[SUMMARY_TOPIC])
    assert last.publish_time == round(traj.steps * 0.1 * 1e9)
    assert last.log_time == traj.wall_start_ns + last.publish_time
    rec = TrialSummaryRecord.model_validate_json(last.data)
    assert rec.result == traj.result and rec.experiment_id == job.experiment_id

    (meta,) = [m for m in reader.iter_metadata() if m.name == METADATA_NAME]
    assert json.loads(meta.metadata["robot"]) == job.robot.model_dump(mode="json")
    assert json.loads(meta.metadata["trial"])["seed"] == 123
    assert meta.metadata["robot_name"] == "cartpole" and meta.metadata["task_name"] == "swingup"
    assert TrialMetadata.from_mcap(dict(meta.metadata)) == metadata_for_job(job)
    (card,) = [m for m in reader.iter_metadata() if m.name == CARD_NAME]
    assert set(card.metadata) == {"card"}  # a built-in robot: no model file, no hash
    assert json.loads(card.metadata["card"]) == card_for(job.robot).model_dump(mode="json")


def test_the_workers_file_has_wall_clock_log_times_and_sim_time_publish_times() -> None:
    """The file the sim worker sends (its handler, a real rollout): log times are dates within a minute of now, a
    control period apart; publish times are the steps' sim time; the card comes back with it."""
    job = make_job()
    lease = Lease(lease_id="l-1", job_id=1, attempt=1, ttl_s=5.0, job=job)
    before = time.time_ns()
    done = rollout_handler("w-1")(lease, JobContext(lease))
    assert done.outcome == "done" and done.mcap_b64 is not None
    data = base64.b64decode(done.mcap_b64)
    reader = make_reader(io.BytesIO(data))
    messages = [m for _, _, m in reader.iter_messages(log_time_order=False)]
    steps = [json.loads(m.data)["step"] for m in messages[:-1]]
    assert steps == list(range(len(messages) - 1)) and len(steps) == 21
    assert [m.publish_time for m in messages] == [round(k * 0.1 * 1e9) for k in [*steps, steps[-1]]]
    start = messages[0].log_time
    assert before <= start <= time.time_ns() and abs(start - time.time_ns()) < 60 * 10**9
    assert time.gmtime(start / 1e9).tm_year >= 2026
    assert [m.log_time - m.publish_time for m in messages] == [start] * len(messages)
    back = read_trial_mcap(data)
    assert back.wall_start_ns == start and back.trajectory.wall_start_ns == start
    assert back.card == card_for(job.robot) and back.model_sha256 is None
    np.testing.assert_allclose(back.trajectory.times, np.arange(21) * 0.1)  # the trajectory keeps sim time
    assert check_trial_file(data, done.result) == []


def test_the_same_trial_and_start_give_the_same_bytes(recorded) -> None:
    job, traj, data = recorded
    pinned = write_trial_mcap(job, traj, start_ns=START_NS)
    assert pinned == write_trial_mcap(job, traj, start_ns=START_NS)  # byte-deterministic for a given start
    assert data == write_trial_mcap(job, traj)  # the rollout's own stamp, again
    later = write_trial_mcap(job, traj, start_ns=START_NS + 10**9)
    assert later != pinned and abs(len(later) - len(pinned)) < 64  # only times differ (ZSTD: a few bytes either way)
    a, b = read_trial_mcap(pinned), read_trial_mcap(later)
    assert (a.wall_start_ns, b.wall_start_ns) == (START_NS, START_NS + 10**9)
    np.testing.assert_array_equal(a.trajectory.states, b.trajectory.states)
    np.testing.assert_array_equal(a.trajectory.times, b.trajectory.times)


def test_a_model_hash_is_recorded_with_the_card(recorded) -> None:
    job, traj, _ = recorded
    sha = "0123456789abcdef" * 4
    buffer = io.BytesIO()
    recorder = TrialRecorder(buffer, metadata_for_job(job), start_ns=START_NS,
                             card=CardRecord(card=card_for(job.robot), model_sha256=sha))
    for r in step_records(traj):
        recorder.add_step(r)
    recorder.finish()
    back = read_trial_mcap(buffer.getvalue())
    assert back.model_sha256 == sha and back.card == card_for(job.robot)
    assert back.card_record is not None and back.card_record.to_mcap()["model_sha256"] == sha


def test_an_mjcf_robots_file_records_its_card_and_the_models_hash() -> None:
    """A robot given as an MJCF file (the config's embedded pendulum model): the file holds the card its config
    gives and the SHA-256 of the model's text; the check refuses a card record with another hash."""
    ours = "mjcf" not in robot_names()  # the mjcf robot's entry, where the package does not list it yet
    if ours:
        register_card(RobotEntry("mjcf", MjcfRobotConfig, mjcf_card, "robots.user.mjcf:MjcfRobot"))
    try:
        config = MjcfRobotConfig()
        assert config.xml is not None and config.sha256 == sha256_text(config.xml)
        job = RolloutJob(experiment_id="own", trial_index=0, robot=config, task=TaskConfig(name="swingup",
                         duration_s=0.2), trial=TrialSpec(policy=RandomPolicySpec(), seed=0))
        rng = np.random.default_rng(0)
        costs = rng.random(4)
        result = TrialResult(total_cost=float(costs.sum()), success=False, steps=4, interaction_s=0.2)
        traj = Trajectory(states=rng.standard_normal((5, 2)), actions=rng.standard_normal((4, 1)), costs=costs,
                          times=np.arange(5) * 0.05, result=result, dt=0.05)
        data = write_trial_mcap(job, traj)
        back = read_trial_mcap(data)
        assert back.model_sha256 == config.sha256 and back.card == mjcf_card(config)
        assert back.card is not None and back.card.state_names == ("hinge", "hinge_dot")
        assert check_trial_file(data, result) == []
        other = rewritten(data, metadata=lambda r: r | {CARD_NAME: r[CARD_NAME] | {"model_sha256": "f" * 64}})
        assert check_trial_file(other, result) == [
            f"metadata {CARD_NAME}: model_sha256 {'f' * 64!r}, the robot config's model is {config.sha256!r}"]
    finally:
        if ours:
            cards.unregister_card("mjcf")


def test_a_file_from_before_wall_clock_log_times_still_reads(recorded) -> None:
    """Log time = sim time and no card record (what the recorder wrote before): the same trajectory, no wall
    start, no card, and the check accepts it (a store written before keeps its trials)."""
    job, traj, data = recorded
    old = legacy(data)
    reader = make_reader(io.BytesIO(old))
    assert all(m.log_time == m.publish_time for _, _, m in reader.iter_messages())
    assert [m.name for m in reader.iter_metadata()] == [METADATA_NAME]
    back = read_trial_mcap(old)
    assert not back.recovered and back.wall_start_ns is None and back.card is None and back.model_sha256 is None
    np.testing.assert_array_equal(back.trajectory.states, traj.states)
    assert back.result == traj.result and back.info == metadata_for_job(job)
    assert check_trial_file(old, traj.result) == []


def test_unfinished_file_is_recovered(recorded) -> None:
    job, traj, _ = recorded
    buffer = io.BytesIO()
    recorder = TrialRecorder(buffer, metadata_for_job(job), chunk_size=512)
    records = list(step_records(traj))
    for r in records[:12]:
        recorder.add_step(r)
    recorder.flush()  # the worker died here: no summary, no footer
    back = read_trial_mcap(buffer.getvalue())
    assert back.recovered and back.result is None
    assert back.info == metadata_for_job(job) and back.card == card_for(job.robot)
    assert back.wall_start_ns == recorder.start_ns
    np.testing.assert_array_equal(back.trajectory.states, traj.states[:12])
    np.testing.assert_array_equal(back.trajectory.actions, traj.actions[:11])
    np.testing.assert_array_equal(back.trajectory.costs, traj.costs[:11])

    # cut in the middle of a later record: the chunks before it are still read
    for r in records[12:]:
        recorder.add_step(r)
    recorder.flush()
    cut = buffer.getvalue()[:-7]
    back = read_trial_mcap(cut)
    assert back.recovered and back.trajectory.states.shape[0] >= 12
    np.testing.assert_array_equal(back.trajectory.states, traj.states[: back.trajectory.states.shape[0]])


def test_failed_and_empty_trials_record(tmp_path: Path) -> None:
    job = make_job(noise=0.0)
    job = job.model_copy(update={"trial": TrialSpec(policy=LinearPolicySpec(weights=[[0, 0, 0, 0]]), seed=1)})
    traj = run_rollout(job, should_stop=lambda: True)  # cancelled before the first step
    back = read_trial_mcap(write_trial_mcap(job, traj))
    t = back.trajectory
    assert t.states.shape == (1, 4) and t.actions.shape == (0, 1) and t.costs.shape == (0,) and t.cancelled
    assert back.result == traj.result and back.result.failure_reason == "cancelled"
    assert back.summary is not None and back.summary.cancelled


def test_garbage_is_not_a_trial() -> None:
    back = read_trial_mcap(b"not an mcap file at all")
    assert back.recovered and back.result is None and back.trajectory.states.shape[0] == 0
