"""A robot from an installed package outside the repository runs through the real platform.

The package (``lab_pendulum``, :mod:`tests.helpers.plugin_dist`) and its ``*.dist-info`` are written into a
temporary folder put on the ``PYTHONPATH`` of every process: the orchestrator validates the spec against the
plug-in's card, a worker started with ``--robot lab_pendulum`` serves it, the learner runs PILCO on it.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from orchestrator.client.sdk import Lab
from robots.cards import spec_from_data
from schemas.specs import PilcoPolicySpec, RandomPolicySpec
from tests.helpers.plugin_dist import on_path, write_pendulum
from tests.helpers.procs import ROOT, ProcGroup, wait_ready
from workers.recording import read_trial_mcap

pytestmark = pytest.mark.integration


def test_pilco_on_a_plugin_robot_through_real_processes(tmp_path: Path, endpoint: str, group: ProcGroup) -> None:
    site = write_pendulum(tmp_path / "site")
    env = {"PYTHONPATH": os.pathsep.join([str(site), str(ROOT)])}
    group.spawn("orchestrator", "orchestrator", "orchestrator", "--listen", endpoint, "--data-dir",
                str(tmp_path / "data"), "--lease-ttl", "2.0", env=env)
    wait_ready(endpoint)
    group.spawn("w1", "workers.sim", "--robot", "lab_pendulum", "--connect", endpoint, "--id", "w1", "--data-dir",
                str(group.data_dir), env=env)
    group.spawn("learner", "workers.learner", "--connect", endpoint, "--id", "learner", "--data-dir",
                str(group.data_dir), env=env)
    with on_path(site), Lab.connect(endpoint) as lab:
        spec = spec_from_data({
            "name": "plug-pilco", "robot": {"name": "lab_pendulum", "length": 0.4},
            "task": {"name": "swingup", "duration_s": 0.5},
            "algorithm": {"kind": "pilco", "n_basis": 4, "optimiser_iters": 3, "gp_iters": 10, "gp_restarts": 1},
            "budget": {"max_trials": 2}, "seed": 1})
        exp = lab.submit(spec)
        final = exp.wait(timeout=120, poll_s=0.5)
        assert final.state == "done", group.logs()
        trials = exp.trials()
        assert [t.worker_id for t in trials] == ["w1", "w1"]
        assert isinstance(trials[0].spec.policy, RandomPolicySpec)
        assert isinstance(trials[1].spec.policy, PilcoPolicySpec)
        assert all(t.result is not None and t.result.failure_reason is None and t.result.steps == 10 for t in trials)
        rec = read_trial_mcap(exp.trial_data(1)).trajectory
        assert rec.states.shape == (11, 2) and abs(rec.states[0, 0]) < 0.5  # the plug-in's card: hanging start
