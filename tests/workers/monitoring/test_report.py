"""``gplab report``: PNG plots whose drawn data equal the records, and a markdown summary."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from robots.cards import card_for
from schemas.gpmpc import GPMPCPolicySpec, ModelRef
from schemas.messages import ExperimentStatus, Proposal, RolloutJob, TrialRecord, TrialResult
from schemas.predictions import BOPredictions, BOSlices, PolicyPrediction
from schemas.robots import CartPoleConfig
from schemas.specs import LinearPolicySpec, TaskConfig, TrialSpec
from workers.monitoring.report import build_report, cost_figure, lines_of
from workers.recording import Trajectory, read_trial_mcap, write_trial_mcap
from workers.sim.rollout import run_rollout


def trials_and_files() -> tuple[list[TrialRecord], dict[int, bytes]]:
    records, files = [], {}
    for i, gain in enumerate([0.0, 1.0, 2.0, 3.0]):
        spec = TrialSpec(policy=LinearPolicySpec(weights=[[gain, 0.5, 20.0 + gain, 2.0]]), seed=i,
                         iteration=0 if i < 2 else 1)
        job = RolloutJob(experiment_id="rep", trial_index=i, robot=CartPoleConfig(),
                         task=TaskConfig(name="balance", duration_s=1.0), trial=spec)
        traj = run_rollout(job)
        state = "failed" if i == 3 else "done"
        records.append(TrialRecord(index=i, state=state, spec=spec, result=traj.result if i < 3 else None))
        files[i] = write_trial_mcap(job, traj)
    return records, files


def status(trials: list[TrialRecord]) -> ExperimentStatus:
    costs = [(t.result.total_cost, t.index) for t in trials if t.result]
    return ExperimentStatus(experiment_id="rep", name="rep", state="done", robot="cartpole", algorithm="bo",
                            trials_done=3, trials_failed=1, trials_running=0, trials_queued=0, max_trials=4,
                            iteration=2, best_cost=min(costs)[0], best_trial=min(costs)[1], created_at=0.0)


def prediction(steps: int = 10) -> PolicyPrediction:
    t = np.arange(steps + 1)[:, None] * 0.1
    return PolicyPrediction(means=np.hstack([t, t, np.pi + t, t]).tolist(), stds=(0.1 + t * np.ones(4)).tolist(),
                            expected_costs=[0.5] * steps, dt=0.1, state_names=["x", "x_dot", "theta", "theta_dot"])


def slices() -> BOSlices:
    x = np.linspace(-1, 1, 5)
    dim = {"low": -1.0, "high": 1.0, "x": x.tolist(), "mean_cost": (x**2).tolist(), "std_cost": [0.1] * 5,
           "acquisition": (-(x**2)).tolist()}
    return BOSlices.model_validate({"incumbent": [0.0, 0.0], "incumbent_mean_cost": 0.0, "points": 5,
                                    "dims": [{"index": 0, **dim}, {"index": 1, **dim}]})


def test_report_matches_the_records(tmp_path: Path) -> None:
    trials, files = trials_and_files()
    proposals = [Proposal(iteration=0, trials=[]),
                 Proposal(iteration=1, trials=[], predictions=prediction()),
                 Proposal(iteration=1, trials=[], predictions=BOPredictions(candidates=[], slices=slices()))]
    rep = build_report(status(trials), trials, proposals, files.__getitem__, tmp_path)
    for name in ("cost", "best_so_far", "prediction", "bo_slices"):
        png = tmp_path / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    data = json.loads((tmp_path / "report.json").read_text())
    assert data == json.loads(json.dumps(rep.data))
    done = [t for t in trials if t.result]
    cost = next(line for line in data["cost"] if line["label"] == "total cost")
    assert cost["x"] == [t.index for t in done] and cost["y"] == [t.result.total_cost for t in done if t.result]
    failed = next(line for line in data["cost"] if line["label"] == "failed")
    assert failed["x"] == [3]
    best = next(line for line in data["best_so_far"] if line["label"] == "best so far")
    assert best["y"] == list(np.minimum.accumulate(cost["y"])) and best["x"] == [1, 2, 3]
    # the latest proposal with a predicted trajectory is iteration 1; its first trial is trial 2
    assert data["prediction_trial"] == 2
    td = read_trial_mcap(files[2]).trajectory
    pred = prediction()
    for i in range(4):
        lines = {line["label"]: line for line in data["prediction"] if line["axes"] == i}
        np.testing.assert_allclose(lines["actual"]["y"], td.states[:, i])
        np.testing.assert_allclose(lines["predicted mean"]["y"], np.array(pred.means)[:, i])
        assert all(u > m > lo for u, m, lo in zip(lines["mean + 2σ"]["y"], lines["predicted mean"]["y"],
                                                   lines["mean − 2σ"]["y"], strict=True))
    md = (tmp_path / "summary.md").read_text()
    assert "# gplab report: rep" in md and "![cost](cost.png)" in md and "| 3 | 1 | failed | - |  |" in md
    # the robot as the files recorded it, and when the finished trials ran (their files' wall-clock starts)
    assert data["robot_card"] == card_for(CartPoleConfig()).model_dump(mode="json") and data["model_sha256"] is None
    assert ("- **robot card** (recorded): cartpole, states x, x_dot, theta, theta_dot; actions force; dt 0.1 s\n"
            in md)
    starts = [read_trial_mcap(files[t.index]).wall_start_ns for t in done]
    assert all(s is not None and abs(s - time.time_ns()) < 60 * 10**9 for s in starts), starts
    day = [time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(s / 1e9)) for s in (min(starts), max(starts))]
    assert f"- **ran**: trials started {day[0]} to {day[1]} (wall clock)\n" in md


def test_report_without_predictions(tmp_path: Path) -> None:
    trials, files = trials_and_files()
    rep = build_report(status(trials), trials[:2], [], files.__getitem__, tmp_path)
    assert {p.name for p in rep.files} == {"cost.png", "best_so_far.png", "success.png", "report.json", "summary.md"}
    assert lines_of(cost_figure([]))[0]["x"] == []


UP, DOWN = [0.0, 0.0, np.pi, 0.0], [0.0, 0.0, 0.0, 0.0]  # the pole upright (tip on target) and hanging
#: Per trial, which of its 30 reached states are upright (steps ``[a, b)``), whether it hit the wall, and
#: what the lab's criterion (the last 10 steps) and the paper's (any 10 consecutive) make of it.
MADE = [((20, 30), False, True, True),    # upright at the end: both
        ((5, 15), False, False, True),    # ten upright steps mid-trial, then fallen: the paper's only
        ((5, 14), False, False, False),   # nine: neither
        ((18, 30), True, False, False),   # upright at the end but it hit the wall: neither
        ((0, 0), False, False, False)]    # never


def made_trials() -> tuple[list[TrialRecord], dict[int, bytes], list[float]]:
    """Hand-made GP-MPC trials (states chosen per :data:`MADE`) with latency and compute per step."""
    records, files, latencies = [], {}, []
    ref = ModelRef(iteration=0, sha256="0" * 64, size=1)
    for i, ((a, b), hit, _, _) in enumerate(MADE):
        reached = np.array([UP if a <= k < b else DOWN for k in range(30)])
        states = np.vstack([DOWN, reached])
        lab = not hit and bool(np.all(np.arange(20, 30) >= a) and b >= 30)
        result = TrialResult(total_cost=30.0 - (b - a), success=lab, steps=30, interaction_s=3.0, violated=hit,
                             violation_step=30 if hit else None)
        info = [{"plan_ms": 30.0 + k, "latency_ms": float(i * 30 + k), "compute_ms": 60.0 + k} for k in range(30)]
        latencies += [d["latency_ms"] for d in info]
        spec = TrialSpec(policy=GPMPCPolicySpec(model=ref, horizon=10, cost_width=0.25), seed=i, iteration=1)
        job = RolloutJob(experiment_id="rep", trial_index=i, robot=CartPoleConfig(),
                         task=TaskConfig(name="swingup", duration_s=3.0), trial=spec)
        traj = Trajectory(states=states, actions=np.zeros((30, 1)), costs=np.ones(30), times=np.arange(31) * 0.1,
                          result=result, dt=0.1, state_names=("x", "x_dot", "theta", "theta_dot"), step_info=info)
        records.append(TrialRecord(index=i, state="done", spec=spec, result=result))
        files[i] = write_trial_mcap(job, traj)
    return records, files, latencies


def test_success_per_trial_by_both_criteria_and_the_time_per_step(tmp_path: Path) -> None:
    trials, files, latencies = made_trials()
    assert [t.result.success for t in trials if t.result] == [lab for *_, lab, _ in MADE]
    rep = build_report(status(trials), trials, [], files.__getitem__, tmp_path)
    data = json.loads((tmp_path / "report.json").read_text())
    assert [(d["trial"], d["lab"], d["paper"], d["violated"]) for d in data["success_by_trial"]] == [
        (i, lab, paper, hit) for i, (_, hit, lab, paper) in enumerate(MADE)]
    lines = {line["label"]: line for line in data["success"]}  # what the figure draws
    lab = lines["lab: each trial"]
    assert lab["x"] == [0, 1, 2, 3, 4] and lab["y"] == [1.0, 0.0, 0.0, 0.0, 0.0]
    assert lines["paper: each trial"]["y"] == [1.0, 1.0, 0.0, 0.0, 0.0]
    assert lines["paper: success (2 of 5)"]["x"] == [0, 1] and lines["violation (1)"]["x"] == [3]
    assert sorted(latencies) == list(range(150))  # 0 .. 149 ms once each: nearest-rank p_q is ceil(1.5 q) - 1
    assert data["step_ms"]["latency_ms"] == {"n": 150, "p50": 74.0, "p95": 142.0, "p99": 148.0, "max": 149.0}
    assert data["step_ms"]["compute_ms"]["p50"] == 60.0 + 74 // 5  # 60 .. 89 ms, five times each
    md = (tmp_path / "summary.md").read_text()
    assert "1 of 5 by the lab's criterion (the last 10 steps), 2 of 5 by the paper's (any 10 consecutive)" in md
    assert "| latency_ms | 150 | 74.0 | 142.0 | 148.0 | 149.0 |" in md
    assert "| 1 | 1 | done | 20 | no |  | yes |" in md  # the table's paper column
    assert "![success](success.png)" in md and rep.files


def test_no_step_times_without_gpmpc(tmp_path: Path) -> None:
    trials, files = trials_and_files()
    rep = build_report(status(trials), trials, [], files.__getitem__, tmp_path)
    assert rep.data["step_ms"] == {} and "GP-MPC per control step" not in (tmp_path / "summary.md").read_text()
    assert [d["lab"] for d in rep.data["success_by_trial"]] == [t.result.success for t in trials if t.result]
