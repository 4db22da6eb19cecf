"""BO numerics: Sobol design, seeded restarts, GP fits, the acquisition step and posterior slices."""

from __future__ import annotations

import json
import math
from typing import Any, Literal, cast

import numpy as np
import pytest
import torch
from botorch.acquisition.acquisition import AcquisitionFunction
from botorch.exceptions.errors import ModelFittingError
from botorch.models import SingleTaskGP
from botorch.utils.sampling import draw_sobol_samples

from workers.algorithms.bo import bayes_opt as bo
from workers.algorithms.bo.bayes_opt import (
    DTYPE,
    FIT_ATTEMPTS,
    SLICE_POINTS,
    SURVIVAL_FEASIBLE,
    BOSeeds,
    BOStep,
    acquire,
    box_tensor,
    fit_gp,
    fit_survival,
    gp_diagnostics,
    objective_output,
    posterior_slices,
    seeded_initial_conditions,
    sobol_points,
    split_kernel,
    survival_slack,
    unique_rows,
)

BOUNDS = [(-3.0, -1.0), (0.0, 0.5), (-10.0, 10.0)]
SEEDS = BOSeeds(fit=1, survival_fit=2, mc=3, prune=4, acqf=5)


def quick(X: torch.Tensor, Y: torch.Tensor, box: torch.Tensor, q: int, **kwargs: Any) -> BOStep:
    """:func:`acquire` with :data:`SEEDS` (unless given) and a small optimiser budget."""
    return acquire(X, Y, box, q, seeds=kwargs.pop("seeds", SEEDS), num_restarts=2, raw_samples=32, **kwargs)


def bowl_data(n: int = 12, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``n`` Sobol points in :data:`BOUNDS` and the negated bowl cost around the box centre (``n x 1``)."""
    box = box_tensor(BOUNDS)
    X = sobol_points(box, n, seed)
    centre, width = box.mean(0), box[1] - box[0]
    Y = -(((X - centre) / width) ** 2).sum(-1, keepdim=True)
    return X, Y, box


def in_box(points: torch.Tensor, box: torch.Tensor) -> bool:
    return bool(((points >= box[0]) & (points <= box[1])).all())


def test_box_tensor_stacks_lows_and_highs() -> None:
    box = box_tensor(BOUNDS)
    assert box.shape == (2, 3) and box.dtype == DTYPE
    assert box[0].tolist() == [-3.0, 0.0, -10.0] and box[1].tolist() == [-1.0, 0.5, 10.0]


def test_sobol_points_lie_in_the_box_and_continue_the_sequence() -> None:
    box = box_tensor(BOUNDS)
    X = sobol_points(box, 8, seed=7)
    assert X.shape == (8, 3) and X.dtype == DTYPE and in_box(X, box)
    head, tail = sobol_points(box, 5, seed=7), sobol_points(box, 3, seed=7, skip=5)
    assert torch.equal(torch.cat([head, tail]), X)
    assert not torch.equal(sobol_points(box, 8, seed=8), X)


def test_seeded_initial_conditions_are_deterministic_and_keep_the_best() -> None:
    box = box_tensor(BOUNDS)

    def score(x: torch.Tensor) -> torch.Tensor:  # b x q x d -> b: best near the box centre
        return -(((x - box.mean(0)) / (box[1] - box[0])) ** 2).sum((-1, -2))

    acq = cast(AcquisitionFunction, score)

    torch.manual_seed(0)
    state = torch.random.get_rng_state()
    a = seeded_initial_conditions(acq, box, q=2, num_restarts=4, raw_samples=64, options={"seed": 11})
    assert torch.equal(torch.random.get_rng_state(), state)
    b = seeded_initial_conditions(acq, box, q=2, num_restarts=4, raw_samples=64, options={"seed": 11})
    c = seeded_initial_conditions(acq, box, q=2, num_restarts=4, raw_samples=64, options={"seed": 12})
    assert a.shape == (4, 2, 3) and torch.equal(a, b) and not torch.equal(a, c)
    raw = draw_sobol_samples(bounds=box, n=64, q=2, seed=11)
    best = raw[int(torch.argmax(score(raw)))]
    assert any(torch.equal(best, x) for x in a)
    everything = seeded_initial_conditions(acq, box, q=2, num_restarts=64, raw_samples=64, options={"seed": 11})
    assert torch.equal(everything, raw)


def test_fit_gp_reports_finite_diagnostics() -> None:
    X, Y, box = bowl_data()
    model, attempts, ok = fit_gp(X, Y, box, seed=3)
    assert (attempts, ok) == (1, True) and not model.training
    d = gp_diagnostics(model)
    assert {"noise", "mll", "lengthscale_0", "lengthscale_2"} <= set(d)
    assert all(math.isfinite(v) for v in d.values())
    assert all(d[f"lengthscale_{i}"] > 0 for i in range(3)) and d["noise"] > 0


def test_fit_gp_failures_restart_from_seeded_hyperparameters(monkeypatch: pytest.MonkeyPatch) -> None:
    def failing_fit(mll, **kwargs):  # type: ignore[no-untyped-def]
        raise ModelFittingError("always (test)")

    monkeypatch.setattr(bo, "fit_gpytorch_mll", failing_fit)
    X, Y, box = bowl_data()
    a, attempts, ok = fit_gp(X, Y, box, seed=3)
    b, _, _ = fit_gp(X, Y, box, seed=3)
    assert (attempts, ok) == (FIT_ATTEMPTS, False) and not a.training
    assert torch.equal(split_kernel(a)[0].lengthscale, split_kernel(b)[0].lengthscale)
    assert all(math.isfinite(v) for v in gp_diagnostics(a).values())


def test_survival_pieces_pick_and_sign_the_outputs() -> None:
    Z = torch.tensor([[[-1.0, 1.0], [2.0, 0.5]]], dtype=DTYPE)
    assert objective_output(Z).tolist() == [[-1.0, 2.0]]
    assert survival_slack(Z)[0].tolist() == pytest.approx([SURVIVAL_FEASIBLE - 1.0, SURVIVAL_FEASIBLE - 0.5])
    X, _, box = bowl_data()
    S = (X[:, :1] < -2.0).to(DTYPE) * 0.9 + 0.1  # survives (1.0) on the lower half of the first axis
    model, diagnostics = fit_survival(X, S, box, seed=2)
    assert isinstance(model, SingleTaskGP)
    assert diagnostics["n_survived"] == float((S >= SURVIVAL_FEASIBLE).sum())
    assert {"survival_noise", "survival_mll", "survival_fit_attempts", "survival_fit_ok"} <= set(diagnostics)


@pytest.mark.parametrize("acquisition", ["qlognei", "ucb"])
def test_acquire_returns_candidates_in_the_box_with_the_typed_fields(acquisition: Literal["qlognei", "ucb"]) -> None:
    X, Y, box = bowl_data()
    pending = X[:1] + 0.01
    step = quick(X, Y, box, 3, pending=pending, acquisition=acquisition, ucb_beta=1.0)
    assert isinstance(step, BOStep)
    assert step.candidates.shape == (3, 3) and in_box(step.candidates, box)
    assert step.mean_cost.shape == step.std_cost.shape == (3,) and bool((step.std_cost >= 0).all())
    assert step.survival_model is None and step.mean_survival is None
    assert step.fit_ok and step.fit_attempts == 1 and 1 <= step.n_baseline <= X.shape[0]
    assert all(math.isfinite(v) for v in step.diagnostics.values())
    assert {"fit_ok", "fit_attempts", "n_baseline", "acq_value", "mll", "noise"} <= set(step.diagnostics)
    with torch.no_grad():
        b = int(torch.argmax(Y))
        assert step.incumbent_mean_cost == pytest.approx(-float(step.model.posterior(X[b : b + 1]).mean))
        assert torch.allclose(step.mean_cost, -step.model.posterior(step.candidates).mean.squeeze(-1))


def test_acquire_is_deterministic_and_leaves_the_global_rng_alone() -> None:
    X, Y, box = bowl_data()
    torch.manual_seed(123)
    state = torch.random.get_rng_state()
    a = quick(X, Y, box, 2)
    assert torch.equal(torch.random.get_rng_state(), state)
    torch.manual_seed(999)
    b = quick(X, Y, box, 2)
    c = quick(X, Y, box, 2, seeds=BOSeeds(fit=1, survival_fit=2, mc=3, prune=4, acqf=6))
    assert torch.equal(a.candidates, b.candidates) and a.diagnostics == b.diagnostics
    assert not torch.equal(a.candidates, c.candidates)


def test_acquire_with_survival_reports_it() -> None:
    X, Y, box = bowl_data(16)
    S = torch.where(X[:, :1] < -2.0, 1.0, 0.1).to(DTYPE)
    step = quick(X, Y, box, 2, survival=S)
    assert step.survival_model is not None and step.mean_survival is not None
    assert step.mean_survival.shape == (2,)
    assert "survival_noise" in step.diagnostics and step.diagnostics["n_survived"] == float((S == 1.0).sum())


def test_acquire_refuses_what_does_not_fit() -> None:
    X, Y, box = bowl_data()
    with pytest.raises(ValueError, match="expected X"):
        quick(X, Y.squeeze(-1), box, 1)
    with pytest.raises(ValueError, match="expected X"):
        quick(X[:, :2], Y, box, 1)
    with pytest.raises(ValueError, match="needs acquisition 'qlognei'"):
        quick(X, Y, box, 1, acquisition="ucb", survival=torch.ones_like(Y))


def test_unique_rows_keep_the_first_of_each_in_order() -> None:
    X = torch.tensor([[1.0, 2.0], [0.0, 1.0], [1.0, 2.0], [0.0, 1.0], [3.0, 0.0]], dtype=DTYPE)
    assert unique_rows(X).tolist() == [[1.0, 2.0], [0.0, 1.0], [3.0, 0.0]]
    distinct = X[[0, 1, 4]]
    assert unique_rows(distinct) is distinct  # nothing to drop: the same tensor, the same order


def test_acquire_on_replicated_starts_reads_the_incumbent_row_and_dedupes() -> None:
    """Every candidate observed from two starts (two rows of X, two noisy Y): the step still fits, the
    baseline holds each candidate once, pending replicates are accepted, and ``incumbent`` picks the
    row whose posterior mean is reported."""
    X0, Y0, box = bowl_data(10)
    gen = torch.Generator().manual_seed(0)
    X = X0.repeat_interleave(2, dim=0)
    Y = Y0.repeat_interleave(2, dim=0) + 0.05 * torch.randn(20, 1, generator=gen, dtype=DTYPE)
    pending = (X0[:2] + 0.01).repeat_interleave(2, dim=0)
    step = quick(X, Y, box, 2, pending=pending, survival=torch.ones_like(Y), incumbent=7)
    assert step.candidates.shape == (2, 3) and in_box(step.candidates, box)
    assert 1 <= step.n_baseline <= 10  # pruned from the 10 distinct rows, not the 20 starts
    assert step.fit_ok and step.diagnostics["noise"] > 0
    with torch.no_grad():
        assert step.incumbent_mean_cost == pytest.approx(-float(step.model.posterior(X[7:8]).mean))
    with pytest.raises(ValueError, match="incumbent row 20"):
        quick(X, Y, box, 1, incumbent=20)
    with pytest.raises(ValueError, match="pending"):
        quick(X, Y, box, 1, pending=X0[:2, :2])


def test_replicates_tell_the_gp_the_start_noise() -> None:
    """Replicated starts whose costs differ by a known spread: the fitted noise grows with that spread
    (in standardised units), so the GP absorbs start-to-start variation instead of fitting it."""
    X0, Y0, box = bowl_data(12)
    noise = {}
    for spread in (0.0, 0.5):
        gen = torch.Generator().manual_seed(1)
        X = X0.repeat_interleave(3, dim=0)
        Y = Y0.repeat_interleave(3, dim=0) + spread * torch.randn(36, 1, generator=gen, dtype=DTYPE)
        model, _, ok = fit_gp(X, Y, box, seed=0)
        assert ok
        noise[spread] = float(model.likelihood.noise.detach())
    assert noise[0.5] > 10 * noise[0.0], noise


def test_posterior_slices_of_an_acquisition_step() -> None:
    X, Y, box = bowl_data()
    step = quick(X, Y, box, 2)
    incumbent = X[int(torch.argmax(Y))]
    out = posterior_slices(step, box, incumbent)
    json.dumps(out, allow_nan=False)
    assert out["points"] == SLICE_POINTS and len(out["dims"]) == 3
    assert out["incumbent"] == incumbent.tolist()
    assert out["incumbent_mean_cost"] == pytest.approx(step.incumbent_mean_cost)
    for i, d in enumerate(out["dims"]):
        assert d["index"] == i and (d["low"], d["high"]) == BOUNDS[i]
        assert d["x"][0] == pytest.approx(d["low"]) and d["x"][-1] == pytest.approx(d["high"])
        assert all(len(d[k]) == SLICE_POINTS for k in ("x", "mean_cost", "std_cost", "acquisition"))
        assert all(s >= 0 for s in d["std_cost"]) and all(a is not None for a in d["acquisition"])


def known_step(model: SingleTaskGP) -> BOStep:
    """A step around ``model`` whose acquisition is the posterior mean (only what the slices read)."""
    empty = torch.zeros(0, dtype=DTYPE)
    return BOStep(candidates=torch.zeros(0, 1, dtype=DTYPE), model=model, survival_model=None,
                  acquisition=lambda x: model.posterior(x).mean.reshape(-1),  # type: ignore[arg-type]
                  mean_cost=empty, std_cost=empty, incumbent_mean_cost=math.nan, mean_survival=None,
                  diagnostics={}, n_baseline=1, fit_attempts=1, fit_ok=True)


@pytest.mark.filterwarnings("ignore::botorch.exceptions.warnings.InputDataWarning")  # one raw outcome, no transform
def test_slices_match_a_known_posterior() -> None:
    """One training point ``(x0, y0)``, unit RBF kernel of lengthscale l, noise s2, zero mean: the
    posterior is ``m(x) = k y0 / (1 + s2)``, ``v(x) = 1 - k^2 / (1 + s2)`` with ``k = exp(-|x - x0|^2 / 2l^2)``."""
    x0, y0, ls, s2 = torch.tensor([[0.3, 0.6]], dtype=DTYPE), 2.0, 0.4, 0.01
    model = SingleTaskGP(x0, torch.tensor([[y0]], dtype=DTYPE), outcome_transform=None)
    kernel, scale = split_kernel(model)
    kernel.lengthscale = torch.full((1, 2), ls, dtype=DTYPE)
    if scale is not None:
        scale.outputscale = torch.tensor(1.0, dtype=DTYPE)
    model.likelihood.noise = torch.tensor([s2], dtype=DTYPE)
    model.mean_module.constant = torch.tensor(0.0, dtype=DTYPE)
    model.eval()
    box = torch.tensor([[0.0, 0.0], [1.0, 1.0]], dtype=DTYPE)
    out = posterior_slices(known_step(model), box, x0[0], n=11)
    assert out["incumbent_mean_cost"] == pytest.approx(-y0 / (1 + s2))
    for d in out["dims"]:
        x = np.array(d["x"])
        k = np.exp(-((x - x0[0, d["index"]].item()) ** 2) / (2 * ls**2))
        np.testing.assert_allclose(d["mean_cost"], -k * y0 / (1 + s2), rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(d["std_cost"], np.sqrt(1 - k**2 / (1 + s2)), rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(d["acquisition"], k * y0 / (1 + s2), rtol=1e-6, atol=1e-9)


def test_slices_of_a_known_model() -> None:
    """On a GP fitted to a bowl, each slice's mean has its minimum near the incumbent's coordinate."""
    gen = torch.Generator().manual_seed(0)
    X = torch.rand(30, 2, dtype=DTYPE, generator=gen)
    Y = -((X - 0.5) ** 2).sum(-1, keepdim=True)
    model = SingleTaskGP(X, Y)
    box = torch.tensor([[0.0, 0.0], [1.0, 1.0]], dtype=DTYPE)
    out = posterior_slices(known_step(model), box, torch.tensor([0.5, 0.5]))
    for d in out["dims"]:
        assert abs(d["x"][int(np.argmin(d["mean_cost"]))] - 0.5) < 0.1
