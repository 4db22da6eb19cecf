"""The FITC marginal likelihood, the pseudo-input optimiser and their use in train_dynamics."""

from __future__ import annotations

import math

import pytest
import torch
from pydantic import ValidationError

from schemas.algorithms import PilcoConfig
from workers.algorithms.gp.dynamics import GPDynamics, GPTrainConfig, _kmeans, train_dynamics
from workers.algorithms.gp.fitc import fitc_nlml, fitc_precompute, optimise_inducing
from workers.algorithms.gp.moment_matching import se_kernel

DT = torch.float64


def _problem(n: int, d: int, e: int, m: int, seed: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, d, generator=g, dtype=DT)
    y = torch.sin(x.sum(1, keepdim=True) * torch.arange(1, e + 1, dtype=DT)) + 0.1 * torch.randn(n, e, generator=g,
                                                                                                 dtype=DT)
    hyp = torch.cat([0.3 * torch.randn(d, e, generator=g, dtype=DT), torch.zeros(1, e, dtype=DT),
                     torch.full((1, e), math.log(0.1), dtype=DT)])
    z = torch.randn(m, d, generator=g, dtype=DT)
    return x, y, hyp, z


def _dense_fitc(x: torch.Tensor, y: torch.Tensor, hyp: torch.Tensor, z: torch.Tensor, jitter: float) -> torch.Tensor:
    """Per-output NLML from the FITC covariance written out as a dense n x n matrix."""
    d, n, m = x.shape[1], x.shape[0], z.shape[0]
    out = []
    for j in range(y.shape[1]):
        h = hyp[:, j:j + 1]
        kmm = se_kernel(z, z, h)[0] + jitter * torch.exp(2 * h[d]) * torch.eye(m, dtype=DT)
        knm, knn = se_kernel(x, z, h)[0], se_kernel(x, x, h)[0]
        q = knm @ torch.linalg.solve(kmm, knm.T)
        cov = q + torch.diag(torch.diag(knn - q)) + torch.exp(2 * h[d + 1]) * torch.eye(n, dtype=DT)
        mvn = torch.distributions.MultivariateNormal(torch.zeros(n, dtype=DT), covariance_matrix=cov)
        out.append(-mvn.log_prob(y[:, j]))
    return torch.stack(out)


def test_nlml_matches_the_dense_fitc_covariance() -> None:
    x, y, hyp, z = _problem(n=15, d=3, e=2, m=5, seed=0)
    for jitter in (1e-8, 1e-3):
        assert torch.allclose(fitc_nlml(x, y, hyp, z, jitter), _dense_fitc(x, y, hyp, z, jitter), rtol=1e-9)


def test_inducing_at_the_data_gives_the_exact_gp() -> None:
    x, y, hyp, _ = _problem(n=10, d=2, e=2, m=1, seed=1)
    sparse = fitc_nlml(x, y, hyp, x.clone(), jitter=1e-12)
    exact = []
    for j in range(2):
        cov = se_kernel(x, x, hyp[:, j:j + 1])[0] + torch.exp(2 * hyp[-1, j]) * torch.eye(10, dtype=DT)
        exact.append(-torch.distributions.MultivariateNormal(torch.zeros(10, dtype=DT), cov).log_prob(y[:, j]))
    assert torch.allclose(sparse, torch.stack(exact), rtol=1e-7)


def test_nlml_gradient_in_z() -> None:
    x, y, hyp, z = _problem(n=7, d=2, e=2, m=3, seed=2)
    z.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda zz: fitc_nlml(x, y, hyp, zz, 1e-6), (z,), eps=1e-6, atol=1e-6)


def _toy() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """1-D data, dense where the function is flat and sparse where it wiggles: k-means puts its few
    centres where the data are, not where they are needed."""
    g = torch.Generator().manual_seed(3)
    x = torch.cat([-3 + 2 * torch.rand(240, 1, generator=g, dtype=DT), -1 + 4 * torch.rand(60, 1, generator=g,
                                                                                             dtype=DT)])
    f = torch.where(x < -1, torch.zeros_like(x), torch.sin(3 * (x + 1)))
    y = f + 0.05 * torch.randn(300, 1, generator=g, dtype=DT)
    hyp = torch.tensor([[math.log(0.4)], [0.0], [math.log(0.05)]], dtype=DT)
    return x, y, hyp


def test_optimiser_lowers_the_nlml_and_moves_towards_the_full_gp() -> None:
    x, y, hyp = _toy()
    g = torch.Generator().manual_seed(4)
    z0 = _kmeans(x, 14, 25, g)
    found = optimise_inducing(x, y, hyp, z0, iterations=100)
    assert not found.failed and 2 <= found.evaluations <= 126
    assert found.nlml_after < found.nlml_before - 10.0
    assert math.isclose(found.nlml_after, float(fitc_nlml(x, y, hyp, found.z).sum()), rel_tol=1e-9)
    assert math.isclose(found.nlml_before, float(fitc_nlml(x, y, hyp, z0).sum()), rel_tol=1e-9)
    xt = torch.linspace(-3, 3, 200, dtype=DT)[:, None]
    full, _ = GPDynamics.from_data(x, y, hyp).predict(xt)
    err = {}
    for name, z in (("kmeans", z0), ("optimised", found.z)):
        mean, _ = GPDynamics.from_data(x, y, hyp, z).predict(xt)
        err[name] = float((mean - full).pow(2).mean().sqrt())
    assert err["optimised"] < 0.5 * err["kmeans"], err
    # no budget: the start, evaluated once
    same = optimise_inducing(x, y, hyp, z0, iterations=0)
    assert torch.equal(same.z, z0) and same.nlml_after == same.nlml_before and same.evaluations == 1


def test_linear_algebra_failure_keeps_the_start() -> None:
    x, y, hyp = _toy()
    z0 = torch.zeros(4, 1, dtype=DT)  # four equal inducing inputs and no jitter: Kmm is singular
    found = optimise_inducing(x, y, hyp, z0, iterations=20, jitter=0.0)
    assert found.failed and torch.equal(found.z, z0) and not math.isfinite(found.nlml_before)


def test_precompute_is_the_predictor_of_gp_dynamics() -> None:
    x, y, hyp, z = _problem(n=20, d=2, e=2, m=6, seed=5)
    beta, ik = fitc_precompute(x, y, hyp, z, 1e-8)
    dyn = GPDynamics.from_data(x, y, hyp, z)
    assert torch.equal(dyn.beta, beta) and torch.equal(dyn.iK, ik) and dyn.sparse


def test_bad_shapes_are_refused() -> None:
    x, y, hyp, z = _problem(n=8, d=2, e=2, m=3, seed=6)
    with pytest.raises(ValueError, match=r"log_hyp must be \(D \+ 2, E\) = \(4, 2\)"):
        fitc_nlml(x, y, hyp[:3], z)
    with pytest.raises(ValueError, match=r"z \(inducing inputs\) must be \(M, D\) = \(M, 2\)"):
        fitc_nlml(x, y, hyp, z[:, :1])
    with pytest.raises(ValueError, match=r"y must be \(8, E\)"):
        fitc_nlml(x, y[:5], hyp, z)
    with pytest.raises(ValueError, match="x must be a float64 tensor"):
        fitc_nlml(x.float(), y, hyp, z)
    with pytest.raises(ValueError, match="z must be a non-empty matrix"):
        fitc_nlml(x, y, hyp, z[:0])
    with pytest.raises(ValueError, match="iterations must be >= 0"):
        optimise_inducing(x, y, hyp, z, iterations=-1)


def test_train_dynamics_optimises_the_pseudo_inputs() -> None:
    g = torch.Generator().manual_seed(7)
    x = 2 * torch.rand(200, 2, generator=g, dtype=DT) - 1
    y = torch.stack([torch.sin(3 * x[:, 0]) * x[:, 1], x[:, 0] ** 2], 1) + 0.02 * torch.randn(200, 2, generator=g,
                                                                                            dtype=DT)
    base = GPTrainConfig(iterations=30, restarts=1, lr=0.08, sparse_threshold=120, n_inducing=15)
    plain = train_dynamics(x, y, torch.Generator().manual_seed(8), base)
    moved = train_dynamics(x, y, torch.Generator().manual_seed(8), GPTrainConfig(**{**base.__dict__,
                                                                                    "inducing_iters": 30}))
    assert plain.fit is not None and moved.fit is not None and plain.fit.inducing is not None
    assert moved.fit.inducing is not None and torch.equal(plain.log_hyp, moved.log_hyp)
    assert plain.fit.inducing.nlml_after == plain.fit.inducing.nlml_before == moved.fit.inducing.nlml_before
    assert moved.fit.inducing.nlml_after < moved.fit.inducing.nlml_before
    assert not torch.equal(plain.support, moved.support) and torch.equal(moved.support, moved.fit.inducing.z)
    assert moved.fit.hyp_seconds > 0 and moved.fit.inducing_seconds > 0
    small = train_dynamics(x[:100], y[:100], g, base)  # exact: no inducing report
    assert not small.sparse and small.fit is not None and small.fit.inducing is None


def test_config_bounds() -> None:
    assert PilcoConfig().inducing_iters == 100 and PilcoConfig(inducing_iters=0).inducing_iters == 0
    for bad in (-1, 5001, 2.5, "many"):
        with pytest.raises(ValidationError, match="inducing_iters"):
            PilcoConfig(inducing_iters=bad)
