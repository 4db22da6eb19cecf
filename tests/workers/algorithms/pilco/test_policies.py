"""Deterministic/Gaussian consistency, Monte Carlo moments and serialisation of the policies."""

from __future__ import annotations

import json

import pytest
import torch

from tests.helpers.mc import assert_cov, assert_mean, sample
from workers.algorithms.gp.features import joint_with_trig, state_features
from workers.algorithms.pilco.policies import LinearPolicy, RBFPolicy, policy_from_dict

DT = torch.float64


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _rbf(g: torch.Generator, target_scale: float = 0.8) -> RBFPolicy:
    m0 = torch.tensor([0.0, 0.5, -0.2], dtype=DT)
    s0 = 0.3 * torch.eye(3, dtype=DT)
    return RBFPolicy.initial(m0, s0, (2.0, 1.0), n_basis=10, generator=g, angle_idx=[1], lengthscales=0.8,
                             target_scale=target_scale)


def _linear(g: torch.Generator) -> LinearPolicy:
    return LinearPolicy.initial(3, [1.5, 0.7], angle_idx=[1], generator=g, scale=0.8)


def test_linear_policy_moments_monte_carlo() -> None:
    """Affine map then squash of a Gaussian input: moment matching is exact."""
    g = _gen(0)
    pol = _linear(g)
    m = torch.tensor([0.3, -0.5, 0.2, 0.4], dtype=DT)
    a = torch.randn(4, 4, generator=g, dtype=DT)
    s = 0.2 * a @ a.T + 0.05 * torch.eye(4, dtype=DT)
    mean, cov, c = pol.moments_features(m, s)
    phi = sample(m, s, g)
    u = pol.act_features(phi)
    assert_mean(u, mean)
    assert_cov(u, u, cov)
    assert_cov(phi, u, s @ c)


def test_rbf_policy_moments_monte_carlo() -> None:
    g = _gen(1)
    pol = _rbf(g, target_scale=0.3)
    m = torch.tensor([0.1, 0.2, 0.4, 0.8], dtype=DT)
    s = 0.05 * torch.eye(4, dtype=DT) + 0.02
    phi = sample(m, s, g)
    # the RBF network itself is matched exactly ...
    mp, sp, cp = pol._pre_moments(m, s)
    pre = pol._pre_act(phi)
    assert_mean(pre, mp)
    assert_cov(pre, pre, sp)
    assert_cov(phi, pre, s @ cp)
    # ... the squash treats the network output as Gaussian, which is close but not exact
    mean, cov, c = pol.moments_features(m, s)
    u = pol.act_features(phi)
    assert torch.allclose(mean, u.mean(0), atol=0.02 * float(pol.u_max.max()))
    assert torch.allclose(cov, torch.cov(u.T), atol=0.02, rtol=0.1)
    assert torch.allclose(s @ c, torch.cov(torch.cat([phi, u], 1).T)[:4, 4:], atol=0.01, rtol=0.1)


@pytest.mark.parametrize("make", [_rbf, _linear])
def test_point_mass_moments_equal_act(make) -> None:
    g = _gen(2)
    pol = make(g)
    x = torch.tensor([0.4, 2.5, -0.3], dtype=DT)
    mean, cov, c = pol.moments(x, torch.zeros(3, 3, dtype=DT))
    assert torch.allclose(mean, pol.act(x), atol=1e-12)
    assert torch.allclose(cov, torch.zeros(2, 2, dtype=DT), atol=1e-12)
    # C = E[du/dx] for a point mass is the Jacobian of act
    jac = torch.autograd.functional.jacobian(pol.act, x)
    assert torch.allclose(c, jac.T, atol=1e-8)
    assert torch.all(pol.act(torch.randn(50, 3, generator=g, dtype=DT) * 5).abs() <= pol.u_max)


def test_state_moments_close_to_monte_carlo() -> None:
    """Through the angle features the input is only approximately Gaussian: close, not exact."""
    g = _gen(3)
    pol = _rbf(g, target_scale=0.3)
    m = torch.tensor([0.2, 0.4, -0.1], dtype=DT)
    s = torch.diag(torch.tensor([0.002, 0.005, 0.003], dtype=DT))
    mean, cov, c = pol.moments(m, s)
    x = sample(m, s, g)
    u = pol.act(x)
    assert torch.allclose(mean, u.mean(0), atol=3e-3)
    assert torch.allclose(cov, torch.cov(u.T), atol=1e-3, rtol=0.05)
    assert torch.allclose(s @ c, torch.cov(torch.cat([x, u], 1).T)[:3, 3:], atol=5e-4, rtol=0.05)
    mz, sz, _ = joint_with_trig(m, s, pol.angle_idx)
    assert mz.shape == (5,) and sz.shape == (5, 5)


@pytest.mark.parametrize("make", [_rbf, _linear])
def test_dict_and_flat_roundtrip(make) -> None:
    g = _gen(4)
    pol = make(g)
    x = torch.tensor([0.1, -1.0, 0.3], dtype=DT)
    d = json.loads(json.dumps(pol.to_dict()))
    back = type(pol).from_dict(d)
    assert torch.equal(back.act(x), pol.act(x))
    assert back.angle_idx == (1,) and back.state_dim == 3
    theta = pol.to_flat()
    assert theta.shape == (pol.num_params,)
    assert torch.equal(pol.with_flat(theta).act(x), pol.act(x))
    assert torch.equal(policy_from_dict(d).act_features(state_features(x, [1])), pol.act(x))


def test_policy_errors() -> None:
    g = _gen(5)
    pol = _rbf(g)
    with pytest.raises(ValueError, match=r"state must be \(3,\)"):
        pol.act(torch.zeros(4, dtype=DT))
    with pytest.raises(ValueError, match="policy input"):
        pol.moments_features(torch.zeros(3, dtype=DT), torch.eye(3, dtype=DT))
    with pytest.raises(ValueError, match="flat parameters"):
        pol.with_flat(torch.zeros(3, dtype=DT))
    with pytest.raises(ValueError, match="lacks keys"):
        policy_from_dict({"type": "rbf", "state_dim": 3})
    with pytest.raises(ValueError, match="policy type"):
        policy_from_dict({"type": "mlp"})
    with pytest.raises(ValueError, match="W must have shape"):
        LinearPolicy(3, [1], [1.0], torch.zeros(1, 3, dtype=DT), torch.zeros(1, dtype=DT))
    with pytest.raises(ValueError, match="u_max"):
        LinearPolicy.initial(2, [-1.0])
    with pytest.raises(ValueError, match=r"LinearPolicy\.from_dict"):
        LinearPolicy.from_dict(pol.to_dict())
