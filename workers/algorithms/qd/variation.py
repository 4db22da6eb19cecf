"""MAP-Elites variation: the random initial batch and the offspring drawn from an archive's elites.

Place in the loop: each learn job of the ``map_elites`` strategy asks for one batch of hundreds of
parameter vectors, so that every worker stays busy: :func:`initial_batch` (uniform in the parameter box)
until the archive holds elites, then :func:`propose`, which picks parents uniformly among the elites and
varies them by iso+line-DD or Gaussian mutation. The trials run on the workers, whose results go back
into :meth:`workers.algorithms.qd.archive.Archive.insert`.

Iso+line-DD (Vassiliades & Mouret, GECCO 2018): with parents ``x`` and ``y`` drawn independently among the
elites, the child is ``x + sigma_iso * w * N(0, I) + sigma_line * (y - x) * N(0, 1)``, where ``w`` is the
width of the parameter box per dimension: their parameters live in ``[0, 1]^p`` (sferes' genotypes), so
``sigma_iso`` is a fraction of each range here. The line term moves the child along the direction between
two elites, which is how the elites of neighbouring niches tend to differ (their "elite hypervolume").
Gaussian mutation is the iso term alone with its own ``sigma``. Children are clipped to the box.

Randomness only from the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from workers.algorithms.qd.archive import Archive

#: Iso+line-DD's isotropic and line spreads: Vassiliades & Mouret (2018), the ``VARIATIONISOLINEDD`` settings
#: of their experiments (resibots/vassiliades_2018_gecco, ``sigma_isotropic = 0.01``, ``sigma_directed = 0.2``;
#: also pymap_elites' ``iso_sigma`` / ``line_sigma`` defaults), on parameters normalised to ``[0, 1]``.
SIGMA_ISO, SIGMA_LINE = 0.01, 0.2
#: Gaussian mutation's spread as a fraction of each parameter's range (their plain isotropic variant, 0.1).
SIGMA_GAUSS = 0.1
#: Largest batch one call may propose.
MAX_BATCH = 100_000

Variation = Literal["iso_line_dd", "gaussian"]


def _count(n: int) -> int:
    if not 1 <= int(n) <= MAX_BATCH:
        raise ValueError(f"expected a batch of 1..{MAX_BATCH} proposals; got {n}")
    return int(n)


def _sigma(value: float, what: str) -> float:
    if not 0.0 <= float(value) < np.inf:
        raise ValueError(f"expected {what} as a finite value >= 0; got {value}")
    return float(value)


def _parents(x: np.ndarray, lo: np.ndarray, hi: np.ndarray, what: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != lo.shape[0]:
        raise ValueError(f"expected {what} as an (n, {lo.shape[0]}) array; got shape {a.shape}")
    if not np.isfinite(a).all() or ((a < lo) | (a > hi)).any():
        raise ValueError(f"expected {what} finite and inside the parameter box")
    return a


def initial_batch(param_lo: np.ndarray, param_hi: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``(n, p)`` parameters drawn uniformly in the box ``[param_lo, param_hi]`` (MAP-Elites' random start)."""
    lo = np.asarray(param_lo, dtype=np.float64)
    hi = np.asarray(param_hi, dtype=np.float64)
    if lo.ndim != 1 or lo.shape != hi.shape or not (hi > lo).all():
        raise ValueError(f"expected a parameter box of two equal-length vectors with lo < hi; got shapes {lo.shape}, "
                         f"{hi.shape}")
    u: np.ndarray = rng.random((_count(n), lo.shape[0]))
    out: np.ndarray = lo + u * (hi - lo)
    return out


def iso_line_dd(x: np.ndarray, y: np.ndarray, param_lo: np.ndarray, param_hi: np.ndarray, rng: np.random.Generator,
                sigma_iso: float = SIGMA_ISO, sigma_line: float = SIGMA_LINE) -> np.ndarray:
    """Iso+line-DD children of the parent pairs ``(x[i], y[i])``, clipped to the box.

    Args:
        x, y: ``(n, p)`` first and second parents, inside the box.
        param_lo, param_hi: ``(p,)`` bounds.
        rng: The generator of the ``n x p`` isotropic and ``n`` line draws (in that order).
        sigma_iso: Isotropic spread as a fraction of each parameter's range.
        sigma_line: Spread along ``y - x``.

    Returns:
        ``(n, p)`` children: ``clip(x + sigma_iso * (hi - lo) * N(0, I) + sigma_line * (y - x) * N(0, 1))``.
    """
    lo = np.asarray(param_lo, dtype=np.float64)
    hi = np.asarray(param_hi, dtype=np.float64)
    a, b = _parents(x, lo, hi, "first parents"), _parents(y, lo, hi, "second parents")
    if a.shape != b.shape:
        raise ValueError(f"expected both parent arrays of one shape; got {a.shape} and {b.shape}")
    iso = rng.standard_normal(a.shape) * (_sigma(sigma_iso, "sigma_iso") * (hi - lo))
    line = rng.standard_normal((a.shape[0], 1)) * _sigma(sigma_line, "sigma_line")
    out: np.ndarray = np.clip(a + iso + line * (b - a), lo, hi)
    return out


def gaussian_mutation(x: np.ndarray, param_lo: np.ndarray, param_hi: np.ndarray, rng: np.random.Generator,
                      sigma: float = SIGMA_GAUSS) -> np.ndarray:
    """Children ``clip(x + sigma * (hi - lo) * N(0, I))`` of the ``(n, p)`` parents ``x``."""
    lo = np.asarray(param_lo, dtype=np.float64)
    hi = np.asarray(param_hi, dtype=np.float64)
    a = _parents(x, lo, hi, "parents")
    out: np.ndarray = np.clip(a + rng.standard_normal(a.shape) * (_sigma(sigma, "sigma") * (hi - lo)), lo, hi)
    return out


def propose(archive: Archive, n: int, rng: np.random.Generator, variation: Variation = "iso_line_dd", *,
            sigma_iso: float = SIGMA_ISO, sigma_line: float = SIGMA_LINE, sigma: float = SIGMA_GAUSS) -> np.ndarray:
    """A batch of ``n`` offspring of the archive's elites.

    Parents are drawn uniformly with replacement among the filled niches (first parents, then, for iso+line-DD,
    second parents, independently: a pair may repeat an elite, whose child is then the iso term alone).

    Args:
        archive: The archive with at least one elite.
        n: Batch size (hundreds per learn job).
        rng: The generator of every draw.
        variation: ``"iso_line_dd"`` or ``"gaussian"``.
        sigma_iso, sigma_line: Iso+line-DD's spreads. sigma: Gaussian mutation's spread.

    Returns:
        ``(n, p)`` parameters inside the archive's parameter box.

    Raises:
        ValueError: An empty archive (start with :func:`initial_batch`), an unknown variation, a bad ``n``.
    """
    count = _count(n)
    idx, params, _, _ = archive.elites()
    if not idx.size:
        raise ValueError("the archive is empty: draw the first batch with initial_batch")
    first = params[rng.integers(0, idx.size, size=count)]
    if variation == "iso_line_dd":
        second = params[rng.integers(0, idx.size, size=count)]
        return iso_line_dd(first, second, archive.param_lo, archive.param_hi, rng, sigma_iso, sigma_line)
    if variation == "gaussian":
        return gaussian_mutation(first, archive.param_lo, archive.param_hi, rng, sigma)
    raise ValueError(f"expected variation 'iso_line_dd' or 'gaussian'; got {variation!r}")


__all__ = ["MAX_BATCH", "SIGMA_GAUSS", "SIGMA_ISO", "SIGMA_LINE", "Variation", "gaussian_mutation", "initial_batch",
           "iso_line_dd", "propose"]
