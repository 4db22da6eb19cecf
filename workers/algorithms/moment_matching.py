"""Closed-form moments of Gaussian-input nonlinearities used by PILCO.

Place in the learning loop: this is the innermost numerics of long-term prediction.
``pilco.propagate`` pushes the state Gaussian through ``trig_moments`` (angle
features), the policy (``moment_match_precomputed(..., iK=None)`` for the RBF
network, then ``squash_moments``), and the dynamics GP (``moment_match`` /
``moment_match_precomputed``); the cost uses ``expected_saturating_cost``.

Conventions follow the PILCO reference code (gp0.m, gp2.m, gTrig.m, gSin.m,
lossSat.m). ``log_hyp`` has shape ``(D + 2, E)``: rows ``0..D-1`` are log
lengthscales, row ``D`` the log signal std, row ``D + 1`` the log noise std. The
returned ``V``/``C`` matrices are ``s^{-1} cov[x, y]``, computed without inverting
``s`` (so ``s`` may be singular). Everything is differentiable with autograd.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import torch

from workers.algorithms.pair_sums import augment, pair_sums, pair_weights

Tensor = torch.Tensor


def _check_gp(inputs: Tensor, log_hyp: Tensor, m: Tensor, s: Tensor) -> tuple[int, int, int]:
    if inputs.dim() != 2:
        raise ValueError(f"inputs must be (n, D), got shape {tuple(inputs.shape)}")
    n, d = inputs.shape
    if log_hyp.dim() != 2 or log_hyp.shape[0] != d + 2:
        raise ValueError(f"log_hyp must be (D + 2, E) = ({d + 2}, E), got shape {tuple(log_hyp.shape)}")
    if m.shape != (d,):
        raise ValueError(f"m must have shape ({d},), got {tuple(m.shape)}")
    if s.shape != (d, d):
        raise ValueError(f"s must have shape ({d}, {d}), got {tuple(s.shape)}")
    return n, d, log_hyp.shape[1]


def se_kernel(a: Tensor, b: Tensor, log_hyp: Tensor) -> Tensor:
    """SE-ARD kernel matrices for every output.

    Args:
        a: ``(n, D)``; b: ``(m, D)``; log_hyp: ``(D + 2, E)``.

    Returns:
        ``(E, n, m)`` with ``k_e(a_i, b_j) = sf_e^2 exp(-|(a_i - b_j) / ell_e|^2 / 2)``.
    """
    d = a.shape[1]
    ell = torch.exp(log_hyp[:d]).T[:, None, :]
    diff = (a[None, :, None, :] - b[None, None, :, :]) / ell[:, :, None, :]
    return torch.exp(2 * log_hyp[d])[:, None, None] * torch.exp(-0.5 * (diff**2).sum(-1))


def gp_precompute(inputs: Tensor, targets: Tensor, log_hyp: Tensor) -> tuple[Tensor, Tensor]:
    """``beta = (K + sn^2 I)^{-1} y`` and ``iK = (K + sn^2 I)^{-1}`` per output.

    Args:
        inputs: ``(n, D)`` training inputs.
        targets: ``(n, E)`` training targets (zero prior mean).
        log_hyp: ``(D + 2, E)``.

    Returns:
        ``beta`` of shape ``(n, E)`` and ``iK`` of shape ``(E, n, n)``.
    """
    n, d = inputs.shape
    if targets.dim() != 2 or targets.shape[0] != n:
        raise ValueError(f"targets must be (n, E) = ({n}, E), got shape {tuple(targets.shape)}")
    if log_hyp.shape != (d + 2, targets.shape[1]):
        raise ValueError(f"log_hyp must be ({d + 2}, {targets.shape[1]}), got {tuple(log_hyp.shape)}")
    eye = torch.eye(n, dtype=inputs.dtype, device=inputs.device)
    k = se_kernel(inputs, inputs, log_hyp) + torch.exp(2 * log_hyp[d + 1])[:, None, None] * eye
    chol = torch.linalg.cholesky(k)
    beta = torch.cholesky_solve(targets.T[:, :, None], chol)[..., 0].T
    return beta, torch.cholesky_inverse(chol)


def gp_posterior(inputs: Tensor, targets: Tensor, log_hyp: Tensor, x: Tensor) -> tuple[Tensor, Tensor]:
    """Plain GP posterior at deterministic test points (latent, i.e. without noise).

    Args:
        inputs: ``(n, D)``; targets: ``(n, E)``; log_hyp: ``(D + 2, E)``; x: ``(N, D)``.

    Returns:
        mean ``(N, E)`` and latent variance ``(N, E)``.
    """
    beta, ik = gp_precompute(inputs, targets, log_hyp)
    ks = se_kernel(x, inputs, log_hyp)  # (E, N, n)
    mean = (ks @ beta.T[:, :, None])[..., 0].T
    var = torch.exp(2 * log_hyp[inputs.shape[1]])[:, None] - ((ks @ ik) * ks).sum(-1)
    return mean, var.T


def moment_match_precomputed(
    inputs: Tensor, beta: Tensor, iK: Tensor | None, log_hyp: Tensor, m: Tensor, s: Tensor,
    weights: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of ``E`` independent SE-ARD GPs at ``x ~ N(m, s)`` from cached solves.

    With ``iK`` given this is gp0.m/gp1.m: ``S`` is the covariance of the latent
    function values including model uncertainty (``sf^2 - tr(iK Q)`` on the
    diagonal) but no observation noise. With ``iK=None`` it is gp2.m: only the GP
    mean function ``f(x) = k(x, X) beta`` is propagated (an RBF network).

    Args:
        inputs: ``(n, D)`` support points (training inputs, inducing points or RBF centres).
        beta: ``(n, E)`` weights, e.g. ``(K + sn^2 I)^{-1} y``.
        iK: ``(E, n, n)`` matrix in the variance term, or ``None`` for mean only.
        log_hyp: ``(D + 2, E)`` log hyperparameters (the noise row is unused here).
        m: ``(D,)`` input mean.
        s: ``(D, D)`` input covariance (PSD, may be singular).
        weights: optional ``pair_sums.pair_weights(beta, iK, *torch.triu_indices(E, E))`` ``(P, n, n)``,
            cached by the caller when ``beta`` and ``iK`` are fixed (a trained dynamics model); computed
            here when ``None``.

    Returns:
        ``M`` ``(E,)``, ``S`` ``(E, E)`` and ``V = s^{-1} cov[x, f(x)]`` ``(D, E)``.
    """
    n, d, e = _check_gp(inputs, log_hyp, m, s)
    if beta.shape != (n, e):
        raise ValueError(f"beta must have shape ({n}, {e}), got {tuple(beta.shape)}")
    if iK is not None and iK.shape != (e, n, n):
        raise ValueError(f"iK must have shape ({e}, {n}, {n}), got {tuple(iK.shape)}")
    s = 0.5 * (s + s.T)
    eye = torch.eye(d, dtype=m.dtype, device=m.device)
    ell = torch.exp(log_hyp[:d]).T  # (E, D)
    log_sf2 = 2 * log_hyp[d]  # (E,)
    inp = inputs - m  # (n, D)
    bt = beta.T  # (E, n)

    # 1) mean and s^{-1} cov[x, f]
    il = 1.0 / ell
    scaled = inp[None] * il[:, None, :]  # (E, n, D)
    chol_b = torch.linalg.cholesky(il[:, :, None] * s * il[:, None, :] + eye)
    t = torch.cholesky_solve(scaled.transpose(1, 2), chol_b).transpose(1, 2)  # scaled B^{-1}
    lb = torch.exp(-0.5 * (scaled * t).sum(-1)) * bt  # (E, n)
    c = torch.exp(log_sf2 - torch.log(torch.diagonal(chol_b, dim1=1, dim2=2)).sum(-1))
    mean = c * lb.sum(-1)
    v = c[:, None] * ((t * il[:, None, :]) * lb[:, :, None]).sum(1)  # (E, D)

    # 2) covariance over output pairs i <= j (symmetry):
    #    Q_ij(a, b) = k_i(x_a, m) k_j(x_b, m) |R|^{-1/2} exp(z^T R^{-1} s z / 2),
    #    R = s (L_i^{-1} + L_j^{-1}) + I, z = L_i^{-1} (x_a - m) + L_j^{-1} (x_b - m)
    kk = log_sf2[:, None] - 0.5 * (scaled**2).sum(-1)  # (E, n)
    ii = inp[None] / ell[:, None, :] ** 2  # (E, n, D)
    if e == 1:  # one output (an RBF policy): its one pair, without the pair indexing
        return _single_output_moments(s, eye, ell, kk, ii, bt, mean, v, log_sf2, iK)
    pi, pj = torch.triu_indices(e, e, device=m.device)
    p = torch.sqrt(1.0 / ell[pi] ** 2 + 1.0 / ell[pj] ** 2)  # (P, D)
    chol_a = torch.linalg.cholesky(p[:, :, None] * s * p[:, None, :] + eye)  # I + P s P
    logdet_r = 2 * torch.log(torch.diagonal(chol_a, dim1=-2, dim2=-1)).sum(-1)  # (P,)
    sp = s * p[:, None, :]  # s diag(p)
    rs = s - sp @ torch.cholesky_solve(sp.transpose(-1, -2), chol_a)  # R^{-1} s (Woodbury), symmetric
    half = 0.25 * (rs + rs.transpose(-1, -2))
    ia, jb = ii[pi], ii[pj]  # (P, n, D)
    ha = ia @ half
    ra = kk[pi] + (ha * ia).sum(-1) - 0.5 * logdet_r[:, None]  # (P, n)
    rb = kk[pj] + ((jb @ half) * jb).sum(-1)
    if weights is None:
        weights = pair_weights(beta, iK, pi, pj)
    elif weights.shape != (len(pi), n, n):
        raise ValueError(f"weights must have shape ({len(pi)}, {n}, {n}), got {tuple(weights.shape)}")
    # beta_i^T Q beta_j, minus tr(iK_i Q) on the diagonal pairs (model uncertainty)
    vals = pair_sums(*augment(ha, ra, jb, rb), weights)  # (P,)
    upper = torch.zeros(e, e, dtype=m.dtype, device=m.device).index_put((pi, pj), vals)
    cov = upper + upper.T - torch.diag(torch.diagonal(upper))
    if iK is not None:  # the prior variance sf^2 of the model-uncertainty term
        cov = cov + torch.diag(torch.exp(log_sf2))
    cov = cov - mean[:, None] * mean[None, :]
    return mean, 0.5 * (cov + cov.T), v.T


def _single_output_moments(s: Tensor, eye: Tensor, ell: Tensor, kk: Tensor, ii: Tensor, bt: Tensor, mean: Tensor,
                           v: Tensor, log_sf2: Tensor, iK: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
    """Step 2 of :func:`moment_match_precomputed` for ``E = 1`` (the same formulas on the one pair (0, 0))."""
    p = math.sqrt(2.0) / ell[0]  # (D,): sqrt(1 / ell^2 + 1 / ell^2)
    chol_a = torch.linalg.cholesky(p[:, None] * s * p[None, :] + eye)
    logdet_r = 2 * torch.log(torch.diagonal(chol_a)).sum()
    sp = s * p[None, :]
    rs = s - sp @ torch.cholesky_solve(sp.T, chol_a)
    half = 0.25 * (rs + rs.T)
    a = ii[0]  # (n, D)
    ha = a @ half
    ra = kk[0] + (ha * a).sum(-1)  # (n,)
    q = torch.exp(torch.addmm(ra[:, None] + ra[None, :] - 0.5 * logdet_r, ha, a.T, alpha=2.0))  # (n, n)
    b = bt[0]
    var = b @ q @ b
    if iK is not None:
        var = var + torch.exp(log_sf2[0]) - (iK[0] * q).sum()
    cov = (var - mean[0] ** 2).reshape(1, 1)
    return mean, cov, v.T


def moment_match_mean(
    inputs: Tensor, beta: Tensor, log_hyp: Tensor, m: Tensor, s: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """gp2.m: moments of the GP mean ``f(x) = k(x, inputs) beta`` (RBF network) at ``x ~ N(m, s)``.

    Same as ``moment_match_precomputed(inputs, beta, None, log_hyp, m, s)``: no model
    uncertainty, ``S`` is the covariance of the mean function only.

    Args:
        inputs: ``(n, D)`` centres; beta: ``(n, E)``; log_hyp: ``(D + 2, E)``; m: ``(D,)``; s: ``(D, D)``.

    Returns:
        ``M`` ``(E,)``, ``S`` ``(E, E)``, ``V = s^{-1} cov[x, f(x)]`` ``(D, E)``.
    """
    return moment_match_precomputed(inputs, beta, None, log_hyp, m, s)


def moment_match(
    inputs: Tensor, targets: Tensor, log_hyp: Tensor, m: Tensor, s: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Exact moment matching of ``E`` SE-ARD GPs at ``x ~ N(m, s)`` (gp0.m).

    Args:
        inputs: ``(n, D)`` training inputs.
        targets: ``(n, E)`` training targets (zero prior mean, ``K + sn^2 I``).
        log_hyp: ``(D + 2, E)`` log lengthscales, log signal std, log noise std.
        m: ``(D,)`` input mean.
        s: ``(D, D)`` input covariance.

    Returns:
        ``M`` ``(E,)``, latent covariance ``S`` ``(E, E)`` (no noise, with
        cross-covariances), and ``V = s^{-1} cov[x, f(x)]`` ``(D, E)``.
    """
    _check_gp(inputs, log_hyp, m, s)
    beta, ik = gp_precompute(inputs, targets, log_hyp)
    return moment_match_precomputed(inputs, beta, ik, log_hyp, m, s)


def _index(i: Sequence[int] | Tensor, d: int) -> list[int]:
    idx = [int(a) for a in (i.tolist() if isinstance(i, Tensor) else i)]
    if not idx or any(not 0 <= a < d for a in idx):
        raise ValueError(f"indices must be a non-empty list within [0, {d}), got {idx}")
    return idx


def _check_mv(m: Tensor, v: Tensor) -> int:
    if m.dim() != 1 or v.shape != (m.shape[0], m.shape[0]):
        raise ValueError(f"expected m (d,) and v (d, d), got {tuple(m.shape)} and {tuple(v.shape)}")
    return m.shape[0]


def _sin_moments(mi: Tensor, vi: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Mean of sin, cov[sin, sin], cov[sin, cos] (rows sin, cols cos) and cov[cos, cos]."""
    vii = torch.diagonal(vi)
    lq = -0.5 * (vii[:, None] + vii[None, :])
    q = torch.exp(lq)
    ep, em = torch.exp(lq + vi) - q, torch.exp(lq - vi) - q
    dm, sm = mi[:, None] - mi[None, :], mi[:, None] + mi[None, :]
    sss = 0.5 * (ep * torch.cos(dm) - em * torch.cos(sm))
    ssc = 0.5 * (ep * torch.sin(dm) + em * torch.sin(sm))
    scc = 0.5 * (ep * torch.cos(dm) + em * torch.cos(sm))
    return sss, ssc, scc


def trig_moments(
    m: Tensor, v: Tensor, i: Sequence[int] | Tensor, e: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of ``[e_1 sin x_i1, e_1 cos x_i1, e_2 sin x_i2, ...]`` for ``x ~ N(m, v)`` (gTrig.m).

    Args:
        m: ``(d,)`` mean; v: ``(d, d)`` covariance; i: ``I`` indices into ``x``;
        e: optional ``(I,)`` scales (default ones).

    Returns:
        ``M`` ``(2I,)``, ``S`` ``(2I, 2I)`` (interleaved sin/cos order) and
        ``C = v^{-1} cov[x, trig]`` ``(d, 2I)``, with respect to the full ``x``:
        only rows ``i`` are non-zero (``C = E[d trig / d x]``).
    """
    d = _check_mv(m, v)
    idx = _index(i, d)
    k = len(idx)
    e = torch.ones(k, dtype=m.dtype, device=m.device) if e is None else e
    if e.shape != (k,):
        raise ValueError(f"e must have shape ({k},), got {tuple(e.shape)}")
    v = 0.5 * (v + v.T)
    if k == 1:  # one angle (the cart-pole's): the same formulas without the pair machinery
        return _one_trig(m, v, idx[0], e)
    mi, vi = m[idx], v[idx][:, idx]
    damp = e * torch.exp(-0.5 * torch.diagonal(vi))
    ms, mc = damp * torch.sin(mi), damp * torch.cos(mi)
    sss, ssc, scc = _sin_moments(mi, vi)
    blocks = torch.stack(
        [torch.stack([sss, ssc], dim=-1), torch.stack([ssc.T, scc], dim=-1)], dim=1
    )  # (I, 2, I, 2)
    cov = (blocks * (e[:, None, None, None] * e[None, None, :, None])).reshape(2 * k, 2 * k)
    sel = torch.eye(d, dtype=m.dtype, device=m.device)[:, idx]  # (d, I)
    c = torch.stack([sel * mc, -sel * ms], dim=-1).reshape(d, 2 * k)
    return torch.stack([ms, mc], dim=-1).reshape(2 * k), 0.5 * (cov + cov.T), c


def _one_trig(m: Tensor, v: Tensor, i: int, e: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`trig_moments` of one angle ``i`` (symmetric ``v``): ``q = exp(-v_ii)``,
    ``var[sin] = (1 - q - (q^2 - q) cos 2m) / 2``, ``cov[sin, cos] = (q^2 - q) sin 2m / 2``,
    ``var[cos] = (1 - q + (q^2 - q) cos 2m) / 2``, each times ``e^2``."""
    mi, vii = m[i], v[i, i]
    q = torch.exp(-vii)
    damp = e[0] * torch.sqrt(q)
    sin, cos = torch.sin(mi), torch.cos(mi)
    ms, mc = damp * sin, damp * cos
    a, b = 1.0 - q, (q * q - q)
    c2, s2 = cos * cos - sin * sin, 2.0 * sin * cos
    e2 = 0.5 * e[0] * e[0]
    cov = e2 * torch.stack([torch.stack([a - b * c2, b * s2]), torch.stack([b * s2, a + b * c2])])
    c = _one_hot(m.shape[0], i, m.dtype, m.device) * torch.stack([mc, -ms])  # (d, 2): only row i
    return torch.stack([ms, mc]), cov, c


def squash_moments(
    m: Tensor, v: Tensor, i: Sequence[int] | Tensor, e: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of the saturation ``e (9 sin x_i + sin 3 x_i) / 8`` for ``x ~ N(m, v)`` (gSin.m).

    Args:
        m: ``(d,)`` mean; v: ``(d, d)`` covariance; i: ``I`` indices into ``x``;
        e: ``(I,)`` output scales (maximum actions).

    Returns:
        ``M`` ``(I,)``, ``S`` ``(I, I)`` and ``C = v^{-1} cov[x, squash(x_i)]`` of shape
        ``(d, I)`` with respect to the full ``x``: ``C[i_k, k]`` is the only non-zero of
        column ``k`` and equals ``E[d squash_k / d x_ik]`` (Stein's lemma).
    """
    d = _check_mv(m, v)
    idx = _index(i, d)
    k = len(idx)
    if e.shape != (k,):
        raise ValueError(f"e must have shape ({k},), got {tuple(e.shape)}")
    v = 0.5 * (v + v.T)
    if k == 1:  # one action: the same formulas on the pair (x_i, 3 x_i) without the matrix assembly
        return _one_squash(m, v, idx[0], e)
    mi, vi = m[idx], v[idx][:, idx]
    my = torch.cat([mi, 3 * mi])
    vy = torch.cat([torch.cat([vi, 3 * vi], 1), torch.cat([3 * vi, 9 * vi], 1)], 0)
    sss, _, _ = _sin_moments(my, vy)
    msin = torch.exp(-0.5 * torch.diagonal(vy)) * torch.sin(my)
    a = torch.cat([torch.diag(9 * e / 8), torch.diag(e / 8)], dim=1)  # (I, 2I)
    mean = a @ msin
    cov = a @ sss @ a.T
    vii = torch.diagonal(vi)
    grad = e * (9 * torch.exp(-0.5 * vii) * torch.cos(mi) + 3 * torch.exp(-4.5 * vii) * torch.cos(3 * mi)) / 8
    c = torch.eye(d, dtype=m.dtype, device=m.device)[:, idx] * grad
    return mean, 0.5 * (cov + cov.T), c


# squash(x) = (9 sin x + sin 3x) / 8 as sum_k w_k sin(f_k x); the pairs (a, b) of its second moment
_SQ_F, _SQ_W = (1.0, 3.0), (9.0 / 8.0, 1.0 / 8.0)
_SQ_A, _SQ_B, _SQ_PW = (1.0, 1.0, 3.0), (1.0, 3.0, 3.0), (81.0 / 64.0, 18.0 / 64.0, 1.0 / 64.0)


@functools.lru_cache(maxsize=64)
def _consts(values: tuple[float, ...], dtype: torch.dtype, device: torch.device) -> Tensor:
    return torch.tensor(values, dtype=dtype, device=device)


@functools.lru_cache(maxsize=64)
def _one_hot(d: int, i: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    return torch.eye(d, dtype=dtype, device=device)[:, i:i + 1]  # (d, 1)


def _one_squash(m: Tensor, v: Tensor, i: int, e: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`squash_moments` of one dimension ``i`` (symmetric ``v``), from ``E[sin(f x)] = exp(-f^2 v / 2)
    sin(f m)`` and ``cov[sin ax, sin bx] = exp(-(a^2 + b^2) v / 2) (expm1(ab v) cos((a - b) m) - expm1(-ab v)
    cos((a + b) m)) / 2`` (gSin.m's formulas on the pair ``(x, 3x)``)."""
    dt, dev = m.dtype, m.device
    mi, vii = m[i], v[i, i]
    f, w = _consts(_SQ_F, dt, dev), _consts(_SQ_W, dt, dev)
    damp = torch.exp(-0.5 * f * f * vii)  # (2,)
    mean = (e[0] * (w * damp * torch.sin(f * mi)).sum()).reshape(1)
    grad = e[0] * (w * f * damp * torch.cos(f * mi)).sum()  # E[d squash / dx] (Stein's lemma)
    a, b, pw = _consts(_SQ_A, dt, dev), _consts(_SQ_B, dt, dev), _consts(_SQ_PW, dt, dev)
    ab = a * b * vii
    q = torch.exp(-0.5 * (a * a + b * b) * vii)
    cov = 0.5 * q * (torch.expm1(ab) * torch.cos((a - b) * mi) - torch.expm1(-ab) * torch.cos((a + b) * mi))
    var = (e[0] * e[0] * (pw * cov).sum()).reshape(1, 1)
    return mean, var, _one_hot(m.shape[0], i, dt, dev) * grad


def expected_saturating_cost(
    m: Tensor, s: Tensor, z: Tensor, W: Tensor, return_var: bool = False
) -> Tensor | tuple[Tensor, Tensor]:
    """``E[1 - exp(-(x - z)^T W (x - z) / 2)]`` for ``x ~ N(m, s)`` in closed form (lossSat.m).

    Args:
        m: ``(D,)`` mean; s: ``(D, D)`` covariance; z: ``(D,)`` target;
        W: ``(D, D)`` symmetric PSD weight (already divided by the squared width).
        return_var: also return the variance of the cost.

    Returns:
        Scalar expected cost, and its variance if ``return_var``.
    """
    d = _check_mv(m, s)
    if z.shape != (d,) or W.shape != (d, d):
        raise ValueError(f"z must be ({d},) and W ({d}, {d}), got {tuple(z.shape)} and {tuple(W.shape)}")
    s = 0.5 * (s + s.T)
    eye = torch.eye(d, dtype=m.dtype, device=m.device)
    r = m - z

    def _gauss_exp(scale: float) -> Tensor:
        a = eye + scale * W @ s
        iswp = torch.linalg.solve(a, W)  # (I + W s)^{-1} W = W (I + s W)^{-1}
        iswp = 0.5 * (iswp + iswp.T)
        return torch.exp(-0.5 * scale * r @ iswp @ r - 0.5 * torch.linalg.slogdet(a)[1])

    e1 = _gauss_exp(1.0)
    if not return_var:
        return 1.0 - e1
    return 1.0 - e1, _gauss_exp(2.0) - e1**2


__all__ = [
    "expected_saturating_cost",
    "gp_posterior",
    "gp_precompute",
    "moment_match",
    "moment_match_mean",
    "moment_match_precomputed",
    "se_kernel",
    "squash_moments",
    "trig_moments",
]
