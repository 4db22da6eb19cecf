"""GP moment matching in NumPy for GP-MPC's fast planner pass, with its slopes in the input moments.

Place in the loop: ``prediction_np.rollout`` calls ``gp_forward`` once per horizon step (the sequential
part) and ``gp_kernels`` once per pass for all steps together (the slopes depend only on each step's
own input moments, so they are batched over the horizon); ``gp_moments`` is the one-point form with
tangents, tested against ``moment_matching.moment_match_precomputed`` (gp0/gp1, or gp2 without ``iK``).

Conventions as pilco-matlab's gp0d/gp1d. Per output pair ``(i, j)``, ``i <= j``:
``Q_ab = k_i(x_a, m) k_j(x_b, m) |R|^-1/2 exp(z_ab^T R^-1 s z_ab / 2)``, ``R = s (L_i^-1 + L_j^-1) + I``,
``z_ab = L_i^-1 (x_a - m) + L_j^-1 (x_b - m)``. Its slope needs no ``(n, n, P)`` array:
``d log Q_ab = z_ab^T R^-1 dm + z_ab^T dG z_ab / 2 - d log|R| / 2`` with ``G = R^-1 s`` and
``dG = R^-1 ds R^-T``, so a pair's slope contracts the moments ``sum W``, ``sum W z``, ``sum W z z^T`` of
``W = (beta_i beta_j^T - [i = j] iK_i) * Q``, the only ``O(n^2)`` work besides ``Q`` itself. The support
points run along the last axis of every ``O(n)`` array (NumPy's fast layout for these sizes).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from workers.algorithms.gp.dynamics import GPDynamics

Array = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class GPArrays:
    """A GP dynamics model as arrays plus the per-model constants of ``gp_forward``.

    Attributes:
        support_t: ``(D, n)`` support points (transposed); beta_t: ``(E, n)``; ik: ``(E, n, n)`` or
        ``None`` (mean only, gp2); sf2: ``(E,)`` signal variances; inv_lam: ``(E, D)`` inverse squared
        lengthscales; il: ``(E, D)`` inverse lengthscales; pi, pj: ``(Np,)`` output pairs ``i <= j``, the
        ``E`` pairs ``(i, i)`` first; pp: ``(Np, D)`` ``sqrt(1 / l_i^2 + 1 / l_j^2)``; scales:
        ``(E + Np, D)`` ``[il; pp]``; derived: outer ``(E + Np, D, D)`` its outer products, ilil
        ``(E, D, D)`` those of ``il``, log_sf2 ``(E, 1)``, bi, bj ``(Np, n)`` the weights of each pair.
    """

    support_t: Array
    beta_t: Array
    ik: Array | None
    sf2: Array
    inv_lam: Array
    il: Array
    pi: NDArray[np.intp]
    pj: NDArray[np.intp]
    pp: Array
    scales: Array
    outer: Array = field(init=False)
    ilil: Array = field(init=False)
    log_sf2: Array = field(init=False)
    bi: Array = field(init=False)
    bj: Array = field(init=False)
    scatter: Array = field(init=False)
    sf2_diag: Array = field(init=False)
    _work: tuple[Array, Array] | None = field(init=False, default=None, repr=False)

    def __post_init__(self) -> None:
        e = self.beta_t.shape[0]
        scatter = np.zeros((e * e, self.pi.shape[0]))  # pair values -> the symmetric (E, E) matrix, flattened
        scatter[self.pi * e + self.pj, np.arange(self.pi.shape[0])] = 1.0
        scatter[self.pj * e + self.pi, np.arange(self.pi.shape[0])] = 1.0
        derived = {"outer": self.scales[:, :, None] * self.scales[:, None, :],  # (E + Np, D, D)
                   "ilil": self.il[:, :, None] * self.il[:, None, :], "log_sf2": np.log(self.sf2)[:, None],
                   "bi": self.beta_t[self.pi], "bj": self.beta_t[self.pj], "scatter": scatter,
                   "sf2_diag": (np.eye(e) * self.sf2).reshape(-1) if self.ik is not None else np.zeros(e * e)}
        for name, value in derived.items():
            object.__setattr__(self, name, value)

    @classmethod
    def build(cls, support: Array, beta: Array, ik: Array | None, log_hyp: Array) -> GPArrays:
        """From ``support`` ``(n, D)``, ``beta`` ``(n, E)``, ``ik`` ``(E, n, n)`` or ``None`` and ``log_hyp``."""
        x, b, hyp = (np.asarray(a, dtype=np.float64) for a in (support, beta, log_hyp))
        if x.ndim != 2 or hyp.ndim != 2 or hyp.shape[0] != x.shape[1] + 2 or b.shape != (x.shape[0], hyp.shape[1]):
            raise ValueError(f"expected support (n, D), beta (n, E), log_hyp (D + 2, E); "
                             f"got {x.shape}, {b.shape}, {hyp.shape}")
        n, d = x.shape
        e = b.shape[1]
        k = None if ik is None else np.ascontiguousarray(ik, dtype=np.float64)
        if k is not None and k.shape != (e, n, n):
            raise ValueError(f"iK must be ({e}, {n}, {n}), got {k.shape}")
        il = np.exp(-hyp[:d]).T
        inv_lam = il**2
        off_i, off_j = np.triu_indices(e, 1)
        pi, pj = np.concatenate([np.arange(e), off_i]), np.concatenate([np.arange(e), off_j])
        pp = np.sqrt(inv_lam[pi] + inv_lam[pj])
        return cls(np.ascontiguousarray(x.T), np.ascontiguousarray(b.T), k, np.exp(2.0 * hyp[d]), inv_lam, il, pi,
                   pj, pp, np.concatenate([il, pp]))

    def work(self) -> tuple[Array, Array]:
        """Buffers ``(Np, D + 2, n)`` for the two factors of ``Q``'s exponent, their constant rows filled.

        Reused across calls (single-threaded use): ``gp_forward`` overwrites the other rows each time.
        """
        if self._work is None:
            (d, n), n_pairs = self.support_t.shape, self.pi.shape[0]
            lt, rt = np.empty((n_pairs, d + 2, n)), np.empty((n_pairs, d + 2, n))
            lt[:, d + 1], rt[:, d] = 1.0, 1.0
            object.__setattr__(self, "_work", (lt, rt))
        assert self._work is not None
        return self._work

    @property
    def input_dim(self) -> int:
        return int(self.support_t.shape[0])

    @property
    def output_dim(self) -> int:
        return int(self.beta_t.shape[0])

    @property
    def n_pairs(self) -> int:
        return int(self.pi.shape[0])


def gp_arrays(dynamics: Any) -> GPArrays | None:
    """``GPArrays`` of a GPDynamics-like model (``support``, ``beta``, ``iK`` or ``None``, ``log_hyp``), else ``None``.

    A subclass of ``GPDynamics`` that overrides ``moments`` is not GPDynamics-like.
    """
    if isinstance(dynamics, GPDynamics) and type(dynamics).moments is not GPDynamics.moments:
        return None
    parts = [getattr(dynamics, name, None) for name in ("support", "beta", "iK", "log_hyp")]
    if any(p is None for i, p in enumerate(parts) if i != 2) or not all(
            hasattr(p, "shape") for p in parts if p is not None):
        return None

    def arr(p: Any) -> Array:
        return np.asarray(p.detach().numpy() if hasattr(p, "detach") else p, dtype=np.float64)

    try:
        return GPArrays.build(arr(parts[0]), arr(parts[1]), None if parts[2] is None else arr(parts[2]),
                              arr(parts[3]))
    except ValueError:
        return None


@dataclass(frozen=True, eq=False)
class GPRecord:
    """What ``gp_kernels`` needs from ``T`` calls of ``gp_forward`` (leading axis: the call), and their workspace.

    Attributes:
        psi: ``(T, E, D, D)`` ``(Lambda_e + s)^-1``; u: ``(T, E, D, n)`` ``psi (x_a - m)``; lb: ``(T, E, n)``;
        c: ``(T, E)``; mean: ``(T, E)``; v: ``(T, E, D)``; ainv: ``(T, Np, D, D)`` ``(I + P s P)^-1``;
        vals: ``(T, Np)`` ``sum W``; zbar: ``(T, Np, D)`` ``sum W z``; z2: ``(T, Np, D, D)`` ``sum W z z^T``;
        lft, rgt: ``(Np, 1 + D, n)`` ``[b_i; b_i ia]`` and ``[b_j; b_j jb]`` (first rows filled once);
        ext: ``(E, 1 + D, n)`` ``[1; ia]`` of the diagonal pairs.
    """

    psi: Array
    u: Array
    lb: Array
    c: Array
    mean: Array
    v: Array
    ainv: Array
    vals: Array
    zbar: Array
    z2: Array
    lft: Array
    rgt: Array
    ext: Array

    @classmethod
    def empty(cls, gp: GPArrays, steps: int) -> GPRecord:
        (d, n), e, n_pairs = gp.support_t.shape, gp.output_dim, gp.n_pairs
        lft, rgt, ext = np.empty((n_pairs, d + 1, n)), np.empty((n_pairs, d + 1, n)), np.empty((e, d + 1, n))
        lft[:, 0], rgt[:, 0], ext[:, 0] = gp.bi, gp.bj, 1.0
        return cls(np.empty((steps, e, d, d)), np.empty((steps, e, d, n)), np.empty((steps, e, n)),
                   np.empty((steps, e)), np.empty((steps, e)), np.empty((steps, e, d)),
                   np.empty((steps, n_pairs, d, d)), np.empty((steps, n_pairs)), np.empty((steps, n_pairs, d)),
                   np.empty((steps, n_pairs, d, d)), lft, rgt, ext)


def _w_moments(gp: GPArrays, q: Array, ia: Array, jb: Array, rec: GPRecord, t: int) -> Array:
    """``sum W``, ``sum W z``, ``sum W z z^T`` of every pair into ``rec[t]`` (``W = (b_i b_j^T - [i = j] iK) * Q``)."""
    e = gp.output_dim
    lft, rgt = rec.lft, rec.rgt
    np.multiply(ia, gp.bi[:, None, :], out=lft[:, 1:])
    np.multiply(jb, gp.bj[:, None, :], out=rgt[:, 1:])
    cl = lft @ q  # (pairs, 1 + D, n): sum_a [b_i, b_i ia]_a Q_ab
    lqr = cl @ rgt.transpose(0, 2, 1)  # [[sum W, sum W jb^T], [sum W ia, ia^T W jb]]
    both = np.concatenate([ia, jb], axis=2)  # (pairs, D, 2n), weighted by the row and the column sums
    wts = np.concatenate([gp.bi * (q @ gp.bj[:, :, None])[:, :, 0], gp.bj * cl[:, 0]], axis=1)
    vals: Array = rec.vals[t]
    zbar, z2 = rec.zbar[t], rec.z2[t]
    vals[:] = lqr[:, 0, 0]
    np.add(lqr[:, 1:, 0], lqr[:, 0, 1:], out=zbar)
    cross = lqr[:, 1:, 1:]
    np.matmul(both * wts[:, None, :], both.transpose(0, 2, 1), out=z2)
    z2 += cross + cross.transpose(0, 2, 1)
    if gp.ik is not None:  # minus the model-uncertainty terms tr(iK Q_ii): W_d = iK * Q_ii (symmetric)
        ext = rec.ext
        ext[:, 1:] = ia[:e]
        wx = ext @ (gp.ik * q[:e])  # (E, 1 + D, n): column sums (= row sums), ia^T W_d
        rd = wx[:, 0]
        vals[:e] -= rd.sum(-1)
        zbar[:e] -= 2.0 * (ext[:, 1:] @ rd[:, :, None])[:, :, 0]
        z2[:e] -= 2.0 * ((ext[:, 1:] * rd[:, None, :] + wx[:, 1:]) @ ia[:e].transpose(0, 2, 1))
    return vals


def gp_forward(gp: GPArrays, m: Array, s: Array, rec: GPRecord | None = None, t: int = 0) -> tuple[Array, Array, Array]:
    """Moment matching at ``x ~ N(m, s)``; with ``rec``, also what the slopes need, written to ``rec[t]``.

    Args:
        gp: the model; m: ``(D,)``; s: ``(D, D)`` symmetric PSD (may be singular).

    Returns:
        ``M`` ``(E,)``, latent ``S`` ``(E, E)`` and ``v = (s^-1 cov[x, f])^T`` ``(E, D)``.
    """
    e, d = gp.inv_lam.shape
    n = gp.support_t.shape[1]
    inp = gp.support_t - m[:, None]  # (D, n)
    mats = gp.outer * s
    mats += np.eye(d)
    inv = np.linalg.inv(mats)  # B_e = I + L_e s L_e (E), then A_p = I + P_p s P_p (pairs)
    logdet = np.linalg.slogdet(mats)[1]
    if rec is None:
        psi, u = inv[:e] * gp.ilil, np.empty((e, d, n))
    else:
        psi, u = rec.psi[t], rec.u[t]
        np.multiply(inv[:e], gp.ilil, out=psi)  # (Lambda_e + s)^-1
        rec.ainv[t] = inv[e:]
    np.matmul(psi, inp, out=u)  # (E, D, n)
    lb = np.exp(-0.5 * np.einsum("edn,dn->en", u, inp)) * gp.beta_t  # (E, n)
    c = gp.sf2 * np.exp(-0.5 * logdet[:e])
    mean = c * lb.sum(-1)
    v = c[:, None] * (u @ lb[:, :, None])[:, :, 0]  # (E, D)

    pi, pj, pp = gp.pi, gp.pj, gp.pp
    iae = inp * gp.inv_lam[:, :, None]  # (E, D, n): Lambda_e^-1 (x_a - m)
    kk = gp.log_sf2 - 0.5 * np.einsum("edn,dn->en", iae, inp)
    sp = s * pp[:, None, :]
    g = s - sp @ inv[e:] @ sp.transpose(0, 2, 1)  # G = R^-1 s (Woodbury)
    half = 0.25 * (g + g.transpose(0, 2, 1))
    ia, jb = iae[pi], iae[pj]  # (pairs, D, n)
    ha = half @ ia
    lt, rt = gp.work()
    np.multiply(ha, 2.0, out=lt[:, :d])
    lt[:, d] = kk[pi] + np.einsum("pdn,pdn->pn", ha, ia) - 0.5 * logdet[e:, None]
    rt[:, :d] = jb
    rt[:, d + 1] = kk[pj] + np.einsum("pdn,pdn->pn", half @ jb, jb)
    q = lt.transpose(0, 2, 1) @ rt
    np.exp(q, out=q)  # Q_ij(a, b) = exp(ra_a + rb_b + 2 (half ia_a)^T jb_b), (pairs, n, n); diagonal pairs first
    if rec is None:
        vals = np.einsum("pn,pn->p", (q @ gp.bj[:, :, None])[:, :, 0], gp.bi)
        if gp.ik is not None:
            vals[:e] -= np.einsum("enm,enm->e", gp.ik, q[:e])
    else:
        vals = _w_moments(gp, q, ia, jb, rec, t)
        rec.lb[t], rec.c[t], rec.mean[t], rec.v[t] = lb, c, mean, v
    cov = (gp.scatter @ vals + gp.sf2_diag).reshape(e, e) - np.outer(mean, mean)  # + sf2 - tr(iK Q) on the diagonal
    return mean, cov, v


@functools.lru_cache(maxsize=16)
def packed_index(nf: int) -> tuple[NDArray[np.intp], NDArray[np.intp], Array]:
    """Packing of symmetric ``(nf, nf)`` tangents: ``ds_p = (ds_kl + ds_lk) w``, ``k <= l``, ``w = 1/2`` if ``k = l``.

    A kernel ``K`` with ``sum_kl K_kl ds_kl`` becomes ``sum_p K_p ds_p`` with ``K_p = (K_kl + K_lk) / 2``:
    exact for symmetric ``ds``, and linear, so also right for a linear combination that is symmetric.
    """
    ku, lu = np.triu_indices(nf)
    return ku, lu, np.where(ku == lu, 0.5, 1.0)


def pack(ds: Array, nf: int) -> Array:
    """``(..., D, D)`` tangents to ``(..., nf (nf + 1) / 2)``: their leading ``(nf, nf)`` block, packed."""
    ku, lu, w = packed_index(nf)
    return (ds[..., ku, lu] + ds[..., lu, ku]) * w


def gp_kernels(gp: GPArrays, rec: GPRecord, nf: int | None = None) -> tuple[Array, Array]:
    """Slopes of the recorded calls in their input moments, batched over the calls.

    Rows: ``M`` ``(E)``, the covariance pairs ``(Np)`` (``S_ij`` for ``pi, pj``), then ``v`` ``(E D)``. Only the
    leading ``(nf, nf)`` block of the input covariance may move (``nf = D`` by default; GP-MPC's controls are
    deterministic, so their rows stay zero): the tangents of a call with input tangents ``dm`` ``(P, D)``,
    ``ds`` ``(P, D, D)`` (symmetric) are ``dm @ km.T + pack(ds, nf) @ ks.T``.

    Returns:
        ``km`` ``(T, E + Np + E D, D)`` and ``ks`` ``(T, E + Np + E D, nf (nf + 1) / 2)``.
    """
    steps, e, d, n = rec.u.shape
    nf = d if nf is None else nf
    ku, lu, _ = packed_index(nf)
    npk = ku.shape[0]
    n_pairs, pi, pj, pp = gp.n_pairs, gp.pi, gp.pj, gp.pp
    u, psi, c, mean, v = rec.u, rec.psi, rec.c, rec.mean, rec.v
    lbu = u * rec.lb[:, :, None, :]  # (T, E, D, n)
    nt = c[:, :, None, None] * (lbu @ u.transpose(0, 1, 3, 2)) - mean[:, :, None, None] * psi  # 2 dM/ds = dv/dm
    uu = np.empty((steps, e, npk, n))  # u_k u_l, k <= l < nf, in packed order
    start = 0
    for k in range(nf):
        np.multiply(u[:, :, k:k + 1], u[:, :, k:nf], out=uu[:, :, start:start + nf - k])
        start += nf - k
    kds = (0.5 * c)[:, :, None, None] * (lbu @ uu.transpose(0, 1, 3, 2))  # c sum_a lb_a u_a (u_a u_a^T) / 2
    psf = psi[:, :, :nf, :nf][..., ku, lu]
    pst = psi[:, :, :, ku] * v[:, :, None, lu] + psi[:, :, :, lu] * v[:, :, None, ku]
    kds -= 0.5 * (v[:, :, :, None] * psf[:, :, None, :] + pst)  # dlog c v, -psi ds v
    rinv = rec.ainv * (pp[:, None, :] / pp[:, :, None])  # R^-1 = P^-1 A^-1 P
    y = (rec.zbar[:, :, None, :] @ rinv)[:, :, 0, :]  # (T, pairs, D)
    lr = (rinv * (pp**2)[:, :, None])[..., :nf, :nf]
    coef = 0.5 * (rinv.transpose(0, 1, 3, 2)[..., :nf, :] @ rec.z2 @ rinv[..., :nf])[..., ku, lu] - 0.25 * rec.vals[
        :, :, None] * (lr[..., ku, lu] + lr[..., lu, ku])
    rows = e + n_pairs + e * d
    km, ks = np.empty((steps, rows, d)), np.empty((steps, rows, npk))
    hm = ks[:, :e]
    km[:, :e], hm[...] = v, 0.5 * nt[:, :, :nf, :nf][..., ku, lu]
    mi, mj = mean[:, pi, None], mean[:, pj, None]
    km[:, e:e + n_pairs] = y - mj * v[:, pi] - mi * v[:, pj]  # S_ij = vals_ij - M_i M_j
    ks[:, e:e + n_pairs] = coef - mj * hm[:, pi] - mi * hm[:, pj]
    km[:, e + n_pairs:] = nt.reshape(steps, e * d, d)
    ks[:, e + n_pairs:] = kds.reshape(steps, e * d, npk)
    return km, ks


def gp_moments(gp: GPArrays, m: Array, s: Array, dm: Array | None = None,
               ds: Array | None = None) -> tuple[Array, Array, Array, Array | None, Array | None, Array | None]:
    """Moment matching at ``x ~ N(m, s)`` and, given input tangents, its tangents (gp0d/gp1d in forward mode).

    Args:
        gp: the model; m: ``(D,)``; s: ``(D, D)``; dm: ``(P, D)`` and ds: ``(P, D, D)`` (symmetric) or ``None``.

    Returns:
        ``M`` ``(E,)``, ``S`` ``(E, E)``, ``v`` ``(E, D)``, then ``dM`` ``(P, E)``, ``dS`` ``(P, E, E)``,
        ``dv`` ``(P, E, D)`` (``None`` without tangents).
    """
    if dm is None or ds is None:
        return (*gp_forward(gp, m, s), None, None, None)
    rec = GPRecord.empty(gp, 1)
    mean, cov, v = gp_forward(gp, m, s, rec, 0)
    km, ks = gp_kernels(gp, rec)
    e, d, p, n_pairs = gp.output_dim, gp.input_dim, dm.shape[0], gp.n_pairs
    out = dm @ km[0].T + pack(ds, d) @ ks[0].T
    dcov = np.empty((p, e, e))
    dcov[:, gp.pi, gp.pj] = out[:, e:e + n_pairs]
    dcov[:, gp.pj, gp.pi] = out[:, e:e + n_pairs]
    return mean, cov, v, out[:, :e], dcov, out[:, e + n_pairs:].reshape(p, e, d)


__all__ = ["GPArrays", "GPRecord", "gp_arrays", "gp_forward", "gp_kernels", "gp_moments", "pack", "packed_index"]
