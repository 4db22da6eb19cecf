"""What the learner logs to an experiment's Rerun recording after each proposal (step 5 of the loop).

Where it sits: the learner service (:mod:`workers.learner.service`) calls :func:`log_proposal` with
the learn job and the strategy's :class:`~schemas.messages.Proposal`; the operations go to the
learner's :class:`~orchestrator.telemetry.monitor.Monitor`. Logged (paths in :mod:`orchestrator.telemetry.blueprint`):

* the predicted state trajectory of the proposed policy, when ``predictions`` is a
  :class:`~schemas.predictions.PredictedTrajectory` (PILCO's, a GP-MPC plan: ``means`` ``(H+1) x S`` with
  ``stds`` or ``covs``), as mean, mean + 2σ and mean − 2σ series per state dimension, on the same
  ``trial`` / ``sim_time`` timelines as the trial's actual states (rows ``dt`` apart);
* the fit diagnostics (``proposal.diagnostics``: hyperparameters, marginal likelihood, ...), as series on
  the ``trial`` timeline and as a markdown table of the latest iterations (:class:`DiagnosticsTable`:
  a static document, so it reads on every timeline);
* for meta-RL, the ``latents`` of a :class:`~schemas.predictions.LatentPlan` (each configuration's
  ``q(h_p)``) as 2-D points with their 2σ ellipses under ``learner/latents/<p>``, labelled with the
  configuration's parameters (green: solved);
* for BO, the ``slices`` of :class:`~schemas.predictions.BOPredictions` as 2-D line strips: the
  posterior cost mean and ±2σ along each parameter through the incumbent, the acquisition scaled into
  the same box, and the incumbent.

The slices are computed by the BO strategy (:func:`workers.algorithms.bo.bayes_opt.posterior_slices`) and
travel in the proposal, so this module only reads them (and ``gplab report`` can
plot them too): for parameter ``i`` a slice varies ``x_i`` over its bounds and keeps the others at the
incumbent, with the posterior cost mean and std and the acquisition at each point (``None`` where
not finite). This module needs no torch.

The proposed trials get the indices ``len(job.trials) ..``: the orchestrator numbers the trials of a
proposal after all existing ones (``gplab report`` uses their ``iteration`` instead).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import numpy as np
import rerun as rr

from orchestrator.telemetry.blueprint import (
    DIAGNOSTICS,
    DIAGNOSTICS_TABLE,
    LATENTS,
    LOWER,
    MEAN,
    SIM_TIME,
    TRIAL,
    UPPER,
    WIDTHS,
    part,
    slice_path,
    state_path,
    trial_color,
)
from orchestrator.telemetry.monitor import Monitor
from robots.cards import card_for, robot_names
from schemas.messages import LearnJob, Proposal
from schemas.predictions import BOPredictions, BOSlices, LatentEmbeddings, LatentPlan, PredictedTrajectory, Predictions

log = logging.getLogger("gplab.monitor.learner")

#: Proposed trials that get the predicted trajectory drawn (a batch shares one prediction).
MAX_PREDICTED_TRIALS = 8
BAND = 2.0
_MEAN_COLOR, _BAND_COLOR = (31, 119, 180), (140, 180, 220)
_ACQ_COLOR, _INCUMBENT_COLOR = (44, 160, 44), (214, 39, 40)
_SOLVED_COLOR = (44, 160, 44)
_LABELS = {MEAN: "predicted mean", UPPER: "predicted mean + 2σ", LOWER: "predicted mean − 2σ"}


def predicted_trajectory(predictions: Predictions, state_dim: int | None = None
                         ) -> tuple[np.ndarray, np.ndarray] | None:
    """``(means, stds)``, both ``(H+1) x S``, of a predicted trajectory, or ``None`` for a variant without one.

    ``stds`` wins over ``covs`` (whose diagonal is used otherwise); negative variances are clipped.

    Raises:
        ValueError: ``means`` has not ``state_dim`` columns.
    """
    if not isinstance(predictions, PredictedTrajectory):
        return None
    means = np.asarray(predictions.means, dtype=np.float64)
    if state_dim is not None and means.shape[1] != state_dim:
        raise ValueError(f"the predicted means have shape {means.shape}; expected (H+1, {state_dim})")
    return means, np.asarray(predictions.std_devs(), dtype=np.float64)


def state_names_for(job: LearnJob, predictions: PredictedTrajectory, dims: int) -> list[str]:
    """Names of the predicted dimensions: from the predictions, the robot, or ``s0 ..``."""
    known = job.spec.robot.name in robot_names()
    names = predictions.state_names or (list(card_for(job.spec.robot).state_names) if known else [])
    return names if len(names) == dims else [f"s{i}" for i in range(dims)]


def log_prediction(rec: rr.RecordingStream, trials: Sequence[int], names: Sequence[str], means: np.ndarray,
                   stds: np.ndarray, dt: float) -> None:
    """Send the mean and ±2σ series of every dimension for each trial index (an op body)."""
    times = np.arange(means.shape[0]) * dt
    for trial in trials:
        index = [rr.TimeColumn(TRIAL, sequence=np.full(len(times), trial, dtype=np.int64)),
                 rr.TimeColumn(SIM_TIME, duration=times)]
        for i, name in enumerate(names):
            for series, values in ((MEAN, means[:, i]), (UPPER, means[:, i] + BAND * stds[:, i]),
                                   (LOWER, means[:, i] - BAND * stds[:, i])):
                path = state_path(name, trial, series)
                label = f"trial {trial}: {_LABELS[series]}"
                rec.log(path, rr.SeriesLines(colors=[trial_color(trial, series)], widths=[WIDTHS[series]],
                                             names=[label]), static=True)
                rec.send_columns(path, indexes=index, columns=rr.Scalars.columns(scalars=values))


def slice_values(values: Sequence[float | None]) -> np.ndarray:
    """A slice's values as floats, ``NaN`` where the learner sent ``None`` (not finite)."""
    return np.array([np.nan if v is None else v for v in values], dtype=np.float64)


def _norm(values: np.ndarray, low: float, high: float) -> np.ndarray:
    return (values - low) / (high - low) if high > low else np.zeros_like(values)


def log_slices(rec: rr.RecordingStream, slices: BOSlices) -> None:
    """Draw BO slices as 2-D strips in a unit box per parameter (an op body; the caller sets the time).

    x is the parameter scaled to ``[0, 1]`` over its bounds; y is the cost scaled to ``[0, 1]`` over the
    band's range, drawn as ``-y`` so that higher cost is higher on screen (2-D views point y down).
    """
    for dim in slices.dims:
        x, mean, std, acq = (slice_values(v) for v in (dim.x, dim.mean_cost, dim.std_cost, dim.acquisition))
        up, lo = mean + BAND * std, mean - BAND * std
        finite = np.isfinite(np.concatenate([up, lo]))
        if not finite.any():
            continue
        ylo, yhi = float(np.nanmin(lo)), float(np.nanmax(up))
        xs = _norm(x, dim.low, dim.high)
        base = slice_path(dim.index)
        for name, ys, color in (("mean", mean, _MEAN_COLOR), ("upper", up, _BAND_COLOR), ("lower", lo, _BAND_COLOR)):
            strip = np.column_stack([xs, -_norm(ys, ylo, yhi)])
            rec.log(f"{base}/{name}", rr.LineStrips2D([strip], colors=[color], labels=[name]))
        if np.isfinite(acq).any():
            a = np.nan_to_num(acq, nan=float(np.nanmin(acq)))
            strip = np.column_stack([xs, -_norm(a, float(a.min()), float(a.max()))])
            rec.log(f"{base}/acquisition", rr.LineStrips2D([strip], colors=[_ACQ_COLOR], labels=["acquisition"]))
        inc, inc_cost = slices.incumbent, slices.incumbent_mean_cost
        if len(inc) > dim.index and inc_cost is not None:
            xi = _norm(np.array([inc[dim.index]]), dim.low, dim.high)[0]
            yi = _norm(np.array([inc_cost]), ylo, yhi)[0]
            rec.log(f"{base}/incumbent", rr.Points2D([[xi, -yi]], colors=[_INCUMBENT_COLOR], radii=[0.02],
                                                     labels=[f"incumbent {inc_cost:.3g}"]))
        rec.log(f"{base}/range", rr.TextDocument(
            f"p{dim.index} in [{dim.low:.3g}, {dim.high:.3g}]; cost in [{ylo:.3g}, {yhi:.3g}]"))


def latent_embeddings(latents: LatentEmbeddings) -> list[tuple[str, np.ndarray, np.ndarray, bool]]:
    """``(label, mean (2,), 2σ ellipse (73, 2), solved)`` per configuration of a meta-RL proposal's latents."""
    means, var = np.asarray(latents.means, dtype=np.float64), np.asarray(latents.vars, dtype=np.float64)
    if means.ndim != 2:
        raise ValueError(f"latents: expected means and vars of shape (P, L), got {means.shape}")
    labels, solved = latents.labels, latents.solved
    if means.shape[1] == 1:
        means = np.column_stack([means[:, 0], np.arange(len(means), dtype=np.float64)])
        var = np.column_stack([var[:, 0], np.zeros(len(var))])
    angle = np.linspace(0.0, 2 * np.pi, 73)
    out = []
    for p, (m, v) in enumerate(zip(means[:, :2], var[:, :2], strict=True)):
        sd = BAND * np.sqrt(np.maximum(v, 0.0))
        ring = np.column_stack([m[0] + sd[0] * np.cos(angle), m[1] + sd[1] * np.sin(angle)])
        out.append((labels[p] if p < len(labels) else f"configuration {p}", m, ring, p < len(solved) and solved[p]))
    return out


def log_latents(rec: rr.RecordingStream, latents: list[tuple[str, np.ndarray, np.ndarray, bool]]) -> None:
    """Each configuration's latent mean (a labelled point) and 2σ ellipse; y is drawn as ``-h[1]`` (2-D views
    point y down), green for solved configurations."""
    flip = np.array([1.0, -1.0])
    for p, (label, mean, ring, solved) in enumerate(latents):
        color = _SOLVED_COLOR if solved else _MEAN_COLOR
        rec.log(f"{LATENTS}/{p}/mean", rr.Points2D([mean * flip], colors=[color], radii=[0.03], labels=[label],
                                                   show_labels=True))
        rec.log(f"{LATENTS}/{p}/ellipse", rr.LineStrips2D([ring * flip], colors=[color]))


# ----------------------------------------------------------------------------------------- the table

#: Diagnostics listed first, in this order, when present (the rest follow: the method's own keys, then the
#: GP's hyperparameters).
HEADLINE = ("expected_cost_before", "expected_cost_after", "J_before", "J_after", "evaluations", "n_points",
            "n_trials_used", "learn_wall_s", "learn_seconds", "gp_seconds", "opt_seconds", "gp_mll",
            "n_observations", "best_observed_cost")


def _fmt(v: float | None) -> str:
    if v is None:
        return ""
    return f"{v:.0f}" if v == int(v) and abs(v) < 1e6 else f"{v:.4g}"


class DiagnosticsTable:
    """The diagnostics of each experiment's latest learn iterations, kept by one learner process.

    Args:
        iterations: Columns of the table (the newest iterations).
        experiments: Experiments remembered (the oldest is forgotten first).
    """

    def __init__(self, iterations: int = 5, experiments: int = 64) -> None:
        self.iterations, self.experiments = iterations, experiments
        self._rows: dict[str, dict[int, dict[str, float]]] = {}

    def add(self, experiment_id: str, iteration: int, diagnostics: dict[str, float]) -> str:
        """Remember one iteration's diagnostics; return the experiment's table as markdown."""
        rows = self._rows.pop(experiment_id, {})
        self._rows[experiment_id] = rows  # newest last
        while len(self._rows) > self.experiments:
            del self._rows[next(iter(self._rows))]
        rows[iteration] = dict(diagnostics)
        for old in sorted(rows)[: -self.iterations]:
            del rows[old]
        return self.markdown(experiment_id)

    def markdown(self, experiment_id: str) -> str:
        rows = self._rows.get(experiment_id, {})
        its = sorted(rows)
        keys = {k for d in rows.values() for k in d}
        head = [k for k in HEADLINE if k in keys]
        rest = sorted(keys - set(head), key=lambda k: (k.startswith("gp_"), k))
        lines = ["| diagnostic | " + " | ".join(f"iteration {i}" for i in its) + " |",
                 "|---|" + "---:|" * len(its)]
        lines += [f"| {k} | " + " | ".join(_fmt(rows[i].get(k)) for i in its) + " |" for k in head + rest]
        note = "this learner's latest iterations (a restarted learner starts a new table)"
        return f"{note}\n\n" + "\n".join(lines)


# ----------------------------------------------------------------------------------------- logging


def log_proposal(monitor: Monitor, job: LearnJob, proposal: Proposal, table: DiagnosticsTable | None = None) -> None:
    """Log one proposal's predictions and diagnostics to the experiment's recording (never raises).

    With ``table``, the diagnostics also go into it and its markdown is logged (static).
    """
    try:
        first = len(job.trials)
        trials = list(range(first, first + min(len(proposal.trials), MAX_PREDICTED_TRIALS)))
        at = first if proposal.trials else max(first - 1, 0)
        diagnostics = {k: float(v) for k, v in proposal.diagnostics.items() if math.isfinite(float(v))}
        pred = proposal.predictions
        traj = predicted_trajectory(pred)
        names, dt = [], card_for(job.spec.robot).dt
        if traj is not None and isinstance(pred, PredictedTrajectory):
            names, dt = state_names_for(job, pred, traj[0].shape[1]), pred.dt
        slices = pred.slices if isinstance(pred, BOPredictions) else None
        latents = latent_embeddings(pred.latents) if isinstance(pred, LatentPlan) else None
        for key, value in (("expected_cost_before", proposal.expected_cost_before),
                           ("expected_cost_after", proposal.expected_cost_after)):
            if value is not None and math.isfinite(value):
                diagnostics.setdefault(key, float(value))
        markdown = table.add(job.experiment_id, job.iteration, diagnostics) if table is not None else None
    except Exception as e:
        log.warning("rerun: could not read the predictions of %s iteration %d: %s", job.experiment_id,
                    job.iteration, e)
        return

    def op(rec: rr.RecordingStream) -> None:
        rec.set_time(TRIAL, sequence=at)
        for key, value in diagnostics.items():
            rec.log(f"{DIAGNOSTICS}/{part(key)}", rr.Scalars(value))
        if markdown is not None:
            rec.log(DIAGNOSTICS_TABLE, rr.TextDocument(markdown, media_type="text/markdown"), static=True)
        if slices is not None:
            # also at sim_time 0: the newest slices then show on the sim_time timeline too
            rec.set_time(SIM_TIME, duration=0.0)
            log_slices(rec, slices)
        if latents is not None:
            rec.set_time(SIM_TIME, duration=0.0)
            log_latents(rec, latents)
        if traj is not None and trials:
            log_prediction(rec, trials, names, traj[0], traj[1], dt)

    monitor.log(job.experiment_id, op)
