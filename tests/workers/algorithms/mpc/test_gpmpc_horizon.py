"""GP-MPC's horizons: the initial-state tangents, the fixed tail (terminal cost), the shrinking horizon and its warm
starts against the guide and the shifted plan, and the curvature carried at the shrinking size."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import pytest
import torch

import workers.algorithms.mpc.controller as controller_module
from tests.helpers.mpc_models import CASES, HIGH, LIN, LOW, WALL, Upward, random_model, random_setup
from workers.algorithms.costs import quadratic_target_cost
from workers.algorithms.mpc import (
    CONTROLLER_OPTIONS,
    LinearConstraint,
    MPCController,
    MPCOptions,
    chance_z,
    constraint_margins,
    gp_arrays,
    numpy_plan,
    predict_controls,
    rollout,
    saturating_arrays,
    shift_hessian,
    solve_mpc,
)

DT = torch.float64


def _rollout(dyn: Any, m0: torch.Tensor, s0: torch.Tensor, u: torch.Tensor, angles: tuple[int, ...], cost: Any,
             cons: LinearConstraint, z: float, **kw: Any) -> Any:
    gp, ca = gp_arrays(dyn), saturating_arrays(cost)
    assert gp is not None and ca is not None
    return rollout(gp, m0.numpy(), s0.numpy(), u.numpy(), angles, ca, cons.A.numpy(), cons.b.numpy(), z, True, **kw)


@pytest.mark.parametrize(("kind", "sdim", "angles", "udim"), CASES)
def test_initial_state_tangents_equal_autograd_and_finite_differences(kind: str, sdim: int, angles: tuple[int, ...],
                                                                      udim: int) -> None:
    dyn, m0, s0, u, cons, cost = random_setup(kind, sdim, angles, udim, seed=3)
    z = chance_z(0.1)

    def f(m: torch.Tensor) -> torch.Tensor:
        p = predict_controls(m, s0, u, dyn, angles, cost)
        return torch.cat([p.expected_costs, constraint_margins(p.means, p.covs, cons, z).reshape(-1)])

    ref = torch.autograd.functional.jacobian(f, m0).numpy()  # (H + H K, S), the torch reference
    r = _rollout(dyn, m0, s0, u, angles, cost, cons, z, state_tangents=True)
    plain = _rollout(dyn, m0, s0, u, angles, cost, cons, z)
    assert r.d_costs_m0 is not None and r.d_margins_m0 is not None and r.gauss_newton_m0 is not None
    h, k = r.margins.shape
    assert r.d_costs_m0.shape == (h, sdim) and r.d_margins_m0.shape == (h, k, sdim)
    assert r.gauss_newton_m0.shape == (h * udim, sdim)
    ours = np.concatenate([r.d_costs_m0, r.d_margins_m0.reshape(-1, sdim)])
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-8 * max(1.0, float(np.abs(ref).max())))
    # the fields a rollout without them has are unchanged, in values and shapes
    for name in ("means", "covs", "costs", "margins", "d_costs", "d_margins", "gauss_newton"):
        np.testing.assert_array_equal(getattr(r, name), getattr(plain, name))
    assert plain.d_costs_m0 is None and plain.d_margins_m0 is None and plain.gauss_newton_m0 is None
    # central differences in each initial-mean direction
    eps = 1e-6
    for i in range(sdim):
        e = torch.zeros(sdim, dtype=DT)
        e[i] = eps
        up = _rollout(dyn, m0 + e, s0, u, angles, cost, cons, z)
        dn = _rollout(dyn, m0 - e, s0, u, angles, cost, cons, z)
        np.testing.assert_allclose((up.costs - dn.costs) / (2 * eps), r.d_costs_m0[:, i], rtol=0, atol=1e-6)
        np.testing.assert_allclose((up.margins - dn.margins) / (2 * eps), r.d_margins_m0[:, :, i], rtol=0, atol=1e-6)


def test_gauss_newton_cross_term_is_the_hessian_in_the_quadratic_limit() -> None:
    """Nearly linear dynamics (long length-scales), a point-mass start, a wide saturating cost (nearly quadratic):
    the Gauss-Newton cross term of ``J`` in the controls and ``m0`` approaches the exact mixed Hessian (its
    relative error falls as the length-scales grow: 13 % at x 20, 0.4 % at x 150, 1e-4 at x 1100)."""
    dyn = random_model("exact", 2, 0, 1, seed=4)
    dyn.log_hyp[:3] += 5.0  # length-scales x 150: the GP mean is nearly linear over the plan
    dyn = type(dyn).from_data(dyn.inputs, dyn.targets, dyn.log_hyp)
    cost = quadratic_target_cost([0.3, -0.2], [1.0, 0.5], width=30.0)
    m0, s0 = torch.tensor([0.1, -0.2], dtype=DT), 1e-8 * torch.eye(2, dtype=DT)
    u = torch.tensor([[0.3], [-0.2], [0.1]], dtype=DT)
    cons = LinearConstraint(torch.tensor([[1.0, 0.0]], dtype=DT), torch.tensor([5.0], dtype=DT))
    r = _rollout(dyn, m0, s0, u, (), cost, cons, 0.0, state_tangents=True)

    def total(c: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        return predict_controls(m, s0, c, dyn, (), cost).total

    hess = torch.autograd.functional.hessian(total, (u, m0))
    mixed = hess[0][1].reshape(3, 2).numpy()  # d^2 J / du dm0
    assert r.gauss_newton_m0 is not None and np.abs(mixed).max() > 1e-8
    np.testing.assert_allclose(r.gauss_newton_m0, mixed, rtol=0, atol=0.02 * np.abs(mixed).max())


def test_a_fixed_tail_counts_its_costs_and_keeps_its_controls_out_of_the_slopes() -> None:
    dyn, m0, s0, u, cons, cost = random_setup("exact", 4, (2,), 1, seed=5)
    z = chance_z(0.05)
    full = _rollout(dyn, m0, s0, u, (2,), cost, cons, z, state_tangents=True)
    part = _rollout(dyn, m0, s0, u, (2,), cost, cons, z, state_tangents=True, free_steps=3)
    np.testing.assert_array_equal(part.costs, full.costs)
    np.testing.assert_allclose(part.d_costs, full.d_costs[:, :3], rtol=0, atol=1e-14)
    np.testing.assert_allclose(part.d_margins, full.d_margins[:, :, :3], rtol=0, atol=1e-14)
    np.testing.assert_allclose(part.d_costs_m0, full.d_costs_m0, rtol=0, atol=1e-14)
    np.testing.assert_allclose(part.gauss_newton, full.gauss_newton[:3, :3], rtol=0, atol=1e-12)
    np.testing.assert_allclose(part.gauss_newton_m0, full.gauss_newton_m0[:3], rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="free_steps"):
        _rollout(dyn, m0, s0, u, (2,), cost, cons, z, free_steps=6)
    # the planner's evaluator with a tail: J of the whole trial, margins of the planned steps only
    plan = numpy_plan(dyn, cost, "numpy", (2,), cons, z, u[3:])
    assert plan is not None
    r = plan.run(m0.numpy(), s0.numpy(), u[:3].numpy(), True, True)
    assert r.means.shape == (6, 4) and r.margins.shape == (3, 2) and r.d_margins.shape == (3, 2, 3)
    assert r.d_margins_m0 is not None and r.d_margins_m0.shape == (3, 2, 4)
    np.testing.assert_array_equal(r.costs, full.costs)
    np.testing.assert_array_equal(r.margins, full.margins[:3])


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_terminal_cost_equals_a_full_rollout_with_the_tail_fixed(backend: str) -> None:
    dyn, m0, s0, u, cons, cost = random_setup("exact", 4, (2,), 1, seed=6)
    lo, hi = torch.tensor([-2.0], dtype=DT), torch.tensor([2.0], dtype=DT)
    tail = u[2:].clamp(-2, 2)
    opts = MPCOptions(mode="chance", delta=0.1, max_iters=3, solver="sqp", backend=backend)  # type: ignore[arg-type]
    sol = solve_mpc(m0, s0, dyn, (2,), cost, 2, lo, hi, cons, opts, warm_start=u[:2].clamp(-2, 2), tail=tail)
    assert sol.controls.shape == (2, 1) and sol.margins.shape == (2, 2) and sol.prediction.means.shape == (6, 4)
    ref = predict_controls(m0, s0, torch.cat([sol.controls, tail]), dyn, (2,), cost)
    assert sol.expected_cost == pytest.approx(float(ref.total), abs=1e-10)
    ref_g = constraint_margins(ref.means[:3], ref.covs[:3], cons, opts.z)
    assert torch.allclose(sol.margins, ref_g, atol=1e-10)
    with pytest.raises(ValueError, match="tail must be"):
        solve_mpc(m0, s0, dyn, (2,), cost, 2, lo, hi, cons, opts, tail=tail[:, 0])


def test_terminal_mode_plans_the_window_and_holds_the_guides_tail() -> None:
    ctl = MPCController(LIN, (), Upward(), 2, LOW, HIGH, WALL, replace(CONTROLLER_OPTIONS, max_iters=2),
                        horizon_mode="terminal", steps=5)
    assert ctl.tail_at(0, 2) is None  # no guide, no tail
    guide = torch.tensor([[0.1], [0.2], [0.3], [0.4], [0.5]], dtype=DT)
    ctl.guide = guide
    assert torch.equal(ctl.tail_at(0, 2), guide[2:]) and torch.equal(ctl.tail_at(2, 2), guide[4:])
    assert ctl.tail_at(3, 2) is None and ctl.horizon_at(0) == 2 and ctl.horizon_at(4) == 2
    u, sol = ctl.act(torch.tensor([-0.5], dtype=DT), step=0)
    assert torch.equal(u, sol.controls[0]) and sol.controls.shape == (2, 1) and sol.prediction.means.shape == (6, 1)
    ref = predict_controls(torch.tensor([-0.5], dtype=DT), ctl.jitter * torch.eye(1, dtype=DT),
                           torch.cat([sol.controls, guide[2:]]), LIN, (), Upward())
    assert sol.expected_cost == pytest.approx(float(ref.total), abs=1e-10)


def test_the_horizon_shrinks_to_the_end_and_warm_starts_follow_the_guide_and_the_plan(
        monkeypatch: pytest.MonkeyPatch) -> None:
    steps, floor = 6, 3
    ctl = MPCController(LIN, (), Upward(), floor, LOW, HIGH, WALL, replace(CONTROLLER_OPTIONS, max_iters=2,
                                                                             curvature="bfgs"), steps=steps,
                        horizon_mode="to_end")
    assert [ctl.horizon_at(t) for t in range(steps)] == [6, 5, 4, 3, 3, 3] and ctl.horizon_at(None) == floor
    guide = 0.1 * torch.arange(1, 8, dtype=DT).reshape(-1, 1)  # one step longer than the trial
    ctl.guide = guide
    seen: list[dict[str, Any]] = []
    real = controller_module.solve_mpc

    def spy(*args: Any, **kw: Any) -> Any:
        seen.append({"h": args[5], "warm": None if kw["warm_start"] is None else kw["warm_start"].clone(),
                     "hess": None if kw["hessian"] is None else kw["hessian"].copy()})
        return real(*args, **kw)

    monkeypatch.setattr(controller_module, "solve_mpc", spy)
    plans, hessians = [], []
    for t in range(steps):
        ctl.act(torch.tensor([-0.5 + 0.05 * t], dtype=DT), step=t)
        assert ctl.plan is not None and ctl.hessian is not None
        plans.append(ctl.plan.clone())
        hessians.append(ctl.hessian.copy())
    assert [s["h"] for s in seen] == [6, 5, 4, 3, 3, 3]
    assert torch.equal(seen[0]["warm"], guide[:6]) and seen[0]["hess"] is None  # t = 0: the time-aligned guide
    for t in (1, 2, 3):  # shrinking: the last plan shifted by one, nothing appended; its curvature shrinks alike
        assert torch.equal(seen[t]["warm"], plans[t - 1][1:])
        np.testing.assert_array_equal(seen[t]["hess"], hessians[t - 1][1:, 1:])
        assert seen[t]["hess"].shape == (seen[t]["h"], seen[t]["h"])
    for t in (4, 5):  # at the floor: shifted, the step entering the horizon from the guide at that time
        assert torch.equal(seen[t]["warm"][:2], plans[t - 1][1:])
        assert float(seen[t]["warm"][2, 0]) == pytest.approx(float(guide[min(t + 2, 6), 0]))  # its last repeated
        np.testing.assert_array_equal(seen[t]["hess"], shift_hessian(hessians[t - 1], 1))
    # without a guide the entering step repeats the last control
    ctl2 = MPCController(LIN, (), Upward(), floor, LOW, HIGH, WALL, replace(CONTROLLER_OPTIONS, max_iters=1),
                         steps=steps, horizon_mode="to_end")
    seen.clear()
    for t in range(5):
        ctl2.act(torch.tensor([-0.5], dtype=DT), step=t)
        last = ctl2.plan
    assert torch.equal(seen[4]["warm"][2], seen[4]["warm"][1]) and last is not None
    assert seen[0]["h"] == 6 and seen[0]["warm"] is None  # no guide, no plan: the solver's own start
    with pytest.raises(ValueError, match="horizon_mode"):
        MPCController(LIN, (), Upward(), 3, LOW, HIGH, horizon_mode="rolling")  # type: ignore[arg-type]
    assert MPCController(LIN, (), Upward(), 3, LOW, HIGH, steps=8).horizon_mode == "fixed"  # as the schemas
    with pytest.raises(ValueError, match="steps"):
        MPCController(LIN, (), Upward(), 3, LOW, HIGH, steps=0)


def test_shift_hessian_keeps_or_shrinks_the_size() -> None:
    b = np.arange(36, dtype=np.float64).reshape(6, 6)
    kept, shrunk = shift_hessian(b, 2), shift_hessian(b, 2, shrink=True)
    assert kept.shape == (6, 6) and shrunk.shape == (4, 4)
    np.testing.assert_array_equal(shrunk, b[2:, 2:])
    np.testing.assert_array_equal(kept[:4, :4], b[2:, 2:])
    with pytest.raises(ValueError, match="one-step"):
        shift_hessian(b[:2, :2], 2, shrink=True)
    with pytest.raises(ValueError, match="hess must be"):
        shift_hessian(b[:5, :5], 2)
