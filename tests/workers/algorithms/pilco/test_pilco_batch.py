"""The batched long-term prediction equals the per-policy one, and its gradient is right."""

from __future__ import annotations

import pytest
import torch

from workers.algorithms.costs import ConstraintPenalty, SaturatingCost, arm_reach_cost, cartpole_cost
from workers.algorithms.gp.dynamics import GPDynamics
from workers.algorithms.gp.features import joint_with_trig
from workers.algorithms.gp.moment_matching import gp_precompute, moment_match_precomputed
from workers.algorithms.pilco.batch import batched_total_cost, joint_with_trig_batch, moment_match_batch
from workers.algorithms.pilco.policies import LinearPolicy, RBFPolicy
from workers.algorithms.pilco.policy_search import fresh_starts, optimise_policy, rollout_prediction, screen_policies

DT = torch.float64


def _gaussians(g: torch.Generator, b: int, d: int, scale: float = 0.1) -> tuple[torch.Tensor, torch.Tensor]:
    m = torch.randn(b, d, generator=g, dtype=DT)
    a = scale * torch.randn(b, d, d, generator=g, dtype=DT)
    return m, a @ a.transpose(-1, -2) + 1e-3 * torch.eye(d, dtype=DT)


def _cartpole(seed: int, n: int = 20, n_basis: int = 5):
    """A cart-pole-shaped GP (D = 6, E = 4) on random data, its p(x0) and a template RBF policy."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 6, generator=g, dtype=DT)
    y = 0.2 * torch.randn(n, 4, generator=g, dtype=DT)
    log_hyp = torch.cat([0.3 * torch.randn(6, 4, generator=g, dtype=DT) + 0.5,
                         torch.full((1, 4), -0.7, dtype=DT), torch.full((1, 4), -2.0, dtype=DT)])
    dyn = GPDynamics.from_data(x, y, log_hyp)
    m0, s0 = torch.tensor([0.0, 0.0, 0.3, 0.0], dtype=DT), 0.01 * torch.eye(4, dtype=DT)
    pol = RBFPolicy.initial(m0, s0, [10.0], n_basis, g, angle_idx=[2], target_scale=0.5)
    return g, dyn, m0, s0, pol


def test_joint_with_trig_batch_matches_per_row() -> None:
    g = torch.Generator().manual_seed(0)
    m, s = _gaussians(g, 3, 5)
    for angles in ([2], [0, 3]):
        mz, sz = joint_with_trig_batch(m, s, angles)
        for i in range(3):
            mi, si, _ = joint_with_trig(m[i], s[i], angles)
            assert torch.allclose(mz[i], mi, atol=1e-13, rtol=0) and torch.allclose(sz[i], si, atol=1e-13, rtol=0)


@pytest.mark.parametrize("e", [1, 3])
def test_moment_match_batch_matches_per_row(e: int) -> None:
    g = torch.Generator().manual_seed(e)
    n, d, b = 12, 4, 3
    x, y = torch.randn(n, d, generator=g, dtype=DT), torch.randn(n, e, generator=g, dtype=DT)
    log_hyp = torch.cat([0.2 * torch.randn(d, e, generator=g, dtype=DT), torch.zeros(1, e, dtype=DT),
                         torch.full((1, e), -1.0, dtype=DT)])
    beta, ik = gp_precompute(x, y, log_hyp)
    m, s = _gaussians(g, b, d, 0.3)
    for k in (ik, None):
        mb, sb, vb = moment_match_batch(x[None], beta[None], k, log_hyp[None], m, s)
        for i in range(b):
            mi, si, vi = moment_match_precomputed(x, beta, k, log_hyp, m[i], s[i])
            assert torch.allclose(mb[i], mi, atol=1e-12, rtol=0)
            assert torch.allclose(sb[i], si, atol=1e-12, rtol=0)
            assert torch.allclose(vb[i], vi, atol=1e-12, rtol=0)


def _per_policy(m0, s0, dyn, pol, thetas, horizon, cost, obs):
    return torch.stack([rollout_prediction(m0, s0, dyn, pol.with_flat(t), horizon, cost, obs).total for t in thetas])


def test_batched_j_equals_per_policy_j_cartpole_with_noise() -> None:
    g, dyn, m0, s0, pol = _cartpole(0)
    thetas = pol.to_flat() + 0.3 * torch.randn(4, pol.num_params, generator=g, dtype=DT)
    cost = cartpole_cost(0.6, 0.25)
    obs = torch.full((4,), 1e-4, dtype=DT)
    jb = batched_total_cost(m0, s0, dyn, pol, thetas, 8, cost, obs)
    assert jb.shape == (4,)
    assert torch.allclose(jb, _per_policy(m0, s0, dyn, pol, thetas, 8, cost, obs), atol=1e-10, rtol=0)
    # the wall penalty (ConstraintPenalty) and a cost that maps the state first (no shared trig joint)
    wall = ConstraintPenalty(cost, torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=DT), 0.2)
    assert torch.allclose(batched_total_cost(m0, s0, dyn, pol, thetas, 6, wall),
                          _per_policy(m0, s0, dyn, pol, thetas, 6, wall, None), atol=1e-10, rtol=0)
    mapped = SaturatingCost(cost.target, cost.W, 0.25, 4, (2,), cost.A, torch.eye(4, dtype=DT))
    assert torch.allclose(batched_total_cost(m0, s0, dyn, pol, thetas, 6, mapped),
                          _per_policy(m0, s0, dyn, pol, thetas, 6, mapped, None), atol=1e-10, rtol=0)


def test_batched_j_linear_policy_two_angles_and_a_generic_dynamics_model() -> None:
    g = torch.Generator().manual_seed(3)
    # the arm's layout: state [q1, q2, dq1, dq2], angles (0, 1), two torques; D = 6 + 2, E = 4
    x, y = torch.randn(15, 8, generator=g, dtype=DT), 0.1 * torch.randn(15, 4, generator=g, dtype=DT)
    log_hyp = torch.cat([torch.full((8, 4), 0.7, dtype=DT), torch.full((1, 4), -1.0, dtype=DT),
                         torch.full((1, 4), -2.5, dtype=DT)])
    dyn = GPDynamics.from_data(x, y, log_hyp)
    pol = LinearPolicy.initial(4, [2.0, 1.5], angle_idx=[0, 1], generator=g, scale=0.3)
    thetas = pol.to_flat() + 0.2 * torch.randn(3, pol.num_params, generator=g, dtype=DT)
    m0, s0 = torch.tensor([0.1, -0.2, 0.0, 0.0], dtype=DT), 0.02 * torch.eye(4, dtype=DT)
    cost = arm_reach_cost((0.5, 0.4), (0.3, 0.5))
    want = _per_policy(m0, s0, dyn, pol, thetas, 5, cost, None)
    assert torch.allclose(batched_total_cost(m0, s0, dyn, pol, thetas, 5, cost), want, atol=1e-10, rtol=0)

    class Plain:  # a dynamics model with moments only: evaluated per policy
        def moments(self, m, s):
            return dyn.moments(m, s)

    assert torch.allclose(batched_total_cost(m0, s0, Plain(), pol, thetas, 5, cost), want, atol=1e-10, rtol=0)


def test_batched_j_gradcheck() -> None:
    g, dyn, m0, s0, pol = _cartpole(1, n=6, n_basis=3)
    thetas = (pol.to_flat() + 0.2 * torch.randn(2, pol.num_params, generator=g, dtype=DT)).requires_grad_(True)
    cost = cartpole_cost(0.6, 0.25)
    obs = torch.full((4,), 1e-4, dtype=DT)
    assert torch.autograd.gradcheck(lambda t: batched_total_cost(m0, s0, dyn, pol, t, 3, cost, obs), (thetas,))


def test_batched_total_cost_refuses_bad_shapes() -> None:
    _, dyn, m0, s0, pol = _cartpole(2)
    cost = cartpole_cost(0.6, 0.25)
    with pytest.raises(ValueError, match=r"thetas must be \(B, "):
        batched_total_cost(m0, s0, dyn, pol, pol.to_flat(), 3, cost)
    with pytest.raises(ValueError, match="initial state mean must have length 4"):
        batched_total_cost(m0[:3], s0[:3, :3], dyn, pol, pol.to_flat()[None], 3, cost)
    with pytest.raises(ValueError, match="horizon"):
        batched_total_cost(m0, s0, dyn, pol, pol.to_flat()[None], 0, cost)
    with pytest.raises(ValueError, match="obs_noise_var"):
        batched_total_cost(m0, s0, dyn, pol, pol.to_flat()[None], 3, cost, torch.ones(3, dtype=DT))


# --------------------------------------------------------------------------- restarts from fresh policies


def test_fresh_starts_are_fresh_and_seeded() -> None:
    _, _, m0, s0, pol = _cartpole(4, n_basis=6)
    a = fresh_starts(pol, m0, s0, 3, torch.Generator().manual_seed(7))
    b = fresh_starts(pol, m0, s0, 3, torch.Generator().manual_seed(7))
    c = fresh_starts(pol, m0, s0, 3, torch.Generator().manual_seed(8))
    assert a.shape == (3, pol.num_params) and torch.equal(a, b) and not torch.equal(a, c)
    for i in range(3):  # far from the warm start and from each other, each a valid initial policy
        assert (a[i] - pol.to_flat()).abs().max() > 0.1
        assert all((a[i] - a[j]).abs().max() > 0.1 for j in range(3) if j != i)
        fresh = pol.with_flat(a[i])
        assert torch.allclose(fresh.log_lengthscales, torch.zeros_like(fresh.log_lengthscales))
    lin = LinearPolicy.initial(4, [10.0], angle_idx=[2])
    rows = fresh_starts(lin, m0, s0, 2, torch.Generator().manual_seed(0))
    assert rows.shape == (2, lin.num_params) and bool((rows != 0).any())
    with pytest.raises(ValueError, match="count"):
        fresh_starts(pol, m0, s0, 0, torch.Generator())


def _screen_setup():
    g, dyn, m0, s0, pol = _cartpole(5, n=25, n_basis=4)
    return g, dyn, m0, s0, pol, cartpole_cost(0.6, 0.25)


def test_screen_keeps_each_starts_best_j() -> None:
    g, dyn, m0, s0, pol, cost = _screen_setup()
    starts = fresh_starts(pol, m0, s0, 3, g)
    res = screen_policies(pol, starts, dyn, m0, s0, cost, 6, iterations=4)
    before = batched_total_cost(m0, s0, dyn, pol, starts, 6, cost).detach()
    assert res.thetas.shape == starts.shape and res.J.shape == (3,) and res.evaluations >= 2
    assert bool((before + 1e-12 >= res.J).all()) and bool((before > res.J).any())
    # J is the predicted J of the kept parameters, row by row
    again = batched_total_cost(m0, s0, dyn, pol, res.thetas, 6, cost).detach()
    assert torch.allclose(again, res.J, atol=1e-10, rtol=0)
    with pytest.raises(ValueError, match="starts must be"):
        screen_policies(pol, starts[0], dyn, m0, s0, cost, 6)


def test_optimise_policy_continues_the_best_screened_start() -> None:
    g, dyn, m0, s0, pol, cost = _screen_setup()
    cands = fresh_starts(pol, m0, s0, 3, g)
    res = optimise_policy(pol, dyn, m0, s0, cost, 6, iterations=3, candidates=cands, screen_iters=3)
    assert len(res.screen_J) == 4 and res.chosen == min(range(4), key=lambda i: res.screen_J[i])
    assert res.J_after <= min(res.screen_J) + 1e-12 and res.J_after <= res.J_before
    # a warm start far worse than every candidate is not the one continued
    bad = pol.with_flat(pol.to_flat() + 3.0)
    res_bad = optimise_policy(bad, dyn, m0, s0, cost, 6, iterations=2, candidates=cands, screen_iters=3)
    assert res_bad.screen_J[0] > min(res_bad.screen_J[1:]) and res_bad.chosen != 0
    # re-initialising: the warm start is neither screened nor kept, even when it is the best
    good = res.policy
    re = optimise_policy(good, dyn, m0, s0, cost, 6, iterations=1, candidates=cands, screen_iters=1,
                         keep_start=False)
    assert len(re.screen_J) == 3 and not torch.equal(re.policy.to_flat(), good.to_flat())
    with pytest.raises(ValueError, match="keep_start=False needs candidates"):
        optimise_policy(pol, dyn, m0, s0, cost, 6, keep_start=False)
    with pytest.raises(ValueError, match="candidates must be"):
        optimise_policy(pol, dyn, m0, s0, cost, 6, candidates=cands[:, :3])
