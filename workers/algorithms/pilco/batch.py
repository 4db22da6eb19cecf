"""Batched PILCO long-term prediction: the predicted ``J`` of ``B`` policies in one pass.

Place in the learning loop: ``policy_search.optimise_policy`` screens several starting policies (the warm start
and fresh ones) before it continues the best; ``batched_total_cost`` evaluates them together. Every
tensor carries a leading batch dimension ``B`` through the same step as ``policy_search.propagate`` (trig joint,
policy moments and squash, dynamics GP, ``x' = x + delta``) and the same closed-form cost, so the
per-operation overhead, which dominates one policy's evaluation, is paid once for all ``B``.

The formulas are those of ``moment_matching`` (gp0.m/gp2.m) and ``gaussian_moments`` (gTrig.m, gSin.m,
lossSat.m) written over a batch dimension; ``tests/workers/algorithms/pilco/test_pilco_batch.py`` holds them
equal to the per-policy ``rollout_prediction``. A dynamics model without the cached GP solves
(``support``, ``beta``, ``iK``, ``log_hyp``) or a cost this module does not know is evaluated per policy
and stacked: still exact, only not faster.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from workers.algorithms.costs import ConstraintPenalty, ExpectedCost, SaturatingCost
from workers.algorithms.gp.features import check_gaussian, feature_index
from workers.algorithms.pilco.policies import LinearPolicy, Policy, RBFPolicy

Tensor = torch.Tensor


def _tr(x: Tensor) -> Tensor:
    return x.transpose(-1, -2)


def _sym(x: Tensor) -> Tensor:
    return 0.5 * (x + _tr(x))


def _diag(x: Tensor) -> Tensor:
    return torch.diagonal(x, dim1=-2, dim2=-1)


def _sub(s: Tensor, idx: Sequence[int]) -> Tensor:
    """``s[b][idx][:, idx]`` for every ``b``."""
    return s[:, idx][:, :, idx]


def _sin_moments(mi: Tensor, vi: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``gaussian_moments._sin_moments`` over a batch: ``mi`` ``(B, k)``, ``vi`` ``(B, k, k)``."""
    vii = _diag(vi)
    lq = -0.5 * (vii[..., :, None] + vii[..., None, :])
    q = torch.exp(lq)
    ep, em = torch.exp(lq + vi) - q, torch.exp(lq - vi) - q
    dm, sm = mi[..., :, None] - mi[..., None, :], mi[..., :, None] + mi[..., None, :]
    sss = 0.5 * (ep * torch.cos(dm) - em * torch.cos(sm))
    ssc = 0.5 * (ep * torch.sin(dm) + em * torch.sin(sm))
    scc = 0.5 * (ep * torch.cos(dm) + em * torch.cos(sm))
    return sss, ssc, scc


def joint_with_trig_batch(m: Tensor, s: Tensor, angles: Sequence[int]) -> tuple[Tensor, Tensor]:
    """``features.joint_with_trig`` over a batch: ``m`` ``(B, S)``, ``s`` ``(B, S, S)`` → ``mz``, ``sz``."""
    idx = list(angles)
    if not idx:
        return m, s
    b, d, k = m.shape[0], m.shape[1], len(idx)
    mi, vi = m[:, idx], _sub(s, idx)
    damp = torch.exp(-0.5 * _diag(vi))
    ms, mc = damp * torch.sin(mi), damp * torch.cos(mi)
    sss, ssc, scc = _sin_moments(mi, vi)
    blocks = torch.stack([torch.stack([sss, ssc], dim=-1), torch.stack([_tr(ssc), scc], dim=-1)], dim=2)
    st = _sym(blocks.reshape(b, 2 * k, 2 * k))
    sel = torch.eye(d, dtype=m.dtype, device=m.device)[:, idx]  # (S, k)
    ct = torch.stack([sel * mc[:, None, :], -sel * ms[:, None, :]], dim=-1).reshape(b, d, 2 * k)
    mt = torch.stack([ms, mc], dim=-1).reshape(b, 2 * k)
    q = s @ ct
    return torch.cat([m, mt], -1), torch.cat([torch.cat([s, q], -1), torch.cat([_tr(q), st], -1)], -2)


def _pair_scatter(e: int, dtype: torch.dtype, device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
    """Upper-triangle pairs ``(pi, pj)`` and the ``(P, E * E)`` matrix that puts pair values in both halves."""
    pi, pj = torch.triu_indices(e, e, device=device)
    scatter = torch.zeros(pi.shape[0], e * e, dtype=dtype, device=device)
    rows = torch.arange(pi.shape[0], device=device)
    scatter[rows, pi * e + pj] = 1.0
    scatter[rows, pj * e + pi] = 1.0
    return pi, pj, scatter


def moment_match_batch(inputs: Tensor, beta: Tensor, iK: Tensor | None, log_hyp: Tensor, m: Tensor,
                       s: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``moment_match_precomputed`` over a batch of input Gaussians (and, optionally, of GPs).

    Args:
        inputs: ``(B | 1, n, D)`` support points; beta: ``(B | 1, n, E)``; iK: ``(E, n, n)`` shared, or
            ``None`` (mean function only, gp2.m); log_hyp: ``(B | 1, D + 2, E)``.
        m: ``(B, D)``; s: ``(B, D, D)``.

    Returns:
        ``M`` ``(B, E)``, ``S`` ``(B, E, E)``, ``V = s^{-1} cov[x, f(x)]`` ``(B, D, E)``.
    """
    d, e = m.shape[-1], beta.shape[-1]
    s = _sym(s)
    eye = torch.eye(d, dtype=m.dtype, device=m.device)
    ell = _tr(torch.exp(log_hyp[:, :d]))  # (B, E, D)
    log_sf2 = 2 * log_hyp[:, d]  # (B, E)
    inp = inputs - m[:, None, :]  # (B, n, D)
    bt = _tr(beta)  # (B, E, n)
    il = 1.0 / ell
    scaled = inp[:, None] * il[:, :, None, :]  # (B, E, n, D)
    chol_b = torch.linalg.cholesky(il[..., :, None] * s[:, None] * il[..., None, :] + eye)  # (B, E, D, D)
    t = _tr(torch.cholesky_solve(_tr(scaled), chol_b))
    lb = torch.exp(-0.5 * (scaled * t).sum(-1)) * bt  # (B, E, n)
    c = torch.exp(log_sf2 - torch.log(_diag(chol_b)).sum(-1))  # (B, E)
    mean = c * lb.sum(-1)
    v = c[..., None] * ((t * il[:, :, None, :]) * lb[..., None]).sum(-2)  # (B, E, D)

    kk = log_sf2[..., None] - 0.5 * (scaled**2).sum(-1)  # (B, E, n)
    ii = inp[:, None] / ell[:, :, None, :] ** 2  # (B, E, n, D)
    pi, pj, scatter = _pair_scatter(e, m.dtype, m.device)
    p = torch.sqrt(1.0 / ell[:, pi] ** 2 + 1.0 / ell[:, pj] ** 2)  # (B, P, D)
    chol_a = torch.linalg.cholesky(p[..., :, None] * s[:, None] * p[..., None, :] + eye)
    logdet_r = 2 * torch.log(_diag(chol_a)).sum(-1)  # (B, P)
    sp = s[:, None] * p[..., None, :]
    rs = s[:, None] - sp @ torch.cholesky_solve(_tr(sp), chol_a)  # R^{-1} s (Woodbury)
    half = 0.25 * (rs + _tr(rs))
    ia, jb = ii[:, pi], ii[:, pj]  # (B, P, n, D)
    ha = ia @ half
    ra = kk[:, pi] + (ha * ia).sum(-1) - 0.5 * logdet_r[..., None]
    rb = kk[:, pj] + ((jb @ half) * jb).sum(-1)
    b, npair, n = ra.shape
    q = torch.exp(torch.baddbmm((ra[..., :, None] + rb[..., None, :]).reshape(b * npair, n, n),
                                ha.reshape(b * npair, n, d), _tr(jb).reshape(b * npair, d, n),
                                alpha=2.0)).reshape(b, npair, n, n)
    bi, bj = bt[:, pi].expand(b, npair, n), bt[:, pj].expand(b, npair, n)
    vals = ((bi[..., None, :] @ q) * bj[..., None, :]).sum((-1, -2))  # (B, P)
    cov = (vals @ scatter).reshape(-1, e, e)
    if iK is not None:
        cov = cov + torch.diag_embed(torch.exp(log_sf2) - (iK * q[:, pi == pj]).sum((-1, -2)))
    cov = cov - mean[..., :, None] * mean[..., None, :]
    return mean, _sym(cov), _tr(v)


def _squash_batch(m: Tensor, v: Tensor, e: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``squash_moments`` of every dim over a batch: ``m`` ``(B, U)``, ``v`` ``(B, U, U)``, ``e`` ``(U,)``."""
    my = torch.cat([m, 3 * m], -1)
    vy = torch.cat([torch.cat([v, 3 * v], -1), torch.cat([3 * v, 9 * v], -1)], -2)
    sss, _, _ = _sin_moments(my, vy)
    msin = torch.exp(-0.5 * _diag(vy)) * torch.sin(my)
    a = torch.cat([torch.diag(9 * e / 8), torch.diag(e / 8)], dim=1)  # (U, 2U)
    mean = msin @ a.T
    cov = a @ sss @ a.T
    vii = _diag(v)
    grad = e * (9 * torch.exp(-0.5 * vii) * torch.cos(m) + 3 * torch.exp(-4.5 * vii) * torch.cos(3 * m)) / 8
    return mean, _sym(cov), torch.diag_embed(grad)


class PolicyBatch:
    """``B`` policies of one template's kind and shape, from flat parameter rows ``thetas`` ``(B, P)``."""

    def __init__(self, template: Policy, thetas: Tensor) -> None:
        p = template.num_params
        if thetas.dim() != 2 or thetas.shape[1] != p or thetas.shape[0] < 1:
            raise ValueError(f"thetas must be (B, {p}) with B >= 1 for this {template.kind} policy, "
                             f"got {tuple(thetas.shape)}")
        if not isinstance(template, RBFPolicy | LinearPolicy):
            raise TypeError(f"no batched moments for a {type(template).__name__}")
        self.template, self.size = template, thetas.shape[0]
        b, dp, u = self.size, template.input_dim, template.action_dim
        if isinstance(template, RBFPolicy):
            n = template.centres.shape[0]
            c, t, ll = torch.split(thetas, [n * dp, n * u, dp * u], dim=1)
            self.centres, self.targets = c.reshape(b, n, dp), t.reshape(b, n, u)
            fixed = torch.stack([template.log_signal_std, template.log_noise_std])[None].expand(b, 2, u)
            self.log_hyp = torch.cat([ll.reshape(b, dp, u), fixed], 1)  # (B, Dp + 2, U)
            self.beta = self._rbf_beta()
        else:
            self.W, self.b = thetas[:, : u * dp].reshape(b, u, dp), thetas[:, u * dp:]

    def _rbf_beta(self) -> Tensor:
        """``gp_precompute(centres, targets, log_hyp)[0]`` per policy: ``(B, N, U)``."""
        x, dp = self.centres, self.template.input_dim
        ell = _tr(torch.exp(self.log_hyp[:, :dp]))  # (B, U, Dp)
        diff = (x[:, None, :, None, :] - x[:, None, None, :, :]) / ell[:, :, None, None, :]
        k = torch.exp(2 * self.log_hyp[:, dp])[..., None, None] * torch.exp(-0.5 * (diff**2).sum(-1))
        eye = torch.eye(x.shape[1], dtype=x.dtype, device=x.device)
        k = k + torch.exp(2 * self.log_hyp[:, dp + 1])[..., None, None] * eye
        chol = torch.linalg.cholesky(k)
        return _tr(torch.cholesky_solve(_tr(self.targets)[..., None], chol)[..., 0])

    def moments_features(self, m: Tensor, s: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``Policy.moments_features`` per policy: ``m`` ``(B, Dp)``, ``s`` ``(B, Dp, Dp)`` → ``M``, ``S``, ``C``."""
        if isinstance(self.template, RBFPolicy):
            mp, sp, cp = moment_match_batch(self.centres, self.beta, None, self.log_hyp, m, s)
        else:
            mp = (self.W @ m[..., None])[..., 0] + self.b
            sp, cp = _sym(self.W @ s @ _tr(self.W)), _tr(self.W)
        mq, sq, cq = _squash_batch(mp, sp, self.template.u_max.to(m.dtype))
        return mq, sq, cp @ cq


def _dynamics_moments(dynamics: object, m: Tensor, s: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    parts = [getattr(dynamics, k, None) for k in ("support", "beta", "iK", "log_hyp")]
    if all(isinstance(t, Tensor) for t in parts):
        sup, beta, ik, hyp = parts
        assert sup is not None and beta is not None and hyp is not None
        return moment_match_batch(sup[None], beta[None], ik, hyp[None], m, s)
    rows = [dynamics.moments(m[i], s[i]) for i in range(m.shape[0])]  # type: ignore[attr-defined]
    return torch.stack([r[0] for r in rows]), torch.stack([r[1] for r in rows]), torch.stack([r[2] for r in rows])


def _saturating_batch(cost: SaturatingCost, m: Tensor, s: Tensor, mz: Tensor | None, sz: Tensor | None) -> Tensor:
    if mz is None or sz is None:
        if cost.state_map is not None:
            t = cost.state_map.to(m.dtype)
            m, s = m @ t.T, t @ s @ t.T
        mz, sz = joint_with_trig_batch(m, s, cost.angle_idx)
    a = cost._a
    my, sy = mz @ a.T, _sym(a @ sz @ a.T)
    w = cost.W / cost.width**2
    r = my - cost.target
    mat = torch.eye(w.shape[0], dtype=m.dtype, device=m.device) + w @ sy
    iswp = _sym(torch.linalg.solve(mat, w.expand_as(mat)))
    quad = (r[:, None, :] @ iswp @ r[:, :, None])[:, 0, 0]
    return 1.0 - torch.exp(-0.5 * quad - 0.5 * torch.linalg.slogdet(mat)[1])


def _cost_batch(cost: ExpectedCost, angles: tuple[int, ...], m: Tensor, s: Tensor, mz: Tensor,
                sz: Tensor) -> Tensor:
    """``E[c(x)]`` per batch row; ``(mz, sz)`` is the state's trig joint over ``angles``."""
    base: object = cost
    penalties: list[ConstraintPenalty] = []
    while isinstance(base, ConstraintPenalty):  # one penalty per constraint, nested
        penalties.append(base)
        base = base.base
    if type(base) is SaturatingCost:
        joint = base.state_map is None and base.angle_idx == angles
        out = _saturating_batch(base, m, s, mz if joint else None, sz if joint else None)
        for penalty in penalties:
            a = penalty.a.to(m.dtype)
            var = (s @ a @ a).clamp_min(penalty.min_var)
            out = out + penalty.weight * 0.5 * torch.erfc(-(m @ a - penalty.b) / torch.sqrt(2.0 * var))
        return out
    return torch.stack([cost.expected(m[i], s[i]) for i in range(m.shape[0])])


def batched_total_cost(m0: Tensor, s0: Tensor, dynamics: object, policy: Policy, thetas: Tensor, horizon: int,
                       cost: ExpectedCost, obs_noise_var: Tensor | None = None) -> Tensor:
    """Predicted ``J = sum_{t=1..H} E[c(x_t)]`` of ``policy.with_flat(thetas[b])`` for every row ``b``.

    Args:
        m0: ``(S,)``; s0: ``(S, S)``: the initial state distribution (shared).
        dynamics: as in ``policy_search.rollout_prediction`` (a ``GPDynamics`` takes the batched path).
        policy: template (kind, shape, fixed hyperparameters) of the batch.
        thetas: ``(B, P)`` flat parameters (``policy.to_flat()`` layout).
        horizon: ``H >= 1``; cost: as in ``rollout_prediction``;
        obs_noise_var: optional ``(S,)`` measurement-noise variance the policy sees.

    Returns:
        ``(B,)`` predicted ``J`` per policy, differentiable in ``thetas``.
    """
    sdim = policy.state_dim
    check_gaussian(m0, s0, sdim, "initial state")
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    if obs_noise_var is not None and obs_noise_var.shape != (sdim,):
        raise ValueError(f"obs_noise_var must have shape ({sdim},), got {tuple(obs_noise_var.shape)}")
    pols = PolicyBatch(policy, thetas)
    b, angles = pols.size, policy.angle_idx
    f = feature_index(sdim, angles)
    zdim, u = sdim + 2 * len(angles), policy.action_dim
    din = f + list(range(zdim, zdim + u))
    m = m0.expand(b, sdim)
    s = _sym(s0).expand(b, sdim, sdim)
    mz, sz = joint_with_trig_batch(m, s, angles)
    total = m0.new_zeros(b)
    for _ in range(horizon):
        if obs_noise_var is None:
            mp, sp = mz[:, f], _sub(sz, f)
        else:
            mn, sn = joint_with_trig_batch(m, s + torch.diag(obs_noise_var), angles)
            mp, sp = mn[:, f], _sub(sn, f)
        mu, su, cu = pols.moments_features(mp, sp)
        q = sz[:, :, f] @ cu  # cov[z, u]
        mzu = torch.cat([mz, mu], -1)
        szu = torch.cat([torch.cat([sz, q], -1), torch.cat([_tr(q), su], -1)], -2)
        md, sd, vd = _dynamics_moments(dynamics, mzu[:, din], _sub(szu, din))
        if md.shape != (b, sdim):
            raise ValueError(f"dynamics must predict {sdim} state differences, got shape {tuple(md.shape[1:])}")
        cxd = szu[:, :sdim][:, :, din] @ vd
        m, s = m + md, _sym(s + sd + cxd + _tr(cxd))
        mz, sz = joint_with_trig_batch(m, s, angles)
        total = total + _cost_batch(cost, angles, m, s, mz, sz)
    return total


__all__ = ["PolicyBatch", "batched_total_cost", "joint_with_trig_batch", "moment_match_batch"]
