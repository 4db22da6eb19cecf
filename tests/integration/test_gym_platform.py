"""The README's Gymnasium example through the real platform: an orchestrator, a ``--robot gym`` worker and a
learner as processes run ``examples/invertedpendulum-gym-bo.yaml`` (BO on InvertedPendulum-v5's own reward) to
its first success; each trial's cost is minus its return, the trial files hold the environment's episodes (the
same trial seed, the same episode) and the Rerun recording has the environment's MuJoCo geometry; a Pendulum-v1
experiment's recording has the environment's frames, drawn by the worker process."""

from __future__ import annotations

import io
import os
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from orchestrator.client.sdk import Lab
from orchestrator.telemetry.blueprint import FRAME, ROBOT
from orchestrator.telemetry.monitor import recording_files
from robots.cards import load_spec, parse_spec
from robots.registry import make_robot
from tests.helpers.procs import ROOT, ProcGroup, wait_ready
from tests.helpers.rrd import read_rows
from workers.recording import read_trial_mcap
from workers.sim.rollout import trial_generators

pytestmark = pytest.mark.integration

EXAMPLE = ROOT / "examples" / "invertedpendulum-gym-bo.yaml"


def test_the_gymnasium_example_runs_to_a_balanced_pole(tmp_path: Path, endpoint: str, group: ProcGroup) -> None:
    began, load = time.monotonic(), os.getloadavg()
    data = tmp_path / "data"
    group.orchestrator(endpoint, data)
    wait_ready(endpoint)
    group.worker(endpoint, "gym1", robot="gym")
    group.learner(endpoint)
    spec = load_spec(EXAMPLE)
    with Lab.connect(endpoint) as lab:
        exp = lab.submit(spec)
        final = exp.wait(timeout=150, poll_s=0.5)
        assert final.state == "done", group.logs()
        trials = exp.trials()
    results = [t.result for t in trials if t.result is not None]
    assert len(results) == len(trials) <= spec.budget.max_trials
    assert results[-1].success and not any(r.success for r in results[:-1])  # stop_on_success: the first one
    for r in results:  # cost: reward. InvertedPendulum pays 1 per step while the pole is up, 0 on the falling one
        assert r.failure_reason is None and r.steps <= 100
        assert r.total_cost == -(r.steps - (r.steps < 100))
        assert r.success == (r.steps == 100)
    # a trial file holds the environment's episode: the same trial seed and actions replay it exactly
    t = trials[-1]
    assert t.mcap_path is not None
    recorded = read_trial_mcap(data / t.mcap_path).trajectory
    robot = make_robot(spec.robot, spec.task)
    np.testing.assert_array_equal(robot.reset(trial_generators(t.spec.seed)[0]), recorded.states[0])
    replayed = [robot.step(a)[0] for a in recorded.actions]
    np.testing.assert_array_equal(replayed, recorded.states[1:])
    rows = read_rows(*recording_files(data, exp.id))
    assert any(p.startswith(f"/{ROBOT}/") for p in rows)  # the environment's MuJoCo geoms, from the worker
    print(f"gym example: {len(trials)} trials to success, {time.monotonic() - began:.1f} s, load {load}")


def test_a_pendulum_worker_streams_the_environments_frames(tmp_path: Path, endpoint: str, group: ProcGroup) -> None:
    data = tmp_path / "data"
    group.orchestrator(endpoint, data)
    wait_ready(endpoint)
    group.worker(endpoint, "gym1", robot="gym")
    group.learner(endpoint)
    spec = parse_spec("name: pendulum-frames\nrobot: {name: gym}\ntask: {name: swingup, duration_s: 1.0}\n"
                      "algorithm: {kind: random, bounds: [[-1, 1], [-1, 1], [-1, 1]], batch_size: 2}\n"
                      "budget: {max_trials: 2}\nseed: 1\n")
    with Lab.connect(endpoint) as lab:
        exp = lab.submit(spec)
        final = exp.wait(timeout=90, poll_s=0.5)
        assert final.state == "done", group.logs()
    rows = read_rows(*recording_files(data, exp.id))
    frames = [r for r in rows.get(f"/{FRAME}", []) if not r.static and r.values.get("EncodedImage:blob")]
    assert sorted({r.times["trial"] for r in frames}) == [0, 1] and len(frames) == 2 * 5  # 5 a second per trial
    picture = np.asarray(Image.open(io.BytesIO(bytes(frames[0].values["EncodedImage:blob"][0]))))
    assert picture.shape == (250, 250, 3) and len(np.unique(picture.reshape(-1, 3) // 32, axis=0)) > 1
