"""Damage recovery's pictures in an experiment's recording: the behaviour map and Intelligent Trial and Error.

Where it sits: after each learn job (step 5 of the loop) the learner service hands plain arrays here
(:mod:`workers.learner.damage_view` reads them from the proposal, the map artifact and M-BOA); this module
draws them with no numerics of its own and no torch. Every picture is a 2-D scene drawn as a plot (frame,
tick values and axis names as labelled points), logged on the ``trial`` timeline at the proposal's first
trial and at ``sim_time`` 0, so the newest one shows on the timeline the viewer opens on (Rerun 0.41 views
follow one global timeline). Under the paths of :mod:`orchestrator.telemetry.blueprint`:

* ``map/archive`` (``map_elites``): the archive as a heat map, one pixel per niche over the descriptor box
  (x: the first descriptor, y: the second, higher up), coloured by performance (viridis, the range in
  ``legend``), empty niches light grey; a descriptor of more than two dimensions shows the best niche over
  the others, one of one dimension a single row;
* ``map/coverage``, ``map/qd_score``: coverage and QD-score against evaluations, one point per learn job
  this learner saw (:class:`MapHistory`);
* ``ite/prior`` and ``ite/posterior`` (``ite``): the map and M-BOA's posterior mean on one colour scale, the
  niches tried in order (white rings labelled 1, 2, ...) and the chosen gait (a red ring);
* ``ite/trials``: predicted (mean ±2σ, blue) against real (black) performance per trial, and the stopping
  threshold ``alpha`` times the posterior maximum (red);
* ``ite/gait``: the chosen niche, its descriptor and gait parameters as text.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import rerun as rr

from orchestrator.telemetry.blueprint import (
    ITE_GAIT,
    ITE_POSTERIOR,
    ITE_PRIOR,
    ITE_TRIALS,
    MAP_ARCHIVE,
    MAP_COVERAGE,
    MAP_QD,
    SIM_TIME,
    TRIAL,
)
from orchestrator.telemetry.monitor import Monitor
from orchestrator.telemetry.plans import ticks

#: Viridis at five stops: the heat map's colours from the lowest to the highest performance.
VIRIDIS = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=np.float64)
#: An empty niche (no elite), or one where the posterior is not defined: a grey viridis never takes.
EMPTY = (225, 225, 225)
_AXES, _TEXT, _MEAN, _BAND, _REAL, _STOP, _TRIED, _CHOSEN = (
    (110, 110, 110), (40, 40, 40), (31, 119, 180), (140, 180, 220), (20, 20, 20), (214, 39, 40), (255, 255, 255),
    (214, 39, 40))


def _ui(points: float) -> float:
    """A radius in ui points (Rerun reads a negative radius so): lines and markers keep their size on zoom."""
    return -abs(points)


@dataclass(frozen=True)
class HeatMap:
    """Performance per niche over two descriptor axes.

    Attributes:
        values: ``(cx, cy)``: axis 0 along the first descriptor, NaN where the niche is empty.
        lo, hi: The two axes' bounds. names: The two axes' names.
    """

    values: np.ndarray
    lo: tuple[float, float]
    hi: tuple[float, float]
    names: tuple[str, str]


def heat_map(grid: np.ndarray, lo: Sequence[float], hi: Sequence[float], names: Sequence[str]) -> HeatMap:
    """A :class:`HeatMap` from an archive's grid (``Archive.grid()``: shape ``cells``, NaN where empty).

    One descriptor dimension gives a single row (the second axis ``[0, 1]``, named ``-``); more than two show,
    per cell of the first two, the best niche over the others.

    Raises:
        ValueError: ``lo``, ``hi`` or ``names`` do not have one entry per grid dimension.
    """
    g = np.asarray(grid, dtype=np.float64)
    d = g.ndim
    if d < 1 or not len(lo) == len(hi) == len(names) == d:
        raise ValueError(f"expected a grid of d >= 1 dims with d bounds and names; got shape {g.shape}, "
                         f"{len(lo)} lows, {len(hi)} highs, {len(names)} names")
    if d == 1:
        return HeatMap(g[:, None], (float(lo[0]), 0.0), (float(hi[0]), 1.0), (str(names[0]), "-"))
    if d > 2:
        flat = g.reshape(g.shape[0], g.shape[1], -1)
        filled = np.isfinite(flat).any(axis=2)
        g = np.where(filled, np.max(np.where(np.isfinite(flat), flat, -np.inf), axis=2), np.nan)
    return HeatMap(g, (float(lo[0]), float(lo[1])), (float(hi[0]), float(hi[1])), (str(names[0]), str(names[1])))


def niche_cell(niche: int, cells: Sequence[int]) -> tuple[int, int]:
    """The heat-map cell ``(i, j)`` of niche ``niche`` (C order over ``cells``, as the archive numbers them)."""
    idx = np.unravel_index(int(niche), tuple(int(c) for c in cells))
    return int(idx[0]), int(idx[1]) if len(idx) > 1 else 0


def colors(values: np.ndarray, vrange: tuple[float, float]) -> np.ndarray:
    """RGB ``uint8`` per value (viridis over ``vrange``, clipped), :data:`EMPTY` where not finite."""
    v = np.asarray(values, dtype=np.float64)
    lo, hi = vrange
    t = np.clip((v - lo) / (hi - lo), 0.0, 1.0) if hi > lo else np.full(v.shape, 0.5)
    t = np.nan_to_num(t, nan=0.0) * (len(VIRIDIS) - 1)
    k = np.minimum(np.floor(t).astype(int), len(VIRIDIS) - 2)
    w = (t - k)[..., None]
    rgb = VIRIDIS[k] * (1 - w) + VIRIDIS[k + 1] * w
    rgb[~np.isfinite(v)] = EMPTY
    out: np.ndarray = np.round(rgb).astype(np.uint8)
    return out


def value_range(*maps: HeatMap) -> tuple[float, float]:
    """The finite range of the maps' values (``(0, 1)`` when none is finite)."""
    finite = np.concatenate([m.values[np.isfinite(m.values)] for m in maps])
    return (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)


def image_of(hm: HeatMap, vrange: tuple[float, float]) -> np.ndarray:
    """The heat map as an image ``(cy, cx, 3)``: column ``i`` is cell ``i`` of the first axis, the top row the
    highest cell of the second."""
    return colors(hm.values.T[::-1], vrange)


@dataclass(frozen=True)
class Plot:
    """A 2-D scene made a plot: data ``[x0, x1] x [y0, y1]`` onto scene ``[0, width] x [0, height]`` (y up)."""

    x0: float
    x1: float
    y0: float
    y1: float
    width: float
    height: float

    def __post_init__(self) -> None:
        if not (self.x1 > self.x0 and self.y1 > self.y0 and self.width > 0 and self.height > 0):
            raise ValueError(f"a plot needs x0 < x1, y0 < y1 and a positive size, got {self}")

    def xy(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Scene points ``(n, 2)`` of data points (values beyond the range drawn at its edge)."""
        xs = np.clip(np.atleast_1d(np.asarray(x, dtype=np.float64)), self.x0, self.x1)
        ys = np.clip(np.atleast_1d(np.asarray(y, dtype=np.float64)), self.y0, self.y1)
        return np.column_stack([(xs - self.x0) / (self.x1 - self.x0) * self.width,
                                (self.y1 - ys) / (self.y1 - self.y0) * self.height])


def padded(lo: float, hi: float) -> tuple[float, float]:
    """A range around ``[lo, hi]`` with 5 % room (one unit around a single value)."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return 0.0, 1.0
    if hi - lo < 1e-12:
        return lo - 0.5, hi + 0.5
    pad = 0.05 * (hi - lo)
    return lo - pad, hi + pad


def log_axes(rec: rr.RecordingStream, base: str, plot: Plot, xname: str, yname: str, title: str) -> None:
    """The plot's frame and tick marks (``base/axes``) and tick values, axis names and title (``base/ticks``)."""
    w, h = plot.width, plot.height
    tick = 0.015 * max(w, h)
    strips = [np.array([[0.0, 0.0], [0.0, h], [w, h]])]
    pos: list[tuple[float, float]] = []
    text: list[str] = []
    for v in ticks(plot.x0, plot.x1, 5):
        (x, _), = plot.xy(v, plot.y0)
        strips.append(np.array([[x, h], [x, h + tick]]))
        pos.append((x, h + 4 * tick))
        text.append(f"{v:g}")
    for v in ticks(plot.y0, plot.y1, 4):
        (_, y), = plot.xy(plot.x0, v)
        strips.append(np.array([[-tick, y], [0.0, y]]))
        pos.append((-5 * tick, y))
        text.append(f"{v:g}")
    pos += [(0.5 * w, h + 9 * tick), (0.0, -3 * tick), (0.5 * w, -7 * tick)]
    text += [xname, f"↑ {yname}", title]
    rec.log(f"{base}/axes", rr.LineStrips2D(strips, colors=[_AXES], radii=[_ui(1.0)],
                                            draw_order=5.0))
    rec.log(f"{base}/ticks", rr.Points2D(np.asarray(pos), labels=text, colors=[_TEXT], radii=[_ui(0.5)],
                                         show_labels=True, draw_order=6.0))


def log_heat_map(rec: rr.RecordingStream, base: str, hm: HeatMap, vrange: tuple[float, float], title: str) -> Plot:
    """One heat map: ``base/image`` (one pixel per niche), its axes, and ``base/legend`` (the colour range)."""
    cx, cy = hm.values.shape
    plot = Plot(hm.lo[0], hm.hi[0], hm.lo[1], hm.hi[1], float(cx), float(cy))
    rec.log(f"{base}/image", rr.Image(image_of(hm, vrange), draw_order=0.0))
    log_axes(rec, base, plot, hm.names[0], hm.names[1], title)
    filled = int(np.isfinite(hm.values).sum())
    rec.log(f"{base}/legend", rr.Points2D(
        [[cx * 1.02, 0.0], [cx * 1.02, cy / 2], [cx * 1.02, float(cy)]], colors=[tuple(VIRIDIS[-1]), tuple(VIRIDIS[2]),
                                                                                   tuple(VIRIDIS[0])],
        radii=[_ui(6.0)], show_labels=True, draw_order=6.0,
        labels=[f"{vrange[1]:.3g} (yellow)", f"{0.5 * (vrange[0] + vrange[1]):.3g}",
                f"{vrange[0]:.3g} (purple); grey: empty ({cx * cy - filled} of {cx * cy})"]))
    return plot


def log_curve(rec: rr.RecordingStream, base: str, xs: np.ndarray, ys: np.ndarray, xname: str, yname: str,
              title: str, color: tuple[int, int, int] = _MEAN) -> None:
    """A line with a point per value, against ``xs`` (``base/line``, ``base/points``), with its axes."""
    x, y = np.asarray(xs, dtype=np.float64), np.asarray(ys, dtype=np.float64)
    plot = Plot(*padded(float(x.min()), float(x.max())), *padded(float(y.min()), float(y.max())), 100.0, 50.0)
    log_axes(rec, base, plot, xname, yname, title)
    pts = plot.xy(x, y)
    rec.log(f"{base}/line", rr.LineStrips2D([pts], colors=[color], radii=[_ui(1.5)], draw_order=7.0))
    rec.log(f"{base}/points", rr.Points2D(pts, colors=[color], radii=[_ui(3.0)], draw_order=8.0))


# ----------------------------------------------------------------------------------------- map_elites


@dataclass
class MapHistory:
    """Coverage and QD-score per learn job of each ``map_elites`` experiment this learner saw (newest last).

    Args:
        experiments: Experiments remembered (the oldest is forgotten first).
    """

    experiments: int = 64
    _rows: dict[str, dict[int, tuple[float, float, float]]] = field(default_factory=dict)

    def add(self, experiment_id: str, iteration: int, evaluations: float, coverage: float, qd_score: float
            ) -> np.ndarray:
        """Remember one learn job; return the experiment's rows ``(n, 3)``: evaluations, coverage, QD-score."""
        rows = self._rows.pop(experiment_id, {})
        self._rows[experiment_id] = rows
        while len(self._rows) > self.experiments:
            del self._rows[next(iter(self._rows))]
        rows[iteration] = (float(evaluations), float(coverage), float(qd_score))
        return np.array([rows[i] for i in sorted(rows)], dtype=np.float64).reshape(-1, 3)


@dataclass(frozen=True)
class MapPicture:
    """What a ``map_elites`` learn job shows: the archive and its progress (rows of :meth:`MapHistory.add`)."""

    heat: HeatMap
    progress: np.ndarray


def log_map(monitor: Monitor, experiment_id: str, at: int, picture: MapPicture) -> None:
    """Send a ``map_elites`` picture to the experiment's recording at trial ``at`` and ``sim_time`` 0."""
    vrange = value_range(picture.heat)
    filled = int(np.isfinite(picture.heat.values).sum())

    def op(rec: rr.RecordingStream) -> None:
        rec.set_time(TRIAL, sequence=at)
        rec.set_time(SIM_TIME, duration=0.0)
        log_heat_map(rec, MAP_ARCHIVE, picture.heat, vrange,
                     f"performance per niche: {filled} of {picture.heat.values.size} filled")
        p = picture.progress
        if len(p):
            log_curve(rec, MAP_COVERAGE, p[:, 0], p[:, 1], "evaluations", "coverage", "coverage against evaluations")
            log_curve(rec, MAP_QD, p[:, 0], p[:, 2], "evaluations", "QD-score", "QD-score against evaluations",
                      (44, 160, 44))

    monitor.log(experiment_id, op)


# ----------------------------------------------------------------------------------------- ite


@dataclass(frozen=True)
class ItePicture:
    """What an ``ite`` learn job shows.

    Attributes:
        prior, posterior: The map and M-BOA's posterior mean (NaN off the map's filled niches).
        tried: The heat-map cells of the niches tried, in trial order.
        predicted, predicted_std, real: Per trial tried, what M-BOA predicted before it ran and what it scored.
        chosen: The cell of the chosen gait (the next trial's niche; when stopped, the best one), or ``None``.
        gait: Text on the chosen gait (niche, descriptor, parameters).
        threshold: ``alpha`` times the posterior maximum (the stopping rule), or ``None``.
    """

    prior: HeatMap
    posterior: HeatMap
    tried: list[tuple[int, int]]
    predicted: list[float]
    predicted_std: list[float]
    real: list[float]
    chosen: tuple[int, int] | None
    gait: str
    threshold: float | None


def _markers(rec: rr.RecordingStream, base: str, hm: HeatMap, tried: Sequence[tuple[int, int]],
             chosen: tuple[int, int] | None) -> None:
    cy = hm.values.shape[1]

    def centre(cell: tuple[int, int]) -> list[float]:
        return [cell[0] + 0.5, cy - cell[1] - 0.5]

    if tried:
        rec.log(f"{base}/tried", rr.Points2D([centre(c) for c in tried], labels=[str(k + 1) for k in range(len(tried))],
                                             colors=[_TRIED], radii=[_ui(5.0)], show_labels=True,
                                             draw_order=9.0))
        rec.log(f"{base}/order", rr.LineStrips2D([[centre(c) for c in tried]], colors=[_TRIED],
                                                 radii=[_ui(1.0)], draw_order=8.5))
    if chosen is not None:
        rec.log(f"{base}/chosen", rr.Points2D([centre(chosen)], labels=["chosen gait"], colors=[_CHOSEN],
                                              radii=[_ui(8.0)], show_labels=True, draw_order=8.0))


def log_trials(rec: rr.RecordingStream, base: str, predicted: Sequence[float], std: Sequence[float],
               real: Sequence[float], threshold: float | None) -> None:
    """Predicted (mean ±2σ) against real performance per trial (x: the trial's number 1, 2, ...)."""
    n = len(real)
    pm, ps, r = (np.asarray(v, dtype=np.float64) for v in (predicted, std, real))
    ys = np.concatenate([pm - 2 * ps, pm + 2 * ps, r] + ([np.array([threshold])] if threshold is not None else []))
    plot = Plot(0.5, max(n, 1) + 0.5, *padded(float(ys.min()), float(ys.max())), 100.0, 50.0)
    log_axes(rec, base, plot, "trial", "performance", "predicted (blue, ±2σ) and real (black) per trial")
    k = np.arange(1, n + 1, dtype=np.float64)
    bars = [np.vstack([plot.xy(x, lo), plot.xy(x, hi)]) for x, lo, hi in zip(k, pm - 2 * ps, pm + 2 * ps, strict=True)]
    rec.log(f"{base}/band", rr.LineStrips2D(bars, colors=[_BAND], radii=[_ui(3.0)], draw_order=7.0))
    rec.log(f"{base}/predicted", rr.Points2D(plot.xy(k, pm), colors=[_MEAN], radii=[_ui(4.0)],
                                             draw_order=8.0))
    rec.log(f"{base}/real", rr.Points2D(plot.xy(k, r), colors=[_REAL], radii=[_ui(4.0)],
                                        labels=[f"{v:.3g}" for v in r], show_labels=True, draw_order=9.0))
    if threshold is not None:
        rec.log(f"{base}/stop", rr.LineStrips2D([plot.xy(np.array([plot.x0, plot.x1]), np.full(2, threshold))],
                                                colors=[_STOP], radii=[_ui(1.5)],
                                                labels=[f"stop at {threshold:.3g}"], show_labels=True, draw_order=6.5))


def log_ite(monitor: Monitor, experiment_id: str, at: int, picture: ItePicture) -> None:
    """Send an ``ite`` picture to the experiment's recording at trial ``at`` and ``sim_time`` 0."""
    vrange = value_range(picture.prior, picture.posterior)

    def op(rec: rr.RecordingStream) -> None:
        rec.set_time(TRIAL, sequence=at)
        rec.set_time(SIM_TIME, duration=0.0)
        for base, hm, title in ((ITE_PRIOR, picture.prior, "prior: the map's performance per niche"),
                                (ITE_POSTERIOR, picture.posterior, "posterior mean after the real trials")):
            log_heat_map(rec, base, hm, vrange, title)
            _markers(rec, base, hm, picture.tried, picture.chosen)
        if picture.real:
            log_trials(rec, ITE_TRIALS, picture.predicted, picture.predicted_std, picture.real, picture.threshold)
        rec.log(ITE_GAIT, rr.TextDocument(picture.gait, media_type="text/markdown"))

    monitor.log(experiment_id, op)
