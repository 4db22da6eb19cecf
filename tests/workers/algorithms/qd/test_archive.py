"""The MAP-Elites archive and its loop on toy problems whose niches are known in closed form."""

from __future__ import annotations

import itertools
from collections.abc import Callable

import numpy as np
import pytest

from workers.algorithms.qd import IMPROVED, NEW, REJECTED, Archive, Variation, initial_batch, propose


def toy(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Descriptor ``(x0, x1)``; performance ``-(x2 - 0.5)^2``: every niche's best is 0, at ``x2 = 0.5``."""
    return -((x[:, 2] - 0.5) ** 2), x[:, :2].copy()


def arm(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vassiliades & Mouret's planar arm: descriptor the tip of unit total length, performance -var(angles)."""
    angles = np.cumsum(x, axis=1)
    tip = np.stack([np.cos(angles).mean(axis=1), np.sin(angles).mean(axis=1)], axis=1)
    return -np.var(x, axis=1), tip


Problem = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def run(archive: Archive, rng: np.random.Generator, batches: int, n: int = 200, variation: Variation = "iso_line_dd",
        f: Problem = toy) -> list[np.ndarray]:
    """The MAP-Elites loop: a random batch, then ``batches`` batches of offspring; the grid after each batch."""
    x = initial_batch(archive.param_lo, archive.param_hi, n, rng)
    grids = []
    for b in range(batches + 1):
        if b:
            x = propose(archive, n, rng, variation)
        perf, desc = f(x)
        archive.insert(x, desc, perf)
        grids.append(archive.grid().copy())
    return grids


def test_cells_follow_the_grid_and_clip_at_the_bounds() -> None:
    a = Archive([0.0, -1.0], [1.0, 1.0], [4, 2], [0.0], [1.0])
    assert a.niches == 8 and a.cells == (4, 2)
    desc = np.array([[0.0, -1.0], [0.24, 0.1], [0.25, -0.1], [1.0, 1.0], [1.7, -3.0], [0.99, 0.0]])
    # row-major: flat = 2 * i + j with i = floor(4 x0), j = floor((x1 + 1))
    assert a.cell_of(desc).tolist() == [0, 1, 2, 7, 6, 7]
    centers = a.centers()
    assert centers.shape == (8, 2)
    np.testing.assert_allclose(centers[a.cell_of(centers)], centers)  # a centre lies in its own cell
    np.testing.assert_allclose(centers[5], [0.625, 0.5])


def test_the_archive_fills_improves_and_stays_elitist() -> None:
    a = Archive([0.0, 0.0], [1.0, 1.0], 10, [0.0, 0.0, 0.0], [1.0, 1.0, 1.0])
    grids = run(a, np.random.default_rng(0), batches=15)
    assert a.coverage() == 1.0 and len(a) == 100 and a.filled().tolist() == list(range(100))
    for before, after in itertools.pairwise(grids):
        kept = ~np.isnan(before)
        assert (after[kept] >= before[kept]).all()  # elitism: a niche never gets worse
    first, last = np.nanmean(grids[0]), np.nanmean(grids[-1])
    assert last > first and last > -1e-3  # close to every niche's known best, 0
    idx, params, desc, perf = a.elites()
    np.testing.assert_array_equal(a.cell_of(desc), idx)  # each elite's own descriptor lies in its niche
    np.testing.assert_allclose(toy(params)[0], perf, rtol=0, atol=0)
    assert a.best() == int(np.argmax(perf)) and a.qd_score(-1.0) == pytest.approx(float((perf + 1.0).sum()))


def test_insert_outcomes_and_ties_keep_the_incumbent() -> None:
    a = Archive([0.0], [1.0], 2, [0.0, 0.0], [1.0, 1.0])
    x = np.array([[0.1, 0.1], [0.2, 0.2], [0.3, 0.3], [0.4, 0.4], [0.5, 0.5]])
    desc = np.array([[0.1], [0.2], [0.3], [0.9], [0.4]])
    perf = np.array([1.0, 1.0, 2.0, -5.0, 0.5])
    out = a.insert(x, desc, perf)
    assert out.tolist() == [NEW, REJECTED, IMPROVED, NEW, REJECTED]
    idx, params, _, p = a.elites()
    assert idx.tolist() == [0, 1] and p.tolist() == [2.0, -5.0]
    np.testing.assert_array_equal(params[0], [0.3, 0.3])
    assert a.insert(x[:1], [[0.05]], [2.0]).tolist() == [REJECTED]  # a tie with the incumbent
    np.testing.assert_array_equal(a.elites()[1][0], [0.3, 0.3])
    grid = a.grid()
    assert grid.shape == (2,) and grid.tolist() == [2.0, -5.0]
    assert a.qd_score(offset=-10.0) == pytest.approx(17.0)


def test_an_empty_archive_reads_as_empty() -> None:
    a = Archive([0.0, 0.0], [1.0, 1.0], [3, 5], [0.0], [1.0])
    assert len(a) == 0 and a.coverage() == 0.0 and a.qd_score() == 0.0 and a.filled().size == 0
    assert np.isnan(a.grid()).all() and a.grid().shape == (3, 5)
    with pytest.raises(ValueError, match="empty"):
        a.best()
    with pytest.raises(ValueError, match="initial_batch"):
        propose(a, 10, np.random.default_rng(0))


def test_map_elites_covers_the_arm_s_reach_where_random_search_does_not() -> None:
    """The arm's tip reaches the unit disc, but random angles mostly end near its centre (a random walk)."""
    lo, hi = -np.pi * np.ones(8), np.pi * np.ones(8)
    me = Archive([-1.0, -1.0], [1.0, 1.0], 20, lo, hi)
    rng = np.random.default_rng(3)
    run(me, rng, batches=14, f=arm)  # 3000 evaluations
    rand = Archive([-1.0, -1.0], [1.0, 1.0], 20, lo, hi)
    x = initial_batch(lo, hi, 3000, rng)
    perf, desc = arm(x)
    rand.insert(x, desc, perf)
    reachable = np.flatnonzero(np.linalg.norm(me.centers(), axis=1) < 0.9)  # 256 of the 400 niches
    share = [float(np.isin(reachable, a.filled()).mean()) for a in (me, rand)]
    assert share[0] >= 0.9 and share[1] < 0.8, share
    assert me.qd_score(-10.0) > 1.5 * rand.qd_score(-10.0)


def test_a_seed_reproduces_the_map() -> None:
    maps = []
    for _ in range(2):
        a = Archive([0.0, 0.0], [1.0, 1.0], 10, [0.0, 0.0, 0.0], [1.0, 1.0, 1.0])
        maps.append(run(a, np.random.default_rng(7), batches=3)[-1])
    np.testing.assert_array_equal(maps[0], maps[1])
    other = Archive([0.0, 0.0], [1.0, 1.0], 10, [0.0, 0.0, 0.0], [1.0, 1.0, 1.0])
    assert not np.array_equal(run(other, np.random.default_rng(8), batches=3)[-1], maps[0], equal_nan=True)


def test_refusals_say_what_was_expected() -> None:
    with pytest.raises(ValueError, match="equal length"):
        Archive([0.0, 0.0], [1.0], 4, [0.0], [1.0])
    with pytest.raises(ValueError, match="lo < hi"):
        Archive([0.0], [0.0], 4, [0.0], [1.0])
    with pytest.raises(ValueError, match="cells as one int or 2 ints"):
        Archive([0.0, 0.0], [1.0, 1.0], [4, 4, 4], [0.0], [1.0])
    with pytest.raises(ValueError, match="at most 100000"):
        Archive([0.0] * 3, [1.0] * 3, 100, [0.0], [1.0])
    a = Archive([0.0, 0.0], [1.0, 1.0], 4, [0.0, 0.0], [1.0, 1.0])
    with pytest.raises(ValueError, match=r"params as an \(n, 2\) array"):
        a.insert(np.zeros((3, 3)), np.zeros((3, 2)), np.zeros(3))
    with pytest.raises(ValueError, match="3 descriptor rows"):
        a.insert(np.zeros((3, 2)), np.zeros((2, 2)), np.zeros(3))
    with pytest.raises(ValueError, match="3 finite values"):
        a.insert(np.zeros((3, 2)), np.zeros((3, 2)), np.array([0.0, np.nan, 0.0]))
    with pytest.raises(ValueError, match="finite descriptors"):
        a.insert(np.zeros((1, 2)), [[np.inf, 0.0]], [0.0])
    with pytest.raises(ValueError, match="outside the parameter box"):
        a.insert([[0.5, 1.5]], [[0.5, 0.5]], [0.0])
    assert len(a) == 0  # nothing of a refused batch went in
