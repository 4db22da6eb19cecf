"""PILCO through the real platform: orchestrator, a cart-pole worker and a learner as processes.

A tiny experiment (one random trial, then two learned ones with a token optimiser budget) must run to
completion, and every learned proposal must carry the predicted trajectory in the shape the
benchmark and the viewers hold against the recorded rollout.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from orchestrator.client.sdk import Lab
from orchestrator.telemetry.blueprint import DIAGNOSTICS_TABLE, SIM_TIME, default_blueprint, state_path
from orchestrator.telemetry.monitor import recording_files
from robots.cards import spec_from_data
from schemas.predictions import PolicyPrediction
from schemas.specs import PilcoPolicySpec, RandomPolicySpec
from tests.helpers.blueprint_check import empty_views
from tests.helpers.procs import ProcGroup, wait_ready
from tests.helpers.rrd import read_rows
from workers.recording import read_trial_mcap

pytestmark = pytest.mark.integration

STEPS = 10


def start(group: ProcGroup, endpoint: str, data: Path, robot: str) -> None:
    """An orchestrator, one worker of ``robot`` and a learner."""
    group.orchestrator(endpoint, data)
    wait_ready(endpoint)
    group.worker(endpoint, f"{robot}1", robot=robot)
    group.learner(endpoint)


def test_small_pilco_experiment(tmp_path: Path, endpoint: str, group: ProcGroup) -> None:
    start(group, endpoint, tmp_path / "data", "cartpole")
    spec = spec_from_data({
        "name": "e2e-pilco", "robot": {"name": "cartpole", "pole_length": 0.6},
        "task": {"name": "swingup", "duration_s": STEPS * 0.1},
        "algorithm": {"kind": "pilco", "n_basis": 6, "optimiser_iters": 3, "gp_iters": 15, "gp_restarts": 1},
        "budget": {"max_trials": 3}, "seed": 2})
    with Lab.connect(endpoint) as lab:
        exp = lab.submit(spec)
        final = exp.wait(timeout=90, poll_s=0.5)
        assert final.state == "done", group.logs()
        trials = exp.trials()
        assert [t.index for t in trials] == [0, 1, 2]
        assert isinstance(trials[0].spec.policy, RandomPolicySpec)
        assert all(isinstance(t.spec.policy, PilcoPolicySpec) for t in trials[1:])
        assert all(t.state == "done" and t.result is not None and t.result.failure_reason is None
                   for t in trials), [(t.index, t.state, t.result) for t in trials]
        props = exp.proposals()
        assert [p.iteration for p in props] == [0, 1, 2]
        for k, p in enumerate(props[1:], start=1):
            assert re.fullmatch(rf"pilco: J \d+\.\d -> \d+\.\d \(iteration {k}, n={k * STEPS}\)", p.message)
            assert p.expected_cost_after is not None and p.expected_cost_before is not None
            assert isinstance(p.predictions, PolicyPrediction)
            means, covs = np.array(p.predictions.means), np.array(p.predictions.covs)
            assert means.shape == (STEPS + 1, 4) and covs.shape == (STEPS + 1, 4, 4)
            assert p.predictions.dt == pytest.approx(0.1)
            assert p.diagnostics["n_points"] == k * STEPS and "learn_wall_s" in p.diagnostics
            # the prediction lines up step by step with the trial it proposed
            rec = read_trial_mcap(exp.trial_data(k)).trajectory
            assert rec.states.shape == means.shape
            assert trials[k].spec.policy == p.trials[0].policy
    # the recording, once every process has stopped: no view of the default layout opens empty, each trial's
    # prediction is drawn in its own colour, and the diagnostics table has a column per learned iteration
    group.close()
    rows = read_rows(*recording_files(tmp_path / "data", exp.id))
    assert empty_views(default_blueprint(spec), rows, SIM_TIME) == []
    colours = {k: [r.values["SeriesLines:colors"] for r in rows[f"/{state_path('theta', k, 'mean')}"] if r.static]
               for k in (1, 2)}
    assert colours[1] and colours[2] and colours[1] != colours[2], colours
    table = [r.values["TextDocument:text"][0] for r in rows[f"/{DIAGNOSTICS_TABLE}"] if r.static][-1]
    assert "| iteration 1 | iteration 2 |" in table and "| J_after |" in table, table


def test_arm_pilco_through_the_platform(tmp_path: Path, endpoint: str, group: ProcGroup) -> None:
    """The arm's reach task learns through an arm worker: the learned trial runs the shipped policy."""
    start(group, endpoint, tmp_path / "data", "arm")
    spec = spec_from_data({
        "name": "e2e-pilco-arm", "robot": {"name": "arm", "dt": 0.1},
        "task": {"name": "reach", "duration_s": 1.0},
        "algorithm": {"kind": "pilco", "n_basis": 5, "optimiser_iters": 3, "gp_iters": 15, "gp_restarts": 1},
        "budget": {"max_trials": 2}, "seed": 4})
    with Lab.connect(endpoint) as lab:
        exp = lab.submit(spec)
        final = exp.wait(timeout=90, poll_s=0.5)
        assert final.state == "done", group.logs()
        trials = exp.trials()
        assert [type(t.spec.policy) for t in trials] == [RandomPolicySpec, PilcoPolicySpec]
        assert all(t.result is not None and t.result.failure_reason is None for t in trials)
        p = exp.proposals()[1]
        assert isinstance(p.predictions, PolicyPrediction)
        assert p.predictions.state_names == ["q1", "q2", "q1_dot", "q2_dot"]
        rec = read_trial_mcap(exp.trial_data(1)).trajectory
        assert rec.states.shape == np.array(p.predictions.means).shape == (STEPS + 1, 4)
        assert rec.actions.shape == (STEPS, 2) and np.all(np.abs(rec.actions) <= 2.0 + 1e-12)
