"""Per-trial figures of ``gplab report``: success by the lab's and by the paper's criterion, and GP-MPC's time
per control step (latency, compute, planning).

Where it sits: after the loop, beside :mod:`workers.monitoring.report`, which calls :func:`score_trials` on
every finished trial's file and draws :func:`success_figure`. A trial succeeds

* by the **lab's** criterion when its ``TrialResult.success`` says so: the task's success test met at each
  of the last ``steps`` control steps (the sim worker scores it, :func:`workers.sim.rollout.run_rollout`);
* by the **paper's** (Kamthe & Deisenroth 2018: "the tip within 8 cm for ten consecutive time steps") when
  the test is met at each of *some* ``steps`` consecutive steps anywhere in the trial
  (:func:`workers.monitoring.success.trial_success` with the ``"paper"`` rule, from the robot's card).

A trial that hit the wall or failed succeeds by neither. A GP-MPC trial's file keeps its step scalars
(``StepRecord.info``); :func:`step_time_stats` gives the percentiles of those in
:data:`~orchestrator.telemetry.blueprint.STEP_MS` it has (``latency_ms`` and ``compute_ms`` come with the
real-time controller, ``plan_ms`` with every one). Each file also says which robot the trial ran on (its card,
and for a robot given as a model file the model's hash) and when (its log times are on the wall clock): the
report tests success by the recorded card (the robot need not be registered where the report runs) and
:func:`robot_markdown` gives the robot and the dates the trials ran.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from orchestrator.telemetry.blueprint import STEP_MS
from robots.cards import card_for
from schemas.gpmpc import GPMPCPolicySpec
from schemas.messages import TrialRecord
from schemas.robots import RobotCard
from workers.monitoring.curves import percentiles
from workers.monitoring.success import has_step_test, trial_success
from workers.recording import read_trial_mcap

#: The percentiles of the time per control step the report gives.
PERCENTILES = (50, 95, 99)


@dataclass(frozen=True)
class TrialScore:
    """One finished trial's success by both criteria.

    Attributes:
        index: The trial.
        lab: Success by the lab's criterion (the trial result's ``success``).
        paper: Success by the paper's (any ``window`` consecutive steps), ``None`` where the task has no
            per-step success test (e.g. the biped's progress test).
        violated: Whether it hit a hard constraint (the wall).
        window: The success test's number of steps (0 when there is none).
    """

    index: int
    lab: bool
    paper: bool | None
    violated: bool
    window: int = 0


@dataclass
class TrialScores:
    """What :func:`score_trials` read: each finished trial's score and the GP-MPC trials' step scalars; the robot's
    card and model hash as the first file that has a card recorded them; the earliest and latest wall-clock
    starts of the trials (ns since the epoch; ``None``: no file says, all written before wall-clock log times)."""

    scores: list[TrialScore] = field(default_factory=list)
    step_ms: dict[str, list[float]] = field(default_factory=lambda: {name: [] for name in STEP_MS})
    card: RobotCard | None = None
    model_sha256: str | None = None
    first_ns: int | None = None
    last_ns: int | None = None


def score_trials(trials: Sequence[TrialRecord], fetch: Callable[[int], bytes]) -> TrialScores:
    """Score every finished trial (its file read through ``fetch``) and gather the GP-MPC trials' step times."""
    out = TrialScores()
    for t in sorted(trials, key=lambda t: t.index):
        if t.state != "done" or t.result is None:
            continue
        recorded = read_trial_mcap(fetch(t.index))
        info, traj = recorded.info, recorded.trajectory
        if out.card is None and recorded.card is not None:
            out.card, out.model_sha256 = recorded.card, recorded.model_sha256
        if (start := recorded.wall_start_ns) is not None:
            out.first_ns = start if out.first_ns is None else min(out.first_ns, start)
            out.last_ns = start if out.last_ns is None else max(out.last_ns, start)
        paper: bool | None = None
        window = 0
        if info is not None and recorded.record == "steps":  # a summary file has no steps to test the paper's way
            card = recorded.card or card_for(info.robot)  # the card the trial ran with (older files: the package's)
            if has_step_test(card, info.task.name):
                test = card.task(info.task.name).success
                window = int(getattr(test, "steps", 0))
                paper = trial_success(card, info.task.name, traj.states[1:], "paper", violated=t.result.violated,
                                      failed=t.result.failure_reason is not None)
        out.scores.append(TrialScore(t.index, bool(t.result.success), paper, bool(t.result.violated), window))
        if isinstance(t.spec.policy, GPMPCPolicySpec) and traj.step_info:
            for name in STEP_MS:
                values = [s.get(name) for s in traj.step_info]
                out.step_ms[name] += [float(v) for v in values if isinstance(v, int | float) and np.isfinite(v)]
    return out


def robot_markdown(scored: TrialScores) -> list[str]:
    """The summary's lines on the robot the trial files recorded (card, model hash) and when the trials ran."""
    lines: list[str] = []
    if scored.card is not None:
        c = scored.card
        sha = f"; model sha256 {scored.model_sha256}" if scored.model_sha256 else ""
        lines.append(f"- **robot card** (recorded): {c.name}, states {', '.join(c.state_names)}; actions "
                     f"{', '.join(c.action_names)}; dt {c.dt:g} s{sha}")
    if scored.first_ns is not None and scored.last_ns is not None:
        def day(ns: int) -> str:
            return time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(ns / 1e9))
        lines.append(f"- **ran**: trials started {day(scored.first_ns)} to {day(scored.last_ns)} (wall clock)")
    return lines


def step_time_stats(step_ms: dict[str, list[float]]) -> dict[str, dict[str, float]]:
    """``{scalar: {"n", "p50", "p95", "p99", "max"}}`` (ms) of the step scalars that have values, by nearest
    rank as the benchmark reports them (:func:`workers.monitoring.curves.percentiles`)."""
    out: dict[str, dict[str, float]] = {}
    for name, values in step_ms.items():
        stats = percentiles(values, PERCENTILES)
        if stats is not None:
            out[name] = stats
    return out


def success_figure(scores: Sequence[TrialScore]) -> Figure:
    """Per trial, success (1, green) or not (0, open) by the lab's criterion and, below, by the paper's;
    violations marked (red)."""
    window = max((s.window for s in scores), default=0)
    rows = [("lab", f"lab: the last {window or 'n'} steps (the trial result)", [s.lab for s in scores], scores)]
    with_paper = [s for s in scores if s.paper is not None]
    if with_paper:
        rows.append(("paper", f"paper: any {window} consecutive steps", [bool(s.paper) for s in with_paper],
                     with_paper))
    fig = Figure(figsize=(7, 1.9 * len(rows) + 0.6), dpi=110, layout="constrained")
    axes = fig.subplots(len(rows), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (label, title, wins, which) in zip(axes, rows, strict=True):
        x = [s.index for s in which]
        y = [1.0 if w else 0.0 for w in wins]
        ax.plot(x, y, "o", color="tab:gray", markerfacecolor="none", markersize=8,
                label=f"{label}: each trial")
        ax.plot([i for i, w in zip(x, wins, strict=True) if w], [1.0] * sum(wins), "o", color="tab:green",
                markersize=8, label=f"{label}: success ({sum(wins)} of {len(wins)})")
        hits = [s.index for s in which if s.violated]
        if hits:
            ax.plot(hits, [0.0] * len(hits), "v", color="tab:red", markersize=8, label=f"violation ({len(hits)})")
        ax.set(title=f"success per trial, {title}", ylim=(-0.25, 1.25), yticks=[0, 1], yticklabels=["no", "yes"])
        ax.grid(alpha=0.3)
        ax.legend(loc="center right", fontsize=7)
    axes[-1].set_xlabel("trial")
    axes[-1].xaxis.set_major_locator(MaxNLocator(integer=True))
    return fig


def success_markdown(scores: Sequence[TrialScore], stats: dict[str, dict[str, float]]) -> list[str]:
    """The summary's lines on success by both criteria and, for GP-MPC, the time per control step."""
    window = max((s.window for s in scores), default=0)
    lab = sum(s.lab for s in scores)
    lines = [f"- **success per trial**: {lab} of {len(scores)} by the lab's criterion (the last {window or 'n'} "
             f"steps)"]
    paper = [s for s in scores if s.paper is not None]
    if paper:
        lines[0] += f", {sum(bool(s.paper) for s in paper)} of {len(paper)} by the paper's (any {window} consecutive)"
    if stats:
        lines += ["", "| GP-MPC per control step | steps | p50 (ms) | p95 (ms) | p99 (ms) | max (ms) |",
                  "|---|---:|---:|---:|---:|---:|"]
        for name, s in stats.items():
            lines.append(f"| {name} | {int(s['n'])} | {s['p50']:.1f} | {s['p95']:.1f} | {s['p99']:.1f} | "
                         f"{s['max']:.1f} |")
    return lines
