"""Long-term prediction, policy optimisation and the saturating costs."""

from __future__ import annotations

import math

import pytest
import torch

from workers.algorithms.costs import SaturatingCost, cartpole_cost, quadratic_target_cost
from workers.algorithms.gp.dynamics import GPDynamics, GPTrainConfig, train_dynamics
from workers.algorithms.gp.features import state_features
from workers.algorithms.pilco.policies import LinearPolicy, RBFPolicy
from workers.algorithms.pilco.policy_search import optimise_policy, propagate, rollout_prediction

DT = torch.float64




def _pendulum_setup(seed: int = 0):
    """State [theta, theta_dot] with the angle in dim 0; GP input [theta_dot, sin, cos, u]."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(8, 4, generator=g, dtype=DT)
    y = 0.3 * torch.randn(8, 2, generator=g, dtype=DT)
    log_hyp = torch.tensor([[0.2, 0.0], [0.3, 0.4], [0.1, -0.1], [0.5, 0.2], [-1.0, -0.5], [-3.0, -3.0]],
                           dtype=DT)
    dyn = GPDynamics.from_data(x, y, log_hyp)
    pol = RBFPolicy.initial(torch.tensor([0.1, 0.0], dtype=DT), 0.2 * torch.eye(2, dtype=DT), [1.5], 3, g,
                            angle_idx=[0], target_scale=0.5)
    return g, dyn, pol


def test_propagate_point_mass_is_one_deterministic_step() -> None:
    _, dyn, pol = _pendulum_setup()
    x = torch.tensor([0.4, -0.3], dtype=DT)
    m1, s1 = propagate(x, torch.zeros(2, 2, dtype=DT), dyn, pol, angle_idx=[0])
    gp_in = torch.cat([state_features(x, [0]), pol.act(x)])[None]
    mean, var = dyn.predict(gp_in)
    assert torch.allclose(m1, x + mean[0], atol=1e-10)
    assert torch.allclose(s1, torch.diag(var[0]), atol=1e-10)


def test_propagate_gradcheck() -> None:
    _, dyn, pol = _pendulum_setup(1)
    m = torch.tensor([0.3, -0.2], dtype=DT, requires_grad=True)
    s = torch.tensor([[0.05, 0.01], [0.01, 0.08]], dtype=DT, requires_grad=True)
    theta = pol.to_flat().clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b, t: propagate(a, b, dyn, pol.with_flat(t)), (m, s, theta))


def test_propagate_observation_noise_and_errors() -> None:
    _, dyn, pol = _pendulum_setup(2)
    m, s = torch.tensor([0.3, -0.2], dtype=DT), 0.05 * torch.eye(2, dtype=DT)
    m1, s1 = propagate(m, s, dyn, pol, obs_noise_var=torch.tensor([0.01, 0.01], dtype=DT))
    assert m1.shape == (2,) and torch.linalg.eigvalsh(s1).min() > 0
    with pytest.raises(ValueError, match="differs from the policy"):
        propagate(m, s, dyn, pol, angle_idx=[1])
    with pytest.raises(ValueError, match="obs_noise_var"):
        propagate(m, s, dyn, pol, obs_noise_var=torch.ones(3, dtype=DT))
    with pytest.raises(ValueError, match="state mean must have length 2"):
        propagate(torch.zeros(3, dtype=DT), torch.eye(3, dtype=DT), dyn, pol)
    small = GPDynamics.from_data(dyn.inputs, dyn.targets[:, :1], dyn.log_hyp[:, :1])
    with pytest.raises(ValueError, match="state differences"):
        propagate(m, s, small, pol)


def test_rollout_prediction_shapes_and_total() -> None:
    _, dyn, pol = _pendulum_setup(3)
    cost = SaturatingCost(torch.tensor([0.0, -1.0], dtype=DT), torch.eye(2, dtype=DT), 0.5, 2, (0,),
                          torch.tensor([[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]], dtype=DT))
    m0, s0 = torch.tensor([0.1, 0.0], dtype=DT), 0.01 * torch.eye(2, dtype=DT)
    pred = rollout_prediction(m0, s0, dyn, pol, 5, cost)
    assert pred.means.shape == (6, 2) and pred.covs.shape == (6, 2, 2) and pred.costs.shape == (5,)
    assert torch.equal(pred.means[0], m0)
    assert torch.allclose(pred.total, pred.costs.sum())
    assert torch.allclose(pred.costs[0], cost.expected(pred.means[1], pred.covs[1]))
    with pytest.raises(ValueError, match="horizon"):
        rollout_prediction(m0, s0, dyn, pol, 0, cost)


def test_optimise_policy_lowers_cost_on_linear_system() -> None:
    g = torch.Generator().manual_seed(4)
    xu = torch.cat([3 * torch.rand(60, 2, generator=g, dtype=DT) - 1.5,
                    4 * torch.rand(60, 1, generator=g, dtype=DT) - 2], 1)
    delta = torch.stack([0.1 * xu[:, 1], 0.1 * xu[:, 2]], 1)  # double integrator, dt = 0.1
    dyn = train_dynamics(xu, delta, g, GPTrainConfig(iterations=60, restarts=1, lr=0.1))
    cost = quadratic_target_cost([0.0, 0.0], [1.0, 0.1], width=1.0)
    m0, s0 = torch.tensor([1.0, 0.0], dtype=DT), 0.01 * torch.eye(2, dtype=DT)
    pol = LinearPolicy.initial(2, [2.0])
    res = optimise_policy(pol, dyn, m0, s0, cost, horizon=15, generator=g, iterations=8, restarts=2)
    assert res.J_after < res.J_before - 0.5
    assert res.prediction.means.shape == (16, 2)
    assert math.isclose(res.J_after, float(res.prediction.total))
    assert res.policy.W[0, 0] < 0  # pushes the position back to the origin
    assert len(res.restart_J) == 2 and res.evaluations > 2


def test_a_restart_ends_when_j_stops_improving_relatively() -> None:
    g = torch.Generator().manual_seed(4)
    xu = torch.cat([3 * torch.rand(60, 2, generator=g, dtype=DT) - 1.5,
                    4 * torch.rand(60, 1, generator=g, dtype=DT) - 2], 1)
    dyn = train_dynamics(xu, torch.stack([0.1 * xu[:, 1], 0.1 * xu[:, 2]], 1), g,
                         GPTrainConfig(iterations=60, restarts=1, lr=0.1))
    cost = quadratic_target_cost([0.0, 0.0], [1.0, 0.1], width=1.0)
    m0, s0 = torch.tensor([1.0, 0.0], dtype=DT), 0.01 * torch.eye(2, dtype=DT)
    pol = RBFPolicy.initial(m0, s0, [2.0], 5, torch.Generator().manual_seed(1))
    full = optimise_policy(pol, dyn, m0, s0, cost, horizon=15, iterations=60)
    early = optimise_policy(pol, dyn, m0, s0, cost, horizon=15, iterations=60, rel_tol=1e-3, patience=5)
    assert early.evaluations < full.evaluations  # it stopped where 5 evaluations gained < 0.1 %
    assert early.J_after < 0.6 * early.J_before and early.J_after < full.J_after * 1.05  # most of the gain, kept


def test_cartpole_cost_geometry_and_expectation() -> None:
    cost = cartpole_cost(pole_length=0.5, width=0.25)
    up = torch.tensor([0.0, 0.0, math.pi, 0.0], dtype=DT)
    down = torch.tensor([0.0, 0.0, 0.0, 0.0], dtype=DT)
    assert float(cost(up)) == pytest.approx(0.0, abs=1e-12)
    assert float(cost(down)) == pytest.approx(1 - math.exp(-8.0))
    shifted = torch.tensor([0.3, 1.0, math.pi, -2.0], dtype=DT)
    assert float(cost(shifted)) == pytest.approx(1 - math.exp(-0.09 / 0.125))
    assert torch.allclose(cost.expected(shifted, torch.zeros(4, 4, dtype=DT)), cost(shifted))
    g = torch.Generator().manual_seed(5)
    m = torch.tensor([0.1, 0.0, 2.8, 0.0], dtype=DT)
    s = torch.diag(torch.tensor([0.01, 0.1, 0.02, 0.1], dtype=DT))
    xs = m + torch.randn(200_000, 4, generator=g, dtype=DT) * s.diagonal().sqrt()
    mean, var = cost.moments(m, s)
    assert abs(float(mean) - float(cost(xs).mean())) < 0.01
    assert abs(float(var) - float(cost(xs).var())) < 0.01


def test_saturating_cost_linear_map_monte_carlo() -> None:
    g = torch.Generator().manual_seed(6)
    a = torch.randn(2, 3, generator=g, dtype=DT)
    cost = SaturatingCost(torch.tensor([0.2, -0.1], dtype=DT), torch.eye(2, dtype=DT), 0.8, 3, (), a)
    m, s = torch.tensor([0.3, 0.1, -0.2], dtype=DT), 0.2 * torch.eye(3, dtype=DT)
    xs = m + torch.randn(200_000, 3, generator=g, dtype=DT) * math.sqrt(0.2)
    c = cost(xs)
    assert abs(float(cost.expected(m, s)) - float(c.mean())) < 5 * float(c.std()) / 200_000**0.5
    with pytest.raises(ValueError, match="A must be"):
        SaturatingCost(torch.zeros(2, dtype=DT), torch.eye(2, dtype=DT), 1.0, 3, (0,), a)
    with pytest.raises(ValueError, match="state must be"):
        cost(torch.zeros(2, dtype=DT))
