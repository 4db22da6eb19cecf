"""Weighted sums of exponentiated bilinear forms with a fused backward: the ``n x n`` part of moment matching.

Place in the learning loop: ``moment_matching.moment_match_precomputed`` needs, for each pair ``p = (i, j)``
of GP outputs, ``beta_i^T Q_p beta_j`` and (for ``i = j``) ``tr(iK_i Q_p)``, where
``Q_p(a, b) = exp(r_i(a) + r_j(b) + 2 h_i(a) . z_j(b))`` is an ``n x n`` matrix (gp0.m's ``Q``). Both are
``<W_p, Q_p>`` for the fixed weight ``W_p = beta_i beta_j^T - [i = j] iK_i``. Written with autograd, each
step of the long-term prediction stores and walks back through half a dozen ``(P, n, n)`` intermediates;
:func:`pair_sums` keeps one (``Q``) and computes its gradient in two batched matrix products, which is
most of the arithmetic of a PILCO policy evaluation at ``n`` in the hundreds.

The exponent is written as one batched product ``A_p B_p^T`` with ``A = [2 h, r_i, 1]`` and
``B = [z, 1, r_j]`` (:func:`augment`), so the forward pass is one ``bmm``, one in-place ``exp`` and one
batched dot product.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch.autograd.function import once_differentiable

Tensor = torch.Tensor


def _exp_(x: Tensor) -> Tensor:
    """In-place ``exp``; NumPy's float64 ``exp`` is about 2.5x faster than torch's on this CPU path."""
    if x.device.type == "cpu" and x.is_contiguous():
        np.exp(x.numpy(), out=x.numpy())
        return x
    return x.exp_()


class _PairSums(torch.autograd.Function):
    # The batched products are taken in the layout that is fastest for these shapes (thin ``k``): as
    # ``(B^T Q^T)^T`` rather than ``Q B``, which measured 3x faster (MKL, float64, one thread).
    @staticmethod
    def forward(ctx: Any, a: Tensor, b: Tensor, w: Tensor) -> Tensor:
        q = _exp_(torch.bmm(a, b.transpose(1, 2)))  # (P, n, m)
        keep_q = ctx.needs_input_grad[2]
        qw = q * w if keep_q else q.mul_(w)
        ctx.save_for_backward(a, b, qw, q if keep_q else None)
        return qw.sum((1, 2))

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, g: Tensor) -> tuple[Tensor | None, Tensor | None, Tensor | None]:
        a, b, qw, q = ctx.saved_tensors
        gs = g[:, None, None]
        gw = q * gs if ctx.needs_input_grad[2] else None
        ge = qw * gs  # d out / d exponent
        ga = torch.bmm(b.transpose(1, 2), ge.transpose(1, 2)).transpose(1, 2) if ctx.needs_input_grad[0] else None
        gb = torch.bmm(a.transpose(1, 2), ge).transpose(1, 2) if ctx.needs_input_grad[1] else None
        return ga, gb, gw


def pair_sums(a: Tensor, b: Tensor, w: Tensor) -> Tensor:
    """``out_p = sum_{x, y} w_p[x, y] exp(a_p[x] . b_p[y])`` with a fused backward (first derivatives only).

    Args:
        a: ``(P, n, k)``; b: ``(P, m, k)``; w: ``(P, n, m)`` weights (gradients flow to all three).

    Returns:
        ``(P,)``.
    """
    if a.dim() != 3 or b.dim() != 3 or a.shape[0] != b.shape[0] or a.shape[2] != b.shape[2]:
        raise ValueError(f"a must be (P, n, k) and b (P, m, k), got {tuple(a.shape)} and {tuple(b.shape)}")
    if w.shape != (a.shape[0], a.shape[1], b.shape[1]):
        raise ValueError(f"w must be (P, n, m) = ({a.shape[0]}, {a.shape[1]}, {b.shape[1]}), got {tuple(w.shape)}")
    out: Tensor = _PairSums.apply(a, b, w)
    return out


def augment(h: Tensor, r_left: Tensor, z: Tensor, r_right: Tensor) -> tuple[Tensor, Tensor]:
    """``A = [2 h, r_left, 1]`` and ``B = [z, 1, r_right]``, so that ``A B^T = r_left + r_right + 2 h z^T``.

    Args:
        h: ``(P, n, D)``; r_left: ``(P, n)``; z: ``(P, m, D)``; r_right: ``(P, m)``.
    """
    ones_l = torch.ones_like(r_left)[..., None]
    ones_r = torch.ones_like(r_right)[..., None]
    return (torch.cat([2.0 * h, r_left[..., None], ones_l], -1),
            torch.cat([z, ones_r, r_right[..., None]], -1))


def pair_weights(beta: Tensor, iK: Tensor | None, pi: Tensor, pj: Tensor) -> Tensor:
    """``W_p = beta_i beta_j^T - [i = j] iK_i`` for the pairs ``p = (pi[p], pj[p])``.

    Args:
        beta: ``(n, E)``; iK: ``(E, n, n)`` or ``None`` (the mean-only case: no ``iK`` term);
        pi, pj: ``(P,)`` output indices.

    Returns:
        ``(P, n, n)``.
    """
    bt = beta.T
    w = bt[pi][:, :, None] * bt[pj][:, None, :]
    if iK is None:
        return w
    diagonal = torch.nonzero(pi == pj)[:, 0]
    return w.index_add(0, diagonal, iK[pi[diagonal]], alpha=-1.0)


__all__ = ["augment", "pair_sums", "pair_weights"]
