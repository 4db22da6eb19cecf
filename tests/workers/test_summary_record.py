"""``record: summary`` trial files: a real biped walk trial written both ways through the sim worker's handler, read
back (result, descriptor, sampled states at their steps), the summary file far smaller; the spec refusals."""

from __future__ import annotations

import base64
import io
import itertools
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from pydantic import ValidationError

from robots.biped.gait import REFERENCE_GAIT
from schemas.messages import Lease, RolloutJob, TrialResult
from schemas.records import MAX_SUMMARY_STATES, METADATA_NAME, TrialSummaryRecord, summary_steps, summary_stride
from schemas.robots import CartPoleConfig
from schemas.specs import ExperimentSpec, RandomPolicySpec, TaskConfig, TrialSpec, load_spec
from schemas.trial_file import check_trial_file
from workers.recording import (
    Trajectory,
    TrialRecorder,
    metadata_for_job,
    read_trial_mcap,
    sample_records,
    write_trial_mcap,
)
from workers.runtime import JobContext
from workers.sim.service import rollout_handler

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def _trial(mode: str, duration_s: float = 5.0) -> tuple[RolloutJob, bytes]:
    job = RolloutJob.model_validate(dict(
        experiment_id="map", trial_index=3, robot=dict(name="biped"), task=dict(name="walk", duration_s=duration_s),
        trial=dict(policy=dict(kind="gait", params=list(REFERENCE_GAIT)), seed=5), record_mode=mode))
    done = rollout_handler("w-1")(Lease(lease_id="l-1", job_id=1, attempt=1, ttl_s=5.0, job=job),
                                  JobContext(Lease(lease_id="l-1", job_id=1, attempt=1, ttl_s=5.0, job=job)))
    assert done.outcome == "done" and done.mcap_b64 is not None and done.result is not None
    return job, base64.b64decode(done.mcap_b64)


def test_summary_steps_are_bounded_and_keep_both_ends() -> None:
    for steps in (0, 1, 99, 100, 101, 250, 1000, 12345):
        kept = summary_steps(steps)
        assert kept[0] == 0 and kept[-1] == steps and len(kept) <= MAX_SUMMARY_STATES
        assert kept == sorted(set(kept))
        assert all(b - a == summary_stride(steps) for a, b in itertools.pairwise(kept[:-1]))
    assert summary_steps(25) == list(range(26)) and summary_stride(26) == 2 and summary_steps(250)[1] == 10
    with pytest.raises(ValueError, match="step count"):
        summary_stride(-1)


def test_a_biped_summary_file_holds_the_result_descriptor_and_sampled_states() -> None:
    _, full = _trial("steps")
    job, small = _trial("summary")
    steps_rec, summ = read_trial_mcap(full), read_trial_mcap(small)
    assert steps_rec.record == "steps" and "record" not in steps_rec.metadata  # a steps file is as it always was
    assert summ.record == "summary" and summ.info is not None and summ.info.record == "summary"
    assert summ.result == steps_rec.result and summ.result is not None and summ.result.descriptor is not None
    assert len(summ.result.descriptor) == 2
    n = steps_rec.trajectory.steps
    kept = summary_steps(n)
    assert summ.info.stride == summary_stride(n) and n > MAX_SUMMARY_STATES
    traj = summ.trajectory
    assert traj.states.shape == (len(kept), steps_rec.trajectory.states.shape[1])
    np.testing.assert_array_equal(traj.states, steps_rec.trajectory.states[kept])
    np.testing.assert_allclose(traj.times, np.asarray(kept) * steps_rec.trajectory.dt)
    assert traj.actions.shape == (0, 4) and traj.costs.shape == (0,) and traj.step_info is None
    assert summ.info.robot == job.robot and not summ.recovered
    assert len(small) * 4 < len(full), (len(small), len(full))  # 5 s: about 10 kB against 60 kB


def test_a_summary_file_cut_short_recovers_its_samples() -> None:
    _, small = _trial("summary", duration_s=2.0)
    whole = read_trial_mcap(small)
    summary = make_reader(io.BytesIO(small)).get_summary()
    assert summary is not None and len(summary.chunk_indexes) == 1
    end = summary.chunk_indexes[0].chunk_start_offset + summary.chunk_indexes[0].chunk_length
    cut = read_trial_mcap(small[:end])  # the one chunk survives, the summary section does not
    assert cut.recovered and cut.record == "summary" and cut.info == whole.info
    np.testing.assert_array_equal(cut.trajectory.states, whole.trajectory.states)
    assert read_trial_mcap(small[:200]).trajectory.states.shape[0] == 0  # only the metadata: no state


def test_a_summary_file_with_a_wrong_state_length_is_refused() -> None:
    _, small = _trial("summary", duration_s=1.0)
    meta = dict(read_trial_mcap(small).metadata)
    buf = io.BytesIO()
    w = Writer(buf, compression=CompressionType.NONE)
    w.start(profile="gplab", library="test")
    w.add_metadata(METADATA_NAME, meta)
    sid = w.register_schema("s", "jsonschema", b"{}")
    ch = w.register_channel("/trial/sample", "json", sid)
    w.add_message(ch, log_time=0, publish_time=0, data=b'{"step": 0, "t": 0.0, "state": [1.0, 2.0]}')
    w.finish()  # type: ignore[no-untyped-call]
    with pytest.raises(ValueError, match="sampled states must each have"):
        read_trial_mcap(buf.getvalue())


def _spec(kind: dict[str, object], record: str) -> dict[str, object]:
    return dict(name="s", robot=dict(name="cartpole"), task=dict(name="swingup"), algorithm=kind, record=record)


@pytest.mark.parametrize("kind", ["pilco", "gpmpc"])
def test_strategies_that_learn_from_steps_refuse_a_summary_record(kind: str) -> None:
    with pytest.raises(ValidationError, match=f"record 'summary' keeps no steps, but algorithm '{kind}'"):
        ExperimentSpec.model_validate(_spec({"kind": kind}, "summary"))
    assert ExperimentSpec.model_validate(_spec({"kind": kind}, "steps")).record == "steps"


def test_the_default_record_is_steps_and_result_strategies_take_a_summary() -> None:
    spec = load_spec(EXAMPLES / "biped-map-elites.yaml")
    assert spec.record == "steps" and load_spec(EXAMPLES / "biped-bo-gait.yaml").record == "steps"
    data = spec.model_dump(mode="json")
    assert ExperimentSpec.model_validate(data | {"record": "summary"}).record == "summary"
    random = _spec({"kind": "random", "bounds": [[-1.0, 1.0]] * 4}, "summary")
    assert ExperimentSpec.model_validate(random).record == "summary"
    with pytest.raises(ValidationError, match="record"):
        ExperimentSpec.model_validate(data | {"record": "every"})


def _synthetic(steps: int, task_steps: int, stride: int | None = None) -> tuple[TrialResult, bytes]:
    """A cart-pole summary file of a ``steps``-step trial of a ``task_steps``-step task (dt 0.01)."""
    rng = np.random.default_rng(steps)
    result = TrialResult(total_cost=1.5, success=False, steps=steps, interaction_s=steps * 0.01)
    traj = Trajectory(states=rng.standard_normal((steps + 1, 4)), actions=rng.standard_normal((steps, 1)),
                      costs=rng.random(steps), times=np.arange(steps + 1) * 0.01, result=result, dt=0.01)
    job = RolloutJob(experiment_id="exp-s", trial_index=2, robot=CartPoleConfig(dt=0.01),
                     task=TaskConfig(name="balance", duration_s=task_steps * 0.01),
                     trial=TrialSpec(policy=RandomPolicySpec(), seed=0), record_mode="summary")
    if stride is None:
        return result, write_trial_mcap(job, traj)
    buf = io.BytesIO()
    rec = TrialRecorder(buf, metadata_for_job(job).model_copy(update={"stride": stride}))
    for sample in sample_records(traj, stride):
        rec.add_sample(sample)
    rec.add_summary(TrialSummaryRecord(experiment_id="exp-s", trial_index=2, result=result), steps * 0.01)
    rec.finish()
    return result, buf.getvalue()


def test_the_trial_file_check_passes_summary_files_and_a_trial_that_ended_early() -> None:
    _, small = _trial("summary")
    recorded = read_trial_mcap(small)
    assert recorded.result is not None and check_trial_file(small, recorded.result) == []
    result, early = _synthetic(steps=37, task_steps=500)  # a fall at step 37 of 500: stride 20, states 0..20, 37
    assert check_trial_file(early, result) == [] and check_trial_file(early, None) == []
    np.testing.assert_allclose(read_trial_mcap(early).trajectory.times, [0.0, 0.2, 0.37])


def test_the_trial_file_check_refuses_a_summary_file_that_disagrees() -> None:
    result, data = _synthetic(steps=100, task_steps=100)
    longer = result.model_copy(update={"steps": 90})
    assert any("the sampled steps must be" in r for r in check_trial_file(data, longer, same_summary=False))
    _, wrong_stride = _synthetic(steps=100, task_steps=100, stride=1)  # every state: beyond the summary's bound
    assert any("stride 1, a summary file of a 100-step task has stride 4" in r
               for r in check_trial_file(wrong_stride, result))
    _, steps_file = _trial("steps", duration_s=1.0)
    meta = read_trial_mcap(steps_file).metadata
    buf = io.BytesIO()
    w = Writer(buf, compression=CompressionType.NONE)
    w.start(profile="gplab", library="test")
    w.add_metadata(METADATA_NAME, {**meta, "record": "summary", "stride": "2"})
    ch = w.register_channel("/trial/step", "json", w.register_schema("s", "jsonschema", b"{}"))
    w.add_message(ch, log_time=0, publish_time=0, data=b'{"step": 0, "t": 0.0, "state": [0.0]}')
    w.finish()  # type: ignore[no-untyped-call]
    assert any("is not one of a summary trial file's (/trial/sample" in r
               for r in check_trial_file(buf.getvalue(), None))
