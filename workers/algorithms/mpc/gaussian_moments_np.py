"""Gaussian moments with forward-mode tangents in NumPy: the trig augmentation and the saturating cost.

Place in the loop: the building blocks of ``prediction_np.rollout`` (GP-MPC's fast planner pass), the
NumPy twins of ``features.joint_with_trig`` (gTrig.m) and ``gaussian_moments.expected_saturating_cost``
(lossSat.m), in the same conventions. Every function takes optional tangents of its inputs, ``dm``
``(..., P, S)`` and ``ds`` ``(..., P, S, S)`` (``P`` directions after any batch dimensions), and
returns the tangents of its outputs alike; without them it computes values only.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def joint_trig(m: Array, s: Array, angles: Sequence[int], dm: Array | None = None,
               ds: Array | None = None) -> tuple[Array, Array, Array | None, Array | None]:
    """Joint Gaussian of ``z = [x, sin x_a1, cos x_a1, ...]`` for ``x ~ N(m, s)``, batched, with tangents.

    Args:
        m: ``(..., S)``; s: ``(..., S, S)`` symmetric; angles: ``A`` angle dims (interleaved sin/cos in order).
        dm: ``(..., P, S)``, ds: ``(..., P, S, S)`` tangents or ``None``.

    Returns:
        ``mz`` ``(..., S + 2A)``, ``sz`` ``(..., S + 2A, S + 2A)`` and their tangents (or ``None``).
    """
    if not angles:
        return m, s, dm, ds
    idx = list(angles)
    sdim, na = m.shape[-1], len(idx)
    zdim = sdim + 2 * na
    mi = m[..., idx]
    sc = s[..., :, idx]  # (..., S, A)
    vi = sc[..., idx, :]  # (..., A, A)
    vii = np.diagonal(vi, axis1=-2, axis2=-1)
    damp = np.exp(-0.5 * vii)
    ms, mc = damp * np.sin(mi), damp * np.cos(mi)
    lq = -0.5 * (vii[..., :, None] + vii[..., None, :])
    q = np.exp(lq)
    xp, xm = np.exp(lq + vi), np.exp(lq - vi)
    ep, em = xp - q, xm - q
    dif, tot = mi[..., :, None] - mi[..., None, :], mi[..., :, None] + mi[..., None, :]
    cd, sd, ct, st = np.cos(dif), np.sin(dif), np.cos(tot), np.sin(tot)
    mz = np.empty((*m.shape[:-1], zdim))
    mz[..., :sdim], mz[..., sdim::2], mz[..., sdim + 1::2] = m, ms, mc
    sz = np.empty((*s.shape[:-2], zdim, zdim))
    sz[..., :sdim, :sdim] = s
    sz[..., :sdim, sdim::2] = sc * mc[..., None, :]
    sz[..., :sdim, sdim + 1::2] = -sc * ms[..., None, :]
    sz[..., sdim:, :sdim] = np.swapaxes(sz[..., :sdim, sdim:], -1, -2)
    ssc = 0.5 * (ep * sd + em * st)
    sz[..., sdim::2, sdim::2] = 0.5 * (ep * cd - em * ct)
    sz[..., sdim::2, sdim + 1::2] = ssc
    sz[..., sdim + 1::2, sdim::2] = np.swapaxes(ssc, -1, -2)
    sz[..., sdim + 1::2, sdim + 1::2] = 0.5 * (ep * cd + em * ct)
    if dm is None or ds is None:
        return mz, sz, None, None

    ins = (slice(None),) * (m.ndim - 1) + (None,)  # a direction axis before the last one(s)
    dmi = dm[..., idx]  # (..., P, A)
    dsc = ds[..., :, idx]  # (..., P, S, A)
    dvi = dsc[..., idx, :]
    dvii = np.diagonal(dvi, axis1=-2, axis2=-1)
    msp, mcp = ms[ins], mc[ins]
    dms = mcp * dmi - 0.5 * msp * dvii
    dmc = -msp * dmi - 0.5 * mcp * dvii
    dlq = -0.5 * (dvii[..., :, None] + dvii[..., None, :])
    qp, xpp, xmp, epp, emp = q[ins], xp[ins], xm[ins], ep[ins], em[ins]
    dq = qp * dlq
    dep, dem = xpp * (dlq + dvi) - dq, xmp * (dlq - dvi) - dq
    ddif, dtot = dmi[..., :, None] - dmi[..., None, :], dmi[..., :, None] + dmi[..., None, :]
    cdp, sdp, ctp, stp = cd[ins], sd[ins], ct[ins], st[ins]
    dmz = np.empty((*dm.shape[:-1], zdim))
    dmz[..., :sdim], dmz[..., sdim::2], dmz[..., sdim + 1::2] = dm, dms, dmc
    dsz = np.empty((*ds.shape[:-2], zdim, zdim))
    dsz[..., :sdim, :sdim] = ds
    scp = sc[ins]
    dsz[..., :sdim, sdim::2] = dsc * mcp[..., None, :] + scp * dmc[..., None, :]
    dsz[..., :sdim, sdim + 1::2] = -dsc * msp[..., None, :] - scp * dms[..., None, :]
    dsz[..., sdim:, :sdim] = np.swapaxes(dsz[..., :sdim, sdim:], -1, -2)
    dssc = 0.5 * (dep * sdp + epp * cdp * ddif + dem * stp + emp * ctp * dtot)
    dsz[..., sdim::2, sdim::2] = 0.5 * (dep * cdp - epp * sdp * ddif - dem * ctp + emp * stp * dtot)
    dsz[..., sdim::2, sdim + 1::2] = dssc
    dsz[..., sdim + 1::2, sdim::2] = np.swapaxes(dssc, -1, -2)
    dsz[..., sdim + 1::2, sdim + 1::2] = 0.5 * (dep * cdp - epp * sdp * ddif + dem * ctp - emp * stp * dtot)
    return mz, sz, dmz, dsz


def phi_moments(m: Array, s: Array, idx: NDArray[np.intp], non: NDArray[np.intp], m_out: Array, s_out: Array,
                cx_out: Array) -> None:
    """Moments of the features ``phi = [x_non, sin x_a1, cos x_a1, ...]`` at one ``x ~ N(m, s)``, into buffers.

    The values of ``joint_trig`` restricted to ``phi`` (``features.feature_index``), with fewer operations
    (via ``E[exp(i (x_k +- x_l))]``), for the sequential part of ``prediction_np.rollout``.

    Args:
        m: ``(S,)``; s: ``(S, S)`` symmetric; idx: angle dims ``(A,)``; non: the other dims ``(S - A,)``.
        m_out: ``(>= F,)`` gets the mean in ``[:F]``; s_out: ``(>= F, >= F)`` the covariance in ``[:F, :F]``;
        cx_out: ``(S, F)`` gets ``cov[x, phi]`` (``F = S + A``).
    """
    nn, f = non.shape[0], non.shape[0] + 2 * idx.shape[0]
    cx_out[:, :nn] = s[:, non]
    m_out[:nn] = m[non]
    if idx.shape[0]:
        sc = s[:, idx]
        vi = sc[idx]
        mu = np.exp(1j * m[idx] - 0.5 * np.diagonal(vi))  # E[exp(i x_k)]
        ev = np.exp(vi)
        minus = np.outer(mu, mu.conj()) * ev  # E[exp(i (x_k - x_l))]
        plus = np.outer(mu, mu) / ev  # E[exp(i (x_k + x_l))]
        ms, mc = mu.imag, mu.real
        m_out[nn:f:2], m_out[nn + 1:f:2] = ms, mc
        cx_out[:, nn::2], cx_out[:, nn + 1::2] = sc * mc, -sc * ms
        ssc = 0.5 * (plus.imag + minus.imag) - np.outer(ms, mc)
        s_out[nn:f:2, nn:f:2] = 0.5 * (minus.real - plus.real) - np.outer(ms, ms)
        s_out[nn:f:2, nn + 1:f:2] = ssc
        s_out[nn + 1:f:2, nn:f:2] = ssc.T
        s_out[nn + 1:f:2, nn + 1:f:2] = 0.5 * (minus.real + plus.real) - np.outer(mc, mc)
    s_out[:nn, :f] = cx_out[non]
    s_out[nn:f, :nn] = cx_out[non, nn:].T


def saturating_expectation(my: Array, sy: Array, target: Array, w: Array, dmy: Array | None = None,
                           dsy: Array | None = None) -> tuple[Array, Array | None, Array, Array]:
    """``E[1 - exp(-(y - target)^T W (y - target) / 2)]`` for ``y ~ N(my, sy)``, batched over ``T``.

    ``1 - |I + W S|^-1/2 exp(-r^T (I + W S)^-1 W r / 2)``, ``r = my - target`` (lossSat.m); with
    ``X = (I + W S)^-1 W``: ``dE = e (r^T X dr - <X r r^T X - X, dS> / 2)``, ``e = 1 - E``.

    Args:
        my: ``(T, K)``; sy: ``(T, K, K)``; target: ``(K,)``; w: ``(K, K)`` symmetric PSD (width included);
        dmy: ``(T, P, K)``, dsy: ``(T, P, K, K)`` tangents or ``None``.

    Returns:
        ``(T,)`` expectations, their ``(T, P)`` tangents (or ``None``), ``e = 1 - E`` ``(T,)`` and ``X``
        ``(T, K, K)``: ``e X`` is the Gauss-Newton curvature of ``E`` in ``my``.
    """
    k = my.shape[-1]
    sy = 0.5 * (sy + np.swapaxes(sy, -1, -2))
    mat = np.eye(k) + w @ sy
    x: Array = np.asarray(np.linalg.solve(mat, np.broadcast_to(w, mat.shape)), dtype=np.float64)
    x = 0.5 * (x + np.swapaxes(x, -1, -2))
    r = my - target
    xr = (x @ r[..., None])[..., 0]
    e1 = np.exp(-0.5 * (r * xr).sum(-1) - 0.5 * np.linalg.slogdet(mat)[1])
    if dmy is None or dsy is None:
        return 1.0 - e1, None, e1, x
    coef = xr[..., :, None] * xr[..., None, :] - x  # (T, K, K)
    slope = (dmy @ xr[..., None])[..., 0] - 0.5 * (dsy * coef[:, None]).sum((-1, -2))
    return 1.0 - e1, e1[:, None] * slope, e1, x


__all__ = ["joint_trig", "phi_moments", "saturating_expectation"]
