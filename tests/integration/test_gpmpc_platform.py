"""GP-MPC through the real platform: the learner ships a model, the orchestrator stores it, the worker
fetches it and plans with it at every control step, and the wall ends a trial as a violation."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from orchestrator.client.sdk import Lab
from orchestrator.telemetry.blueprint import SIM_TIME, default_blueprint, plan_path, plan_time_path
from orchestrator.telemetry.monitor import recording_files
from robots.cards import spec_from_data
from schemas.gpmpc import GPMPCPolicySpec
from schemas.specs import RandomPolicySpec
from tests.helpers.blueprint_check import empty_views
from tests.helpers.procs import ProcGroup, wait_ready
from tests.helpers.rrd import read_rows
from workers.recording import read_trial_mcap

pytestmark = pytest.mark.integration

STEPS = 10


def test_small_gpmpc_experiment_with_a_wall(tmp_path: Path, endpoint: str, group: ProcGroup) -> None:
    data = tmp_path / "data"
    group.orchestrator(endpoint, data)
    wait_ready(endpoint)
    group.worker(endpoint, "cartpole1", robot="cartpole")
    group.learner(endpoint)
    spec = spec_from_data({
        "name": "e2e-gpmpc", "robot": {"name": "cartpole", "pole_length": 0.5, "noise_std": 0.01},
        "task": {"name": "swingup", "duration_s": STEPS * 0.1, "wall_x": -0.7},
        "algorithm": {"kind": "gpmpc", "horizon": 5, "sparse_points": 20, "gp_iters": 15, "gp_restarts": 1,
                      "max_iters": 3},
        "budget": {"max_trials": 3}, "seed": 1})
    with Lab.connect(endpoint) as lab:
        exp = lab.submit(spec)
        final = exp.wait(timeout=150, poll_s=0.5)
        assert final.state == "done", group.logs()
        trials = exp.trials()
        assert isinstance(trials[0].spec.policy, RandomPolicySpec)
        assert all(isinstance(t.spec.policy, GPMPCPolicySpec) for t in trials[1:]) and len(trials) == 3
        assert all(t.state == "done" and t.result is not None and t.result.failure_reason is None
                   for t in trials), [(t.index, t.state, t.result) for t in trials]
        for t in trials[1:]:
            ref = t.spec.policy.model  # type: ignore[union-attr]
            stored = data / "experiments" / exp.id / "models" / f"{ref.iteration:05d}.safetensors"
            assert hashlib.sha256(stored.read_bytes()).hexdigest() == ref.sha256  # what the worker planned with
            traj = read_trial_mcap(exp.trial_data(t.index)).trajectory
            assert traj.step_info is not None and len(traj.step_info) == t.result.steps  # type: ignore[union-attr]
            assert all(s["plan_ms"] > 0 and s["evaluations"] >= 1 for s in traj.step_info)
        assert all(p.model_b64 is None for p in exp.proposals())  # stored as files, not in the database
    group.close()  # every recording finished
    rows = read_rows(*recording_files(data, exp.id))
    assert f"/{plan_time_path(1)}" in rows and f"/{plan_path('x', 'mean')}" in rows
    assert f"/{plan_path('x', 'limit')}" in rows  # the wall drawn beside the planned tube
    assert empty_views(default_blueprint(spec), rows, SIM_TIME) == []  # no view of the layout opens empty
