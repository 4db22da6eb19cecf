"""Bayesian optimisation: initial design, batch counts, determinism, failed trials, learning progress."""

from __future__ import annotations

import json
import math
import statistics
import time

import pytest
import torch
from botorch.exceptions.errors import ModelFittingError

from schemas.predictions import BOPredictions
from workers.algorithms.bo import bayes_opt as bo_numerics
from workers.learner.strategies import bo as bo_module
from workers.learner.strategies import get_strategy, make_trials

BOUNDS = [(-3.0, -1.0), (0.0, 0.5), (-10.0, 10.0), (2.0, 2.25)]


def observed(toy, n: int, seed: int = 11, bounds=None):
    """``n`` finished trials with random gains in ``bounds`` and bowl costs."""
    spec = toy.make_spec("random", seed=seed, bounds=bounds or toy.BOX, batch_size=n)
    return toy.run_loop(spec, n)[0]


def in_bounds(rows, bounds) -> bool:
    return all(lo <= v <= hi for row in rows for v, (lo, hi) in zip(row, bounds, strict=True))


@pytest.mark.parametrize(("initial_trials", "remaining", "expected"), [(4, 100, 4), (8, 5, 5), (1, 1, 1)])
def test_initial_design_is_a_capped_sobol_batch(toy, initial_trials, remaining, expected):
    spec = toy.make_spec("bo", bounds=BOUNDS, initial_trials=initial_trials, batch_size=1)
    proposal = get_strategy("bo").propose(toy.make_job(spec, [], parallelism=1, remaining=remaining))
    rows = toy.params_of(proposal)
    assert len(rows) == expected
    assert in_bounds(rows, BOUNDS)
    assert len({t.seed for t in proposal.trials}) == expected


def test_initial_design_fills_the_box(toy):
    spec = toy.make_spec("bo", initial_trials=16)
    rows = toy.params_of(get_strategy("bo").propose(toy.make_job(spec, [])))
    for j in range(4):  # a scrambled Sobol set of 16 puts 8 points in each half of every axis
        assert sum(r[j] < 0 for r in rows) == 8


@pytest.mark.parametrize(
    ("batch_size", "parallelism", "remaining", "expected"),
    [(2, 4, 100, 2), (4, 3, 100, 3), (4, 4, 2, 2), (3, 1, 100, 1)],
)
def test_gp_batch_is_capped_by_batch_size_parallelism_and_budget(toy, batch_size, parallelism, remaining,
                                                                 expected):
    spec = toy.make_spec("bo", bounds=BOUNDS, batch_size=batch_size)
    job = toy.make_job(spec, observed(toy, 6, bounds=BOUNDS), parallelism=parallelism, remaining=remaining)
    proposal = get_strategy("bo").propose(job)
    rows = toy.params_of(proposal)
    assert len(rows) == expected
    assert in_bounds(rows, BOUNDS)
    pred = proposal.predictions
    assert isinstance(pred, BOPredictions) and pred.posterior_mean_cost and pred.posterior_std_cost
    assert len(pred.posterior_mean_cost) == expected
    assert all(s >= 0 for s in pred.posterior_std_cost)


def test_gp_step_is_deterministic_and_leaves_the_global_rng_alone(toy):
    trials = observed(toy, 8)
    job = toy.make_job(toy.make_spec("bo", seed=5), trials, parallelism=2)
    torch.manual_seed(123)
    state = torch.random.get_rng_state()
    a = get_strategy("bo").propose(job)
    assert torch.equal(torch.random.get_rng_state(), state)
    torch.manual_seed(999)  # a different global state must not change the answer
    b = get_strategy("bo").propose(job)
    assert a.model_dump() == b.model_dump()
    c = get_strategy("bo").propose(toy.make_job(toy.make_spec("bo", seed=6), trials, parallelism=2))
    assert toy.params_of(a) != toy.params_of(c)
    assert {t.seed for t in a.trials}.isdisjoint({t.seed for t in c.trials})


def test_initial_design_depends_on_the_seed(toy):
    a = get_strategy("bo").propose(toy.make_job(toy.make_spec("bo", seed=1), []))
    b = get_strategy("bo").propose(toy.make_job(toy.make_spec("bo", seed=1), []))
    c = get_strategy("bo").propose(toy.make_job(toy.make_spec("bo", seed=2), []))
    assert a.model_dump() == b.model_dump()
    assert toy.params_of(a) != toy.params_of(c)


def test_failed_trials_are_excluded_from_the_model(toy):
    trials = observed(toy, 8)
    spec = toy.make_spec("bo")
    clean = get_strategy("bo").propose(toy.make_job(spec, trials, parallelism=2))
    polluted = list(trials)
    # a failed trial at the optimum with an absurd cost, a failed record without result, a diverged run
    star = polluted[0].spec.model_copy(update={"policy": polluted[0].spec.policy.model_copy(
        update={"weights": [list(toy.X_STAR)]})})
    polluted.append(toy.record(8, star, -1e6, failure_reason="simulation diverged"))
    polluted.append(toy.record(9, star, None, state="failed"))
    polluted.append(toy.record(10, star, 1e6, state="failed"))
    dirty = get_strategy("bo").propose(toy.make_job(spec, polluted, parallelism=2))
    assert dirty.diagnostics["n_observations"] == 8
    assert dirty.diagnostics["n_excluded"] == 3
    assert toy.params_of(dirty) == toy.params_of(clean)
    assert dirty.diagnostics["best_observed_cost"] == clean.diagnostics["best_observed_cost"] > 0


def test_too_few_usable_observations_fall_back_to_sobol(toy):
    spec = toy.make_spec("bo", bounds=BOUNDS, initial_trials=2, batch_size=3)
    first = get_strategy("bo").propose(toy.make_job(spec, [], parallelism=3))
    trials = [toy.record(0, first.trials[0], None, state="failed"),
              toy.record(1, first.trials[1], 1.0)]
    proposal = get_strategy("bo").propose(toy.make_job(spec, trials, parallelism=3))
    rows = toy.params_of(proposal)
    assert len(rows) == 3
    assert in_bounds(rows, BOUNDS)
    assert "Sobol" in proposal.message
    assert not set(map(tuple, rows)) & set(map(tuple, toy.params_of(first)))  # the sequence continues
    assert proposal.diagnostics["best_observed_cost"] == 1.0


def test_diagnostics_and_predictions(toy):
    spec = toy.make_spec("bo")
    proposal = get_strategy("bo").propose(toy.make_job(spec, observed(toy, 10), parallelism=2))
    d = proposal.diagnostics
    for key in ("best_observed_cost", "lengthscale_0", "lengthscale_3", "noise", "mll", "n_observations"):
        assert key in d and math.isfinite(d[key]), key
    assert d["fit_ok"] == 1.0
    assert all(d[f"lengthscale_{i}"] > 0 for i in range(4))
    p = proposal.predictions
    assert isinstance(p, BOPredictions) and p.incumbent is not None and p.posterior_mean_cost is not None
    assert p.acquisition == "qlognei"
    assert p.candidates == toy.params_of(proposal)
    assert p.incumbent.cost == d["best_observed_cost"]
    assert proposal.expected_cost_after == min(p.posterior_mean_cost)
    text = proposal.model_dump_json()
    assert json.loads(text)["predictions"]["posterior_std_cost"] == p.posterior_std_cost
    assert json.loads(text)["predictions"]["kind"] == "bo"
    json.dumps(p.model_dump(), allow_nan=False)


def test_slices_come_with_every_acquisition_step(toy, monkeypatch):
    spec = toy.make_spec("bo")
    sobol = get_strategy("bo").propose(toy.make_job(spec, [])).predictions
    assert isinstance(sobol, BOPredictions) and sobol.slices is None  # Sobol design
    assert "slices" not in sobol.model_dump()
    job = toy.make_job(spec, observed(toy, 8), parallelism=2)
    proposal = get_strategy("bo").propose(job)
    pred = proposal.predictions
    assert isinstance(pred, BOPredictions) and pred.slices is not None and pred.incumbent is not None
    sl = pred.slices
    assert len(sl.dims) == 4 and sl.incumbent == pred.incumbent.params
    assert sl.incumbent_mean_cost == pytest.approx(pred.incumbent.posterior_mean_cost)

    def broken(*args, **kwargs):
        raise RuntimeError("no slices (test)")

    monkeypatch.setattr(bo_module, "posterior_slices", broken)
    failed = get_strategy("bo").propose(job)  # a failure leaves a note and changes nothing else
    assert isinstance(failed.predictions, BOPredictions) and failed.predictions.slices is not None
    assert failed.predictions.slices.model_dump() == {"error": "RuntimeError: no slices (test)", "dims": []}
    failed_dump, proposal_dump = failed.model_dump(), proposal.model_dump()
    failed_dump["predictions"].pop("slices")
    proposal_dump["predictions"].pop("slices")
    assert failed_dump == proposal_dump


@pytest.mark.parametrize("acquisition", ["ucb", "qlognei"])
def test_acquisitions_with_pending_points(toy, acquisition):
    trials = observed(toy, 8)
    pending = toy.record(8, trials[0].spec, None, state="running")
    spec = toy.make_spec("bo", acquisition=acquisition, ucb_beta=1.0, batch_size=3)
    proposal = get_strategy("bo").propose(toy.make_job(spec, [*trials, pending], parallelism=3))
    assert len(proposal.trials) == 3
    assert isinstance(proposal.predictions, BOPredictions) and proposal.predictions.acquisition == acquisition
    assert proposal.diagnostics["n_pending"] == 1
    json.loads(proposal.model_dump_json())


@pytest.mark.parametrize("failures", [1, 99])
def test_gp_fit_failures_are_retried_then_tolerated(toy, monkeypatch, failures):
    real_fit = bo_numerics.fit_gpytorch_mll
    calls = []

    def flaky_fit(mll, **kwargs):
        calls.append(1)
        if len(calls) <= failures:
            raise ModelFittingError("all attempts failed (test)")
        return real_fit(mll, **kwargs)

    monkeypatch.setattr(bo_numerics, "fit_gpytorch_mll", flaky_fit)
    job = toy.make_job(toy.make_spec("bo"), observed(toy, 8), parallelism=2)
    proposal = get_strategy("bo").propose(job)
    d = proposal.diagnostics
    assert d["fit_ok"] == float(failures < bo_numerics.FIT_ATTEMPTS)
    assert d["fit_attempts"] == min(failures + 1, bo_numerics.FIT_ATTEMPTS)
    assert len(proposal.trials) == 2
    assert in_bounds(toy.params_of(proposal), toy.BOX)
    calls.clear()
    assert get_strategy("bo").propose(job).model_dump() == proposal.model_dump()


def test_budget_spent_stops(toy):
    proposal = get_strategy("bo").propose(toy.make_job(toy.make_spec("bo"), observed(toy, 4), remaining=0))
    assert proposal.stop and proposal.trials == []


def test_one_step_on_forty_observations_is_fast(toy):
    job = toy.make_job(toy.make_spec("bo"), observed(toy, 40), parallelism=2)
    strategy = get_strategy("bo")
    strategy.propose(toy.make_job(toy.make_spec("bo"), observed(toy, 6), parallelism=2))  # warm imports
    start = time.process_time()  # CPU seconds of this process: robust to other load on the machine
    proposal = strategy.propose(job)
    elapsed = time.process_time() - start
    assert len(proposal.trials) == 2
    assert elapsed < 10.0, f"one BO step took {elapsed:.1f} CPU s"  # typically ~1 CPU s (~0.6 s wall, 2 cores)


def test_bo_beats_random_search_on_a_bowl(toy):
    budget = 20
    bo, rnd = [], []
    for seed in (0, 1, 2):
        bo.append(toy.best_cost(toy.run_loop(toy.make_spec("bo", seed=seed), budget, parallelism=2)[0]))
        rnd.append(toy.best_cost(toy.run_loop(toy.make_spec("random", seed=seed), budget)[0]))
    assert statistics.median(bo) < 0.35, (bo, rnd)
    assert statistics.median(bo) < 0.5 * statistics.median(rnd), (bo, rnd)


# ------------------------------------------------------------------------ falls as an outcome constraint


def survival_records(spec, rows, costs, survived):
    """Finished trials whose results ran ``survived`` of the horizon's control steps."""
    from schemas.messages import TrialRecord, TrialResult

    horizon = round(spec.task.duration_s / spec.robot.dt)
    trials = make_trials(rows, spec, iteration=0)
    return [TrialRecord(index=i, state="done", spec=t,
                        result=TrialResult(total_cost=c, success=False, steps=round(f * horizon),
                                           interaction_s=f * spec.task.duration_s))
            for i, (t, c, f) in enumerate(zip(trials, costs, survived, strict=True))]


def test_survival_fractions_read_steps_over_the_horizon(toy):
    spec = toy.make_spec("bo", survival_constraint=True)
    records = survival_records(spec, [[0.0] * 4] * 3, [1.0, 2.0, 3.0], [1.0, 0.25, 0.5])
    horizon = round(spec.task.duration_s / spec.robot.dt)
    expected = [round(f * horizon) / horizon for f in (0.5, 1.0, 0.25)]
    assert bo_module.survival_fractions(records, [2, 0, 1], horizon) == pytest.approx(expected)
    assert bo_module.survival_fractions(records, [0], horizon // 2) == [1.0]  # clipped to a full trial
    with pytest.raises(ValueError, match="horizon"):
        bo_module.survival_fractions(records, [0], 0)
    with pytest.raises(ValueError, match="no result"):
        bo_module.survival_fractions(records, [7], horizon)


def test_survival_constraint_needs_nei(toy):
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="survival_constraint needs acquisition 'qlognei'"):
        toy.make_spec("bo", acquisition="ucb", survival_constraint=True)


def test_survival_constraint_keeps_candidates_where_trials_survive(toy):
    """The cost falls towards x0 = 2 (the upper edge), but every trial beyond x0 = 0 ends early in a
    fall. Unconstrained, BO chases the low cost to the edge; with the survival GP as a constraint it
    stays where trials ran to the end, and it reports the survival it expects there."""
    rows = [[float(v) for v in r] for r in bo_numerics.sobol_points(bo_numerics.box_tensor(toy.BOX), 20, 3).tolist()]
    costs = [-r[0] for r in rows]
    survived = [1.0 if r[0] < 0.0 else 0.1 for r in rows]
    picks = {}
    for constrained in (False, True):
        spec = toy.make_spec("bo", seed=2, batch_size=1, survival_constraint=constrained, num_restarts=4,
                             raw_samples=128)
        job = toy.make_job(spec, survival_records(spec, rows, costs, survived), parallelism=1)
        proposal = get_strategy("bo").propose(job)
        picks[constrained] = proposal
    free = [r[0] for r in toy.params_of(picks[False])]
    safe = [r[0] for r in toy.params_of(picks[True])]
    assert max(free) > 0.5  # the unconstrained optimum lies among the falls
    assert max(safe) < 0.3  # the constrained one stays (nearly) where trials survive
    constrained_pred, free_pred = picks[True].predictions, picks[False].predictions
    assert isinstance(constrained_pred, BOPredictions) and isinstance(free_pred, BOPredictions)
    survival = constrained_pred.posterior_mean_survival
    assert survival is not None and len(survival) == 1 and min(survival) > 0.7
    assert picks[True].diagnostics["n_survived"] == sum(f == 1.0 for f in survived)
    assert "survival_noise" in picks[True].diagnostics and free_pred.posterior_mean_survival is None
