"""GP-MPC with static latent state dims (meta-RL): ``x_aug = [x, h]``, the GP predicts only ``x``'s differences."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from tests.helpers.mc import assert_cov, assert_mean, sample
from workers.algorithms.costs import (
    ConstraintPenalty,
    PaddedCost,
    SaturatingCost,
    arm_reach_cost,
    cartpole_cost,
    pad_state,
    quadratic_target_cost,
)
from workers.algorithms.gp.dynamics import GPDynamics
from workers.algorithms.gp.features import state_features
from workers.algorithms.mpc import (
    CONTROLLER_OPTIONS,
    LinearConstraint,
    MPCController,
    MPCOptions,
    chance_z,
    constraint_margins,
    lift_constraint,
    lift_cost,
    predict_controls,
    solve_mpc,
)
from workers.algorithms.mpc.moment_matching_np import gp_arrays
from workers.algorithms.mpc.prediction import check_latent
from workers.algorithms.mpc.prediction_np import rollout, saturating_arrays

DT = torch.float64
#: cart-pole-like state ``[x, x_dot, theta, theta_dot]`` (angle 2) with two latent dims.
S, L, ANGLES, U = 4, 2, (2,), 1


def _spd(d: int, g: torch.Generator, scale: float) -> torch.Tensor:
    a = torch.randn(d, d, generator=g, dtype=DT)
    return scale * (a @ a.T / d + 0.05 * torch.eye(d, dtype=DT))


def _latent_gp(seed: int, sdim: int = S, ldim: int = L, n_angles: int = 1, udim: int = U, n: int = 30,
               sparse: bool = False, e: int | None = None) -> GPDynamics:
    """Random GP on inputs ``[phi(x_aug), u]``, ``D = (S - A + L) + 2A + U``, with ``E`` (default ``S``) targets."""
    g = torch.Generator().manual_seed(seed)
    d, e = sdim - n_angles + ldim + 2 * n_angles + udim, sdim if e is None else e
    x = torch.randn(n, d, generator=g, dtype=DT)
    y = 0.3 * torch.randn(n, e, generator=g, dtype=DT)
    log_hyp = torch.cat([0.4 + 0.3 * torch.randn(d, e, generator=g, dtype=DT),
                         -0.5 + 0.2 * torch.randn(1, e, generator=g, dtype=DT), torch.full((1, e), -2.0, dtype=DT)])
    return GPDynamics.from_data(x, y, log_hyp, x[:9] + 0.1 if sparse else None)


def _start(seed: int, correlated: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """``N(m0, s0)`` of ``[x, h]``: correlated, or block diagonal (``x`` and ``h`` independent)."""
    g = torch.Generator().manual_seed(500 + seed)
    m0 = 0.5 * torch.randn(S + L, generator=g, dtype=DT)
    if correlated:
        return m0, _spd(S + L, g, 0.03)
    return m0, torch.block_diag(_spd(S, g, 0.02), _spd(L, g, 0.2))


def _costs() -> dict[str, SaturatingCost]:
    return {"padded": pad_state(cartpole_cost(pole_length=0.6), L),  # the state map [I, 0]
            "full": quadratic_target_cost(torch.linspace(0.2, -0.2, S + L), torch.linspace(1.0, 0.5, S + L), 0.8)}


def _numpy(dyn, m0, s0, u, cost, cons, z, tangents=False):
    gp, ca = gp_arrays(dyn), saturating_arrays(cost)
    assert gp is not None and ca is not None
    return rollout(gp, m0.numpy(), s0.numpy(), u.numpy(), ANGLES, ca, cons.A.numpy(), cons.b.numpy(), z, tangents)


def _setup(seed: int, sparse: bool):
    g = torch.Generator().manual_seed(900 + seed)
    dyn = _latent_gp(seed, sparse=sparse)
    m0, s0 = _start(seed)
    u = 0.7 * torch.randn(5, U, generator=g, dtype=DT)
    cons = LinearConstraint(torch.randn(3, S + L, generator=g, dtype=DT), torch.tensor([0.5, 0.8, 1.0], dtype=DT))
    return dyn, m0, s0, u, cons


# --- (a) the NumPy pass against the torch reference -------------------------------------------------------------


@pytest.mark.parametrize("sparse", [False, True])
@pytest.mark.parametrize("which", ["padded", "full"])
def test_numpy_rollout_with_static_dims_equals_predict_controls(sparse: bool, which: str) -> None:
    dyn, m0, s0, u, cons = _setup(1, sparse)
    cost, z = _costs()[which], chance_z(0.05)
    ref = predict_controls(m0, s0, u, dyn, ANGLES, cost)
    ref_g = constraint_margins(ref.means, ref.covs, cons, z)
    assert ref.means.shape == (6, S + L) and ref.covs.shape == (6, S + L, S + L)
    for tangents in (False, True):
        r = _numpy(dyn, m0, s0, u, cost, cons, z, tangents)
        np.testing.assert_allclose(r.means, ref.means.numpy(), rtol=0, atol=1e-10)
        np.testing.assert_allclose(r.covs, ref.covs.numpy(), rtol=0, atol=1e-10)
        np.testing.assert_allclose(r.costs, ref.expected_costs.numpy(), rtol=0, atol=1e-10)
        np.testing.assert_allclose(r.margins, ref_g.numpy(), rtol=0, atol=1e-10)


@pytest.mark.parametrize("sparse", [False, True])
@pytest.mark.parametrize("which", ["padded", "full"])
def test_static_dim_tangents_equal_autograd(sparse: bool, which: str) -> None:
    dyn, m0, s0, u, cons = _setup(2, sparse)
    cost, z = _costs()[which], chance_z(0.1)

    def f(c: torch.Tensor) -> torch.Tensor:
        p = predict_controls(m0, s0, c, dyn, ANGLES, cost)
        return torch.cat([p.expected_costs, constraint_margins(p.means, p.covs, cons, z).reshape(-1)])

    ref = torch.autograd.functional.jacobian(f, u).reshape(-1, u.numel()).numpy()
    r = _numpy(dyn, m0, s0, u, cost, cons, z, tangents=True)
    assert r.d_costs is not None and r.d_margins is not None and r.gauss_newton is not None
    ours = np.concatenate([r.d_costs, r.d_margins.reshape(-1, u.numel())])
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-7 * max(1.0, float(np.abs(ref).max())))
    gn = r.gauss_newton
    assert np.allclose(gn, gn.T, atol=1e-12) and np.linalg.eigvalsh(gn).min() > -1e-10 * max(1.0, np.abs(gn).max())


def test_static_dim_tangents_equal_finite_differences() -> None:
    dyn, m0, s0, u, cons = _setup(3, False)
    cost, z, eps = _costs()["padded"], chance_z(0.05), 1e-6
    r = _numpy(dyn, m0, s0, u, cost, cons, z, tangents=True)
    assert r.d_costs is not None and r.d_margins is not None
    for k in range(u.numel()):
        step = torch.zeros(u.numel(), dtype=DT)
        step[k] = eps
        hi = _numpy(dyn, m0, s0, u + step.reshape(u.shape), cost, cons, z)
        lo = _numpy(dyn, m0, s0, u - step.reshape(u.shape), cost, cons, z)
        np.testing.assert_allclose(r.d_costs[:, k], (hi.costs - lo.costs) / (2 * eps), rtol=0, atol=1e-6)
        np.testing.assert_allclose(r.d_margins[:, :, k], (hi.margins - lo.margins) / (2 * eps), rtol=0, atol=1e-6)


# --- (b) one step against Monte Carlo; (c) the static block over the horizon ---------------------------------------


def test_one_step_with_latent_dims_matches_monte_carlo() -> None:
    """Joint draws of ``[x0, h]``, one GP step by sampling: mean, covariance and ``cov[x1, h]`` as moment matched."""
    dyn = _latent_gp(4, n=40)
    g = torch.Generator().manual_seed(44)
    m0 = torch.tensor([0.2, -0.1, 0.4, 0.3, 0.5, -0.4], dtype=DT)
    a = 0.1 * torch.randn(S + L, S + L, generator=g, dtype=DT)
    s0 = a @ a.T + torch.diag(torch.tensor([0.02, 0.03, 0.01, 0.02, 0.15, 0.1], dtype=DT))
    u = torch.tensor([[0.3]], dtype=DT)
    pred = predict_controls(m0, s0, u, dyn, ANGLES)
    x0 = sample(m0, s0, g, 100_000)
    mean, var = dyn.predict(torch.cat([state_features(x0, ANGLES), u.expand(x0.shape[0], -1)], 1))
    delta = mean + var.clamp_min(0.0).sqrt() * torch.randn(mean.shape, generator=g, dtype=DT)
    x1 = torch.cat([x0[:, :S] + delta, x0[:, S:]], 1)  # h_1 = h_0
    assert_mean(x1, pred.means[1])
    assert_cov(x1, x1, pred.covs[1])
    assert_cov(x1[:, :S], x0[:, S:], pred.covs[1, :S, S:])  # cov[x_1, h]
    assert float(pred.covs[1, :S, S:].sub(s0[:S, S:]).abs().max()) > 1e-3  # cov[delta, h] moved it


@pytest.mark.parametrize("backend", ["torch", "numpy"])
def test_latent_block_stays_the_prior_and_its_covariance_with_x_grows(backend: str) -> None:
    dyn = _latent_gp(5)
    m0, s0 = _start(5, correlated=False)
    u = 0.5 * torch.randn(8, U, generator=torch.Generator().manual_seed(5), dtype=DT)
    if backend == "torch":
        pred = predict_controls(m0, s0, u, dyn, ANGLES)
        means, covs = pred.means, pred.covs
    else:
        gp = gp_arrays(dyn)
        assert gp is not None
        r = rollout(gp, m0.numpy(), s0.numpy(), u.numpy(), ANGLES)
        means, covs = torch.from_numpy(r.means), torch.from_numpy(r.covs)
    assert torch.equal(means[:, S:], m0[S:].expand(9, L))
    assert torch.equal(covs[:, S:, S:], s0[S:, S:].expand(9, L, L))
    assert float(covs[0, :S, S:].abs().max()) == 0.0
    for t in range(1, 9):
        assert float(covs[t, :S, S:].abs().max()) > 1e-4, t
        assert torch.equal(covs[t], covs[t].T) and float(torch.linalg.eigvalsh(covs[t]).min()) > -1e-12
    assert float((means[1:, :S] - means[:-1, :S]).abs().max()) > 1e-3  # x itself does move


# --- (d) the solve and the controller on an augmented model ------------------------------------------------------


def _control_gp() -> GPDynamics:
    """``x = [p, theta]`` (angle 1), ``h`` (L = 1): ``dp = 0.4 u + 0.1 h``, ``dtheta = 0.1 sin theta`` on inputs
    ``[p, h, sin theta, cos theta, u]``."""
    g = torch.Generator().manual_seed(8)
    n = 60
    p, h = 2 * torch.rand(n, generator=g, dtype=DT) - 1, 2 * torch.rand(n, generator=g, dtype=DT) - 1
    th, u = math.pi * (2 * torch.rand(n, generator=g, dtype=DT) - 1), 2 * torch.rand(n, generator=g, dtype=DT) - 1
    inputs = torch.stack([p, h, torch.sin(th), torch.cos(th), u], 1)
    targets = torch.stack([0.4 * u + 0.1 * h, 0.1 * torch.sin(th)], 1) + 0.01 * torch.randn(n, 2, generator=g,
                                                                                            dtype=DT)
    log_hyp = torch.tensor([[1.0, 1.5], [0.7, 1.5], [1.0, 0.5], [1.0, 0.5], [0.7, 1.5], [-0.7, -1.5],
                            [math.log(0.01)] * 2], dtype=DT)
    return GPDynamics.from_data(inputs, targets, log_hyp)


P_GOAL, P_MAX = 1.0, 0.4
GOAL = SaturatingCost(torch.tensor([P_GOAL], dtype=DT), torch.eye(1, dtype=DT), 0.5, 2, (), torch.tensor([[1.0, 0.0]]))
WALL = LinearConstraint.box(2, upper={0: P_MAX})
LOW, HIGH = torch.tensor([-1.0], dtype=DT), torch.tensor([1.0], dtype=DT)
PRIOR = (torch.tensor([0.3], dtype=DT), torch.tensor([[0.05]], dtype=DT))


def test_solve_mpc_on_the_augmented_state_honours_bounds_and_the_chance_constraint() -> None:
    dyn = _control_gp()
    m0, s0 = torch.tensor([0.0, 0.2, PRIOR[0][0]], dtype=DT), torch.block_diag(1e-4 * torch.eye(2), PRIOR[1])
    cost, wall = lift_cost(GOAL, 1), lift_constraint(WALL, 1)
    assert isinstance(cost, SaturatingCost) and torch.equal(wall.A, torch.tensor([[1.0, 0.0, 0.0]], dtype=DT))
    free = solve_mpc(m0, s0, dyn, [1], cost, 5, LOW, HIGH, wall, MPCOptions(mode="none", solver="sqp", max_iters=20))
    assert float(free.prediction.means[1:, 0].max()) > P_MAX + 0.1  # without the constraint it would cross
    sol = solve_mpc(m0, s0, dyn, [1], cost, 5, LOW, HIGH, wall,
                    MPCOptions(mode="chance", delta=0.05, solver="sqp", max_iters=20))
    assert sol.backend == "numpy" and sol.feasible
    assert bool((sol.controls >= LOW).all() and (sol.controls <= HIGH).all())
    pred = sol.prediction
    g = constraint_margins(pred.means[:, :2], pred.covs[:, :2, :2], WALL, chance_z(0.05))
    assert float(g.max()) <= 1e-6 and float(g.max()) > -0.02  # honoured, and binding
    assert torch.equal(pred.means[:, 2], m0[2].expand(6)) and float(pred.covs[-1, 0, 2]) > 1e-4
    with pytest.raises(ValueError, match=r"cost acts on S=2 states, m0 has 3"):
        solve_mpc(m0, s0, dyn, [1], GOAL, 5, LOW, HIGH, wall)


class NoCondition:
    """A GPDynamics-like model without ``condition`` (as a sparse variational model would be)."""

    def __init__(self, gp: GPDynamics) -> None:
        self.support, self.beta, self.iK, self.log_hyp = gp.support, gp.beta, gp.iK, gp.log_hyp
        self.input_dim, self.output_dim, self._gp = gp.input_dim, gp.output_dim, gp

    def moments(self, m: torch.Tensor, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self._gp.moments(m, s)


def test_controller_with_a_latent_prior_plans_on_the_augmented_state() -> None:
    dyn = _control_gp()
    ctl = MPCController(dyn, [1], GOAL, 5, LOW, HIGH, WALL, replace(CONTROLLER_OPTIONS, max_iters=10), latent=PRIOR)
    g = torch.Generator().manual_seed(9)
    x = torch.tensor([0.0, 0.2], dtype=DT)
    for _ in range(4):
        u, sol = ctl.act(x, torch.full((2,), 1e-4, dtype=DT))
        assert sol.backend == "numpy" and sol.feasible and abs(float(u)) <= 1.0
        pred = sol.prediction
        assert pred.means.shape == (6, 3) and torch.equal(pred.means[0], torch.cat([x, PRIOR[0]]))
        assert torch.equal(pred.covs[0], torch.block_diag(torch.diag(torch.full((2,), 1e-4, dtype=DT)), PRIOR[1]))
        g_x = constraint_margins(pred.means[:, :2], pred.covs[:, :2, :2], WALL, chance_z(0.05))
        assert float(g_x.max()) <= 1e-6
        x_next = x + torch.stack([0.4 * u[0] + 0.03, 0.1 * torch.sin(x[1])]) + 0.01 * torch.randn(
            2, generator=g, dtype=DT)
        ctl.observe(x, u, x_next)  # conditions on [phi([x, mu_h]), u] -> x_next - x
        assert torch.allclose(ctl.dynamics.inputs[-1], torch.cat([state_features(torch.cat([x, PRIOR[0]]), [1]), u]))
        assert torch.equal(ctl.dynamics.targets[-1], x_next - x)
        x = x_next
    assert ctl.dynamics.inputs.shape == (64, 5)
    ctl.set_latent(torch.tensor([-0.5], dtype=DT), torch.tensor([[0.01]], dtype=DT))
    _, sol = ctl.act(x)
    assert float(sol.prediction.means[0, 2]) == -0.5 and float(sol.prediction.covs[3, 2, 2]) == 0.01
    # a model that cannot be conditioned: observe records nothing
    quiet = MPCController(NoCondition(dyn), [1], GOAL, 5, LOW, HIGH, WALL, replace(CONTROLLER_OPTIONS, max_iters=5),
                          latent=PRIOR)
    u, sol = quiet.act(x)
    assert sol.backend == "numpy"
    quiet.observe(x, u, x)
    assert quiet.pending == 0
    quiet.flush()
    with pytest.raises(ValueError, match="latent prior"):
        ctl.set_latent(torch.zeros(2, dtype=DT), torch.eye(1, dtype=DT))
    with pytest.raises(ValueError, match="positive semidefinite"):
        ctl.set_latent(torch.zeros(1, dtype=DT), -torch.eye(1, dtype=DT))


# --- (e) mismatched dims -----------------------------------------------------------------------------------------


def test_mismatched_model_dims_raise_with_the_expected_dims() -> None:
    m0, s0 = _start(6)
    u = torch.zeros(3, U, dtype=DT)
    too_many = _latent_gp(6, e=S + L + 1)  # E = 7 outputs for a 6-dim planned state
    with pytest.raises(ValueError, match=r"E=7 state differences, the state has S=6"):
        predict_controls(m0, s0, u, too_many, ANGLES)
    gp = gp_arrays(too_many)
    assert gp is not None
    with pytest.raises(ValueError, match=r"E=7, the plan needs D=8 .* and E <= 6"):
        rollout(gp, m0.numpy(), s0.numpy(), u.numpy(), ANGLES)
    short = _latent_gp(6, ldim=1)  # D = 7: a model with one latent dim, planned with two
    with pytest.raises(ValueError, match=r"dynamics expects D=7 inputs, but \[phi\(x\), u\] has .* = 8"):
        predict_controls(m0, s0, u, short, ANGLES)
    gp = gp_arrays(short)
    assert gp is not None
    with pytest.raises(ValueError, match=r"dynamics maps D=7 inputs to E=4, the plan needs D=8"):
        rollout(gp, m0.numpy(), s0.numpy(), u.numpy(), ANGLES, tangents=True)
    cost = _costs()["padded"]
    with pytest.raises(ValueError, match=r"the plan needs D=8"):
        solve_mpc(m0, s0, short, ANGLES, cost, 3, LOW, HIGH)
    ctl = MPCController(_latent_gp(6), ANGLES, cartpole_cost(pole_length=0.6), 3, LOW, HIGH, latent=PRIOR)
    with pytest.raises(ValueError, match=r"dynamics maps D=8 inputs to E=4, the plan needs D=7"):  # L = 1, not 2
        ctl.act(torch.zeros(S, dtype=DT))


# --- the lifting helpers ----------------------------------------------------------------------------------------


def test_pad_state_and_pad_ignore_the_latent_dims() -> None:
    g = torch.Generator().manual_seed(10)
    m, s = torch.randn(S + L, generator=g, dtype=DT), _spd(S + L, g, 0.1)
    xs = torch.randn(7, S + L, generator=g, dtype=DT)
    arm = arm_reach_cost((0.5, 0.4), (0.3, 0.5), state_dim=S)
    for base in (cartpole_cost(pole_length=0.6), arm):
        lifted = pad_state(base, L)
        assert isinstance(lifted, SaturatingCost) and saturating_arrays(lifted) is not None
        assert lifted.state_dim == S + L and pad_state(base, 0) is base
        assert torch.allclose(lifted.expected(m, s), base.expected(m[:S], s[:S, :S]), atol=1e-14, rtol=0)
        assert torch.allclose(lifted(xs), base(xs[:, :S]), atol=1e-14, rtol=0)
    penalty = ConstraintPenalty(cartpole_cost(pole_length=0.6), torch.tensor([1.0, 0, 0, 0], dtype=DT), 0.3)
    wrapped = pad_state(penalty, L)
    assert isinstance(wrapped, PaddedCost) and wrapped.state_dim == S + L and saturating_arrays(wrapped) is None
    assert torch.equal(wrapped.expected(m, s), penalty.expected(m[:S], s[:S, :S]))
    assert torch.equal(wrapped(xs), penalty(xs[:, :S]))
    with pytest.raises(ValueError, match="state_dim"):
        pad_state(penalty, L, state_dim=3)
    with pytest.raises(ValueError, match="extra"):
        pad_state(penalty, -1)
    box = LinearConstraint.box(S, lower={0: -0.7}, upper={2: 3.0})
    wide = box.pad(L)
    assert wide.state_dim == S + L and torch.equal(wide.A[:, :S], box.A) and not bool(wide.A[:, S:].any())
    assert torch.equal(wide.b, box.b)
    mean, cov = check_latent(torch.zeros(2), torch.tensor([[1.0, 0.2], [0.2, 0.5]]))
    assert mean.dtype == DT and cov.dtype == DT
