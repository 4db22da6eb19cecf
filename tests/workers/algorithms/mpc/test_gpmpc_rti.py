"""GP-MPC's real-time iteration: the prepared QP, its feedback on the measured state, late states, a whole trial."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest
import torch

from tests.helpers.mpc_models import random_model
from workers.algorithms.costs import cartpole_cost, quadratic_target_cost
from workers.algorithms.gp.dynamics import GPDynamics
from workers.algorithms.mpc import (
    CONTROLLER_OPTIONS,
    LinearConstraint,
    MPCController,
    feedback,
    linearise,
    numpy_plan,
    rollout,
    solve_qp,
)

DT = torch.float64
LOW, HIGH = torch.tensor([-2.0], dtype=DT), torch.tensor([2.0], dtype=DT)
OBS = torch.full((4,), 1e-4, dtype=DT)
START = torch.tensor([0.1, 0.0, 0.2, 0.0], dtype=DT)
WALL = LinearConstraint(torch.tensor([[-1.0, 0.0, 0.0, 0.0]], dtype=DT), torch.tensor([0.7], dtype=DT))


def _controller(iters: int = 3, steps: int = 8, **kw: object) -> MPCController:
    """A controller planning to the end of its ``steps`` (the shrinking horizon these tests follow)."""
    kw.setdefault("horizon_mode", "to_end")
    dyn = random_model("exact", 4, 1, 1, seed=11)
    return MPCController(dyn, (2,), cartpole_cost(pole_length=0.6), 3, LOW, HIGH, WALL,
                         replace(CONTROLLER_OPTIONS, max_iters=iters), steps=steps, **kw)  # type: ignore[arg-type]


def test_feedback_with_no_deviation_returns_the_prepared_control() -> None:
    ctl = _controller()
    prep = ctl.prepare(OBS, start=START)
    assert prep is not None and prep.step == 0 and prep.qp is not None and prep.on_time
    assert prep.controls.shape == (8, 1) and torch.equal(prep.m_pred, START)
    u, sol = ctl.act(START.clone(), OBS, step=0)
    assert ctl.last_path == "feedback" and torch.allclose(u, prep.controls[0], atol=1e-12, rtol=0)
    assert torch.equal(sol.controls, ctl.plan) and ctl.prepared is None  # used once
    # the next preparation plans step 1 from the one-step prediction under u_0, the measurement covariance
    nxt = ctl.prepare(OBS)
    assert nxt is not None and nxt.step == 1 and nxt.controls.shape == (7, 1)
    s1 = torch.diag(OBS)
    assert torch.allclose(nxt.solution.prediction.covs[0], s1, atol=1e-15, rtol=0)


def test_feedback_with_a_deviation_is_the_qp_of_the_linearised_problem() -> None:
    ctl = _controller()
    prep = ctl.prepare(OBS, start=START)
    assert prep is not None and prep.qp is not None
    dx = torch.tensor([0.03, -0.1, 0.05, 0.2], dtype=DT)
    u, sol = ctl.act(START + dx, OBS, step=0)
    assert ctl.last_path == "feedback"
    # the linearised problem, built here from the rollout's slopes at the prepared SQP plan
    cost, cons = ctl.cost, ctl.constraint
    plan = numpy_plan(ctl.dynamics, cost, "numpy", (2,), cons, ctl.options.z)
    assert plan is not None and cons is not None
    v_star = prep.solution.controls.reshape(-1).numpy() / 2.0  # u = 2 v on [-2, 2]
    r = rollout(plan.gp, START.numpy(), torch.diag(OBS).numpy(), prep.solution.controls.numpy(), (2,), plan.cost,
                cons.A.numpy(), cons.b.numpy(), ctl.options.z, True, state_tangents=True)
    assert r.gauss_newton is not None and r.d_costs is not None and r.d_margins is not None
    assert r.gauss_newton_m0 is not None and r.d_margins_m0 is not None
    gn = 4.0 * r.gauss_newton
    hess = gn + 1e-2 * np.trace(gn) / gn.shape[0] * np.eye(gn.shape[0])
    grad = 2.0 * r.d_costs.sum(0) + 2.0 * r.gauss_newton_m0 @ dx.numpy()
    g = r.margins.reshape(-1) + r.d_margins_m0.reshape(-1, 4) @ dx.numpy()
    d, _ = solve_qp(hess, grad, 2.0 * r.d_margins.reshape(-1, 8), g, -1.0 - v_star, 1.0 - v_star)
    want = 2.0 * np.clip(v_star + d, -1.0, 1.0)
    np.testing.assert_allclose(sol.controls.reshape(-1).numpy(), want, rtol=0, atol=1e-9)
    assert float(u) == pytest.approx(want[0], abs=1e-9) and abs(float(u) - float(prep.controls[0])) > 1e-4
    # and the same through the module's own pieces
    qp = linearise(plan, START, torch.diag(OBS), prep.solution.controls, LOW, HIGH)
    assert qp is not None
    assert torch.allclose(feedback(qp, dx), sol.controls, atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match="dx must be"):
        feedback(qp, dx[:2])


def test_a_late_state_gets_the_prepared_control_at_once() -> None:
    ctl = _controller()
    t0 = time.perf_counter()
    prep = ctl.prepare(OBS, deadline=time.perf_counter() - 1.0, start=START)  # the deadline already passed
    assert prep is not None and not prep.on_time and prep.qp is None and torch.equal(prep.controls,
                                                                                     prep.solution.controls)
    prep_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    u, sol = ctl.act(START + 0.05, OBS, step=0)
    act_s = time.perf_counter() - t1
    assert ctl.last_path == "late" and torch.equal(u, prep.controls[0]) and torch.equal(sol.controls, prep.controls)
    assert act_s < 0.2 * prep_s + 1e-3  # no rollout: a copy of the prepared plan
    # a preparation done in time, but the state flagged late: the prepared plan's first control too
    done = ctl.prepare(OBS)
    assert done is not None and done.on_time and done.qp is not None
    u2, _ = ctl.act(START, OBS, step=1, late=True)
    assert ctl.last_path == "late" and torch.equal(u2, done.controls[0])
    # a preparation for another step is not used: a full solve
    ctl.prepare(OBS)
    ctl.act(START, OBS, step=5)
    assert ctl.last_path == "solve"


def test_the_deadline_bounds_the_preparation() -> None:
    ctl = _controller(iters=50)
    t0 = time.perf_counter()
    prep = ctl.prepare(OBS, deadline=t0 + 0.05, start=START)
    assert prep is not None and prep.solution.iterations < 50 and "deadline" in prep.solution.status
    assert time.perf_counter() - t0 < 0.6


def _double_integrator_gp() -> GPDynamics:
    """A GP of ``p' = p + 0.1 v``, ``v' = v + 0.1 u`` from 60 seeded samples (inputs ``[p, v, u]``)."""
    g = torch.Generator().manual_seed(3)
    x = torch.cat([torch.rand(60, 2, generator=g, dtype=DT) * 2 - 1, torch.rand(60, 1, generator=g, dtype=DT) * 4 - 2],
                  1)
    y = torch.stack([0.1 * x[:, 1], 0.1 * x[:, 2]], 1)
    log_hyp = torch.tensor([[1.5, 1.5], [1.5, 1.5], [1.5, 1.5], [-1.0, -1.0], [-6.0, -6.0]], dtype=DT)
    return GPDynamics.from_data(x, y, log_hyp)


@pytest.mark.parametrize(("mode", "share", "near"), [("to_end", 0.01, 0.1), ("fixed", 0.05, 0.2)])
def test_rti_over_a_trial_tracks_the_full_solve_on_a_known_model(mode: str, share: float, near: float) -> None:
    """The plant is the planner's own GP (its mean step), a smooth problem: RTI's controls follow the full
    solve's closely, and every step's control comes from the feedback QP. Planning to the end, the problem
    changes little from step to step (0.25 % of the control range seen); a fixed 5-step window moves its end
    each step, so the prepared solution is one iteration behind a moving target (3 % seen), and both it and
    the full solve end short of the target after 15 steps (0.38 of 0.5 seen)."""
    steps, obs = 15, torch.full((2,), 1e-4, dtype=DT)
    dyn = _double_integrator_gp()
    cost = quadratic_target_cost([0.5, 0.0], [1.0, 0.2], width=1.0)
    wall = LinearConstraint(torch.tensor([[1.0, 0.0]], dtype=DT), torch.tensor([0.55], dtype=DT))
    opts = replace(CONTROLLER_OPTIONS, max_iters=3)
    full, fast = (MPCController(dyn, (), cost, 5, LOW, HIGH, wall, opts, steps=steps,
                                horizon_mode=mode)  # type: ignore[arg-type]
                  for _ in range(2))

    def plant(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        mean, _ = dyn.predict(torch.cat([x, u])[None])
        return x + mean[0]

    start = torch.tensor([-0.3, 0.0], dtype=DT)
    x_a, x_b = start.clone(), start.clone()
    us_a, us_b, paths = [], [], []
    fast.prepare(obs, start=start)
    for t in range(steps):
        u_a, _ = full.act(x_a, obs, step=t)
        u_b, _ = fast.act(x_b, obs, step=t)
        paths.append(fast.last_path)
        fast.prepare(obs)
        us_a.append(float(u_a))
        us_b.append(float(u_b))
        x_a, x_b = plant(x_a, u_a), plant(x_b, u_b)
    assert paths == ["feedback"] * steps and fast.prepared is None  # nothing to prepare after the last step
    gap = np.abs(np.array(us_a) - np.array(us_b))
    assert gap.max() < share * 4.0  # a share of the control range
    assert torch.allclose(x_a, x_b, atol=0.02) and abs(float(x_b[0]) - 0.5) < near  # the target
