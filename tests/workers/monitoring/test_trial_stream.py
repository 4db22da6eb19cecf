"""A trial's stream to Rerun, live (the rollout hook) and replayed from its MCAP file: same data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from orchestrator.telemetry.blueprint import LABEL, ROBOT, action_path, state_path, step_cost_path, trial_color
from orchestrator.telemetry.monitor import Monitor, recording_files
from robots.cartpole.robot import CartPole
from schemas.messages import RolloutJob
from schemas.robots import CartPoleConfig
from schemas.specs import RandomPolicySpec, TaskConfig, TrialSpec
from tests.helpers.rrd import Row, read_rows, recording_ids, scalars
from tests.helpers.trial_files import legacy
from workers.monitoring.replay import main as replay_main
from workers.monitoring.replay import replay_trial
from workers.monitoring.sim import TrialStream
from workers.recording import Trajectory, write_trial_mcap
from workers.sim.rollout import run_rollout

NAMES = ("x", "x_dot", "theta", "theta_dot")


def job(index: int = 4, duration: float = 1.0) -> RolloutJob:
    return RolloutJob(experiment_id="exp-s", trial_index=index, robot=CartPoleConfig(),
                      task=TaskConfig(name="swingup", duration_s=duration),
                      trial=TrialSpec(policy=RandomPolicySpec(), seed=11))


def live(tmp_path: Path, j: RolloutJob) -> tuple[Trajectory, dict[str, list[Row]]]:
    m = Monitor("worker", tmp_path)
    stream = TrialStream(m, j.experiment_id, j.trial_index)
    traj = run_rollout(j, on_step=stream.on_step)
    stream.finish(initial_state=traj.states[0])
    m.close()
    return traj, read_rows(*recording_files(tmp_path, j.experiment_id))


def poses(rows: list[Row]) -> list[tuple[int, list[float], list[float]]]:
    return sorted((r.times["sim_time"], r.values["Transform3D:translation"][0], r.values["Transform3D:mat3x3"][0])
                  for r in rows if not r.static)


def _rgba(rgb: tuple[int, int, int]) -> int:
    r, g, b = rgb
    return (r << 24) | (g << 16) | (b << 8) | 0xFF


def ns(t: np.ndarray) -> list[int]:
    return [round(v * 1e9) for v in t]


def test_live_stream_holds_the_trajectory(tmp_path: Path) -> None:
    traj, rows = live(tmp_path, job())
    for i, name in enumerate(NAMES):
        pts = scalars(rows[f"/{state_path(name, 4, 'actual')}"], "sim_time")
        assert [t for t, _ in pts] == ns(traj.times)
        np.testing.assert_allclose([v for _, v in pts], traj.states[:, i])
    act = scalars(rows[f"/{action_path('force', 4)}"], "sim_time")
    assert [t for t, _ in act] == ns(traj.times[:-1])
    np.testing.assert_allclose([v for _, v in act], traj.actions[:, 0])
    cost = scalars(rows[f"/{step_cost_path(4)}"], "sim_time")
    assert [t for t, _ in cost] == ns(traj.times[1:])
    np.testing.assert_allclose([v for _, v in cost], traj.costs)
    assert all(r.times["trial"] == 4 for r in rows[f"/{step_cost_path(4)}"] if not r.static)
    assert len(poses(rows[f"/{ROBOT}/cart"])) == traj.steps  # every step after the start
    # the trial's colour on its real lines, and the 3-D view's label names it
    style = [r.values for r in rows[f"/{state_path('theta', 4, 'actual')}"] if r.static]
    assert style and style[0]["SeriesLines:colors"] == [_rgba(trial_color(4))], style
    label = [r.values for r in rows[f"/{LABEL}"] if r.static]
    assert label and label[-1]["Points3D:labels"] == ["trial 4"]


def test_replay_from_mcap_matches_the_live_stream(tmp_path: Path) -> None:
    j = job()
    traj, live_rows = live(tmp_path / "live", j)
    mcap = tmp_path / "4.mcap"
    mcap.write_bytes(write_trial_mcap(j, traj))
    out = tmp_path / "replay.rrd"
    m = Monitor("replay", file_for=lambda _e: out)
    replay_trial(mcap, m)
    m.close()
    assert recording_ids(out) == [("gplab", "exp-s")]
    rep = read_rows(out)
    assert set(live_rows) == set(rep)
    for path in live_rows:
        if path.startswith(f"/{ROBOT}/") and path != f"/{ROBOT}/rail":
            lp, rp = poses(live_rows[path]), poses(rep[path])
            assert [p[0] for p in rp][1:] == [p[0] for p in lp]  # the replay also has the start pose
            np.testing.assert_allclose([p[1] for p in rp][1:], [p[1] for p in lp], atol=1e-6)
            np.testing.assert_allclose([p[2] for p in rp][1:], [p[2] for p in lp], atol=1e-6)
        elif path.startswith(("/state", "/action", "/step_cost")):
            np.testing.assert_allclose(scalars(rep[path], "sim_time"), scalars(live_rows[path], "sim_time"))


def test_replay_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    j = job(index=2, duration=0.5)
    mcap = tmp_path / "2.mcap"
    data = write_trial_mcap(j, run_rollout(j), start_ns=1_767_225_600 * 10**9)  # 2026-01-01T00:00:00Z
    mcap.write_bytes(data)
    assert replay_main([str(mcap)]) == 0  # default: next to the MCAP file
    out = capsys.readouterr().out
    assert "replayed exp-s trial 2 (6 steps)" in out
    assert "ran 2026-01-01 00:00:00 UTC on cartpole (states x, x_dot, theta, theta_dot; actions force)\n" in out
    assert f"/{state_path('theta', 2, 'actual')}" in read_rows(tmp_path / "2.rrd")
    mcap.write_bytes(legacy(data))  # a file from before wall-clock log times and the card record
    assert replay_main([str(mcap)]) == 0
    assert ("ran an unknown time (a file from before wall-clock log times) on a robot whose card the file does "
            "not hold") in capsys.readouterr().out
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file")
    assert replay_main([str(tmp_path / "junk.mcap"), "--out", str(tmp_path / "x.rrd")]) == 2


def test_a_planner_s_plots_and_times_are_logged_live(tmp_path: Path) -> None:
    """The simulator's stream (MuJoCo bound) draws the plan against trial time and the wall at its value."""
    from orchestrator.telemetry.blueprint import plan_path, plan_time_path
    from orchestrator.telemetry.plans import Frame
    from workers.sim.policies import StepInfo

    m = Monitor("w", tmp_path)
    stream = TrialStream(m, "exp-plan", 2)
    stream.set_limits({"x": -0.7})
    robot = CartPole(CartPoleConfig(), TaskConfig(name="swingup", duration_s=0.5))
    robot.reset(np.random.default_rng(0))
    h = 4
    for k in range(3):
        means = np.tile([0.1 * k, 0.0, 1.0, 0.0], (h + 1, 1))
        stds = np.full((h + 1, 4), 0.05)
        stream.on_info(k, StepInfo({"plan_ms": 10.0 + k}, means, stds))
        obs, cost, _ = robot.step(np.zeros(1))
        stream.on_step(robot, k, obs, np.zeros(1), cost)
    stream.finish(robot.state)
    m.close()
    rows = read_rows(*recording_files(tmp_path, "exp-plan"))
    assert [v for _, v in scalars(rows[f"/{plan_time_path(2)}"], "sim_time")] == [10.0, 11.0, 12.0]
    strips = [r for r in rows[f"/{plan_path('x', 'mean')}"] if not r.static]
    assert [r.times["sim_time"] for r in strips] == [0, 100_000_000, 200_000_000]  # one plan per control step
    frame = Frame(0.5, -2.0, 2.0)  # the trial's length; the cart-pole's display range of x
    last = np.array(strips[-1].values["LineStrips2D:strips"][0])
    np.testing.assert_allclose(last[:, 0], 0.2 + 0.1 * np.arange(h + 1), atol=1e-6)  # from t_k on, in s
    np.testing.assert_allclose(frame.value(last[:, 1]), 0.2, atol=1e-6)
    limit = np.array([r for r in rows[f"/{plan_path('x', 'limit')}"] if not r.static][-1]
                     .values["LineStrips2D:strips"][0])
    np.testing.assert_allclose(frame.value(limit[:, 1]), -0.7, atol=1e-6)
    assert f"/{plan_path('theta', 'limit')}" not in rows  # only constrained dimensions get a line


def test_a_gpmpc_trial_replays_its_step_times_measured_state_and_wall(tmp_path: Path) -> None:
    """The trial file keeps the step scalars, not the plans: the replay draws the times per step and, in the
    plots, the state measured up to each step beside the wall."""
    import hashlib

    from orchestrator.telemetry.blueprint import PERIOD_PATH, plan_path, step_ms_path
    from orchestrator.telemetry.plans import Frame
    from schemas.gpmpc import GPMPCPolicySpec, ModelRef, StateConstraint

    j = job(index=5)
    traj = run_rollout(j)
    ref = ModelRef(iteration=1, sha256=hashlib.sha256(b"m").hexdigest(), size=1)
    policy = GPMPCPolicySpec(model=ref, horizon=5, cost_width=0.25,
                             constraints=[StateConstraint(coeffs=[-1.0, 0.0, 0.0, 0.0], upper=0.7)])
    gp = j.model_copy(update={"trial": TrialSpec(policy=policy, seed=11)})
    traj.step_info = [{"plan_ms": 20.0 + k, "latency_ms": 3.0 + k, "compute_ms": 40.0 + k, "feasible": 1.0}
                      for k in range(traj.steps)]
    m = Monitor("replay", tmp_path)
    replay_trial(write_trial_mcap(gp, traj), m)
    m.close()
    rows = read_rows(*recording_files(tmp_path, "exp-s"))
    at = ns(traj.times[:-1])
    for name, base in (("latency_ms", 3.0), ("compute_ms", 40.0), ("plan_ms", 20.0)):
        assert scalars(rows[f"/{step_ms_path(name, 5)}"], "sim_time") == [(t, base + k) for k, t in enumerate(at)]
    assert [v for _, v in scalars(rows[f"/{PERIOD_PATH}"], "sim_time")] == [100.0, 100.0]
    frame = Frame(1.0, -2.0, 2.0)
    wall = [r for r in rows[f"/{plan_path('x', 'limit')}"] if not r.static]
    assert len(wall) == traj.steps
    np.testing.assert_allclose(frame.value(np.array(wall[0].values["LineStrips2D:strips"][0])[:, 1]), -0.7, atol=1e-6)
    measured = [r for r in rows[f"/{plan_path('x', 'measured')}"] if not r.static]
    last = np.array(max(measured, key=lambda r: r.times["sim_time"]).values["LineStrips2D:strips"][0])
    np.testing.assert_allclose(last[:, 0], traj.times[:-1], atol=1e-6)
    np.testing.assert_allclose(frame.value(last[:, 1]), traj.states[:-1, 0], atol=1e-5)
    assert not [r for r in rows.get(f"/{plan_path('x', 'mean')}", []) if not r.static]  # no plans in the file


def test_the_telemetry_stream_alone_logs_the_named_states_without_geometry(tmp_path: Path) -> None:
    from orchestrator.telemetry.trial import TrialStream as PlainStream

    j = job(index=2)
    m = Monitor("worker", tmp_path)
    stream = PlainStream(m, j.experiment_id, j.trial_index)
    traj = run_rollout(j, on_step=stream.on_step)
    stream.finish(initial_state=traj.states[0])
    m.close()
    assert not stream.failed and stream.scene is None
    assert stream.state_names == NAMES and stream.action_names == ("force",)
    rows = read_rows(*recording_files(tmp_path, j.experiment_id))
    for i, name in enumerate(NAMES):
        np.testing.assert_allclose([v for _, v in scalars(rows[f"/{state_path(name, 2, 'actual')}"], "sim_time")],
                                   traj.states[:, i])
    assert not any(path.startswith(f"/{ROBOT}/") for path in rows)  # no MuJoCo geoms: nothing drawn in 3-D
