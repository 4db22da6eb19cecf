"""Latent-variable sparse GP dynamics shared across robot configurations (meta-RL, Saemundsson et al., UAI 2018).

Place in the learning loop: the learner pools transitions of ``P`` configurations (``tasks``) and calls
``train_lvgp`` (warm-started with ``init`` after each batch of trials); the planner gets ``LatentGP.dynamics``
with one configuration's ``q(h_p)`` as static state. For a new configuration ``infer_latent`` fits ``q(h*)`` to a
few transitions with the GP fixed, from the exported ``SparseGPDynamics`` alone (a worker can run it).

Model: ``E`` independent SE-ARD outputs of ``f(x, u, h)``; the latent ``h`` (``L`` dims, prior ``N(0, I)``,
``q(h_p) = N(mu_p, diag sigma_p^2)``) is inserted at column ``insert_at`` of ``[phi(x), u]`` (``insert_latent``).
The GP is a gpytorch ``ApproximateGP`` (whitened ``VariationalStrategy``: ``u = chol(Kuu) v``, ``q(v_e) =
N(m_e, S_e)``, ``M`` inducing points shared by the outputs). ELBO (``elbo_terms``): ``sum_n E_q(h)[log N(y_n |
mu_f, sn^2) - var_f / (2 sn^2)] - KL(q(v) || p(v)) - KL(q(H) || p(H))``, Monte Carlo over ``q(h)``; Adam on the
rest with a natural-gradient step on ``q(v)`` after each, on standardised inputs (latent columns unscaled) and
targets divided by their RMS (no centring: the predictor has zero mean).

Export (``export_dynamics``): with ``Lu = chol(K(Z, Z) + jitter I)``, ``beta = Lu^-T m`` and ``iK = Lu^-T (I - S)
Lu^-1`` per output, mapped back to raw units exactly (lengthscales times the input scale, inducing points
un-standardised, signal/noise std times the output scale, ``beta`` / ``iK`` divided by it / its square): mean
``k(x, Z) beta``, latent variance ``sf^2 - k(x, Z) iK k(Z, x)`` (gpytorch adds ``jitter``), the form of
``moment_matching.moment_match_precomputed`` and of the NumPy planner (``mpc.moment_matching_np.gp_arrays``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gpytorch
import torch

from workers.algorithms.gp.sparse_dynamics import SparseGPDynamics

Tensor = torch.Tensor
DTYPE = torch.float64


@dataclass(frozen=True)
class LVGPConfig:
    """Model size and training budget (sizes of noise and spreads relative to the standardised data)."""

    latent_dim: int = 2
    n_inducing: int = 150
    iterations: int = 600
    lr: float = 0.2
    latent_lr: float = 0.1  # Adam step of q(H)
    lr_final: float = 0.1  # cosine decay of the Adam step to lr * lr_final
    mc_samples: int = 1  # reparameterised draws of every h_p per step (8x that for the reported ELBO)
    batch_size: int | None = 512  # transitions per step when n is larger (likelihood rescaled by n / batch)
    latent_init_std: float = 0.1  # spread of the seeded initial latent means
    latent_init_sigma: float = 0.03  # initial posterior std of every latent dim
    noise_init_rel: float = 0.1  # initial noise std, relative to the target spread
    noise_floor_rel: float = 1e-3  # noise std >= this * RMS(target)
    natural_rate: float = 1.0  # natural-gradient step on q(v) after each Adam step (halved with mini-batches)
    jitter: float = 1e-6  # on Kuu in standardised units (gpytorch's variational jitter)


@dataclass(frozen=True)
class Standardisation:
    """Affine map of the full GP input ``x' = (x - center) / scale`` (``(D,)``) and output scale ``(E,)``."""

    center: Tensor
    scale: Tensor
    y_scale: Tensor


class LVGPModel(gpytorch.models.ApproximateGP):
    """``E`` independent zero-mean SE-ARD outputs over ``M`` shared, learned inducing points (whitened)."""

    def __init__(self, inducing: Tensor, n_outputs: int, jitter: float = 1e-6) -> None:
        if inducing.dim() != 2 or n_outputs < 1:
            raise ValueError(f"expected inducing (M, D) and n_outputs >= 1, got {tuple(inducing.shape)}, {n_outputs}")
        batch = torch.Size([n_outputs])
        dist = gpytorch.variational.CholeskyVariationalDistribution(inducing.shape[0], batch_shape=batch)
        strategy = gpytorch.variational.VariationalStrategy(self, inducing.to(DTYPE), dist,
                                                            learn_inducing_locations=True, jitter_val=jitter)
        super().__init__(strategy)
        self.mean_module = gpytorch.means.ZeroMean(batch_shape=batch)
        base = gpytorch.kernels.RBFKernel(ard_num_dims=inducing.shape[1], batch_shape=batch)
        self.covar_module = gpytorch.kernels.ScaleKernel(base, batch_shape=batch)
        self.to(DTYPE)
        strategy.variational_params_initialized.fill_(1)  # keep q(v) = N(0, I): no draw from the global RNG

    def forward(self, x: Tensor) -> gpytorch.distributions.MultivariateNormal:
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))

    def whitened(self) -> tuple[Tensor, Tensor]:
        """Variational mean ``(E, M)`` and lower Cholesky factor ``(E, M, M)`` of ``q(v)``."""
        dist = self.variational_strategy._variational_distribution
        return dist.variational_mean, torch.tril(dist.chol_variational_covar)

    def set_whitened(self, mean: Tensor, chol: Tensor) -> None:
        """Overwrite ``q(v)`` with mean ``(E, M)`` and lower Cholesky factor ``(E, M, M)``."""
        dist = self.variational_strategy._variational_distribution
        with torch.no_grad():
            dist.variational_mean.copy_(mean)
            dist.chol_variational_covar.copy_(torch.tril(chol))

    def kuu_chol(self) -> Tensor:
        """Cholesky factor ``(E, M, M)`` of ``K(Z, Z) + jitter I`` as the variational strategy uses it."""
        z = self.variational_strategy.inducing_points
        jitter = self.variational_strategy.jitter_val * torch.eye(z.shape[0], dtype=DTYPE)
        chol: Tensor = torch.linalg.cholesky(self.covar_module(z, z).to_dense() + jitter)
        return chol


def insert_latent(inputs: Tensor, h: Tensor, insert_at: int) -> Tensor:
    """GP inputs ``cat(inputs[:, :insert_at], h, inputs[:, insert_at:])``.

    Args:
        inputs: ``(n, Dx)``; h: ``(n, L)`` or ``(L,)`` (the same latent for every row); insert_at: in ``[0, Dx]``.

    Returns:
        ``(n, Dx + L)``.
    """
    if inputs.dim() != 2 or h.dim() not in (1, 2) or (h.dim() == 2 and h.shape[0] != inputs.shape[0]):
        raise ValueError(f"expected inputs (n, Dx) and h (n, L) or (L,), got {tuple(inputs.shape)} and "
                         f"{tuple(h.shape)}")
    if not 0 <= insert_at <= inputs.shape[1]:
        raise ValueError(f"insert_at must lie in [0, {inputs.shape[1]}], got {insert_at}")
    hh = h.to(inputs.dtype).expand(inputs.shape[0], -1) if h.dim() == 1 else h.to(inputs.dtype)
    return torch.cat([inputs[:, :insert_at], hh, inputs[:, insert_at:]], 1)


def _sample_inputs(inputs: Tensor, tasks: Tensor, mu: Tensor, log_std: Tensor, insert_at: int, eps: Tensor) -> Tensor:
    """``(S, n, D)`` GP inputs with ``h_p = mu_p + exp(log_std_p) eps_s,p`` inserted for each row's task."""
    s, n = eps.shape[0], inputs.shape[0]
    h = (mu + torch.exp(log_std) * eps)[:, tasks]
    return torch.cat([inputs[:, :insert_at].expand(s, n, -1), h, inputs[:, insert_at:].expand(s, n, -1)], -1)


def elbo_terms(model: LVGPModel, noise_var: Tensor, inputs: Tensor, targets: Tensor, tasks: Tensor, latent_mean: Tensor,
               latent_log_std: Tensor, insert_at: int, eps: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The three ELBO terms in the model's (standardised) units.

    Args:
        model: GP over ``D = Dx + L`` inputs; noise_var: ``(E,)``; inputs: ``(n, Dx)``; targets: ``(n, E)``.
        tasks: ``(n,)`` int64 in ``[0, P)``; latent_mean, latent_log_std: ``(P, L)``; insert_at: latent column.
        eps: ``(S, P, L)`` standard normal base samples, ``h_p^(s) = mu_p + sigma_p eps_s,p``.

    Returns:
        ``(1 / S) sum_s sum_n sum_e [log N(y | mu_f, sn^2) - var_f / (2 sn^2)]``, ``KL(q(v) || p(v))`` (summed over
        outputs) and ``KL(q(H) || p(H))``.
    """
    s, p, l = eps.shape
    if latent_mean.shape != (p, l) or latent_log_std.shape != (p, l):
        raise ValueError(f"latent_mean and latent_log_std must be (P, L) = ({p}, {l}), got "
                         f"{tuple(latent_mean.shape)} and {tuple(latent_log_std.shape)}")
    n = inputs.shape[0]
    out = model(_sample_inputs(inputs, tasks, latent_mean, latent_log_std, insert_at, eps).reshape(s * n, -1))
    mu, var = out.mean.reshape(-1, s, n), out.variance.reshape(-1, s, n)  # (E, S, n)
    sn2 = noise_var.reshape(-1, 1, 1)
    ll = -0.5 * torch.log(2 * math.pi * sn2) - ((targets.T[:, None, :] - mu) ** 2 + var) / (2 * sn2)
    kl_u = model.variational_strategy.kl_divergence().sum()
    sig2 = torch.exp(2 * latent_log_std)
    kl_h = 0.5 * (sig2 + latent_mean**2 - 1.0 - 2 * latent_log_std).sum()
    return ll.sum() / s, kl_u, kl_h


def export_dynamics(model: LVGPModel, noise_var: Tensor, scaling: Standardisation) -> SparseGPDynamics:
    """Moment-matching form of ``model`` in raw units (see the module docstring).

    Args:
        model: trained model in standardised units; noise_var: ``(E,)`` in those units.
        scaling: the map from raw to standardised units, ``center``/``scale`` ``(D,)``, ``y_scale`` ``(E,)``.
    """
    with torch.no_grad():
        chol, (m_v, c_v), sy = model.kuu_chol(), model.whitened(), scaling.y_scale
        eye = torch.eye(chol.shape[-1], dtype=DTYPE)
        l_inv_t = torch.linalg.solve_triangular(chol, eye.expand_as(chol), upper=False).transpose(1, 2)  # Lu^-T
        beta = (l_inv_t @ m_v[:, :, None])[..., 0] / sy[:, None]  # (E, M)
        ik = l_inv_t @ (eye - c_v @ c_v.transpose(1, 2)) @ l_inv_t.transpose(1, 2)
        kern = model.covar_module
        log_hyp = torch.cat([(torch.log(kern.base_kernel.lengthscale[:, 0, :]) + torch.log(scaling.scale)).T,
                             (0.5 * torch.log(kern.outputscale.reshape(-1)) + torch.log(sy))[None],
                             (0.5 * torch.log(noise_var.reshape(-1)) + torch.log(sy))[None]], 0)
        z = model.variational_strategy.inducing_points * scaling.scale + scaling.center
        return SparseGPDynamics(log_hyp, z.clone(), beta.T.contiguous(),
                                0.5 * (ik + ik.transpose(1, 2)) / sy[:, None, None] ** 2)


@dataclass(frozen=True, eq=False)
class LatentGP:
    """Result of ``train_lvgp``.

    Attributes:
        dynamics: exported GP over ``D = Dx + L`` inputs (raw units, latent at ``insert_at``).
        latent_mean, latent_var: ``(P, L)`` posterior ``q(h_p)`` per configuration.
        insert_at: column of the first latent dim in the GP input; noise_var: ``(E,)`` raw noise variances.
        elbo: final ELBO (Monte Carlo estimate over ``q(H)``, raw units).
        whitened_mean: ``(E, M)``; whitened_chol: ``(E, M, M)``: ``q(v)`` for warm starts.
    """

    dynamics: SparseGPDynamics
    latent_mean: Tensor
    latent_var: Tensor
    insert_at: int
    noise_var: Tensor
    elbo: float
    whitened_mean: Tensor
    whitened_chol: Tensor


def _check_data(inputs: Tensor, targets: Tensor, insert_at: int, min_n: int) -> None:
    if (inputs.dim() != 2 or targets.dim() != 2 or inputs.shape[0] != targets.shape[0]
            or inputs.shape[0] < min_n or targets.shape[1] < 1):
        raise ValueError(f"expected inputs (n, Dx) and targets (n, E) with n >= {min_n}, got "
                         f"{tuple(inputs.shape)} and {tuple(targets.shape)}")
    if not 0 <= insert_at <= inputs.shape[1]:
        raise ValueError(f"insert_at must lie in [0, {inputs.shape[1]}], got {insert_at}")
    if not bool(torch.isfinite(inputs).all() and torch.isfinite(targets).all()):
        raise ValueError("inputs and targets must be finite")


def _natural_step(model: LVGPModel, x: Tensor, y: Tensor, noise_var: Tensor, weight: float, rate: float) -> None:
    """Move ``q(v)`` by ``rate`` in natural parameters towards its optimum for inputs ``x`` ``(N, D)``, targets
    ``y`` ``(N, E)`` and the data term weighted by ``weight`` (Titsias' optimum at ``rate = 1``)."""
    with torch.no_grad():
        z = model.variational_strategy.inducing_points
        a = torch.linalg.solve_triangular(model.kuu_chol(), model.covar_module(z, x).to_dense(), upper=False)
        w = (weight / noise_var)[:, None, None]
        prec = torch.eye(z.shape[0], dtype=DTYPE) + w * (a @ a.transpose(1, 2))
        eta = w[..., 0] * (a @ y.T[:, :, None])[..., 0]
        if rate < 1.0:
            m_v, c_v = model.whitened()
            old = torch.cholesky_inverse(c_v)
            prec, eta = (1 - rate) * old + rate * prec, (1 - rate) * (old @ m_v[:, :, None])[..., 0] + rate * eta
        # prec = U U^T with U upper (the Cholesky factor of prec with rows and columns reversed), so U^-T is a lower
        # Cholesky factor of S = prec^-1
        flip = torch.linalg.cholesky(0.5 * (prec + prec.transpose(1, 2)).flip(-1, -2)).flip(-1, -2)  # U
        chol = torch.linalg.solve_triangular(flip, torch.eye(z.shape[0], dtype=DTYPE).expand_as(flip), upper=True).mT
        model.set_whitened((chol @ (chol.mT @ eta[:, :, None]))[..., 0], chol)


def train_lvgp(inputs: Tensor, targets: Tensor, tasks: Tensor, n_tasks: int, insert_at: int,
               config: LVGPConfig, generator: torch.Generator, init: LatentGP | None = None) -> LatentGP:
    """Fit the latent-variable sparse GP to transitions pooled over ``n_tasks`` configurations.

    Args:
        inputs: ``(n, Dx)`` GP inputs without the latent; targets: ``(n, E)``.
        tasks: ``(n,)`` int64 configuration of each row, in ``[0, n_tasks)``.
        n_tasks: ``P``; insert_at: column in ``[0, Dx]`` where the latent is inserted.
        config: model size and budget (``latent_dim`` and ``n_inducing`` are taken from ``init`` when given).
        generator: source of all randomness (initial latents and inducing points, MC draws, mini-batches).
        init: earlier result to warm-start from (same ``Dx``, ``E``, ``insert_at``, at most ``n_tasks``
            configurations; new ones start from fresh latents). A refit after a batch of trials needs a smaller
            budget, e.g. ``LVGPConfig(iterations=150, lr=0.05, latent_lr=0.02)``.

    Returns:
        ``LatentGP`` with the export in raw units.
    """
    _check_data(inputs, targets, insert_at, 1)
    (n, dx), e = inputs.shape, targets.shape[1]
    if tasks.shape != (n,) or tasks.dtype != torch.int64 or n_tasks < 1 or bool((tasks < 0).any()):
        raise ValueError(f"tasks must be ({n},) int64 >= 0 and n_tasks >= 1, got {tuple(tasks.shape)} {tasks.dtype}, "
                         f"{n_tasks}")
    if bool((tasks >= n_tasks).any()):
        raise ValueError(f"tasks must lie in [0, {n_tasks})")
    l = config.latent_dim if init is None else init.latent_mean.shape[1]
    if init is not None and (init.dynamics.log_hyp.shape != (dx + l + 2, e) or init.insert_at != insert_at
                             or init.latent_mean.shape[0] > n_tasks):
        raise ValueError(f"init must be over D = Dx + L = {dx} + {l} inputs, E = {e} outputs, insert_at = {insert_at} "
                         f"and at most {n_tasks} tasks; got log_hyp {tuple(init.dynamics.log_hyp.shape)}, insert_at = "
                         f"{init.insert_at}, P = {init.latent_mean.shape[0]}")
    x, y = inputs.detach().to(DTYPE), targets.detach().to(DTYPE)
    sx = x.std(0) if n > 1 else torch.ones(dx, dtype=DTYPE)
    sx, sy = (torch.where(v > 1e-12, v, torch.ones_like(v)) for v in (sx, y.pow(2).mean(0).sqrt()))
    xn, yn = (x - x.mean(0)) / sx, y / sy
    zeros, ones = torch.zeros(1, l, dtype=DTYPE), torch.ones(1, l, dtype=DTYPE)
    scaling = Standardisation(insert_latent(x.mean(0)[None], zeros, insert_at)[0],
                              insert_latent(sx[None], ones, insert_at)[0], sy)
    mu = config.latent_init_std * torch.randn(n_tasks, l, generator=generator, dtype=DTYPE)
    log_sig = torch.full((n_tasks, l), math.log(config.latent_init_sigma), dtype=DTYPE)
    floor = config.noise_floor_rel**2
    lik = gpytorch.likelihoods.GaussianLikelihood(batch_shape=torch.Size([e]),
                                                  noise_constraint=gpytorch.constraints.GreaterThan(floor)).to(DTYPE)
    if init is None:
        idx = torch.randperm(n, generator=generator)[: config.n_inducing]
        h0 = mu[tasks[idx]] + config.latent_init_sigma * torch.randn(len(idx), l, generator=generator, dtype=DTYPE)
        model = LVGPModel(insert_latent(xn[idx], h0, insert_at), e, config.jitter)
        model.covar_module.outputscale = torch.ones(e, dtype=DTYPE)
        model.covar_module.base_kernel.lengthscale = torch.ones(e, 1, dx + l, dtype=DTYPE)
        spread = yn.std(0) if n > 1 else torch.ones(e, dtype=DTYPE)
        lik.noise = (config.noise_init_rel * spread).pow(2).clamp_min(1.01 * floor)[:, None]
        _natural_step(model, insert_latent(xn, mu[tasks], insert_at), yn, lik.noise[:, 0], 1.0, 1.0)
    else:
        hyp = init.dynamics.log_hyp
        model = LVGPModel((init.dynamics.support - scaling.center) / scaling.scale, e, config.jitter)
        model.covar_module.outputscale = torch.exp(2 * hyp[dx + l]) / sy**2
        model.covar_module.base_kernel.lengthscale = (torch.exp(hyp[: dx + l]).T / scaling.scale)[:, None]
        lik.noise = (init.noise_var / sy**2).clamp_min(1.01 * floor)[:, None]
        model.set_whitened(init.whitened_mean, init.whitened_chol)
        mu[: len(init.latent_mean)], log_sig[: len(init.latent_mean)] = init.latent_mean, 0.5 * init.latent_var.log()
    elbo = _fit(model, lik, xn, yn, tasks, mu.requires_grad_(True), log_sig.requires_grad_(True), insert_at, config,
                generator) - n * float(torch.log(sy).sum())
    noise = lik.noise.detach().reshape(-1).clone()
    m_v, c_v = (t.detach().clone() for t in model.whitened())
    return LatentGP(export_dynamics(model, noise, scaling), mu.detach().clone(), torch.exp(2 * log_sig).detach(),
                    insert_at, noise * sy**2, elbo, m_v, c_v)


def _fit(model: LVGPModel, lik: gpytorch.likelihoods.GaussianLikelihood, xn: Tensor, yn: Tensor, tasks: Tensor,
         mu: Tensor, log_sig: Tensor, insert_at: int, config: LVGPConfig, generator: torch.Generator) -> float:
    """Adam on hyperparameters, inducing points, noise and ``q(H)``, a natural step on ``q(v)`` after each;
    returns the final ELBO (standardised units) on ``8 mc_samples`` fresh draws over all data."""
    n, (p, l) = xn.shape[0], mu.shape
    every = [*model.parameters(), *lik.parameters(), mu, log_sig]
    variational = {id(q) for q in model.variational_strategy._variational_distribution.parameters()}
    hyper = [q for q in every[:-2] if id(q) not in variational]
    groups: list[dict[str, Any]] = [{"params": hyper}, {"params": [mu, log_sig], "lr": config.latent_lr}]
    opt = torch.optim.Adam(groups, lr=config.lr)
    end, its = config.lr_final, max(1, config.iterations)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: end + (1 - end) * 0.5 * (1 + math.cos(math.pi * k / its)))
    batch = n if config.batch_size is None else min(n, config.batch_size)
    s = max(1, config.mc_samples)
    rate = config.natural_rate if batch == n else 0.5 * config.natural_rate
    model.train()
    good = [q.detach().clone() for q in every]
    for _ in range(config.iterations):
        idx = torch.arange(n) if batch == n else torch.randperm(n, generator=generator)[:batch]
        eps = torch.randn(s, p, l, generator=generator, dtype=DTYPE)
        opt.zero_grad()
        try:
            ll, kl_u, kl_h = elbo_terms(model, lik.noise.reshape(-1), xn[idx], yn[idx], tasks[idx], mu, log_sig,
                                        insert_at, eps)
            loss = -(ll * (n / batch) - kl_u - kl_h) / n
            if not bool(torch.isfinite(loss)):
                break
            good = [q.detach().clone() for q in every]
            loss.backward()
            opt.step()
            sched.step()
            with torch.no_grad():
                x_s = _sample_inputs(xn[idx], tasks[idx], mu, log_sig, insert_at, eps).reshape(s * batch, -1)
            _natural_step(model, x_s, yn[idx].repeat(s, 1), lik.noise.detach().reshape(-1), n / (s * batch), rate)
        except (RuntimeError, gpytorch.utils.errors.NotPSDError):
            break
    with torch.no_grad():
        for q, g in zip(every, good, strict=True):
            q.copy_(g)
        eps = torch.randn(8 * s, p, l, generator=generator, dtype=DTYPE)
        ll, kl_u, kl_h = elbo_terms(model, lik.noise.reshape(-1), xn, yn, tasks, mu, log_sig, insert_at, eps)
        return float(ll - kl_u - kl_h)


def infer_latent(dynamics: SparseGPDynamics, inputs: Tensor, targets: Tensor, insert_at: int, noise_var: Tensor,
                 prior_mean: Tensor, prior_var: Tensor, generator: torch.Generator, mc_samples: int = 16,
                 iterations: int = 50) -> tuple[Tensor, Tensor]:
    """Few-shot ``q(h*) = N(mean, diag var)`` of a new configuration with the GP fixed.

    Maximises ``sum_n E_q(h)[log N(y_n | mu_f, sn^2) - var_f / (2 sn^2)] - KL(q(h) || N(prior_mean, prior_var))``
    by L-BFGS (strong Wolfe) over the mean and log variance, on ``mc_samples`` base samples drawn once (common
    random numbers: a deterministic objective). The kernel factors over input dims, so the data enter only via
    ``A = k_x(X, Z)`` (latent dims left out): ``A^T A``, ``A^T y`` and ``sum y^2`` are formed once and each
    evaluation costs ``O(S E M^2)`` whatever ``n``.

    Args:
        dynamics: exported GP over ``D = Dx + L`` inputs (latent at ``insert_at``), raw units.
        inputs: ``(n, Dx)``; targets: ``(n, E)`` (``n = 0`` returns the prior); noise_var: ``(E,)`` raw.
        prior_mean, prior_var: ``(L,)`` prior of ``h*`` (e.g. ``N(0, I)``, or the training latents' spread).
        generator: source of the base samples; mc_samples: ``S``; iterations: L-BFGS iteration budget.

    Returns:
        Posterior mean ``(L,)`` and variance ``(L,)``.
    """
    if prior_mean.dim() != 1 or prior_var.shape != prior_mean.shape or not bool((prior_var > 0).all()):
        raise ValueError(f"prior_mean and prior_var must be (L,) with prior_var > 0, got {tuple(prior_mean.shape)} "
                         f"and {tuple(prior_var.shape)}")
    l, d, e = prior_mean.shape[0], dynamics.input_dim, dynamics.output_dim
    if inputs.dim() != 2 or inputs.shape[1] != d - l or targets.shape != (inputs.shape[0], e):
        raise ValueError(f"expected inputs (n, {d - l}) and targets (n, {e}) for D = {d}, L = {l}, got "
                         f"{tuple(inputs.shape)} and {tuple(targets.shape)}")
    _check_data(inputs, targets, insert_at, 0)
    if noise_var.shape != (e,) or not bool((noise_var > 0).all()):
        raise ValueError(f"noise_var must be ({e},) and positive, got {tuple(noise_var.shape)}")
    m0, v0 = prior_mean.detach().to(DTYPE), prior_var.detach().to(DTYPE)
    n = inputs.shape[0]
    if n == 0:
        return m0.clone(), v0.clone()
    lat = (torch.arange(d) >= insert_at) & (torch.arange(d) < insert_at + l)
    hyp = dynamics.log_hyp.detach()
    beta, ik, z = dynamics.beta.detach().T, dynamics.iK.detach(), dynamics.support.detach()
    ell, sf2, sn2 = torch.exp(hyp[:d]).T, torch.exp(2 * hyp[d]), noise_var.detach().to(DTYPE)
    x, y = inputs.detach().to(DTYPE), targets.detach().to(DTYPE)
    diff = (x[None, :, None, :] - z[None, None, :, ~lat]) / ell[:, None, None, ~lat]
    a = sf2[:, None, None] * torch.exp(-0.5 * (diff**2).sum(-1))  # (E, n, M)
    gram = a.transpose(1, 2) @ a  # (E, M, M)
    quad = (beta[:, :, None] * beta[:, None, :] - ik) * gram
    lin = -2 * beta * (a.transpose(1, 2) @ y.T[:, :, None])[..., 0]  # (E, M)
    const = (y**2).sum(0) + n * sf2  # (E,)
    eps = torch.randn(max(1, mc_samples), l, generator=generator, dtype=DTYPE)
    zl, il = z[:, lat], 1.0 / ell[:, lat]  # (M, L), (E, L)
    mean, log_var = m0.clone().requires_grad_(True), torch.log(v0).requires_grad_(True)

    def closure() -> Tensor:
        opt.zero_grad()
        h = mean + torch.exp(0.5 * log_var) * eps  # (S, L)
        r = (h[None, :, None, :] - zl[None, None]) * il[:, None, None, :]
        b = torch.exp(-0.5 * (r**2).sum(-1))  # (E, S, M)
        sq = const[:, None] + (b * lin[:, None]).sum(-1) + ((b @ quad) * b).sum(-1)  # sum_n (y - mu_f)^2 + var_f
        ll = (-0.5 * n * torch.log(2 * math.pi * sn2)[:, None] - sq / (2 * sn2[:, None])).sum(0).mean()
        kl = 0.5 * (torch.exp(log_var) / v0 + (mean - m0) ** 2 / v0 - 1.0 - log_var + torch.log(v0)).sum()
        loss = -(ll - kl) / (n * e)
        loss.backward()
        return loss

    opt = torch.optim.LBFGS([mean, log_var], lr=1.0, max_iter=iterations, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-10, tolerance_change=1e-12)
    opt.step(closure)
    return mean.detach().clone(), torch.exp(log_var).detach()


__all__ = ["LVGPConfig", "LVGPModel", "LatentGP", "Standardisation", "elbo_terms", "export_dynamics", "infer_latent",
           "insert_latent", "train_lvgp"]
