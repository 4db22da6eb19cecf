"""Damage recovery's figures in ``gplab report``: the behaviour map of a ``map_elites`` experiment and the
adaptation of an ``ite`` one.

Where it sits: after the loop, beside :mod:`workers.monitoring.report`, which calls :func:`damage_report` with
the experiment's proposals (their diagnostics, as the strategies wrote them) and, where it has one, the map's
artifact bytes (:func:`workers.model_artifacts.archive_to_bytes`): for ``map_elites`` the artifact of the
newest learn job that shipped one (the final map); for ``ite`` the map it adapted from (``gplab report ID
--map NAME``). Figures:

* ``map.png`` (``map_elites``): the final map as a heat map of performance per niche over the descriptor
  box, axes named by the card's descriptor, empty niches light grey; ``map_progress.png``: filled niches and
  QD-score over learn jobs (the strategy's ``filled_niches`` and ``qd_score`` diagnostics);
* ``ite_trials.png`` (``ite``): per trial, the performance M-BOA predicted before it ran (mean ±2σ) and the
  real one (the ``last_predicted_mean``, ``last_predicted_std`` and ``last_real`` diagnostics of the learn
  job after it); ``ite_map.png``: the niches tried, in order, on the map, and the chosen gait.

The markdown lines say what the map holds or how the adaptation went (the niches tried, in order).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import matplotlib as mpl
import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from orchestrator.telemetry.damage import HeatMap, heat_map, niche_cell
from robots.cards import default_card, robot_names
from schemas.messages import Proposal
from workers.algorithms.qd import Archive
from workers.model_artifacts import archive_from_bytes


@dataclass
class DamageReport:
    """The figures, plotted data and markdown lines of :func:`damage_report`."""

    figures: dict[str, Figure] = field(default_factory=dict)
    data: dict[str, Any] = field(default_factory=dict)
    markdown: list[str] = field(default_factory=list)


def descriptor_names(robot: str, dims: int) -> list[str]:
    """The robot card's descriptor names when it has ``dims`` of them, else ``d0, d1, ...``."""
    desc = default_card(robot).descriptor if robot in robot_names() else None
    names = list(desc.names) if desc is not None else []
    return names if len(names) == dims else [f"d{i}" for i in range(dims)]


def map_figure(hm: HeatMap, title: str, tried: Sequence[tuple[int, int]] = (),
               chosen: tuple[int, int] | None = None) -> Figure:
    """The heat map (viridis, empty niches light grey) with the cells ``tried`` numbered in order and ``chosen``."""
    cx, cy = hm.values.shape
    fig = Figure(figsize=(6.5, 5.2), dpi=110, layout="constrained")
    ax = fig.add_subplot()
    cmap = mpl.colormaps["viridis"].with_extremes(bad="lightgrey")
    extent = (hm.lo[0], hm.hi[0], hm.lo[1], hm.hi[1])
    im = ax.imshow(np.ma.masked_invalid(hm.values.T), origin="lower", extent=extent, cmap=cmap, aspect="auto",
                   interpolation="nearest")
    fig.colorbar(im, ax=ax, label="performance (score per second); grey: empty niche")
    w, h = (hm.hi[0] - hm.lo[0]) / cx, (hm.hi[1] - hm.lo[1]) / cy

    def centre(c: tuple[int, int]) -> tuple[float, float]:
        return hm.lo[0] + (c[0] + 0.5) * w, hm.lo[1] + (c[1] + 0.5) * h

    if tried:
        xs, ys = zip(*(centre(c) for c in tried), strict=True)
        ax.plot(xs, ys, "o-", color="white", markeredgecolor="black", label="niches tried, in order")
        for k, (x, y) in enumerate(zip(xs, ys, strict=True)):
            ax.annotate(str(k + 1), (x, y), textcoords="offset points", xytext=(5, 5), color="black", fontsize=9,
                        fontweight="bold")
    if chosen is not None:
        x, y = centre(chosen)
        ax.plot([x], [y], "o", markersize=16, markerfacecolor="none", markeredgecolor="tab:red", markeredgewidth=2,
                label="chosen gait")
    if tried or chosen is not None:
        ax.legend(loc="upper right", fontsize=8)
    ax.set(title=title, xlabel=hm.names[0], ylabel=hm.names[1])
    return fig


def map_progress_figure(proposals: Sequence[Proposal]) -> Figure | None:
    """Filled niches and QD-score over learn jobs (``None`` when no proposal reports them)."""
    rows = sorted((p.iteration, p.diagnostics["filled_niches"], p.diagnostics.get("qd_score", np.nan))
                  for p in proposals if "filled_niches" in p.diagnostics)
    if not rows:
        return None
    it, filled, score = (np.array(v, dtype=np.float64) for v in zip(*rows, strict=True))
    fig = Figure(figsize=(8, 3.5), dpi=110, layout="constrained")
    a, b = fig.subplots(1, 2)
    a.plot(it, filled, "o-", color="tab:blue", label="filled niches")
    a.set(title="filled niches over learn jobs", xlabel="learn job (iteration)", ylabel="filled niches")
    b.plot(it, score, "o-", color="tab:green", label="QD-score")
    b.set(title="QD-score over learn jobs", xlabel="learn job (iteration)", ylabel="QD-score")
    for ax in (a, b):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
    return fig


@dataclass(frozen=True)
class IteTrial:
    """One adaptation trial as the learn job after it reported it."""

    number: int
    niche: int
    predicted: float
    std: float
    real: float


def ite_trials(proposals: Sequence[Proposal]) -> list[IteTrial]:
    """The trials M-BOA observed, in order, from each learn job's ``last_*`` diagnostics (one per trial)."""
    out: dict[int, IteTrial] = {}
    for p in sorted(proposals, key=lambda p: p.iteration):
        d = p.diagnostics
        if {"last_niche", "last_real", "last_predicted_mean", "trials_observed"} <= d.keys():
            n = int(d["trials_observed"])
            out[n] = IteTrial(n, int(d["last_niche"]), d["last_predicted_mean"], d.get("last_predicted_std", 0.0),
                              d["last_real"])
    return [out[n] for n in sorted(out)]


def ite_trials_figure(trials: Sequence[IteTrial]) -> Figure:
    """Predicted (mean ±2σ) against real performance per adaptation trial."""
    fig = Figure(figsize=(7, 3.5), dpi=110, layout="constrained")
    ax = fig.add_subplot()
    k = [t.number for t in trials]
    pm = np.array([t.predicted for t in trials])
    ps = np.array([t.std for t in trials])
    bx = np.repeat(np.array(k, dtype=np.float64), 3)
    by = np.column_stack([pm - 2 * ps, pm + 2 * ps, np.full(len(k), np.nan)]).ravel()
    bx[2::3] = np.nan  # one vertical segment per trial
    ax.plot(bx, by, "-", color="tab:blue", alpha=0.4, linewidth=4, label="predicted ±2σ")
    ax.plot(k, pm, "o", color="tab:blue", label="predicted mean")
    ax.plot(k, [t.real for t in trials], "s", color="black", label="real")
    for t in trials:
        ax.annotate(f"niche {t.niche}", (t.number, t.real), textcoords="offset points", xytext=(5, -10), fontsize=7)
    ax.set(title="ITE: predicted vs real performance per trial", xlabel="trial", ylabel="performance per second")
    ax.set_xticks(k)
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    return fig


def _grid_data(hm: HeatMap) -> dict[str, Any]:
    return {"names": list(hm.names), "lo": list(hm.lo), "hi": list(hm.hi),
            "values": [[None if not np.isfinite(v) else float(v) for v in row] for row in hm.values]}


def _map(blob: bytes | None, robot: str) -> tuple[Archive, HeatMap] | None:
    if blob is None:
        return None
    archive = archive_from_bytes(blob)
    names = descriptor_names(robot, archive.descriptor_dim)
    return archive, heat_map(archive.grid(), archive.lo.tolist(), archive.hi.tolist(), names)


def damage_report(algorithm: str, robot: str, proposals: Sequence[Proposal], map_bytes: bytes | None
                  ) -> DamageReport:
    """The figures and markdown of a ``map_elites`` or ``ite`` experiment (empty for any other algorithm).

    Raises:
        SpecError: ``map_bytes`` is not a behaviour map.
    """
    rep = DamageReport()
    loaded = _map(map_bytes, robot)
    if algorithm == "map_elites":
        progress = map_progress_figure(proposals)
        if progress is not None:
            rep.figures["map_progress"] = progress
        if loaded is not None:
            archive, hm = loaded
            rep.figures["map"] = map_figure(hm, f"behaviour map: {len(archive)} of {archive.niches} niches filled")
            rep.data["map_grid"] = _grid_data(hm)
            best = "" if not len(archive) else f", best performance {float(np.nanmax(archive.grid())):.4g}"
            rep.markdown.append(f"- **behaviour map**: {len(archive)} of {archive.niches} niches filled (coverage "
                                f"{100 * archive.coverage():.1f} %){best}")
        last = max((p for p in proposals if "filled_niches" in p.diagnostics), key=lambda p: p.iteration, default=None)
        if last is not None:
            d = last.diagnostics
            rep.markdown.append(f"- **map progress** (learn job {last.iteration}): {d['filled_niches']:.0f} filled "
                                f"niches, QD-score {d.get('qd_score', float('nan')):.4g} after "
                                f"{d.get('evaluations', float('nan')):.0f} evaluations")
    elif algorithm == "ite":
        trials = ite_trials(proposals)
        rep.data["ite_trial_records"] = [t.__dict__ for t in trials]
        if trials:
            rep.figures["ite_trials"] = ite_trials_figure(trials)
        final = max(proposals, key=lambda p: p.iteration, default=None)
        fd = {} if final is None else final.diagnostics
        pick = fd.get("chosen_niche", fd.get("best_niche"))
        if loaded is not None:
            archive, hm = loaded
            tried = [niche_cell(t.niche, archive.cells) for t in trials]
            chosen = None if pick is None else niche_cell(int(pick), archive.cells)
            rep.figures["ite_map"] = map_figure(hm, "the map: niches tried in order, the chosen gait", tried, chosen)
            rep.data["map_grid"] = _grid_data(hm)
        order = ", ".join(str(t.niche) for t in trials) or "none yet"
        rep.markdown.append(f"- **adaptation (ITE)**: {len(trials)} trial(s); niches tried in order: {order}")
        if trials:
            top = max(trials, key=lambda t: t.real)
            rep.markdown.append(f"- **best real performance**: {top.real:.4g} in niche {top.niche} (trial "
                                f"{top.number}; predicted {top.predicted:.4g} ± {2 * top.std:.3g})")
        if pick is not None:
            what = "next gait" if "chosen_niche" in fd else "chosen gait"
            rep.markdown.append(f"- **{what}**: niche {int(pick)}" + (f" ({final.message})" if final and final.stop
                                                                       else ""))
        if loaded is None:
            rep.markdown.append("- the tried niches on the map: pass `--map NAME` (the map this experiment adapted "
                                "from) to draw them")
    return rep
