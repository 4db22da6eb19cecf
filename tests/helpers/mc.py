"""Monte Carlo checks shared by the numerics tests: draw Gaussian samples, compare means and covariances
against closed forms within a few standard errors."""

from __future__ import annotations

import torch

DT = torch.float64
#: Samples per Monte Carlo check.
N_MC = 200_000


def sample(m: torch.Tensor, s: torch.Tensor, g: torch.Generator, n: int = N_MC) -> torch.Tensor:
    """``n`` draws of ``N(m, s)`` as rows, from ``g``."""
    return m + torch.randn(n, m.shape[0], generator=g, dtype=DT) @ torch.linalg.cholesky(s).T


def assert_mean(samples: torch.Tensor, expected: torch.Tensor, k: float = 5.0) -> None:
    """Each column of ``samples`` must average to ``expected`` within ``k`` standard errors."""
    se = samples.std(0) / samples.shape[0] ** 0.5
    err = (samples.mean(0) - expected).abs()
    assert torch.all(err <= k * se + 1e-10), f"err {err} > {k} se {se}"


def assert_cov(a: torch.Tensor, b: torch.Tensor, expected: torch.Tensor, k: float = 5.0) -> None:
    """cov[a, b] (columns) must match ``expected`` within ``k`` standard errors per entry."""
    prods = (a - a.mean(0))[:, :, None] * (b - b.mean(0))[:, None, :]
    assert_mean(prods.reshape(a.shape[0], -1), expected.reshape(-1), k)
