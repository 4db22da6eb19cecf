"""The MAP-Elites archive: a regular grid over a behaviour-descriptor box holding one elite per cell.

Place in the loop: the ``map_elites`` learner strategy keeps one :class:`Archive` per experiment (in its
model artifact, :func:`workers.model_artifacts.archive_to_bytes`). Each learn job inserts the finished
trials, rows of ``(params, descriptor, performance)`` with the descriptor computed on the worker, by
:meth:`Archive.insert`; :func:`workers.algorithms.qd.variation.propose` then draws the next batch of
parameters from the elites. The ``ite`` strategy reads the filled cells (:meth:`Archive.elites`) as the
prior of M-BOA (:mod:`workers.algorithms.qd.mboa`).

The grid (Mouret & Clune 2015): dimension ``j`` of the box ``[lo_j, hi_j]`` is cut into ``cells_j`` equal
intervals, so the archive has ``prod(cells)`` niches, numbered in C order (the last dimension varies
fastest; :meth:`Archive.grid` reshapes to ``cells``). A descriptor falls in the interval that holds it; one
on or beyond a bound is clipped into the edge cell. Insertion is elitist: a row enters an empty niche
(:data:`NEW`) or replaces an incumbent it strictly outperforms (:data:`IMPROVED`); otherwise, ties included,
the incumbent stays (:data:`REJECTED`). The niche keeps the elite's own descriptor, not the cell centre, as
Cully et al. (2015) keep the measured duty factors of each elite.

Pure NumPy, float64, no randomness.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

#: Per-row outcomes of :meth:`Archive.insert`.
REJECTED, NEW, IMPROVED = 0, 1, 2
#: Bounds on an archive's shape (also what a model artifact may describe).
MAX_DESCRIPTOR_DIMS, MAX_PARAMS, MAX_CELLS_PER_DIM, MAX_NICHES = 8, 64, 1000, 100_000

FloatArray = np.ndarray


def _box(lo: Sequence[float] | FloatArray, hi: Sequence[float] | FloatArray, what: str,
         max_dims: int) -> tuple[FloatArray, FloatArray]:
    low = np.array(lo, dtype=np.float64)
    high = np.array(hi, dtype=np.float64)
    if low.ndim != 1 or low.shape != high.shape or not 1 <= low.shape[0] <= max_dims:
        raise ValueError(f"expected the {what} box as two vectors of equal length 1..{max_dims}; got shapes "
                         f"{low.shape} and {high.shape}")
    if not (np.isfinite(low).all() and np.isfinite(high).all() and (high > low).all()):
        raise ValueError(f"expected a finite {what} box with lo < hi in every dimension; got lo {low.tolist()}, "
                         f"hi {high.tolist()}")
    return low, high


class Archive:
    """A grid MAP-Elites archive: one elite (parameters, descriptor, performance) per niche.

    Args:
        lo, hi: ``(d,)`` bounds of the behaviour-descriptor box (``1 <= d <=`` :data:`MAX_DESCRIPTOR_DIMS`).
        cells: Cells per descriptor dimension: one int for every dimension, or ``d`` ints
            (each in ``1..``:data:`MAX_CELLS_PER_DIM`, their product at most :data:`MAX_NICHES`).
        param_lo, param_hi: ``(p,)`` bounds of the parameter box the elites live in.

    Raises:
        ValueError: Boxes or cells that do not fit, with what was expected.
    """

    def __init__(self, lo: Sequence[float] | FloatArray, hi: Sequence[float] | FloatArray,
                 cells: int | Sequence[int], param_lo: Sequence[float] | FloatArray,
                 param_hi: Sequence[float] | FloatArray) -> None:
        self.lo, self.hi = _box(lo, hi, "descriptor", MAX_DESCRIPTOR_DIMS)
        self.param_lo, self.param_hi = _box(param_lo, param_hi, "parameter", MAX_PARAMS)
        d = self.lo.shape[0]
        shape = [int(cells)] * d if isinstance(cells, (int, np.integer)) else [int(c) for c in cells]
        if len(shape) != d or any(not 1 <= c <= MAX_CELLS_PER_DIM for c in shape):
            raise ValueError(f"expected cells as one int or {d} ints in 1..{MAX_CELLS_PER_DIM}; got {cells!r}")
        if math.prod(shape) > MAX_NICHES:
            raise ValueError(f"a grid of {shape} has {math.prod(shape)} niches; at most {MAX_NICHES} are allowed")
        self.cells: tuple[int, ...] = tuple(shape)
        n = math.prod(shape)
        self._perf = np.full(n, -np.inf)
        self._filled = np.zeros(n, dtype=bool)
        self._params = np.zeros((n, self.param_dim))
        self._desc = np.zeros((n, d))

    # ------------------------------------------------------------------------------------ shape

    @property
    def descriptor_dim(self) -> int:
        """``d``, the descriptor length."""
        return int(self.lo.shape[0])

    @property
    def param_dim(self) -> int:
        """``p``, the parameter length."""
        return int(self.param_lo.shape[0])

    @property
    def niches(self) -> int:
        """Number of niches, ``prod(cells)``."""
        return int(self._perf.shape[0])

    def __len__(self) -> int:
        """Number of filled niches."""
        return int(self._filled.sum())

    def _rows(self, values: FloatArray | Sequence[Sequence[float]], width: int, what: str) -> FloatArray:
        a = np.asarray(values, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != width:
            raise ValueError(f"expected {what} as an (n, {width}) array; got shape {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"expected finite {what}; got NaN or infinite values")
        return a

    def cell_of(self, descriptors: FloatArray | Sequence[Sequence[float]]) -> np.ndarray:
        """Flat niche index of each descriptor row (``(n, d)`` in, ``(n,)`` int64 out), clipped into the grid."""
        desc = self._rows(descriptors, self.descriptor_dim, "descriptors")
        cells = np.asarray(self.cells)
        u = (desc - self.lo) / (self.hi - self.lo)
        idx = np.clip(np.floor(u * cells).astype(np.int64), 0, cells - 1)
        flat: np.ndarray = np.ravel_multi_index(tuple(idx.T), self.cells).astype(np.int64)
        return flat

    def centers(self) -> FloatArray:
        """``(niches, d)`` centre of every cell, in niche order."""
        axes = [self.lo[j] + (np.arange(c) + 0.5) * (self.hi[j] - self.lo[j]) / c for j, c in enumerate(self.cells)]
        mesh = np.meshgrid(*axes, indexing="ij")
        return np.stack([m.reshape(-1) for m in mesh], axis=1)

    # ---------------------------------------------------------------------------------- insertion

    def insert(self, params: FloatArray | Sequence[Sequence[float]],
               descriptors: FloatArray | Sequence[Sequence[float]],
               performance: FloatArray | Sequence[float]) -> np.ndarray:
        """Insert evaluated rows elitistically, one row at a time in order.

        Args:
            params: ``(n, p)`` parameters, inside the parameter box.
            descriptors: ``(n, d)`` behaviour descriptors (clipped into the descriptor box).
            performance: ``(n,)`` performance to maximise (finite).

        Returns:
            ``(n,)`` int8 outcomes: :data:`NEW`, :data:`IMPROVED` or :data:`REJECTED` (a row that loses to an
            earlier row of the same batch is rejected; a row later displaced in the batch keeps its outcome).

        Raises:
            ValueError: Shapes that do not fit, non-finite values, or parameters outside their box.
        """
        x = self._rows(params, self.param_dim, "params")
        n = x.shape[0]
        perf = np.asarray(performance, dtype=np.float64)
        if perf.shape != (n,) or not np.isfinite(perf).all():
            raise ValueError(f"expected performance as {n} finite values (one per params row); got shape "
                             f"{perf.shape}")
        desc = self._rows(descriptors, self.descriptor_dim, "descriptors")
        if desc.shape[0] != n:
            raise ValueError(f"expected {n} descriptor rows (one per params row); got {desc.shape[0]}")
        outside = (x < self.param_lo) | (x > self.param_hi)
        if outside.any():
            row = int(np.argmax(outside.any(axis=1)))
            raise ValueError(f"params row {row} lies outside the parameter box [{self.param_lo.tolist()}, "
                             f"{self.param_hi.tolist()}]: {x[row].tolist()}")
        cells = self.cell_of(desc)
        out = np.zeros(n, dtype=np.int8)
        for i in range(n):
            c = int(cells[i])
            if not self._filled[c]:
                out[i] = NEW
            elif perf[i] > self._perf[c]:
                out[i] = IMPROVED
            else:
                continue
            self._filled[c] = True
            self._perf[c] = perf[i]
            self._params[c] = x[i]
            self._desc[c] = desc[i]
        return out

    # ------------------------------------------------------------------------------------ reading

    def filled(self) -> np.ndarray:
        """Flat indices of the filled niches, ascending (int64)."""
        return np.flatnonzero(self._filled).astype(np.int64)

    def coverage(self) -> float:
        """Fraction of the niches that hold an elite."""
        return len(self) / self.niches

    def qd_score(self, offset: float = 0.0) -> float:
        """QD-score: the sum over filled niches of ``performance - offset``.

        Args:
            offset: A floor below every performance the task can give (the fall score, say), so that each
                elite adds a positive amount and filling a niche never lowers the score.
        """
        return float((self._perf[self._filled] - offset).sum())

    def elites(self) -> tuple[np.ndarray, FloatArray, FloatArray, FloatArray]:
        """The filled niches: ``(indices (m,), params (m, p), descriptors (m, d), performance (m,))``, copies."""
        idx = self.filled()
        return idx, self._params[idx].copy(), self._desc[idx].copy(), self._perf[idx].copy()

    def best(self) -> int:
        """Flat index of the best elite (the lowest index on ties).

        Raises:
            ValueError: The archive is empty.
        """
        if not len(self):
            raise ValueError("the archive is empty: it has no best elite")
        return int(np.argmax(np.where(self._filled, self._perf, -np.inf)))

    def grid(self) -> FloatArray:
        """Performance per niche shaped ``cells`` (NaN where empty), for a heat map."""
        return np.where(self._filled, self._perf, np.nan).reshape(self.cells)

    def restore(self, indices: np.ndarray, params: FloatArray, descriptors: FloatArray,
                performance: FloatArray) -> None:
        """Fill niches from stored elites (a decoded artifact): each row must lie in the niche it names.

        Raises:
            ValueError: Shapes that do not fit, repeated or out-of-range indices, or a descriptor whose cell is
                not its index.
        """
        idx = np.asarray(indices)
        m = idx.shape[0] if idx.ndim == 1 else -1
        if idx.ndim != 1 or idx.dtype.kind not in "iu" or len(np.unique(idx)) != m:
            raise ValueError(f"expected distinct integer niche indices as a vector; got shape {idx.shape}, "
                             f"dtype {idx.dtype}")
        if m and (idx.min() < 0 or idx.max() >= self.niches):
            raise ValueError(f"expected niche indices in [0, {self.niches}); got {int(idx.min())}..{int(idx.max())}")
        desc = self._rows(descriptors, self.descriptor_dim, "descriptors")
        x = self._rows(params, self.param_dim, "params")
        perf = np.asarray(performance, dtype=np.float64)
        if desc.shape[0] != m or x.shape[0] != m or perf.shape != (m,) or not np.isfinite(perf).all():
            raise ValueError(f"expected {m} rows of descriptors, params and finite performance; got "
                             f"{desc.shape[0]}, {x.shape[0]}, shape {perf.shape}")
        if m and not np.array_equal(self.cell_of(desc), idx):
            raise ValueError("an elite's descriptor does not fall in the niche its index names")
        if ((x < self.param_lo) | (x > self.param_hi)).any():
            raise ValueError("an elite's params lie outside the parameter box")
        self._filled[:] = False
        self._perf[:] = -np.inf
        self._filled[idx] = True
        self._perf[idx] = perf
        self._params[idx] = x
        self._desc[idx] = desc


__all__ = ["IMPROVED", "MAX_CELLS_PER_DIM", "MAX_DESCRIPTOR_DIMS", "MAX_NICHES", "MAX_PARAMS", "NEW", "REJECTED",
           "Archive"]
