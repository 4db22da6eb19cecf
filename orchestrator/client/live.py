"""One live terminal display of an experiment (rich): progress, the learner's latest step, the workers.

Where it sits: the client side of step 6 of the loop. ``gplab watch``, ``gplab submit --wait`` and
``gplab demo`` hand each progress event to :meth:`LiveView.on_event` while the experiment runs; on a
terminal a :class:`rich.live.Live` redraws one panel in place of scrolling lines:

* the experiment, its algorithm and robot, a progress bar of trials done, the best cost so far;
* the current iteration: the learner's expected cost before and after its optimisation and the real cost
  of the trials that followed (the number a person compares);
* the workers and learners (busy / idle / gone, jobs done), refreshed at most every ``workers_every_s``;
* the last few events (proposals, trials, requeues).

Where the output is not a terminal (a log file, CI) the same events print as the plain lines of
:func:`orchestrator.client.console.progress_line`, one per event. The processes' own logs never reach
this display: the demo writes them to ``<data-dir>/logs/`` (``--verbose`` sends them to the terminal).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from typing import Any, TextIO

from rich.console import Console, Group
from rich.live import Live
from rich.panel import Panel
from rich.progress_bar import ProgressBar
from rich.table import Table
from rich.text import Text

from schemas.messages import ExperimentStatus, ProgressEvent, WorkerStatus

#: Events shown in the panel's log.
RECENT = 6


class LiveView:
    """The live state of one experiment as a rich renderable, updated from progress events.

    Args:
        status: The experiment's status when watching starts.
        workers: ``() -> list[WorkerStatus]`` (``Lab.workers``), called at most every ``workers_every_s``.
        workers_every_s: Seconds between worker refreshes.
        clock: Time source (tests).
    """

    def __init__(self, status: ExperimentStatus, workers: Callable[[], list[WorkerStatus]] | None = None,
                 workers_every_s: float = 2.0, clock: Callable[[], float] = time.monotonic) -> None:
        self.status = status
        self.done, self.total, self.best = status.trials_done, status.max_trials, status.best_cost
        self.state = status.state
        self.expected: tuple[float, float] | None = None
        self.iteration_costs: list[float] = []
        self.message = ""
        self.recent: deque[str] = deque(maxlen=RECENT)
        self._workers_fn, self._every, self._clock = workers, workers_every_s, clock
        self._workers: list[WorkerStatus] = []
        self._workers_at = -float("inf")
        self.refresh_workers()

    def refresh_workers(self, force: bool = False) -> None:
        """Ask for the workers again when ``workers_every_s`` has passed (a failed ask keeps the last list)."""
        now = self._clock()
        if self._workers_fn is None or (not force and now - self._workers_at < self._every):
            return
        self._workers_at = now
        try:
            self._workers = list(self._workers_fn())
        except Exception:  # the bus may be briefly unavailable; the display keeps what it had
            return

    def on_event(self, ev: ProgressEvent) -> None:
        """Fold one progress event into the display."""
        self.done, self.total, self.state = ev.trials_done, ev.max_trials, ev.state
        if ev.best_cost is not None:
            self.best = ev.best_cost
        if ev.kind == "proposal":
            self.message = ev.message
            self.iteration_costs = []
            if ev.expected_cost_before is not None and ev.expected_cost_after is not None:
                self.expected = (ev.expected_cost_before, ev.expected_cost_after)
            elif ev.expected_cost_after is not None:
                self.expected = (float("nan"), ev.expected_cost_after)
        if ev.kind == "trial_done" and ev.total_cost is not None:
            self.iteration_costs.append(ev.total_cost)
        if ev.kind in ("trial_done", "trial_failed", "proposal", "requeued", "finished"):
            self.recent.append(event_line(ev))
        self.refresh_workers()

    def __rich__(self) -> Panel:
        s = self.status
        head = Text.assemble((s.experiment_id, "bold"), f"  {s.algorithm} on {s.robot}  ",
                             (self.state, _tone(self.state)))
        bar = Table.grid(padding=(0, 1))
        bar.add_row(ProgressBar(total=max(self.total, 1), completed=self.done, width=40),
                    Text(f"{self.done}/{self.total} trials"),
                    Text(f"best {'-' if self.best is None else f'{self.best:.3f}'}", style="bold"))
        step = Table.grid(padding=(0, 2))
        expected = "-" if self.expected is None else f"{_num(self.expected[0])} -> {_num(self.expected[1])}"
        real = ", ".join(f"{c:.3f}" for c in self.iteration_costs[-4:]) or "waiting for its trials"
        step.add_row(Text("expected cost", style="dim"), Text(expected))
        step.add_row(Text("real cost", style="dim"), Text(real))
        if self.message:
            step.add_row(Text("learner", style="dim"), Text(self.message, overflow="ellipsis", no_wrap=True))
        workers = Table("worker", "role", "robot", "state", "jobs", box=None, pad_edge=False, header_style="dim")
        for w in self._workers:
            d = w.descriptor
            state = ("busy" if w.busy else "idle") if w.alive else "gone"
            workers.add_row(d.worker_id, d.role, d.robot or "-", Text(state, style=_tone(state)), str(w.jobs_done))
        recent = Text("\n".join(self.recent) or "no events yet", style="dim")
        return Panel(Group(head, bar, Text(""), step, Text(""), workers, Text(""), recent), title="gplab",
                     border_style="blue")


def event_line(ev: ProgressEvent) -> str:
    """One short line per event for the panel's log."""
    if ev.kind == "trial_done":
        what = f"trial {ev.trial_index} done: cost {_num(ev.total_cost)}" + (" (success)" if ev.success else "")
    elif ev.kind == "trial_failed":
        what = f"trial {ev.trial_index} failed: {ev.message}"
    elif ev.kind == "requeued":
        what = f"trial {ev.trial_index} requeued: {ev.message}"
    elif ev.kind == "finished":
        what = f"finished ({ev.state}): {ev.message}"
    else:
        what = ev.message
    return time.strftime("%H:%M:%S ", time.localtime(ev.time)) + what


def follow(wait: Callable[..., ExperimentStatus], view: LiveView, out: TextIO,
           on_line: Callable[[ProgressEvent], None], extra: Callable[[ProgressEvent], Any] | None = None,
           live: bool = True, **wait_args: Any) -> ExperimentStatus:
    """Run ``wait(on_event=...)`` with the live panel on a terminal, or ``on_line`` per event elsewhere.

    Args:
        wait: ``Experiment.wait``; view: the display; out: where to draw; on_line: the plain-line printer.
        extra: also called with every event (e.g. to raise ``KeyboardInterrupt`` on a stop request).
        live: ``False`` prints lines even on a terminal (the demo's ``--verbose``, whose logs share it).
    """
    if not (live and out.isatty()):
        def plain(ev: ProgressEvent) -> None:
            if extra is not None:
                extra(ev)
            view.on_event(ev)
            on_line(ev)
        return wait(on_event=plain, **wait_args)
    console = Console(file=out)
    with Live(view, console=console, refresh_per_second=4, transient=False) as panel:
        def draw(ev: ProgressEvent) -> None:
            if extra is not None:
                extra(ev)
            view.on_event(ev)
            panel.refresh()
        final = wait(on_event=draw, **wait_args)
        view.refresh_workers(force=True)
        panel.refresh()
    return final


def _num(v: float | None) -> str:
    return "-" if v is None or v != v else f"{v:.2f}"


def _tone(state: str) -> str:
    return {"running": "yellow", "busy": "yellow", "done": "green", "idle": "green", "failed": "red",
            "gone": "red", "cancelled": "red"}.get(state, "")
