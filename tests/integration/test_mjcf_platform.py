"""A lab's own MJCF robot through the real platform: an orchestrator, a ``--robot mjcf`` worker and a learner as
processes run PILCO on a robot card and a model file this test writes in a folder outside the package, and then the
README's MJCF example (``examples/double-pendulum-pilco.yaml``: its robot and task, a token PILCO budget).

The worker runs in the checkout, not beside the spec, and the file is deleted once the spec is submitted: the job
carries the model's text (hash-checked), so the worker never reads the file. The trial files record the model and
its hash; the same trial seed and actions replay a recorded trial exactly on a robot built from the spec; the
Rerun recording has the model's geometry (capsules, a box, a sphere) from the worker.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest

from orchestrator.client.sdk import Lab
from orchestrator.telemetry.blueprint import ROBOT
from orchestrator.telemetry.monitor import recording_files
from robots.cards import load_spec
from robots.registry import make_robot
from schemas.specs import PilcoPolicySpec, RandomPolicySpec
from schemas.user_robots import MjcfRobotConfig, sha256_text
from tests.helpers.procs import ROOT, ProcGroup, wait_ready
from tests.helpers.rrd import read_rows
from workers.recording import read_trial_mcap
from workers.sim.rollout import trial_generators

pytestmark = pytest.mark.integration

#: A double pendulum, two torques (the card names them in the other order), a bob on the tip.
MODEL = """<mujoco model="acrobat">
  <option timestep="0.01" gravity="0 0 -9.81"/>
  <default><joint type="hinge" axis="0 1 0" damping="0.02"/></default>
  <worldbody>
    <geom name="mount" type="box" pos="0 0.05 1" size="0.04 0.01 0.04"/>
    <body name="upper" pos="0 0 1">
      <joint name="q1"/>
      <geom name="upper_link" type="capsule" fromto="0 0 0 0 0 -0.4" size="0.02" mass="0.4"/>
      <body name="lower" pos="0 0 -0.4">
        <joint name="q2"/>
        <geom name="lower_link" type="cylinder" fromto="0 0 0 0 0 -0.4" size="0.02" mass="0.3"/>
        <geom name="bob" type="sphere" pos="0 0 -0.4" size="0.04" mass="0.1"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="tau1" joint="q1" ctrlrange="-3 3"/>
    <motor name="tau2" joint="q2" ctrlrange="-3 3"/>
  </actuator>
</mujoco>
"""

CARD = """name: own-acrobat
robot:
  name: mjcf
  model: acrobat.xml
  joints: [q1, q2]
  angles: [q1, q2]
  actuators: [{name: tau2, low: -1.5, high: 1.5}, {name: tau1}]
  dt: 0.1
  substeps: 10
  noise_std: 0.01
  tasks:
    - name: up
      start: {std: {q1: 0.1, q2: 0.1}}
      target: {q1: 3.141592653589793}
      weights: {q1: 1.0, q2: 1.0}
      success: {radius: 0.3, hold_s: 0.3}
task: {name: up, duration_s: 1.0, cost_width: 0.5}
algorithm: {kind: pilco, n_basis: 6, optimiser_iters: 3, gp_iters: 15, gp_restarts: 1}
budget: {max_trials: 3}
seed: 4
"""

EXAMPLE = ROOT / "examples" / "double-pendulum-pilco.yaml"


def test_pilco_on_a_robot_card_and_an_mjcf_file_outside_the_package(tmp_path: Path, endpoint: str,
                                                                     group: ProcGroup) -> None:
    began, load = time.monotonic(), os.getloadavg()
    lab_dir = tmp_path / "our-lab"
    lab_dir.mkdir()
    (lab_dir / "acrobat.xml").write_text(MODEL, encoding="utf-8")
    (lab_dir / "acrobat-pilco.yaml").write_text(CARD, encoding="utf-8")
    assert not (ROOT / "acrobat.xml").exists()  # the worker's working directory has no such file
    data = tmp_path / "data"
    group.orchestrator(endpoint, data)
    wait_ready(endpoint)
    group.worker(endpoint, "mjcf1", robot="mjcf")
    group.learner(endpoint)
    spec = load_spec(lab_dir / "acrobat-pilco.yaml")
    example = load_spec(EXAMPLE)
    token = example.model_copy(update={
        "algorithm": example.algorithm.model_copy(update={"n_basis": 6, "optimiser_iters": 3, "gp_iters": 15,
                                                          "gp_restarts": 1}),
        "budget": example.budget.model_copy(update={"max_trials": 2})})
    with Lab.connect(endpoint) as lab:
        exp = lab.submit(lab_dir / "acrobat-pilco.yaml")  # the SDK reads the file relative to the spec
        (lab_dir / "acrobat.xml").unlink()  # from here on only the job's copy exists
        final = exp.wait(timeout=120, poll_s=0.5)
        assert final.state == "done", group.logs()
        trials = exp.trials()
        ex = lab.submit(token)
        assert ex.wait(timeout=120, poll_s=0.5).state == "done", group.logs()
        example_trials = ex.trials()
    assert [t.index for t in trials] == [0, 1, 2]
    assert isinstance(trials[0].spec.policy, RandomPolicySpec)
    assert all(isinstance(t.spec.policy, PilcoPolicySpec) for t in trials[1:])
    for t in trials + example_trials:
        assert t.result is not None and t.result.failure_reason is None, t
        assert 0.0 <= t.result.total_cost <= t.result.steps
    assert [t.result.steps for t in trials] == [10, 10, 10]
    assert [t.result.steps for t in example_trials if t.result] == [30, 30]
    # The trial file records the model the job carried, its hash and the card's names.
    last = trials[-1]
    assert last.mcap_path is not None
    recorded = read_trial_mcap(data / last.mcap_path)
    assert recorded.info is not None and isinstance(recorded.info.robot, MjcfRobotConfig)
    assert recorded.info.robot.xml == MODEL and recorded.info.robot.sha256 == sha256_text(MODEL)
    assert recorded.info.state_names == ["q1", "q2", "q1_dot", "q2_dot"]
    assert recorded.info.action_names == ["tau2", "tau1"]
    # Replayed here from the spec alone: the same seed and actions give the same observations.
    robot = make_robot(spec.robot, spec.task)
    traj = recorded.trajectory
    np.testing.assert_array_equal(robot.reset(trial_generators(last.spec.seed)[0]), traj.states[0])
    np.testing.assert_array_equal([robot.step(a)[0] for a in traj.actions], traj.states[1:])
    assert np.all(np.abs(traj.actions[:, 0]) <= 1.5)  # the card's tighter bound on tau2
    rows = read_rows(*recording_files(data, exp.id))
    assert {f"/{ROBOT}/upper_link", f"/{ROBOT}/lower_link", f"/{ROBOT}/bob"} <= set(rows), sorted(rows)[:20]
    print(f"mjcf platform: {len(trials)} + {len(example_trials)} trials, {time.monotonic() - began:.1f} s, "
          f"load {load}")
