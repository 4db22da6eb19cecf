"""ELBO, export, few-shot inference and moment matching of the latent-variable sparse GP (meta.lvgp)."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch

from tests.helpers.mc import assert_cov, assert_mean, sample
from workers.algorithms.meta.lvgp import (
    LatentGP,
    LVGPConfig,
    LVGPModel,
    SparseGPDynamics,
    Standardisation,
    _natural_step,
    elbo_terms,
    export_dynamics,
    infer_latent,
    insert_latent,
    train_lvgp,
)
from workers.algorithms.mpc.moment_matching_np import gp_arrays

DT = torch.float64
A_TASKS = torch.linspace(-1.0, 1.0, 6, dtype=DT)  # configuration parameter a_p
HELD_OUT = 1  # a = -0.6: inside the range, away from the centre (where h = 0 would already do well)
TRAIN = [p for p in range(6) if p != HELD_OUT]


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _task_fn(x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    return torch.stack([torch.sin(1.5 * x[:, 0] + 1.5 * a), a * torch.cos(x[:, 0])], 1)


def _task_data(a: torch.Tensor, n: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    x = 4 * torch.rand(n, 1, generator=g, dtype=DT) - 2
    return x, _task_fn(x, a) + 0.02 * torch.randn(n, 2, generator=g, dtype=DT)


@pytest.fixture(scope="module")
def trained() -> LatentGP:
    """A 1-D latent over five configurations of y = g(x; a_p), 40 transitions each."""
    g = _gen(0)
    data = [_task_data(A_TASKS[p], 40, g) for p in TRAIN]
    x, y = torch.cat([d[0] for d in data]), torch.cat([d[1] for d in data])
    tasks = torch.arange(len(TRAIN)).repeat_interleave(40)
    return train_lvgp(x, y, tasks, len(TRAIN), 1, LVGPConfig(latent_dim=1, n_inducing=30, iterations=300), g)


def _random_model(g: torch.Generator, m: int, d: int, e: int) -> LVGPModel:
    model = LVGPModel(torch.randn(m, d, generator=g, dtype=DT), e)
    model.covar_module.base_kernel.lengthscale = 0.5 + torch.rand(e, 1, d, generator=g, dtype=DT)
    model.covar_module.outputscale = 0.5 + torch.rand(e, generator=g, dtype=DT)
    chol = torch.tril(0.3 * torch.randn(e, m, m, generator=g, dtype=DT)) + 0.5 * torch.eye(m, dtype=DT)
    model.set_whitened(torch.randn(e, m, generator=g, dtype=DT), chol)
    return model


def test_elbo_terms_match_hand_computation() -> None:
    g = _gen(1)
    model = _random_model(g, m=2, d=2, e=1)  # D = Dx + L = 1 + 1, latent inserted at column 1
    x = torch.tensor([[0.3], [-0.5], [1.1]], dtype=DT)
    y = torch.tensor([[0.2], [-0.4], [0.7]], dtype=DT)
    tasks = torch.tensor([0, 1, 1])
    mu = torch.tensor([[0.4], [-0.3]], dtype=DT)
    log_std = torch.tensor([[-1.0], [-0.5]], dtype=DT)
    eps = torch.tensor([[[0.7], [-1.2]]], dtype=DT)  # one MC sample
    noise = torch.tensor([0.05], dtype=DT)
    ll, kl_u, kl_h = elbo_terms(model, noise, x, y, tasks, mu, log_std, 1, eps)

    n_ = lambda t: t.detach().numpy().astype(np.float64)  # noqa: E731
    z, ls = n_(model.variational_strategy.inducing_points), n_(model.covar_module.base_kernel.lengthscale)[0, 0]
    sf2, sn2, jit = float(model.covar_module.outputscale.detach()), 0.05, model.variational_strategy.jitter_val
    m_v, c_v = (n_(t)[0] for t in model.whitened())
    h = n_(mu)[:, 0] + np.exp(n_(log_std)[:, 0]) * n_(eps)[0, :, 0]
    xf = np.stack([n_(x)[:, 0], h[[0, 1, 1]]], 1)

    def k(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return sf2 * np.exp(-0.5 * (((a[:, None, :] - b[None, :, :]) / ls) ** 2).sum(-1))

    kuu = k(z, z) + jit * np.eye(2)
    lu = np.linalg.cholesky(kuu)
    kxu = k(xf, z)
    s_v = c_v @ c_v.T
    interp = np.linalg.solve(lu, kxu.T)  # Lu^-1 Kux
    mean = interp.T @ m_v
    var = sf2 + jit - np.sum(interp * interp, 0) + np.sum(interp * (s_v @ interp), 0)
    yv = n_(y)[:, 0]
    ll_hand = np.sum(-0.5 * np.log(2 * math.pi * sn2) - ((yv - mean) ** 2 + var) / (2 * sn2))
    kl_u_hand = 0.5 * (np.trace(s_v) + m_v @ m_v - 2 - np.linalg.slogdet(s_v)[1])
    sig2 = np.exp(2 * n_(log_std))
    kl_h_hand = 0.5 * np.sum(sig2 + n_(mu) ** 2 - 1 - np.log(sig2))
    assert float(ll) == pytest.approx(ll_hand, rel=1e-9, abs=1e-9)
    assert float(kl_u) == pytest.approx(kl_u_hand, rel=1e-9, abs=1e-9)
    assert float(kl_h) == pytest.approx(kl_h_hand, rel=1e-9, abs=1e-9)


def test_natural_step_reaches_the_optimal_q_of_v() -> None:
    """Rate 1 gives the q(v) that maximises the ELBO for fixed inputs; rate 1/2 averages natural parameters."""
    g = _gen(14)
    model = _random_model(g, m=6, d=2, e=2)
    x, y = torch.randn(15, 1, generator=g, dtype=DT), torch.randn(15, 2, generator=g, dtype=DT)
    tasks, mu = torch.zeros(15, dtype=torch.int64), torch.tensor([[0.3]], dtype=DT)
    log_std, eps = torch.zeros(1, 1, dtype=DT), torch.zeros(1, 1, 1, dtype=DT)  # h = mu exactly
    noise = torch.tensor([0.1, 0.3], dtype=DT)
    half = copy.deepcopy(model)
    _natural_step(model, insert_latent(x, mu[0], 1), y, noise, 1.0, 1.0)
    ll, kl_u, _ = elbo_terms(model, noise, x, y, tasks, mu, log_std, 1, eps)
    dist = model.variational_strategy._variational_distribution
    grads = torch.autograd.grad(ll - kl_u, [dist.variational_mean, dist.chol_variational_covar])
    assert all(float(gr.abs().max()) < 1e-6 for gr in grads), grads

    def natural(mdl: LVGPModel) -> tuple[torch.Tensor, torch.Tensor]:
        m_v, c_v = (t.detach() for t in mdl.whitened())
        prec = torch.cholesky_inverse(c_v)
        return prec, (prec @ m_v[:, :, None])[..., 0]

    old = natural(half)
    _natural_step(half, insert_latent(x, mu[0], 1), y, noise, 1.0, 0.5)
    for a, b, c in zip(natural(half), old, natural(model), strict=True):
        assert torch.allclose(a, 0.5 * (b + c), rtol=1e-8, atol=1e-8)


def test_export_matches_gpytorch_predictive() -> None:
    g = _gen(2)
    d, e = 3, 2  # Dx = 2 and L = 1 at column 1
    model = _random_model(g, m=7, d=d, e=e)
    scaling = Standardisation(torch.tensor([0.7, 0.0, -2.0], dtype=DT), torch.tensor([3.0, 1.0, 0.2], dtype=DT),
                              torch.tensor([0.05, 4.0], dtype=DT))
    noise = torch.tensor([0.01, 0.03], dtype=DT)
    dyn = export_dynamics(model, noise, scaling)
    raw = scaling.center + scaling.scale * torch.randn(25, d, generator=g, dtype=DT)
    model.eval()
    with torch.no_grad():
        out = model((raw - scaling.center) / scaling.scale)
    mean, var = dyn.predict(raw)
    sy = scaling.y_scale
    jitter = model.variational_strategy.jitter_val
    assert torch.allclose(mean, out.mean.T * sy, rtol=1e-9, atol=1e-10)
    assert torch.allclose(var + jitter * sy**2, out.variance.T * sy**2, rtol=1e-8, atol=1e-10)
    assert torch.allclose(torch.exp(2 * dyn.log_hyp[-1]), noise * sy**2)
    assert dyn.sparse and dyn.input_dim == d and dyn.output_dim == e
    # the NumPy planner recognises the export as GPDynamics-like
    arrays = gp_arrays(dyn)
    assert arrays is not None and arrays.input_dim == d and arrays.output_dim == e


def test_few_shot_inference_recovers_held_out_configuration(trained: LatentGP) -> None:
    means = trained.latent_mean[:, 0]
    ranks = lambda t: t.argsort().argsort().to(DT)  # noqa: E731
    rho = torch.corrcoef(torch.stack([ranks(means), ranks(A_TASKS[TRAIN])]))[0, 1]
    assert abs(float(rho)) >= 0.9, f"latent means {means.tolist()} not ordered by a"

    g = _gen(3)
    x, y = _task_data(A_TASKS[HELD_OUT], 20, g)
    zero, one = torch.zeros(1, dtype=DT), torch.ones(1, dtype=DT)
    h_mean, h_var = infer_latent(trained.dynamics, x, y, 1, trained.noise_var, zero, one, g)
    assert h_mean.shape == (1,) and h_var.shape == (1,) and bool((h_var > 0).all() and (h_var < 1).all())
    x_test = torch.linspace(-1.9, 1.9, 200, dtype=DT)[:, None]
    y_test = _task_fn(x_test, A_TASKS[HELD_OUT])

    def rmse(h: torch.Tensor) -> float:
        return float((trained.dynamics.predict(insert_latent(x_test, h, 1))[0] - y_test).pow(2).mean().sqrt())

    assert rmse(h_mean) < 0.5 * rmse(zero), (rmse(h_mean), rmse(zero))
    assert rmse(h_mean) < 0.1


@pytest.mark.parametrize("widen", [0.0, 0.05])
def test_moments_match_monte_carlo(trained: LatentGP, widen: float) -> None:
    p = 2
    m = torch.tensor([0.3, float(trained.latent_mean[p, 0])], dtype=DT)
    s = torch.diag(torch.tensor([0.2, float(trained.latent_var[p, 0]) + widen], dtype=DT))
    s[0, 1] = s[1, 0] = 0.3 * math.sqrt(0.2 * float(s[1, 1]))
    mean, cov, v = trained.dynamics.moments(m, s)
    xs = sample(m, s, _gen(4))
    mu, var = trained.dynamics.predict(xs)
    assert_mean(mu, mean)
    total = torch.cov(mu.T) + torch.diag(var.mean(0))  # latent covariance: mean spread plus model variance
    assert torch.allclose(cov, total, atol=3e-3, rtol=0.0)
    assert_cov(mu, mu, cov - torch.diag(var.mean(0)))
    assert_cov(xs, mu, s @ v)


def test_infer_latent_is_stationary_for_the_direct_objective(trained: LatentGP) -> None:
    """The factorised objective of infer_latent equals the one written with ``predict``: zero gradient there."""
    dyn, sn2 = trained.dynamics, trained.noise_var
    x, y = _task_data(A_TASKS[3], 15, _gen(12))
    m0, v0 = torch.tensor([0.1], dtype=DT), torch.tensor([0.8], dtype=DT)
    mean, var = infer_latent(dyn, x, y, 1, sn2, m0, v0, _gen(13), mc_samples=6)
    eps = torch.randn(6, 1, generator=_gen(13), dtype=DT)  # the base samples infer_latent draws first

    def grads(m: torch.Tensor, v: torch.Tensor) -> list[float]:
        mu, log_var = m.clone().requires_grad_(True), torch.log(v).requires_grad_(True)
        total = torch.zeros((), dtype=DT)
        for e_s in eps:
            f, v_f = dyn.predict(insert_latent(x, mu + torch.exp(0.5 * log_var) * e_s, 1))
            total = total + (-0.5 * torch.log(2 * math.pi * sn2) - ((y - f) ** 2 + v_f) / (2 * sn2)).sum() / len(eps)
        kl = 0.5 * (torch.exp(log_var) / v0 + (mu - m0) ** 2 / v0 - 1 - log_var + torch.log(v0)).sum()
        g_mu, g_log_var = torch.autograd.grad(total - kl, [mu, log_var])
        return [float((g_mu * v.sqrt()).abs().max()), float(g_log_var.abs().max())]  # in the posterior's own scale

    assert max(grads(m0, v0)) > 1.0  # the start is far from the optimum
    assert max(grads(mean, var)) < 1e-4


def test_infer_latent_prior_shapes_and_reproducibility(trained: LatentGP) -> None:
    dyn, noise = trained.dynamics, trained.noise_var
    m0, v0 = torch.tensor([0.2], dtype=DT), torch.tensor([0.5], dtype=DT)
    mean, var = infer_latent(dyn, torch.zeros(0, 1, dtype=DT), torch.zeros(0, 2, dtype=DT), 1, noise, m0, v0, _gen(5))
    assert torch.equal(mean, m0) and torch.equal(var, v0)
    x, y = _task_data(A_TASKS[4], 10, _gen(6))
    first = infer_latent(dyn, x, y, 1, noise, m0, v0, _gen(7), mc_samples=8)
    again = infer_latent(dyn, x, y, 1, noise, m0, v0, _gen(7), mc_samples=8)
    assert torch.equal(first[0], again[0]) and torch.equal(first[1], again[1])
    with pytest.raises(ValueError, match=r"inputs \(n, 1\) and targets \(n, 2\)"):
        infer_latent(dyn, torch.zeros(3, 2, dtype=DT), y[:3], 1, noise, m0, v0, _gen(0))
    with pytest.raises(ValueError, match=r"noise_var must be \(2,\)"):
        infer_latent(dyn, x, y, 1, noise[:1], m0, v0, _gen(0))
    with pytest.raises(ValueError, match="prior_mean and prior_var must be"):
        infer_latent(dyn, x, y, 1, noise, m0, torch.ones(2, dtype=DT), _gen(0))


def test_training_reproducible_and_warm_start_exact() -> None:
    g = _gen(8)
    x = torch.randn(60, 2, generator=g, dtype=DT)
    tasks = torch.arange(3).repeat(20)
    y = torch.stack([torch.sin(x[:, 0]) * (1 + tasks), x[:, 1] ** 2 - tasks], 1).to(DT)
    cfg = LVGPConfig(n_inducing=12, iterations=25, batch_size=40)
    first, again = (train_lvgp(x, y, tasks, 3, 2, cfg, _gen(9)) for _ in range(2))
    for a, b in zip(first.dynamics.to_tensors().values(), again.dynamics.to_tensors().values(), strict=True):
        assert torch.equal(a, b)
    assert torch.equal(first.latent_mean, again.latent_mean) and math.isfinite(first.elbo)
    assert first.dynamics.input_dim == 4 and first.latent_var.shape == (3, 2) and first.noise_var.shape == (2,)
    # a warm start without steps on more data (new standardisation, one new task) keeps the predictor
    x2, y2 = torch.cat([x, 3 + x[:10]]), torch.cat([y, 2 * y[:10]])
    t2 = torch.cat([tasks, torch.full((10,), 3)])
    warm = train_lvgp(x2, y2, t2, 4, 2, LVGPConfig(iterations=0), _gen(10), init=first)
    probe = insert_latent(x, first.latent_mean[tasks], 2)
    for a, b in zip(warm.dynamics.predict(probe), first.dynamics.predict(probe), strict=True):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-5 * float(b.abs().max()))
    assert torch.equal(warm.latent_mean[:3], first.latent_mean) and warm.latent_mean.shape == (4, 2)
    with pytest.raises(ValueError, match="init must be over D = Dx"):
        train_lvgp(x, y, tasks, 3, 1, cfg, _gen(0), init=first)


def test_validation_and_serialisation(trained: LatentGP) -> None:
    x, y = torch.zeros(4, 2, dtype=DT), torch.zeros(4, 1, dtype=DT)
    with pytest.raises(ValueError, match=r"tasks must be \(4,\) int64"):
        train_lvgp(x, y, torch.zeros(4), 1, 0, LVGPConfig(), _gen(0))
    with pytest.raises(ValueError, match=r"tasks must lie in \[0, 2\)"):
        train_lvgp(x, y, torch.tensor([0, 1, 2, 0]), 2, 0, LVGPConfig(), _gen(0))
    with pytest.raises(ValueError, match=r"insert_at must lie in \[0, 2\]"):
        insert_latent(x, torch.zeros(1, dtype=DT), 3)
    assert insert_latent(x + 1, torch.tensor([5.0, 6.0], dtype=DT), 1)[0].tolist() == [1.0, 5.0, 6.0, 1.0]
    tensors = trained.dynamics.to_tensors()
    back = SparseGPDynamics.from_tensors(tensors)
    probe = torch.randn(5, 2, generator=_gen(11), dtype=DT)
    assert torch.equal(back.predict(probe)[0], trained.dynamics.predict(probe)[0])
    with pytest.raises(ValueError, match="missing"):
        SparseGPDynamics.from_tensors({k: v for k, v in tensors.items() if k != "iK"})
    with pytest.raises(ValueError, match="float64"):
        SparseGPDynamics.from_tensors({**tensors, "beta": tensors["beta"].float()})
    with pytest.raises(ValueError, match=r"iK must be \(E, M, M\)"):
        SparseGPDynamics.from_tensors({**tensors, "iK": tensors["iK"][:, :-1]})
    with pytest.raises(ValueError, match="non-finite"):
        SparseGPDynamics.from_tensors({**tensors, "support": tensors["support"] * math.nan})
    with pytest.raises(ValueError, match=r"x must be \(N, 2\)"):
        trained.dynamics.predict(probe[:, :1])
