"""MAP-Elites variation against its closed form: iso+line-DD and Gaussian mutation are Gaussians, clipped."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from workers.algorithms.qd import (
    SIGMA_ISO,
    SIGMA_LINE,
    Archive,
    gaussian_mutation,
    initial_batch,
    iso_line_dd,
    propose,
)

N = 100_000
LO, HI = np.array([-10.0, -5.0, 0.0]), np.array([10.0, 5.0, 40.0])


def whitened(z: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    chol = np.linalg.cholesky(cov)
    return np.linalg.solve(chol, (z - mean).T).T


def assert_standard_normal(w: np.ndarray) -> None:
    """Mean 0 and identity covariance within a few standard errors, and normal marginals (KS)."""
    n = w.shape[0]
    assert np.abs(w.mean(axis=0)).max() < 5 / np.sqrt(n)
    assert np.abs(np.cov(w.T) - np.eye(w.shape[1])).max() < 5 * np.sqrt(2 / n)
    for j in range(w.shape[1]):
        assert stats.kstest(w[:, j], "norm").pvalue > 1e-3


def test_iso_line_dd_follows_its_closed_form() -> None:
    """Child ~ N(x, diag((sigma_iso w)^2) + sigma_line^2 (y - x)(y - x)^T) when the box does not clip."""
    x, y = np.array([1.0, -0.5, 20.0]), np.array([2.0, 0.5, 22.0])
    z = iso_line_dd(np.tile(x, (N, 1)), np.tile(y, (N, 1)), LO, HI, np.random.default_rng(0))
    w = HI - LO
    cov = np.diag((SIGMA_ISO * w) ** 2) + SIGMA_LINE**2 * np.outer(y - x, y - x)
    assert_standard_normal(whitened(z, x, cov))


def test_gaussian_mutation_follows_its_closed_form() -> None:
    x = np.array([0.0, 1.0, 15.0])
    z = gaussian_mutation(np.tile(x, (N, 1)), LO, HI, np.random.default_rng(1), sigma=0.02)
    assert_standard_normal(whitened(z, x, np.diag((0.02 * (HI - LO)) ** 2)))


def test_children_stay_in_the_box_and_the_clipped_mass_sits_on_the_bound() -> None:
    """A parent on the lower bound (and ``y = x``): half its children land exactly on that bound."""
    x = np.array([-10.0, 5.0, 10.0])
    z = iso_line_dd(np.tile(x, (N, 1)), np.tile(x, (N, 1)), LO, HI, np.random.default_rng(2), sigma_iso=0.2)
    assert ((z >= LO) & (z <= HI)).all()
    for j, share in ((0, (z[:, 0] == LO[0]).mean()), (1, (z[:, 1] == HI[1]).mean())):
        assert abs(share - 0.5) < 5 * np.sqrt(0.25 / N), (j, share)
    far = np.array([[-10.0, -5.0, 0.0]])
    wide = iso_line_dd(np.repeat(far, 500, axis=0), np.repeat(-far, 500, axis=0), LO, np.abs(LO) + 40.0,
                       np.random.default_rng(3), sigma_iso=1.0, sigma_line=3.0)
    assert ((wide >= LO) & (wide <= np.abs(LO) + 40.0)).all()


def test_propose_draws_parents_among_the_elites() -> None:
    a = Archive([0.0], [1.0], 4, LO, HI)
    elites = np.array([[1.0, 1.0, 1.0], [3.0, -2.0, 30.0]])
    a.insert(elites, [[0.1], [0.9]], [0.0, 1.0])
    rng = np.random.default_rng(4)
    same = propose(a, 4000, rng, sigma_iso=0.0, sigma_line=0.0)  # no spread: the children are the parents
    is_first = (same == elites[0]).all(axis=1)
    assert (is_first | (same == elites[1]).all(axis=1)).all()
    assert abs(is_first.mean() - 0.5) < 5 * np.sqrt(0.25 / 4000)
    line = propose(a, 2000, rng, sigma_iso=0.0)  # the line term alone: children on the line through the elites
    d = elites[1] - elites[0]
    for child in line[(line > LO).all(axis=1) & (line < HI).all(axis=1)]:
        offset = child - elites[0]
        np.testing.assert_allclose(np.cross(offset, d), 0.0, atol=1e-9)
    gauss = propose(a, 3000, rng, "gaussian", sigma=0.001)
    nearest = np.abs(gauss[:, None, :] - elites[None]).max(axis=2).min(axis=1)
    assert (nearest < 0.001 * 40 * 6).all()
    np.testing.assert_array_equal(propose(a, 300, np.random.default_rng(5)), propose(a, 300, np.random.default_rng(5)))


def test_the_initial_batch_is_uniform_in_the_box() -> None:
    x = initial_batch(LO, HI, N, np.random.default_rng(6))
    assert x.shape == (N, 3) and ((x >= LO) & (x < HI)).all()
    for j in range(3):
        assert stats.kstest((x[:, j] - LO[j]) / (HI[j] - LO[j]), "uniform").pvalue > 1e-3


def test_refusals_say_what_was_expected() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match=r"batch of 1\.\.100000"):
        initial_batch(LO, HI, 0, rng)
    with pytest.raises(ValueError, match=r"first parents as an \(n, 3\) array"):
        iso_line_dd(np.zeros((2, 2)), np.zeros((2, 2)), LO, HI, rng)
    with pytest.raises(ValueError, match="one shape"):
        iso_line_dd(np.zeros((2, 3)) + 1, np.zeros((3, 3)) + 1, LO, HI, rng)
    with pytest.raises(ValueError, match="inside the parameter box"):
        gaussian_mutation(np.array([[11.0, 0.0, 1.0]]), LO, HI, rng)
    with pytest.raises(ValueError, match="sigma_iso as a finite value >= 0"):
        iso_line_dd(np.ones((1, 3)), np.ones((1, 3)), LO, HI, rng, sigma_iso=-1.0)
    a = Archive([0.0], [1.0], 4, LO, HI)
    a.insert([[0.0, 0.0, 1.0]], [[0.5]], [0.0])
    with pytest.raises(ValueError, match="'iso_line_dd' or 'gaussian'"):
        propose(a, 3, rng, "sbx")  # type: ignore[arg-type]
