"""A Gymnasium environment without MuJoCo geometry in Rerun: its rgb_array frames as JPEG images on the trial's
timelines (read back from the recording and decoded), a MuJoCo environment's geometry instead, and the blueprint's
robot view on the frames."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
import rerun.blueprint as rrb
from PIL import Image

from orchestrator.telemetry.blueprint import FRAME, ROBOT, SIM_TIME, default_blueprint
from orchestrator.telemetry.monitor import Monitor, recording_files
from orchestrator.telemetry.trial import MAX_FRAME_PX
from robots.user.gym_facts import complete_config
from schemas.messages import RolloutJob
from schemas.specs import RandomPolicySpec, TaskConfig, TrialSpec, parse_spec
from schemas.user_robots import GymRobotConfig
from tests.helpers.blueprint_check import empty_views, walk
from tests.helpers.gym_envs import register_point
from tests.helpers.rrd import read_rows
from workers.monitoring.sim import TrialStream
from workers.sim.rollout import run_rollout


def streamed(tmp_path: Path, robot: GymRobotConfig, task: str, duration: float, **kw: float) -> dict:
    job = RolloutJob(experiment_id="e", trial_index=2, robot=robot, task=TaskConfig(name=task, duration_s=duration),
                     trial=TrialSpec(policy=RandomPolicySpec(), seed=1))
    monitor = Monitor("worker", tmp_path)
    stream = TrialStream(monitor, "e", 2, **kw)
    traj = run_rollout(job, on_step=stream.on_step)
    stream.finish(initial_state=traj.states[0])
    monitor.close()
    assert not stream.failed
    return read_rows(*recording_files(tmp_path, "e"))


def test_pendulum_frames_are_logged_as_images(tmp_path: Path) -> None:
    rows = streamed(tmp_path, complete_config(GymRobotConfig()), "swingup", 2.0)
    frames = [r for r in rows[f"/{FRAME}"] if not r.static and r.values.get("EncodedImage:blob")]
    # one picture every 0.2 s of sim time (the default), from the first step (t = 0.05 s) on
    times = [r.times[SIM_TIME] / 1e9 for r in frames]
    np.testing.assert_allclose(times, 0.05 + 0.2 * np.arange(10), atol=1e-9)
    assert all(r.times["trial"] == 2 and r.values["EncodedImage:media_type"] == ["image/jpeg"] for r in frames)
    pictures = [np.asarray(Image.open(io.BytesIO(bytes(r.values["EncodedImage:blob"][0])))) for r in frames]
    assert all(p.shape == (250, 250, 3) and max(p.shape) <= MAX_FRAME_PX for p in pictures)  # 500 px halved
    assert all(len(np.unique(p.reshape(-1, 3) // 32, axis=0)) > 1 for p in pictures)  # a drawing, not a blank
    assert any(not np.array_equal(pictures[0], p) for p in pictures[1:])  # the pendulum moves
    assert not any(p.startswith(f"/{ROBOT}/") for p in rows)  # no geometry: it has none


def test_a_drawn_picture_is_where_the_state_says(tmp_path: Path) -> None:
    env_id = register_point("drawn")
    rows = streamed(tmp_path, complete_config(GymRobotConfig(env_id=env_id)), "task", 0.5, frame_every_s=0.1)
    frames = [r for r in rows[f"/{FRAME}"] if not r.static]
    assert len(frames) == 5  # dt 0.05 (render_fps 20), a picture every 0.1 s over 0.5 s
    states = {r.times[SIM_TIME]: r.values["Scalars:scalars"][0] for r in rows["/state/obs_0/trial_0002_actual"]
              if not r.static}
    for r in frames:
        img = np.asarray(Image.open(io.BytesIO(bytes(r.values["EncodedImage:blob"][0]))))
        red = np.argwhere((img[..., 0] > 150) & (img[..., 1] < 100))
        assert img.shape == (32, 32, 3) and len(red)
        row = int(np.clip((states[r.times[SIM_TIME]] + 1.0) * 16, 2, 29))  # the helper's square on obs_0
        assert row - 2 <= red[:, 0].mean() <= row + 1


def test_a_mujoco_environment_streams_geometry_not_frames(tmp_path: Path) -> None:
    rows = streamed(tmp_path, complete_config(GymRobotConfig(env_id="InvertedPendulum-v5")), "task", 0.4)
    assert f"/{FRAME}" not in rows
    assert any(p.startswith(f"/{ROBOT}/") and any(not r.static for r in rs) for p, rs in rows.items())


@pytest.mark.parametrize(("robot", "view"), [("{name: gym}", rrb.Spatial2DView),
                                            ("{name: gym, env_id: InvertedPendulum-v5}", rrb.Spatial3DView)])
def test_the_robot_view_shows_what_is_streamed(tmp_path: Path, robot: str, view: type) -> None:
    spec = parse_spec(f"name: g\nrobot: {robot}\ntask: {{name: {'swingup' if 'Inv' not in robot else 'task'}}}\n"
                      "algorithm: {kind: bo, bounds: [[-1, 1], [-1, 1], [-1, 1], [-1, 1]]}\n")
    cfg = complete_config(GymRobotConfig.model_validate(spec.robot.model_dump()))
    spec = spec.model_copy(update={"robot": cfg})
    bp = default_blueprint(spec)
    first = next(v for _, v in walk(bp.root_container))  # type: ignore[arg-type]
    assert isinstance(first, view) and str(first.name).startswith("robot")
    rows = streamed(tmp_path, cfg, spec.task.name, 0.5)
    assert not [e for e in empty_views(bp, rows, SIM_TIME) if e.startswith("per step (sim_time) / robot")]
