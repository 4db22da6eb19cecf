"""Lines a person reads in a terminal: experiment status, progress, trials, workers, models (CLI and demo).

Where it sits: the client side of step 6 of the loop. ``gplab status/trials/workers/models/watch`` and the
demo of :mod:`orchestrator.launcher` print what these functions format from the messages the SDK
returns; :func:`watch` follows one experiment's progress events until it ends.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

from orchestrator.client.sdk import Lab
from schemas import keys
from schemas.messages import ExperimentStatus, NamedModel, ProgressEvent, TrialRecord, WorkerStatus
from schemas.specs import format_overrides

#: Event kinds that get a line of their own (the others only redraw the progress bar on a terminal).
LINE_EVENTS = ("trial_done", "trial_failed", "proposal", "requeued", "finished")


def format_status(s: ExperimentStatus) -> str:
    """One line: id, state, algorithm, robot, trial counts, best cost, (when ended) the reason, and who submitted
    it when that was a named identity."""
    best = "-" if s.best_cost is None else f"{s.best_cost:.3f} (trial {s.best_trial})"
    return (f"{s.experiment_id:<36} {s.state:<9} {s.algorithm:<6} {s.robot:<9} "
            f"{s.trials_done}/{s.max_trials} done, {s.trials_running} running, {s.trials_failed} failed; "
            f"best {best}" + (f"; {s.reason}" if s.reason and s.state != "running" else "")
            + (f"; by {s.owner}" if s.owner not in (None, keys.ANONYMOUS) else ""))


def progress_line(ev: ProgressEvent, best: float | None, width: int = 30) -> str:
    """``[####....] done/max best B  message [expected cost before -> after]``."""
    frac = ev.trials_done / ev.max_trials if ev.max_trials else 0.0
    bar = "#" * int(frac * width) + "." * (width - int(frac * width))
    b = "-" if best is None else f"{best:.3f}"
    expected = ""
    if ev.expected_cost_before is not None and ev.expected_cost_after is not None:
        expected = f" [expected cost {ev.expected_cost_before:.2f} -> {ev.expected_cost_after:.2f}]"
    return f"[{bar}] {ev.trials_done}/{ev.max_trials} best {b}  {ev.message}{expected}"


def format_trial(t: TrialRecord) -> str:
    """One line per trial: index, state, iteration, policy kind, robot variant and what it overrides (a trial
    of an experiment with ``robot_variants``), cost, success, violation, failure reason."""
    cost = "-" if t.result is None else f"{t.result.total_cost:.3f}"
    ok = "" if t.result is None else (" success" if t.result.success else "")
    if t.result is not None and t.result.violated:
        ok += f" VIOLATED at step {t.result.violation_step}"
    variant = ""
    if t.spec.variant is not None:
        variant = f"variant {t.spec.variant} ({format_overrides(t.variant_overrides or {})}) "
    return (f"{t.index:>4} {t.state:<9} it {t.spec.iteration:<3} {t.spec.policy.kind:<7} {variant}cost {cost}{ok}"
            + (f"  ({t.failure_reason})" if t.failure_reason else ""))


MODEL_COLUMNS = ("name", "experiment", "iteration", "robot", "algorithm", "size", "updated")


def format_models(models: list[NamedModel]) -> list[str]:
    """A table of the named models: a header, then one row each (``-``: no artifact shipped yet)."""
    rows = [MODEL_COLUMNS]
    for m in models:
        updated = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(m.updated_at))
        rows.append((m.name, m.experiment_id, "-" if m.iteration is None else str(m.iteration), m.robot,
                     m.algorithm, "-" if m.size is None else f"{m.size} B", updated))
    widths = [max(len(r[i]) for r in rows) for i in range(len(MODEL_COLUMNS))]
    return ["  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)).rstrip() for r in rows]


def format_worker(w: WorkerStatus) -> str:
    """One line per worker or learner: id, role, robot, busy / idle / gone, jobs done."""
    d = w.descriptor
    state = ("busy" if w.busy else "idle") if w.alive else "gone"
    return f"{d.worker_id:<40} {d.role:<8} {d.robot or '-':<9} {state:<5} jobs {w.jobs_done}"


def watch(lab: Lab, experiment_id: str, out: TextIO = sys.stdout) -> ExperimentStatus:
    """Follow an experiment until it ends and return its final status: on a terminal one live panel
    (:class:`orchestrator.client.live.LiveView`: progress, expected and real cost, workers), elsewhere one
    progress line per event."""
    from orchestrator.client.live import LiveView, follow

    exp = lab.experiment(experiment_id)
    st = exp.status()
    out.write(format_status(st) + "\n")
    view = LiveView(st, lab.workers if out.isatty() else None)

    def line(ev: ProgressEvent) -> None:
        out.write(progress_line(ev, view.best) + "\n")
        out.flush()

    final = follow(exp.wait, view, out, line)
    out.write(format_status(final) + "\n")
    return final
