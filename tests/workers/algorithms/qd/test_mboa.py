"""M-BOA against the closed-form GP with a non-zero prior mean, its UCB choice and Cully's stopping rule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from workers.algorithms.qd import ITE_ALPHA, ITE_KAPPA, ITE_LENGTHSCALE, ITE_NOISE, MBOA, MBOATrial


def matern52(a: np.ndarray, b: np.ndarray, lengthscale: float, variance: float) -> np.ndarray:
    r = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2)) / lengthscale
    k: np.ndarray = variance * (1.0 + math.sqrt(5.0) * r + 5.0 / 3.0 * r**2) * np.exp(-math.sqrt(5.0) * r)
    return k


def closed_form(desc: np.ndarray, prior: np.ndarray, tried: list[int], real: list[float], lengthscale: float,
                variance: float, noise: float) -> tuple[np.ndarray, np.ndarray]:
    """Posterior mean m + k*^T (K + noise I)^-1 (y - m(X)) and variance s2 - k*^T (K + noise I)^-1 k*."""
    X = desc[tried]
    K = matern52(X, X, lengthscale, variance) + noise * np.eye(len(tried))
    ks = matern52(X, desc, lengthscale, variance)
    mean = prior + ks.T @ np.linalg.solve(K, np.asarray(real) - prior[tried])
    var = variance - np.einsum("ij,ij->j", ks, np.linalg.solve(K, ks))
    return mean, var


def a_map(m: int = 60, d: int = 3, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    desc = rng.random((m, d))
    return desc, 2.0 + np.sin(6.0 * desc[:, 0]) + desc[:, 1]  # a prior far from zero


@pytest.mark.parametrize(("lengthscale", "variance", "noise"), [(ITE_LENGTHSCALE, 1.0, ITE_NOISE), (0.7, 2.5, 0.01)])
def test_the_posterior_is_the_closed_form_gp_with_the_map_as_prior_mean(lengthscale: float, variance: float,
                                                                        noise: float) -> None:
    desc, prior = a_map()
    mboa = MBOA(desc, prior, lengthscale=lengthscale, signal_variance=variance, noise=noise)
    tried, real = [3, 17, 3, 42, 8], [0.4, 2.9, 0.5, 1.1, -0.3]  # niche 3 twice (a replicate)
    for i, y in zip(tried, real, strict=True):
        mboa.observe(i, y)
    mean, std = mboa.posterior()
    want_mean, want_var = closed_form(desc, prior, tried, real, lengthscale, variance, noise)
    np.testing.assert_allclose(mean, want_mean, rtol=0, atol=1e-8)
    np.testing.assert_allclose(std**2, want_var, rtol=0, atol=1e-8)
    assert abs(mean[17] - 2.9) < 0.05 and std[17] < 0.1  # the low noise pins a tried niche
    np.testing.assert_allclose(mboa.acquisition(), mean + ITE_KAPPA * std, rtol=0, atol=0)


def test_each_trial_records_the_prediction_made_before_it() -> None:
    desc, prior = a_map()
    mboa = MBOA(desc, prior)
    first = mboa.observe(5, 1.0)
    assert first == MBOATrial(5, 1.0, float(prior[5]), 1.0)  # before any data: the map and the prior's std
    mean, std = mboa.posterior()
    second = mboa.observe(9, 2.0)
    assert (second.predicted_mean, second.predicted_std) == (float(mean[9]), float(std[9]))
    assert mboa.history == (first, second) and mboa.best() == second


def test_ucb_picks_the_map_s_best_niche_before_any_data_and_follows_the_posterior_after() -> None:
    desc, prior = a_map()
    mboa = MBOA(desc, prior)
    assert mboa.best() is None and mboa.model() is None
    mean, std = mboa.posterior()
    np.testing.assert_array_equal(mean, prior)
    np.testing.assert_array_equal(std, np.ones_like(prior))
    best = int(np.argmax(prior))
    assert mboa.next() == best
    mboa.observe(best, float(prior[best]) - 2.0)  # the map's best fails on the damaged robot
    nxt = mboa.next()
    assert nxt != best and nxt == int(np.argmax(mboa.acquisition()))
    tied = MBOA(np.array([[0.0], [1.0], [2.0]]), np.array([1.0, 3.0, 3.0]))
    assert tied.next() == 1  # ties go to the lowest index


def test_the_stopping_rule_is_alpha_of_the_highest_predicted_performance() -> None:
    desc = np.array([[0.0, 0.0], [0.1, 0.0], [1.0, 1.0], [3.0, 3.0]])
    prior = np.array([1.0, 0.9, 0.5, 0.95])
    mboa = MBOA(desc, prior)
    assert not mboa.should_stop()  # never before the first trial
    mboa.observe(0, 0.3)  # niche 3, far away, still predicts ~0.95: 0.3 < 0.9 * 0.95
    mean, _ = mboa.posterior()
    assert mean.max() == pytest.approx(0.95, abs=1e-3) and not mboa.should_stop()
    mboa.observe(3, 0.86)  # max mu is now niche 3's own, about 0.86: 0.86 >= 0.9 * 0.86
    mean, _ = mboa.posterior()
    assert mboa.should_stop() == (ITE_ALPHA * mean.max() <= 0.86)
    assert mboa.should_stop()
    strict = MBOA(desc, prior, alpha=1.0)
    strict.observe(0, 0.3)
    strict.observe(3, 0.86)
    assert not strict.should_stop()  # alpha 1: niche 3's posterior, pulled up by its prior 0.95, stays above 0.86
    budget = MBOA(desc, prior, budget=2)
    budget.observe(0, -5.0)
    assert not budget.should_stop()
    budget.observe(1, -5.0)
    assert budget.should_stop()  # the budget is spent


def test_it_adapts_to_a_damage_in_a_few_trials() -> None:
    """The map's best region is broken (a fifth of its performance); a good gait elsewhere still works."""
    g = (np.arange(20) + 0.5) / 20
    desc = np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1).reshape(-1, 2)
    prior = np.exp(-8 * ((desc - [0.8, 0.8]) ** 2).sum(axis=1)) + 0.8 * np.exp(-8 * ((desc - [0.2, 0.3]) ** 2).sum(1))
    damaged = np.where((desc > 0.5).all(axis=1), 0.2 * prior, prior)
    mboa = MBOA(desc, prior)
    while not mboa.should_stop():
        i = mboa.next()
        mboa.observe(i, float(damaged[i]))
    best = mboa.best()
    assert best is not None and len(mboa.history) <= 10
    assert best.real >= 0.9 * damaged.max()


def test_refusals_say_what_was_expected() -> None:
    desc, prior = a_map()
    with pytest.raises(ValueError, match=r"prior descriptors \(m, d\)"):
        MBOA(desc, prior[:-1])
    with pytest.raises(ValueError, match="finite prior"):
        MBOA(desc, np.where(np.arange(60) == 3, np.nan, prior))
    with pytest.raises(ValueError, match="lengthscale finite and > 0"):
        MBOA(desc, prior, lengthscale=0.0)
    with pytest.raises(ValueError, match="0 < alpha <= 1"):
        MBOA(desc, prior, alpha=1.5)
    mboa = MBOA(desc, prior)
    with pytest.raises(ValueError, match=r"niche index in \[0, 60\)"):
        mboa.observe(60, 1.0)
    with pytest.raises(ValueError, match="finite real performance"):
        mboa.observe(0, math.inf)
    assert mboa.history == ()
