"""FITC sparse GP: the predictor's cached solves, its marginal likelihood and the pseudo-input optimiser.

Place in the learning loop: ``dynamics.train_dynamics`` calls these once the data exceed
``sparse_threshold``. The hyperparameters come from a full GP fitted on a subset; the inducing inputs
``Z`` (shared by the ``E`` outputs) start at k-means centres of the inputs and, with a non-zero budget,
are then moved to lower the FITC negative log marginal likelihood with the hyperparameters held fixed
(Snelson & Ghahramani 2006; pilco-matlab's ``gp/train.m`` does the same with ``gp/fitc.m``). The
predictor ``GPDynamics`` then expands on ``Z`` (``fitc_precompute``).

FITC (per output, SE-ARD ``log_hyp`` ``(D + 2, E)``: log lengthscales, log signal std, log noise std):
``y ~ N(0, Qnn + diag(Knn - Qnn) + sn^2 I)`` with ``Qnn = Knm Kmm^-1 Kmn`` and
``Kmm`` carrying a jitter of ``jitter * sf^2`` on its diagonal (the same ``Kmm`` as the predictor's).
Everything is computed through ``V = chol(Kmm)^-1 Kmn`` and ``Lambda = diag(Knn - Qnn) + sn^2``,
``O(n M^2)`` per output, and is differentiable in ``Z`` (autograd).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from workers.algorithms.gp.moment_matching import se_kernel

Tensor = torch.Tensor
DTYPE = torch.float64


def check_fitc_shapes(x: Tensor, y: Tensor, log_hyp: Tensor, z: Tensor) -> None:
    """``ValueError`` unless ``x`` ``(n, D)``, ``y`` ``(n, E)``, ``log_hyp`` ``(D + 2, E)``, ``z`` ``(M, D)``
    are float64 and agree (``n, M, D, E >= 1``)."""
    for name, t in (("x", x), ("y", y), ("log_hyp", log_hyp), ("z", z)):
        if not isinstance(t, Tensor) or t.dtype != DTYPE:
            raise ValueError(f"{name} must be a float64 tensor, got {getattr(t, 'dtype', type(t).__name__)}")
        if t.dim() != 2 or 0 in t.shape:
            raise ValueError(f"{name} must be a non-empty matrix, got shape {tuple(t.shape)}")
    (n, d), e = x.shape, y.shape[1]
    if y.shape[0] != n:
        raise ValueError(f"y must be ({n}, E) to match x ({n}, {d}), got {tuple(y.shape)}")
    if log_hyp.shape != (d + 2, e):
        raise ValueError(f"log_hyp must be (D + 2, E) = ({d + 2}, {e}), got {tuple(log_hyp.shape)}")
    if z.shape[1] != d:
        raise ValueError(f"z (inducing inputs) must be (M, D) = (M, {d}), got {tuple(z.shape)}")


def _factors(x: Tensor, log_hyp: Tensor, z: Tensor, jitter: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``chol(Kmm)`` ``(E, M, M)``, ``V`` ``(E, M, n)``, ``Lambda`` ``(E, n)``, ``chol(I + V Lambda^-1 V^T)``."""
    d, m = x.shape[1], z.shape[0]
    sf2, sn2 = torch.exp(2 * log_hyp[d]), torch.exp(2 * log_hyp[d + 1])
    eye = torch.eye(m, dtype=x.dtype)
    chol = torch.linalg.cholesky(se_kernel(z, z, log_hyp) + jitter * sf2[:, None, None] * eye)
    v = torch.linalg.solve_triangular(chol, se_kernel(z, x, log_hyp), upper=False)
    lam = (sf2[:, None] - (v**2).sum(1)).clamp_min(0.0) + sn2[:, None]
    chol_a = torch.linalg.cholesky(eye + (v / lam[:, None, :]) @ v.transpose(1, 2))
    return chol, v, lam, chol_a


def fitc_precompute(x: Tensor, y: Tensor, log_hyp: Tensor, z: Tensor, jitter: float) -> tuple[Tensor, Tensor]:
    """The FITC predictor in moment-matching form.

    Args:
        x: ``(n, D)`` training inputs; y: ``(n, E)`` targets; log_hyp: ``(D + 2, E)``; z: ``(M, D)``.
        jitter: added to ``Kmm``'s diagonal, relative to ``sf^2``.

    Returns:
        ``beta = Sigma Kmn Lambda^-1 y`` ``(M, E)`` and ``iK = Kmm^-1 - Sigma`` ``(E, M, M)``, with
        ``Sigma = (Kmm + Kmn Lambda^-1 Knm)^-1``.
    """
    m = z.shape[0]
    chol, v, lam, chol_a = _factors(x, log_hyp, z, jitter)
    eye = torch.eye(m, dtype=x.dtype)
    a_inv = torch.cholesky_inverse(chol_a)
    w = a_inv @ (v @ (y.T / lam)[:, :, None])  # (E, M, 1)
    beta = torch.linalg.solve_triangular(chol.transpose(1, 2), w, upper=True)[..., 0].T
    l_inv = torch.linalg.solve_triangular(chol, eye.expand(chol.shape[0], m, m), upper=False)
    ik = l_inv.transpose(1, 2) @ (eye - a_inv) @ l_inv
    return beta, 0.5 * (ik + ik.transpose(1, 2))


def fitc_nlml(x: Tensor, y: Tensor, log_hyp: Tensor, z: Tensor, jitter: float = 1e-8) -> Tensor:
    """FITC negative log marginal likelihood of each output, differentiable in ``z`` (and ``log_hyp``).

    Args:
        x: ``(n, D)`` training inputs; y: ``(n, E)`` targets; log_hyp: ``(D + 2, E)`` SE-ARD log hyperparameters.
        z: ``(M, D)`` inducing inputs shared by the outputs.
        jitter: added to ``Kmm``'s diagonal, relative to ``sf^2`` (as :func:`fitc_precompute`).

    Returns:
        ``(E,)``: ``0.5 (y^T C^-1 y + log|C| + n log 2 pi)``, ``C = Qnn + diag(Knn - Qnn) + sn^2 I``.

    Raises:
        ValueError: bad shapes or dtypes. ``torch.linalg.LinAlgError``: ``Kmm`` not positive definite.
    """
    check_fitc_shapes(x, y, log_hyp, z)
    _, v, lam, chol_a = _factors(x, log_hyp, z, jitter)
    yl = y.T / lam  # (E, n): Lambda^-1 y
    c = torch.linalg.solve_triangular(chol_a, (v @ yl[:, :, None]), upper=False)[..., 0]  # (E, M)
    quad = (y.T * yl).sum(1) - (c**2).sum(1)  # y^T C^-1 y by the Woodbury identity
    logdet = torch.log(lam).sum(1) + 2 * torch.log(torch.diagonal(chol_a, dim1=-2, dim2=-1)).sum(1)
    out: Tensor = 0.5 * (quad + logdet + x.shape[0] * math.log(2 * math.pi))
    return out


@dataclass(frozen=True)
class InducingFit:
    """What :func:`optimise_inducing` did: the summed FITC NLML before and after, and its effort.

    Attributes:
        z: ``(M, D)`` the inducing inputs kept (the best finite NLML met).
        nlml_before: summed over outputs at the initial ``z``; nlml_after: at the kept ``z``.
        evaluations: NLML evaluations made (the start's included).
        failed: whether a linear-algebra failure ended the search (or the start's NLML was not finite).
    """

    z: Tensor
    nlml_before: float
    nlml_after: float
    evaluations: int
    failed: bool


def optimise_inducing(x: Tensor, y: Tensor, log_hyp: Tensor, z0: Tensor, iterations: int,
                      jitter: float = 1e-8) -> InducingFit:
    """Move the shared inducing inputs to lower the summed FITC NLML, hyperparameters held fixed.

    L-BFGS with a strong Wolfe line search for at most ``iterations`` iterations (each one line search, as
    pilco-matlab's ``minimize`` budget counts them; at most ``1.25 * iterations`` evaluations). It works on
    ``(z - mean(x)) / std(x)`` so that the steps are on the scale of the data. The best finite value met is
    kept; a linear-algebra failure (``Kmm`` no longer positive definite) ends the search with what was found.

    Args:
        x: ``(n, D)``; y: ``(n, E)``; log_hyp: ``(D + 2, E)``; z0: ``(M, D)`` the start (e.g. k-means centres).
        iterations: L-BFGS iteration budget (0: return ``z0`` evaluated).
        jitter: as :func:`fitc_nlml`.

    Returns:
        An :class:`InducingFit`.

    Raises:
        ValueError: bad shapes or a negative budget. (A non-finite NLML at ``z0`` returns ``z0`` with
        ``failed`` set, so that the caller can still build its predictor there.)
    """
    check_fitc_shapes(x, y, log_hyp, z0)
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    x, y, log_hyp = x.detach(), y.detach(), log_hyp.detach()
    try:
        with torch.no_grad():
            start = float(fitc_nlml(x, y, log_hyp, z0.detach(), jitter).sum())
    except RuntimeError:  # torch.linalg.LinAlgError: Kmm at z0 is not positive definite
        start = math.inf
    if not math.isfinite(start):
        return InducingFit(z0.detach().clone(), start, start, 1, True)
    shift = x.mean(0)
    scale = x.std(0) if x.shape[0] > 1 else torch.ones_like(shift)
    scale = torch.where(scale > 1e-12, scale, torch.ones_like(scale))
    u = ((z0.detach() - shift) / scale).clone().requires_grad_(True)
    best_value, best_z = start, z0.detach().clone()
    count, failed = 1, False  # the start's evaluation counts
    if iterations > 0:
        opt = torch.optim.LBFGS([u], lr=1.0, max_iter=iterations, max_eval=math.ceil(1.25 * iterations),
                                tolerance_grad=1e-9, tolerance_change=1e-12, line_search_fn="strong_wolfe")

        def closure() -> Tensor:
            nonlocal count, best_value, best_z
            opt.zero_grad()
            count += 1
            z = u * scale + shift
            loss = fitc_nlml(x, y, log_hyp, z, jitter).sum()
            value = float(loss.detach())
            if math.isfinite(value) and value < best_value:
                best_value, best_z = value, z.detach().clone()
            loss.backward()
            return loss

        try:
            opt.step(closure)
        except RuntimeError:  # torch.linalg.LinAlgError is one: Kmm or A stopped being positive definite
            failed = True
    return InducingFit(best_z, start, best_value, count, failed)


__all__ = ["InducingFit", "check_fitc_shapes", "fitc_nlml", "fitc_precompute", "optimise_inducing"]
