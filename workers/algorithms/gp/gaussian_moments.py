"""Closed-form moments of the other Gaussian-input nonlinearities of PILCO: angles, the action squash, the cost.

Place in the learning loop: ``pilco.policy_search.propagate`` maps the state Gaussian through :func:`trig_moments`
(``features.joint_with_trig``: the angles' sin/cos), squashes the policy's output through
:func:`squash_moments` (``pilco.policies.Policy.moments_features``) and charges each predicted state
:func:`expected_saturating_cost` (``costs.SaturatingCost``); the GP parts are in
:mod:`workers.algorithms.gp.moment_matching`.

Conventions follow the PILCO reference code (gTrig.m, gSin.m, lossSat.m). The returned ``C`` matrices
are ``v^{-1} cov[x, y]`` (``E[dy/dx]`` by Stein's lemma), computed without inverting ``v``. One angle and
one action take shortcuts (the cart-pole's hot path) equal to the general formulas to rounding.
Everything is differentiable with autograd.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import torch

Tensor = torch.Tensor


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


__all__ = ["expected_saturating_cost", "squash_moments", "trig_moments"]
