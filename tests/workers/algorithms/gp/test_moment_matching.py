"""Monte Carlo, limit and gradient checks for workers.algorithms.gp.moment_matching and gaussian_moments."""

from __future__ import annotations

import pytest
import torch

from tests.helpers.mc import assert_cov, assert_mean, sample
from workers.algorithms.gp.gaussian_moments import expected_saturating_cost, squash_moments, trig_moments
from workers.algorithms.gp.moment_matching import (
    gp_posterior,
    gp_precompute,
    moment_match,
    moment_match_precomputed,
    se_kernel,
)

DT = torch.float64


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _spd(d: int, g: torch.Generator, scale: float = 0.3) -> torch.Tensor:
    a = torch.randn(d, d, generator=g, dtype=DT)
    return scale * (a @ a.T / d + 0.2 * torch.eye(d, dtype=DT))


def _toy_gp(g: torch.Generator, n: int = 12, d: int = 2, e: int = 2):
    x = torch.randn(n, d, generator=g, dtype=DT)
    y = torch.stack([torch.sin(x[:, 0]) + 0.5 * x[:, 1], torch.cos(x.sum(1))], 1)[:, :e]
    log_hyp = torch.tensor([[0.1, -0.2], [0.3, 0.0], [0.0, -0.3], [-2.0, -2.5]], dtype=DT)[: d + 2, :e]
    return x, y, log_hyp


def test_moment_match_monte_carlo() -> None:
    g = _gen(0)
    x, y, log_hyp = _toy_gp(g)
    m = torch.tensor([0.2, -0.1], dtype=DT)
    s = _spd(2, g)
    mean, cov, v = moment_match(x, y, log_hyp, m, s)
    xs = sample(m, s, g)
    mu, var = gp_posterior(x, y, log_hyp, xs)
    assert_mean(mu, mean)
    # law of total covariance: independent GPs add their latent variance on the diagonal
    total = torch.cov(mu.T) + torch.diag(var.mean(0))
    assert torch.allclose(cov, total, atol=4e-3, rtol=0.0)
    assert_cov(mu, mu, cov - torch.diag(var.mean(0)))
    assert_cov(xs, mu, s @ v)


def test_mean_only_variant_monte_carlo() -> None:
    g = _gen(1)
    x, y, log_hyp = _toy_gp(g)
    beta, _ = gp_precompute(x, y, log_hyp)
    m = torch.tensor([-0.3, 0.4], dtype=DT)
    s = _spd(2, g)
    mean, cov, v = moment_match_precomputed(x, beta, None, log_hyp, m, s)
    xs = sample(m, s, g)
    f = (se_kernel(xs, x, log_hyp) @ beta.T[:, :, None])[..., 0].T
    assert_mean(f, mean)
    assert_cov(f, f, cov)
    assert_cov(xs, f, s @ v)


def test_moment_match_zero_input_variance_is_gp_posterior() -> None:
    g = _gen(2)
    x, y, log_hyp = _toy_gp(g)
    m = torch.tensor([0.5, 0.1], dtype=DT)
    mean, cov, _ = moment_match(x, y, log_hyp, m, torch.zeros(2, 2, dtype=DT))
    mu, var = gp_posterior(x, y, log_hyp, m[None])
    assert torch.allclose(mean, mu[0], atol=1e-10)
    assert torch.allclose(cov, torch.diag(var[0]), atol=1e-10)


def test_moment_match_gradcheck() -> None:
    g = _gen(3)
    x, y, log_hyp = _toy_gp(g, n=5)
    m = torch.tensor([0.2, -0.1], dtype=DT)
    s = _spd(2, g)
    args = tuple(a.clone().requires_grad_() for a in (x, y, log_hyp, m, s))
    assert torch.autograd.gradcheck(lambda *a: moment_match(*a), args)


def test_moment_match_shape_errors() -> None:
    g = _gen(4)
    x, y, log_hyp = _toy_gp(g)
    m, s = torch.zeros(2, dtype=DT), torch.eye(2, dtype=DT)
    with pytest.raises(ValueError, match="log_hyp"):
        moment_match(x, y, log_hyp[:3], m, s)
    with pytest.raises(ValueError, match="m must have shape"):
        moment_match(x, y, log_hyp, torch.zeros(3, dtype=DT), s)
    with pytest.raises(ValueError, match="s must have shape"):
        moment_match(x, y, log_hyp, m, torch.eye(3, dtype=DT))
    with pytest.raises(ValueError, match="targets"):
        moment_match(x, y[:5], log_hyp, m, s)


def test_trig_moments_monte_carlo() -> None:
    g = _gen(5)
    m = torch.tensor([0.3, 2.5, -1.0], dtype=DT)
    s = _spd(3, g, scale=0.8)
    idx = [2, 0]
    mean, cov, c = trig_moments(m, s, idx)
    xs = sample(m, s, g)
    trig = torch.stack([torch.sin(xs[:, 2]), torch.cos(xs[:, 2]), torch.sin(xs[:, 0]), torch.cos(xs[:, 0])], 1)
    assert_mean(trig, mean)
    assert_cov(trig, trig, cov)
    assert_cov(xs, trig, s @ c)
    assert torch.all(c[1] == 0)


def test_squash_moments_monte_carlo_and_limit() -> None:
    g = _gen(6)
    m = torch.tensor([0.4, -0.8, 1.2], dtype=DT)
    s = _spd(3, g, scale=1.0)
    e = torch.tensor([2.0, 0.5], dtype=DT)
    idx = [1, 2]
    mean, cov, c = squash_moments(m, s, idx, e)
    xs = sample(m, s, g)
    u = e * (9 * torch.sin(xs[:, idx]) + torch.sin(3 * xs[:, idx])) / 8
    assert_mean(u, mean)
    assert_cov(u, u, cov)
    assert_cov(xs, u, s @ c)
    m0, s0, _ = squash_moments(m, torch.zeros(3, 3, dtype=DT), idx, e)
    assert torch.allclose(m0, e * (9 * torch.sin(m[idx]) + torch.sin(3 * m[idx])) / 8)
    assert torch.allclose(s0, torch.zeros(2, 2, dtype=DT), atol=1e-12)


def test_expected_saturating_cost_monte_carlo() -> None:
    g = _gen(7)
    m = torch.tensor([0.3, -0.2, 0.1], dtype=DT)
    s = _spd(3, g, scale=0.5)
    z = torch.tensor([0.0, 0.5, 0.0], dtype=DT)
    a = torch.randn(2, 3, generator=g, dtype=DT)
    w = a.T @ a  # singular PSD weight
    mean, var = expected_saturating_cost(m, s, z, w, return_var=True)
    xs = sample(m, s, g)
    d = xs - z
    cost = 1 - torch.exp(-0.5 * ((d @ w) * d).sum(1))
    assert_mean(cost[:, None], mean.reshape(1))
    assert abs(cost.var() - var) < 5e-3 * var + 1e-6


def test_nonlinear_moment_gradchecks() -> None:
    g = _gen(8)
    m = torch.tensor([0.4, -0.8, 1.2], dtype=DT, requires_grad=True)
    s = _spd(3, g).requires_grad_()
    e = torch.tensor([2.0, 0.5], dtype=DT, requires_grad=True)
    z = torch.tensor([0.1, 0.0, -0.2], dtype=DT)
    w = _spd(3, g, scale=2.0)
    assert torch.autograd.gradcheck(lambda a, b, c: squash_moments(a, b, [0, 2], c), (m, s, e))
    assert torch.autograd.gradcheck(lambda a, b: trig_moments(a, b, [1]), (m, s))
    assert torch.autograd.gradcheck(
        lambda a, b: expected_saturating_cost(a, b, z, w, return_var=True), (m, s)
    )


def test_nonlinear_shape_errors() -> None:
    m, s = torch.zeros(3, dtype=DT), torch.eye(3, dtype=DT)
    with pytest.raises(ValueError, match="expected m"):
        squash_moments(m, torch.eye(2, dtype=DT), [0], torch.ones(1, dtype=DT))
    with pytest.raises(ValueError, match="e must have shape"):
        squash_moments(m, s, [0, 1], torch.ones(3, dtype=DT))
    with pytest.raises(ValueError, match="indices"):
        trig_moments(m, s, [3])
    with pytest.raises(ValueError, match="W"):
        expected_saturating_cost(m, s, torch.zeros(3, dtype=DT), torch.eye(2, dtype=DT))


def test_moment_match_monte_carlo_at_the_cartpole_size() -> None:
    """D = 6 inputs, E = 4 outputs, n = 120 points, correlated input: mean, output covariance (off-diagonal
    terms included) and the input-output covariance ``cov[x, f] = s V`` against 200k samples."""
    g = _gen(7)
    n, d, e = 120, 6, 4
    x = torch.randn(n, d, generator=g, dtype=DT)
    w = torch.randn(d, e, generator=g, dtype=DT) / d**0.5
    y = torch.sin(x @ w) + 0.3 * (x[:, :e] ** 2) + 0.05 * torch.randn(n, e, generator=g, dtype=DT)
    log_hyp = torch.cat([torch.log(1.0 + torch.rand(d, e, generator=g, dtype=DT)),
                         torch.zeros(1, e, dtype=DT), torch.full((1, e), -2.0, dtype=DT)])
    m = 0.3 * torch.randn(d, generator=g, dtype=DT)
    s = _spd(d, g, scale=0.25)
    mean, cov, v = moment_match(x, y, log_hyp, m, s)
    xs = sample(m, s, g, n=100_000)
    mu, var = gp_posterior(x, y, log_hyp, xs)
    assert_mean(mu, mean)
    latent = cov - torch.diag(var.mean(0))  # law of total covariance: independent output GPs
    assert_cov(mu, mu, latent)
    assert torch.allclose(cov, torch.cov(mu.T) + torch.diag(var.mean(0)), atol=5e-3 * float(cov.abs().max()), rtol=0)
    assert float(latent[~torch.eye(e, dtype=torch.bool)].abs().max()) > 1e-2  # the cross terms are really tested
    assert_cov(xs, mu, s @ v)


def test_the_one_output_paths_equal_the_general_formulas_and_pass_gradcheck() -> None:
    """One angle, one action and one GP output take shortcuts (the cart-pole's hot path): each equals the general
    computation (the same dimension inside a larger call) to rounding, and its gradients are right."""
    g = torch.Generator().manual_seed(11)
    for _ in range(3):
        m = 2 * torch.randn(4, generator=g, dtype=torch.float64)
        a = torch.randn(4, 4, generator=g, dtype=torch.float64)
        v = 0.3 * a @ a.T
        one, two = torch.tensor([1.7], dtype=torch.float64), torch.tensor([1.7, 1.0], dtype=torch.float64)
        for fn, k in ((trig_moments, 2), (squash_moments, 1)):
            m1, s1, c1 = fn(m, v, [2], one)
            m2, s2, c2 = fn(m, v, [2, 0], two)
            assert torch.allclose(m1, m2[:k], atol=1e-14) and torch.allclose(s1, s2[:k, :k], atol=1e-14)
            assert torch.allclose(c1, c2[:, :k], atol=1e-14)
            args = (m.clone().requires_grad_(True), v.clone().requires_grad_(True))
            assert torch.autograd.gradcheck(lambda x, y, fn=fn, e=one: fn(x, 0.5 * (y + y.T), [2], e), args)
        x = torch.randn(30, 4, generator=g, dtype=torch.float64)
        beta = torch.randn(30, 1, generator=g, dtype=torch.float64)
        lh = 0.3 * torch.randn(6, 1, generator=g, dtype=torch.float64)
        for ik in (None, 0.1 * torch.eye(30, dtype=torch.float64)[None]):
            m1, s1, v1 = moment_match_precomputed(x, beta, ik, lh, m, v)
            m2, s2, v2 = moment_match_precomputed(x, beta.repeat(1, 2), None if ik is None else ik.repeat(2, 1, 1),
                                                  lh.repeat(1, 2), m, v)
            assert torch.allclose(m1, m2[:1], atol=1e-13) and torch.allclose(s1, s2[:1, :1], rtol=1e-12, atol=1e-13)
            assert torch.allclose(v1, v2[:, :1], atol=1e-13)
        args = (m.clone().requires_grad_(True), v.clone().requires_grad_(True))
        assert torch.autograd.gradcheck(
            lambda mm, vv, x=x, b=beta, h=lh: moment_match_precomputed(x, b, None, h, mm, 0.5 * (vv + vv.T)), args)
