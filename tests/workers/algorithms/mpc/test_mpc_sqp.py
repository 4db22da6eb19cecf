"""The GP-MPC SQP: its QP against scipy and KKT, the solver on a toy problem, the controller's carried state."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from workers.algorithms.costs import cartpole_cost
from workers.algorithms.gp.dynamics import GPDynamics
from workers.algorithms.mpc import CONTROLLER_OPTIONS, LinearConstraint, MPCController, MPCOptions, solve_mpc
from workers.algorithms.mpc.sqp import elastic_qp, restore, shift_hessian, solve_qp, sqp

DT = torch.float64


def _reference_qp(h, c, gj, g, lo, hi):
    r = minimize(lambda d: 0.5 * d @ h @ d + c @ d, np.zeros(c.shape[0]), jac=lambda d: h @ d + c, method="SLSQP",
                 bounds=list(zip(lo, hi, strict=True)), options={"ftol": 1e-15, "maxiter": 500},
                 constraints=[{"type": "ineq", "fun": lambda d: -(g + gj @ d), "jac": lambda d: -gj}])
    return r.x


@pytest.mark.parametrize("seed", range(6))
def test_qp_matches_scipy_and_satisfies_kkt(seed: int) -> None:
    rng = np.random.default_rng(seed)
    p, m = 8, 5
    a = rng.normal(size=(p, p))
    h = a @ a.T + 0.1 * np.eye(p)
    c, gj, g = 3.0 * rng.normal(size=p), rng.normal(size=(m, p)), -rng.random(m) * 0.5
    v = rng.uniform(-1.0, 1.0, size=p)
    v[0] = 1.0  # a variable on its bound
    lo, hi = -1.0 - v, 1.0 - v
    d, lam = solve_qp(h, c, gj, g, lo, hi)
    obj = lambda x: 0.5 * x @ h @ x + c @ x  # noqa: E731
    assert obj(d) <= obj(_reference_qp(h, c, gj, g, lo, hi)) + 1e-9
    assert (g + gj @ d).max() <= 1e-9 and np.all(d >= lo - 1e-12) and np.all(d <= hi + 1e-12)
    assert np.all(lam >= 0) and abs(lam @ (g + gj @ d)) < 1e-8  # complementarity
    free = (d > lo + 1e-9) & (d < hi - 1e-9)
    assert np.abs((h @ d + c + gj.T @ lam)[free]).max(initial=0.0) < 1e-8  # stationarity off the bounds
    d2, lam2 = elastic_qp(h, c, gj, g, lo, hi)
    assert obj(d2) == pytest.approx(obj(d), abs=1e-5) and np.abs(lam2 - lam).max() < 1e-3


def test_inconsistent_linearisation_minimises_the_violation() -> None:
    h, c = np.eye(2), np.array([1.0, 0.0])
    gj, g = np.array([[-1.0, 0.0]]), np.array([2.0])  # wants d_0 >= 2, the box allows at most 1
    d, lam = solve_qp(h, c, gj, g, -np.ones(2), np.ones(2))
    assert d == pytest.approx([1.0, 0.0], abs=1e-6) and lam[0] > 1.0


def test_shift_hessian() -> None:
    b = np.arange(36.0).reshape(6, 6)
    b = b + b.T
    out = shift_hessian(b, 2)
    assert np.array_equal(out[:4, :4], b[2:, 2:]) and np.array_equal(out[4:, 4:], b[4:, 4:])
    assert not out[:4, 4:].any() and not out[4:, :4].any()


def _toy(curvature_given: bool):
    """``J = (v0 - 0.5)^2 + 2 (v1 + 0.3)^2 + v0^4`` subject to ``v0 + v1 >= 0.5``."""
    calls = {"jac": 0, "all": 0}

    def evaluate(v: np.ndarray, jac: bool):
        calls["all"] += 1
        vals = np.array([(v[0] - 0.5) ** 2 + 2 * (v[1] + 0.3) ** 2 + v[0] ** 4, 0.5 - v[0] - v[1]])
        if not jac:
            return vals, None, None
        calls["jac"] += 1
        grad = np.array([[2 * (v[0] - 0.5) + 4 * v[0] ** 3, 4 * (v[1] + 0.3)], [-1.0, -1.0]])
        hess = np.diag([2.0 + 12 * v[0] ** 2, 4.0]) if curvature_given else None
        return vals, grad, hess

    return evaluate, calls


@pytest.mark.parametrize("curvature", ["bfgs", "gauss-newton"])
def test_sqp_reaches_the_constrained_optimum(curvature: str) -> None:
    ref = minimize(lambda v: (v[0] - 0.5) ** 2 + 2 * (v[1] + 0.3) ** 2 + v[0] ** 4, np.zeros(2), method="SLSQP",
                   bounds=[(-1, 1)] * 2, constraints=[{"type": "ineq", "fun": lambda v: v[0] + v[1] - 0.5}],
                   options={"ftol": 1e-14}).x
    evaluate, calls = _toy(curvature == "gauss-newton")
    res = sqp(evaluate, np.array([-0.9, -0.9]), 40, tol=1e-12, curvature=curvature)
    assert res.message == "converged" and np.allclose(res.v, ref, atol=1e-5)
    assert res.iterations <= (8 if curvature == "gauss-newton" else 20) and calls["jac"] <= calls["all"]
    assert np.all(np.linalg.eigvalsh(res.hessian) > 0)
    with pytest.raises(ValueError, match="curvature"):
        sqp(evaluate, np.zeros(2), 3, curvature="newton")
    with pytest.raises(ValueError, match="needs an evaluator"):
        sqp(_toy(False)[0], np.zeros(2), 3, curvature="gauss-newton")


def _cartpole_gp(n: int = 40) -> GPDynamics:
    g = torch.Generator().manual_seed(3)
    x = torch.cat([torch.randn(n, 5, generator=g, dtype=DT), 3 * torch.randn(n, 1, generator=g, dtype=DT)], 1)
    y = 0.1 * torch.randn(n, 4, generator=g, dtype=DT)
    log_hyp = torch.cat([torch.full((6, 4), 0.7, dtype=DT), torch.full((1, 4), -1.5, dtype=DT),
                         torch.full((1, 4), -3.0, dtype=DT)])
    return GPDynamics.from_data(x, y, log_hyp, x[:15].clone())


@pytest.mark.parametrize("curvature", ["auto", "bfgs"])
def test_controller_sqp_plans_feasibly_and_carries_its_hessian(curvature: str) -> None:
    wall = LinearConstraint.box(4, lower={0: -0.7})
    lo, hi = torch.tensor([-10.0], dtype=DT), torch.tensor([10.0], dtype=DT)
    ctl = MPCController(_cartpole_gp(), [2], cartpole_cost(pole_length=0.6), 6, lo, hi, wall,
                        replace(CONTROLLER_OPTIONS, max_iters=3, curvature=curvature))
    x = torch.tensor([-0.3, 0.0, 3.0, 0.0], dtype=DT)
    for _ in range(3):
        u, sol = ctl.act(x, torch.full((4,), 1e-4, dtype=DT))
        assert sol.backend == "numpy" and sol.status.startswith("SQP") and (sol.iterations <= 3 or sol.phase1)
        assert sol.hessian is not None and sol.hessian.shape == (6, 6) and ctl.hessian is sol.hessian
        assert bool((u.abs() <= 10.0).all()) and torch.isfinite(sol.margins).all()
        assert sol.feasible or (curvature == "bfgs" and sol.phase1)  # Gauss-Newton finds a feasible plan at once
        x = x + 0.05 * torch.tensor([1.0, 0.0, 0.1, 0.0], dtype=DT)
    ctl.reset()
    assert ctl.hessian is None and ctl.plan is None


def test_sqp_and_slsqp_agree_on_a_well_posed_plan() -> None:
    dyn, wall = _cartpole_gp(), LinearConstraint.box(4, lower={0: -0.7})
    lo, hi = torch.tensor([-10.0], dtype=DT), torch.tensor([10.0], dtype=DT)
    args = (torch.tensor([-0.3, 0.0, 3.0, 0.0], dtype=DT), 1e-4 * torch.eye(4, dtype=DT), dyn, [2],
            cartpole_cost(pole_length=0.6), 4, lo, hi, wall)
    a = solve_mpc(*args, MPCOptions(max_iters=60, tol=1e-10, solver="slsqp"))
    b = solve_mpc(*args, MPCOptions(max_iters=60, tol=1e-10, solver="sqp"))
    assert b.expected_cost <= a.expected_cost + 1e-5 and b.feasible
    with pytest.raises(ValueError, match="curvature must be one of"):
        solve_mpc(*args, MPCOptions(solver="sqp", curvature="exact"))  # type: ignore[arg-type]


def test_restoration_reaches_the_feasible_set_in_one_step_for_a_linear_constraint() -> None:
    evaluate, _ = _toy(False)
    seen: list[np.ndarray] = []

    def logged(v: np.ndarray, jac: bool):
        seen.append(v.copy())
        return evaluate(v, jac)

    steps, ok = restore(logged, np.array([-0.5, 0.2]), np.eye(2), 3)
    assert ok and steps == 1 and seen[-1].sum() > 0.5  # aimed inside by half the violation (0.8 / 2)
    assert seen[-1].sum() == pytest.approx(0.5 + 0.4 + 1e-5, abs=1e-9)
