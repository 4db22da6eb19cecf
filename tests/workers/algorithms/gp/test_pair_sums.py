"""The fused n x n kernel of moment matching: values and gradients against plain autograd, and its uses."""

from __future__ import annotations

import pytest
import torch

from workers.algorithms.gp.dynamics import GPDynamics
from workers.algorithms.gp.moment_matching import moment_match_precomputed
from workers.algorithms.gp.pair_sums import augment, pair_sums, pair_weights

DT = torch.float64


def _direct(a: torch.Tensor, b: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return (w * torch.exp(a @ b.transpose(1, 2))).sum((1, 2))


def _inputs(g: torch.Generator, p: int = 3, n: int = 7, m: int = 5, k: int = 4) -> tuple[torch.Tensor, ...]:
    a = 0.4 * torch.randn(p, n, k, generator=g, dtype=DT)
    b = 0.4 * torch.randn(p, m, k, generator=g, dtype=DT)
    w = torch.randn(p, n, m, generator=g, dtype=DT)
    return a, b, w


def test_values_and_gradients_equal_plain_autograd() -> None:
    g = torch.Generator().manual_seed(3)
    a, b, w = _inputs(g)
    up = torch.randn(a.shape[0], generator=g, dtype=DT)
    leaves = [t.clone().requires_grad_(True) for t in (a, b, w)]
    fused = pair_sums(*leaves)
    grads = torch.autograd.grad((fused * up).sum(), leaves)
    plain = [t.clone().requires_grad_(True) for t in (a, b, w)]
    ref = _direct(*plain)
    ref_grads = torch.autograd.grad((ref * up).sum(), plain)
    assert torch.allclose(fused, ref, rtol=1e-13, atol=0)
    for got, want in zip(grads, ref_grads, strict=True):
        assert torch.allclose(got, want, rtol=1e-12, atol=1e-13)


def test_gradcheck_with_and_without_a_weight_gradient() -> None:
    g = torch.Generator().manual_seed(4)
    a, b, w = (t.requires_grad_(True) for t in _inputs(g, p=2, n=4, m=3, k=3))
    assert torch.autograd.gradcheck(pair_sums, (a, b, w))
    assert torch.autograd.gradcheck(lambda x, y: pair_sums(x, y, w.detach()), (a, b))


def test_augment_writes_the_exponent_as_one_product() -> None:
    g = torch.Generator().manual_seed(5)
    h, z = torch.randn(2, 6, 3, generator=g, dtype=DT), torch.randn(2, 4, 3, generator=g, dtype=DT)
    rl, rr = torch.randn(2, 6, generator=g, dtype=DT), torch.randn(2, 4, generator=g, dtype=DT)
    left, right = augment(h, rl, z, rr)
    want = rl[:, :, None] + rr[:, None, :] + 2.0 * h @ z.transpose(1, 2)
    assert torch.allclose(left @ right.transpose(1, 2), want, rtol=1e-14, atol=1e-14)


def test_pair_weights_subtract_ik_on_the_diagonal_pairs_only() -> None:
    g = torch.Generator().manual_seed(6)
    beta, ik = torch.randn(5, 3, generator=g, dtype=DT), torch.randn(3, 5, 5, generator=g, dtype=DT)
    pi, pj = torch.triu_indices(3, 3)
    w = pair_weights(beta, ik, pi, pj)
    for p, (i, j) in enumerate(zip(pi.tolist(), pj.tolist(), strict=True)):
        want = torch.outer(beta[:, i], beta[:, j]) - (ik[i] if i == j else 0.0)
        assert torch.allclose(w[p], want, rtol=0, atol=1e-15)
    assert torch.equal(pair_weights(beta, None, pi, pj)[1], torch.outer(beta[:, 0], beta[:, 1]))


def test_bad_shapes_are_refused() -> None:
    g = torch.Generator().manual_seed(7)
    a, b, w = _inputs(g)
    with pytest.raises(ValueError, match=r"a must be \(P, n, k\)"):
        pair_sums(a[0], b, w)
    with pytest.raises(ValueError, match=r"w must be \(P, n, m\)"):
        pair_sums(a, b, w[:, :, :2])


def test_a_model_s_cached_weights_give_the_uncached_moments_and_gradients() -> None:
    g = torch.Generator().manual_seed(8)
    x, y = torch.randn(25, 4, generator=g, dtype=DT), torch.randn(25, 3, generator=g, dtype=DT)
    log_hyp = torch.cat([0.3 * torch.randn(4, 3, generator=g, dtype=DT), torch.zeros(1, 3, dtype=DT),
                         torch.full((1, 3), -2.0, dtype=DT)])
    model = GPDynamics.from_data(x, y, log_hyp)
    a = torch.randn(4, 4, generator=g, dtype=DT)
    m0, s0 = torch.randn(4, generator=g, dtype=DT), 0.2 * a @ a.T
    outs = []
    for cached in (True, False):
        m, s = m0.clone().requires_grad_(True), s0.clone().requires_grad_(True)
        got = model.moments(m, s) if cached else moment_match_precomputed(model.support, model.beta, model.iK,
                                                                          model.log_hyp, m, s)
        total = got[0].sum() + got[1].sum() + got[2].sum()
        outs.append([*got, *torch.autograd.grad(total, (m, s))])
    for got, want in zip(*outs, strict=True):
        assert torch.allclose(got, want, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="weights must have shape"):
        moment_match_precomputed(model.support, model.beta, model.iK, model.log_hyp, m0, s0,
                                 model.pair_weights[:, :3])
