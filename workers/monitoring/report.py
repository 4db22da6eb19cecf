"""``gplab report ID``: learning-curve plots (PNG, matplotlib) and a short markdown summary of an experiment.

Where it sits: after (or during) the loop, as a client. ``gplab report`` execs
``python -m workers.monitoring.report``, which fetches everything through the SDK
(:class:`orchestrator.client.sdk.Lab`: status, trials, proposals, trial MCAP files) and writes to ``--out``
(default ``report-<id>/``):

* ``cost.png``: total cost per trial, successes marked;
* ``prediction.png``: for the latest trial whose proposal carried a predicted trajectory (a
  :class:`~schemas.predictions.PredictedTrajectory`, e.g. PILCO's), the actual states against the
  predicted mean with its ±2σ band, one panel per state dimension;
* ``best_so_far.png``: the best cost so far against the number of evaluations (all algorithms);
* ``success.png``: per trial, success by the lab's criterion (the trial result: the last 10 steps) and by
  the paper's (any 10 consecutive steps meeting the task's test), violations marked
  (:mod:`workers.monitoring.report_trials`); ``summary.md`` counts both and, for GP-MPC, gives the
  p50/p95/p99 of ``latency_ms``, ``compute_ms`` and ``plan_ms`` per control step where the trials carry them;
* ``bo_slices.png``: for BO, the latest posterior cost ±2σ and acquisition along each parameter;
* ``latents.png``: for meta-RL (a :class:`~schemas.predictions.LatentPlan`), the latest latent embeddings: the mean and
  2σ ellipse of each configuration's ``q(h_p)`` (first two latent dims), labelled with its parameters,
  solved ones in green; ``summary.md`` then lists each configuration's trials and first success;
* ``map.png`` and ``map_progress.png`` for MAP-Elites (the final map as a heat map, filled niches and QD-score
  over learn jobs); ``ite_trials.png`` and ``ite_map.png`` for ITE (predicted vs real performance per trial,
  the niches tried on the map): :mod:`workers.monitoring.report_damage`, with their lines in ``summary.md``;
* ``summary.md`` linking them, and ``report.json`` with the plotted arrays, read back from the
  figures' own line data (what is drawn is what is recorded).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.figure import Figure

from orchestrator.telemetry.learner import BAND, predicted_trajectory, slice_values
from robots.cards import default_card, robot_names
from schemas.messages import ExperimentStatus, Proposal, TrialRecord
from schemas.predictions import BOPredictions, BOSlices, LatentEmbeddings, LatentPlan, PredictedTrajectory
from workers.monitoring.report_damage import damage_report
from workers.monitoring.report_trials import (
    TrialScore,
    robot_markdown,
    score_trials,
    step_time_stats,
    success_figure,
    success_markdown,
)
from workers.recording import read_trial_mcap

if TYPE_CHECKING:
    from orchestrator.client.sdk import Lab


@dataclass
class Report:
    """What :func:`build_report` wrote: file paths and the plotted data per figure."""

    out: Path
    files: list[Path] = field(default_factory=list)
    data: dict[str, Any] = field(default_factory=dict)


def lines_of(fig: Figure) -> list[dict[str, Any]]:
    """The data of every line drawn in ``fig``: ``[{axes, label, x, y}]`` (NaN as ``None``)."""
    out = []
    for i, ax in enumerate(fig.axes):
        for line in ax.get_lines():
            x = np.asarray(line.get_xdata(), dtype=np.float64)
            y = np.asarray(line.get_ydata(), dtype=np.float64)
            out.append({"axes": i, "title": ax.get_title(), "label": str(line.get_label()),
                        "x": [None if not np.isfinite(v) else float(v) for v in x],
                        "y": [None if not np.isfinite(v) else float(v) for v in y]})
    return out


def cost_figure(trials: Sequence[TrialRecord]) -> Figure:
    """Total cost per finished trial (line), successes (green markers), constraint violations (red
    triangles: the trial hit the wall and ended), failed trials (red ticks)."""
    done = [t for t in trials if t.state == "done" and t.result is not None]
    fig = Figure(figsize=(7, 3.5), dpi=110, layout="constrained")
    ax = fig.add_subplot()
    x = [t.index for t in done]
    ax.plot(x, [t.result.total_cost for t in done if t.result], "o-", color="tab:blue", label="total cost")
    wins = [t for t in done if t.result and t.result.success]
    ax.plot([t.index for t in wins], [t.result.total_cost for t in wins if t.result], "o", color="tab:green",
            markersize=9, label="success")
    hits = [t for t in done if t.result and t.result.violated]
    if hits:
        ax.plot([t.index for t in hits], [t.result.total_cost for t in hits if t.result], "v", color="tab:red",
                markersize=9, label=f"violation ({len(hits)})")
    failed = [t.index for t in trials if t.state == "failed"]
    if failed:
        ax.plot(failed, [0.0] * len(failed), "x", color="tab:red", label="failed")
    ax.set(title="cost per trial", xlabel="trial", ylabel="total cost")
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    return fig


def latent_figure(latents: LatentEmbeddings) -> Figure:
    """The latent embeddings: each configuration's ``q(h_p)`` mean with its 2σ ellipse (dims 0 and 1)."""
    means = np.asarray(latents.means, dtype=np.float64)
    var = np.asarray(latents.vars, dtype=np.float64)
    labels = latents.labels or [f"configuration {p}" for p in range(len(means))]
    solved = latents.solved or [False] * len(means)
    if means.ndim != 2 or means.shape != var.shape or means.shape[0] != len(labels):
        raise ValueError(f"latents: expected means and vars (P, L) with P labels, got {means.shape}, {var.shape}")
    if means.shape[1] == 1:  # one latent dim: draw it against the configuration's index
        means = np.column_stack([means[:, 0], np.arange(len(means), dtype=np.float64)])
        var = np.column_stack([var[:, 0], np.zeros(len(var))])
    fig = Figure(figsize=(6.5, 5), dpi=110, layout="constrained")
    ax = fig.add_subplot()
    angle = np.linspace(0.0, 2 * np.pi, 73)
    for p, (m, v) in enumerate(zip(means[:, :2], var[:, :2], strict=True)):
        color = "tab:green" if p < len(solved) and solved[p] else "tab:blue"
        sd = BAND * np.sqrt(np.maximum(v, 0.0))
        ax.plot(m[0] + sd[0] * np.cos(angle), m[1] + sd[1] * np.sin(angle), "-", color=color, alpha=0.6,
                label=f"{labels[p]} ±{BAND:g}σ")
        ax.plot([m[0]], [m[1]], "o", color=color)
        ax.annotate(labels[p].replace(",", "\n"), (m[0], m[1]), textcoords="offset points", xytext=(5, 5),
                    fontsize=7)
    ax.set(title="latent embeddings q(h_p) (green: solved)", xlabel="h[0]", ylabel="h[1]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    return fig


def best_so_far_figure(trials: Sequence[TrialRecord]) -> Figure:
    """The lowest total cost among the first n finished trials (in index order) against n."""
    done = sorted((t for t in trials if t.state == "done" and t.result and not t.result.failure_reason),
                  key=lambda t: t.index)
    costs = np.array([t.result.total_cost for t in done if t.result], dtype=np.float64)
    fig = Figure(figsize=(7, 3.5), dpi=110, layout="constrained")
    ax = fig.add_subplot()
    ax.step(np.arange(1, len(costs) + 1), np.minimum.accumulate(costs) if len(costs) else costs, where="post",
            color="tab:red", label="best so far")
    ax.plot(np.arange(1, len(costs) + 1), costs, ".", color="tab:gray", label="evaluation")
    ax.set(title="best so far vs evaluations", xlabel="evaluations", ylabel="total cost")
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    return fig


def prediction_figure(trial: int, times: np.ndarray, states: np.ndarray, means: np.ndarray, stds: np.ndarray,
                      dt: float, names: Sequence[str]) -> Figure:
    """One panel per state dimension: actual trajectory, predicted mean and its ±2σ band."""
    s = means.shape[1]
    fig = Figure(figsize=(4 * min(s, 4), 3.2 * ((s + 3) // 4)), dpi=110, layout="constrained")
    t_pred = np.arange(means.shape[0]) * dt
    for i in range(s):
        ax = fig.add_subplot((s + 3) // 4, min(s, 4), i + 1)
        lo, hi = means[:, i] - BAND * stds[:, i], means[:, i] + BAND * stds[:, i]
        ax.fill_between(t_pred, lo, hi, color="tab:blue", alpha=0.2, label="predicted ±2σ")
        ax.plot(t_pred, hi, color="tab:blue", linewidth=0.6, label="mean + 2σ")
        ax.plot(t_pred, lo, color="tab:blue", linewidth=0.6, label="mean − 2σ")
        ax.plot(t_pred, means[:, i], color="tab:blue", label="predicted mean")
        ax.plot(times, states[:, i], color="tab:orange", label="actual")
        ax.set(title=names[i], xlabel="sim time (s)")
        ax.grid(alpha=0.3)
    fig.axes[0].legend(loc="best", fontsize=7)
    fig.suptitle(f"trial {trial}: predicted vs actual")
    return fig


def slices_figure(slices: BOSlices, names: Sequence[str] = (), acquisition: str = "acquisition") -> Figure:
    """BO posterior cost mean ±2σ and the acquisition (right axis) along each parameter slice.

    Args:
        slices: The slices of a BO proposal.
        names: A label per parameter (e.g. the state a gain multiplies); ``p<i>`` when absent.
        acquisition: Name of the acquisition function, for the right axis.
    """
    dims = slices.dims
    fig = Figure(figsize=(4 * max(1, len(dims)), 3.4), dpi=110, layout="constrained")
    for k, d in enumerate(dims):
        ax = fig.add_subplot(1, max(1, len(dims)), k + 1)
        x, m, sd, acq = (slice_values(v) for v in (d.x, d.mean_cost, d.std_cost, d.acquisition))
        ax.fill_between(x, m - BAND * sd, m + BAND * sd, color="tab:blue", alpha=0.2, label="±2σ")
        ax.plot(x, m, color="tab:blue", label="posterior mean cost")
        if len(slices.incumbent) > d.index:
            ax.axvline(slices.incumbent[d.index], color="tab:red", linestyle=":", label="incumbent")
        if np.isfinite(acq).any():
            twin = ax.twinx()
            twin.plot(x, acq, color="tab:green", linewidth=0.8, label=acquisition)
            twin.set_ylabel(acquisition, color="tab:green", fontsize=8)
        i = d.index
        label = names[i] if i < len(names) else f"p{i}"
        ax.set(title=f"p{i}: {label}" if i < len(names) else label, xlabel="parameter value", ylabel="cost")
    if dims:
        fig.axes[0].legend(loc="upper right", fontsize=7)
    fig.suptitle("BO posterior through the incumbent (latest proposal)")
    return fig


def _state_names(robot: str) -> tuple[str, ...]:
    return default_card(robot).state_names if robot in robot_names() else ()


def latest_prediction(trials: Sequence[TrialRecord], proposals: Sequence[Proposal]
                      ) -> tuple[Proposal, TrialRecord] | None:
    """The newest proposal with a predicted trajectory whose first trial is done, and that trial."""
    for p in sorted(proposals, key=lambda p: p.iteration, reverse=True):
        if not isinstance(p.predictions, PredictedTrajectory):
            continue
        ran = sorted((t for t in trials if t.spec.iteration == p.iteration and t.state == "done"),
                     key=lambda t: t.index)
        if ran:
            return p, ran[0]
    return None


def build_report(status: ExperimentStatus, trials: Sequence[TrialRecord], proposals: Sequence[Proposal],
                 fetch: Callable[[int], bytes], out: Path, map_bytes: bytes | None = None) -> Report:
    """Write the figures, ``summary.md`` and ``report.json`` for one experiment into ``out``.

    ``map_bytes``: a behaviour map's artifact (``map_elites``: the final map; ``ite``: the map it adapted from).
    """
    out.mkdir(parents=True, exist_ok=True)
    rep = Report(out)
    figures: dict[str, Figure] = {"cost": cost_figure(trials), "best_so_far": best_so_far_figure(trials)}
    scored = score_trials(trials, fetch)
    if scored.scores:
        figures["success"] = success_figure(scored.scores)
    rep.data["success_by_trial"] = [{"trial": s.index, "lab": s.lab, "paper": s.paper, "violated": s.violated,
                                     "window": s.window} for s in scored.scores]
    rep.data["step_ms"] = step_time_stats(scored.step_ms)
    rep.data["robot_card"] = scored.card.model_dump(mode="json") if scored.card is not None else None
    rep.data["model_sha256"] = scored.model_sha256
    rep.data["robot_lines"] = robot_markdown(scored)
    recorded_names = scored.card.state_names if scored.card is not None else _state_names(status.robot)
    pair = latest_prediction(trials, proposals)
    if pair is not None:
        p, t = pair
        recorded = read_trial_mcap(fetch(t.index))
        td = recorded.trajectory  # a summary file's sampled states at their times plot against the prediction too
        predicted = p.predictions
        assert isinstance(predicted, PredictedTrajectory)
        pred = predicted_trajectory(predicted)
        assert pred is not None
        means, stds = pred
        names = predicted.state_names or list(recorded_names)
        names = names if len(names) == means.shape[1] else [f"s{i}" for i in range(means.shape[1])]
        figures["prediction"] = prediction_figure(t.index, td.times, td.states, means, stds, predicted.dt,
                                                  names)
        rep.data["prediction_trial"] = t.index
    with_slices = [(p.iteration, p.predictions) for p in proposals if isinstance(p.predictions, BOPredictions)
                   and p.predictions.slices is not None and p.predictions.slices.dims]
    if with_slices:
        latest = max(with_slices, key=lambda pair: pair[0])[1]
        assert latest.slices is not None
        state = recorded_names
        names = [f"gain on {n}" for n in state] if len(state) == len(latest.slices.dims) else []
        acq = {"qlognei": "log NEI", "ucb": "UCB"}.get(str(latest.acquisition), "acquisition")
        figures["bo_slices"] = slices_figure(latest.slices, names, acq)
    with_latents = [(p.iteration, p.predictions.latents) for p in proposals if isinstance(p.predictions, LatentPlan)]
    if with_latents:
        latest_l = max(with_latents, key=lambda pair: pair[0])[1]
        figures["latents"] = latent_figure(latest_l)
        rep.data["latent_labels"] = list(latest_l.labels)
    damage = damage_report(status.algorithm, status.robot, proposals, map_bytes)
    figures.update(damage.figures)
    rep.data.update(damage.data)
    rep.data["damage_lines"] = damage.markdown
    for name, fig in figures.items():
        path = out / f"{name}.png"
        rep.data[name] = lines_of(fig)
        fig.savefig(path)
        rep.files.append(path)
    (out / "report.json").write_text(json.dumps(rep.data, indent=1, allow_nan=False) + "\n")
    (out / "summary.md").write_text(summary_markdown(status, trials, rep))
    rep.files += [out / "report.json", out / "summary.md"]
    return rep


def summary_markdown(status: ExperimentStatus, trials: Sequence[TrialRecord], rep: Report) -> str:
    """A short markdown summary: state, counts, best trial, the figures, one row per trial."""
    done = [t for t in trials if t.result is not None]
    wins = sum(1 for t in done if t.result and t.result.success)
    hits = sum(1 for t in done if t.result and t.result.violated)
    best = "-" if status.best_cost is None else f"{status.best_cost:.4g} (trial {status.best_trial})"
    lines = [f"# gplab report: {status.experiment_id}", "",
             f"- **state**: {status.state}" + (f" ({status.reason})" if status.reason else ""),
             f"- **algorithm / robot**: {status.algorithm} on {status.robot}",
             f"- **trials**: {status.trials_done} done of {status.max_trials}, {status.trials_failed} failed, "
             f"{wins} successful, {hits} violated a constraint; {status.interaction_s:.1f} s of interaction",
             f"- **best total cost**: {best}", *(rep.data.get("robot_lines") or [])]
    scores = [TrialScore(d["trial"], d["lab"], d["paper"], d["violated"], d["window"])
              for d in rep.data.get("success_by_trial", [])]
    lines += success_markdown(scores, rep.data.get("step_ms", {})) if scores else []
    lines += list(rep.data.get("damage_lines") or [])
    lines.append("")
    lines += [f"![{p.stem}]({p.name})" for p in rep.files if p.suffix == ".png"]
    variants = sorted({v for t in trials if (v := getattr(t.spec, "variant", None)) is not None})
    labels = list(rep.data.get("latent_labels") or [])
    if variants:
        lines += ["", "| configuration | trials | first success |", "|---|---:|---|"]
        for v in variants:
            mine = sorted((t for t in done if t.spec.variant == v), key=lambda t: t.index)
            first = next((k + 1 for k, t in enumerate(mine) if t.result and t.result.success), None)
            name = labels[v] if v < len(labels) else str(v)
            lines.append(f"| {name} | {len(mine)} | {'trial ' + str(first) if first else '-'} |")
    paper = {d["trial"]: d["paper"] for d in rep.data.get("success_by_trial", [])}
    head = "| trial | iteration | state | total cost | success | violation | success (paper) |"
    rule = "|---:|---:|---|---:|---|---|---|"
    if variants:
        head = head.replace("| iteration |", "| iteration | configuration |")
        rule = rule.replace("|---:|---:|", "|---:|---:|---:|", 1)
    lines += ["", head, rule]
    for t in trials:
        cost = "-" if t.result is None else f"{t.result.total_cost:.4g}"
        ok = "" if t.result is None else ("yes" if t.result.success else "no")
        hit = "" if t.result is None or not t.result.violated else f"step {t.result.violation_step}"
        conf = "" if not variants else f" {'' if t.spec.variant is None else t.spec.variant} |"
        by_paper = {True: "yes", False: "no", None: ""}[paper.get(t.index)]
        lines.append(f"| {t.index} | {t.spec.iteration} |{conf} {t.state} | {cost} | {ok} | {hit} | {by_paper} |")
    return "\n".join(lines) + "\n"


def map_artifact(lab: Lab, status: ExperimentStatus, proposals: Sequence[Proposal], name: str | None
                 ) -> bytes | None:
    """The behaviour map to draw: ``map_elites``' newest shipped archive, or the map ``name`` (its current
    artifact, for ``ite``); ``None`` when there is none."""
    if name is not None:
        ref = lab.models(name)[0].ref()
        return None if ref is None else lab.model_data(ref.experiment_id, ref.iteration)
    if status.algorithm != "map_elites":
        return None
    shipped = [p.iteration for p in proposals if "model_bytes" in p.diagnostics]
    return lab.model_data(status.experiment_id, max(shipped)) if shipped else None


def main(argv: Sequence[str] | None = None) -> int:
    from orchestrator.client.sdk import Lab
    from orchestrator.client.shell import ExitCode, Settings
    from schemas.errors import GplabError

    ap = argparse.ArgumentParser(prog="gplab report", description="plots and a summary of one experiment")
    ap.add_argument("experiment_id")
    ap.add_argument("--out", type=Path, default=None, help="output folder (default report-<id>)")
    ap.add_argument("--map", default=None, help="ite: the named behaviour map it adapted from (draws the tried "
                                                "niches on it)")
    Settings.add_flags(ap, "connect", "lab", "log_level", log_level="WARNING",
                       help={"connect": "orchestrator endpoint (default $GPLAB_CONNECT or local)", "lab": None})
    args = ap.parse_args(argv)
    settings = Settings.from_args(args)
    settings.configure_logging()
    out = args.out or Path(f"report-{args.experiment_id}")
    try:
        with Lab.connect(settings.endpoint(), settings.lab, timeout=30.0) as lab:
            exp = lab.experiment(args.experiment_id)
            status = exp.status()
            proposals = exp.proposals()
            rep = build_report(status, exp.trials(), proposals, exp.trial_data, out,
                               map_bytes=map_artifact(lab, status, proposals, args.map))
    except GplabError as e:
        print(f"gplab report: {e}", file=sys.stderr)
        return ExitCode.UNAVAILABLE if e.code == "unavailable" else ExitCode.REFUSED
    print(f"report of {args.experiment_id} in {out}: " + ", ".join(p.name for p in rep.files))
    return ExitCode.OK


if __name__ == "__main__":
    sys.exit(main())
