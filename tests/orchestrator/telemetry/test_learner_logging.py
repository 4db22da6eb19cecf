"""The learner's part of the recording: predicted trajectories with ±2σ, fit diagnostics, BO slices."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from orchestrator.telemetry.blueprint import DIAGNOSTICS, LOWER, MEAN, UPPER, slice_path, state_path
from orchestrator.telemetry.learner import log_proposal, predicted_trajectory
from orchestrator.telemetry.monitor import Monitor, recording_files
from schemas.messages import Proposal
from schemas.predictions import BOPredictions, PolicyPrediction
from tests.helpers.rrd import read_rows, scalars
from tests.helpers.toy_loop import make_job, make_spec, run_loop
from workers.algorithms.bo.bayes_opt import SLICE_POINTS
from workers.learner.strategies.bo import BOStrategy

NAMES = ["x", "x_dot", "theta", "theta_dot"]


def pilco_like(h: int = 12, covs: bool = True, stds: bool = False) -> PolicyPrediction:
    t = np.linspace(0, 1, h + 1)[:, None]
    means = np.hstack([np.sin(3 * t), np.cos(2 * t), np.pi * t, t**2])
    sd = 0.05 + 0.3 * t * np.array([1.0, 2.0, 0.5, 3.0])
    out: dict = {"means": means.tolist(), "dt": 0.1, "state_names": NAMES, "expected_costs": [0.5] * h}
    if covs:
        a = np.random.default_rng(0).standard_normal((h + 1, 4, 4)) * 0.01
        out["covs"] = (a @ a.transpose(0, 2, 1) + np.einsum("ki,ij->kij", sd**2, np.eye(4))).tolist()
    if stds:
        out["stds"] = sd.tolist()
    return PolicyPrediction.model_validate(out)


@pytest.mark.parametrize("form", ["covs", "stds"])
def test_band_lies_around_the_mean(tmp_path: Path, form: str) -> None:
    spec = make_spec("random")
    trials, _ = run_loop(spec, 3)  # the proposal is for trial 3
    job = make_job(spec, trials, iteration=2)
    pred = pilco_like(covs=form == "covs", stds=form == "stds")
    proposal = Proposal(iteration=2, trials=[trials[0].spec], predictions=pred,
                        diagnostics={"mll": -1.5, "lengthscale_0": 0.7})
    m = Monitor("learner", tmp_path)
    log_proposal(m, job, proposal)
    m.close()
    rows = read_rows(*recording_files(tmp_path, "exp"))
    means, stds = predicted_trajectory(pred)  # type: ignore[misc]
    for i, name in enumerate(NAMES):
        mean = scalars(rows[f"/{state_path(name, 3, MEAN)}"], "sim_time")
        up = scalars(rows[f"/{state_path(name, 3, UPPER)}"], "sim_time")
        lo = scalars(rows[f"/{state_path(name, 3, LOWER)}"], "sim_time")
        assert [t for t, _ in mean] == [round(k * 0.1e9) for k in range(13)] == [t for t, _ in up]
        m_, u_, l_ = (np.array([v for _, v in s]) for s in (mean, up, lo))
        assert np.all(u_ > m_) and np.all(l_ < m_)
        np.testing.assert_allclose(m_, means[:, i])
        np.testing.assert_allclose(u_ - m_, 2 * stds[:, i], rtol=1e-9)
        assert all(r.times["trial"] == 3 for r in rows[f"/{state_path(name, 3, MEAN)}"] if not r.static)
    assert scalars(rows[f"/{DIAGNOSTICS}/mll"], "trial") == [(3, -1.5)]
    assert scalars(rows[f"/{DIAGNOSTICS}/lengthscale_0"], "trial") == [(3, 0.7)]
    with pytest.raises(ValueError, match="finite"):  # a NaN diagnostic never reaches the monitoring
        Proposal(iteration=2, trials=[], diagnostics={"bad": float("nan")})


def test_bad_predictions_never_raise(tmp_path: Path) -> None:
    spec = make_spec("random")
    m = Monitor("learner", tmp_path)
    with pytest.raises(ValidationError, match="means is ragged"):  # the contract refuses ragged rows
        Proposal(iteration=0, trials=[], predictions={"means": [[1, 2], [3]], "stds": [[1, 2], [3]],
                                                      "expected_costs": [], "dt": 0.1, "state_names": []})
    ragged = PolicyPrediction.model_construct(means=[[1, 2], [3]], stds=[[1, 2], [3]], expected_costs=[], dt=0.1,
                                              state_names=[])  # built past the contract: still never raises
    log_proposal(m, make_job(spec, []), Proposal.model_construct(iteration=0, trials=[], predictions=ragged,
                                                                 diagnostics={}))
    m.close()
    with pytest.raises(ValueError):
        predicted_trajectory(PolicyPrediction(means=[[0.0, 1.0]], stds=[[1.0]], expected_costs=[], dt=0.1,
                                              state_names=[]))
    with pytest.raises(ValueError, match=r"expected \(H\+1, 3\)"):
        predicted_trajectory(pilco_like(), state_dim=3)


@pytest.fixture
def one_thread():  # type: ignore[no-untyped-def]
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_bo_slices_through_the_incumbent(tmp_path: Path, one_thread: None) -> None:
    spec = make_spec("bo", initial_trials=4, batch_size=2, num_restarts=2, raw_samples=32)
    trials, _ = run_loop(spec, 6)
    job = make_job(spec, trials, iteration=2, remaining=2)
    p = BOStrategy().propose(job)  # the strategy always sends the slices with an acquisition step
    assert isinstance(p.predictions, BOPredictions) and p.predictions.incumbent is not None
    sl = p.predictions.slices
    assert sl is not None and len(sl.dims) == 4 and sl.points == SLICE_POINTS
    assert sl.incumbent == p.predictions.incumbent.params
    for d in sl.dims:
        assert d.x[0] == pytest.approx(d.low) and d.x[-1] == pytest.approx(d.high)
        assert all(s is not None and s >= 0 for s in d.std_cost) and len(d.mean_cost) == SLICE_POINTS
    m = Monitor("learner", tmp_path)
    log_proposal(m, job, p)
    m.close()
    rows = read_rows(*recording_files(tmp_path, "exp"))
    for i in range(4):
        strips = {s: rows[f"/{slice_path(i)}/{s}"][0].values["LineStrips2D:strips"][0]
                  for s in ("mean", "upper", "lower", "acquisition")}
        mean, up, lo = (np.array(strips[s])[:, 1] for s in ("mean", "upper", "lower"))
        # drawn as -y (2-D views point down): the upper band is above the mean on screen
        assert np.all(up <= mean + 1e-6) and np.all(lo >= mean - 1e-6)
        assert rows[f"/{slice_path(i)}/mean"][0].times["trial"] == 6
    assert f"/{DIAGNOSTICS}/mll" in rows


def test_diagnostics_table_keeps_the_latest_iterations_headline_first() -> None:
    from orchestrator.telemetry.learner import DiagnosticsTable

    table = DiagnosticsTable(iterations=3, experiments=2)
    for it in range(5):
        md = table.add("e", it, {"gp_x_log_sf": 0.5 * it, "J_after": 10.0 - it, "evaluations": 100.0 + it,
                                 "custom": 1e-7 * it})
    lines = md.splitlines()
    assert lines[2] == "| diagnostic | iteration 2 | iteration 3 | iteration 4 |"
    keys = [line.split(" | ")[0].strip("| ") for line in lines[4:]]
    assert keys == ["J_after", "evaluations", "custom", "gp_x_log_sf"]  # headline, then own keys, then the GP's
    assert lines[4] == "| J_after | 8 | 7 | 6 |" and "| custom | 2e-07 | 3e-07 | 4e-07 |" in lines
    table.add("f", 0, {"a": 1.0})
    table.add("g", 0, {"a": 1.0})  # a third experiment: the oldest ("e") is forgotten
    assert "iteration" not in table.markdown("e").splitlines()[2]
