"""The lab view: what the orchestrator logs to each experiment's Rerun recording (step 6 of the loop).

Where it sits: the daemon's engine thread calls :meth:`Telemetry.on_event` for every progress event
it publishes after a commit and :meth:`Telemetry.tick` once per loop turn, handing over the engine as
an :class:`EngineView` (what is read of it: the running specs, the census, the stored trials; this
layer imports nothing of the daemon side). Both only append to
in-memory buffers; at most every ``flush_s`` seconds per experiment the buffered rows go to the
process's :class:`~orchestrator.telemetry.monitor.Monitor` as one operation (columns, not rows), so the engine's
latency does not depend on Rerun. Logged (see :mod:`orchestrator.telemetry.blueprint`):

* cost, success and best-so-far per trial as series on the ``trial`` timeline;
* the same as static bar charts (``trials/bars/*``: real cost, the successful trials' cost, the cost the
  learner predicted for the trial, best so far), which read the same on every timeline;
* the lab's running experiments and busy/idle workers (series on ``trial`` and a one-line document);
* the progress messages (all but ``trial_done``, whose content is in the series), on ``trial`` and at
  ``sim_time`` 0, so the events view is full on both timelines;
* the default blueprint on submit.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import rerun as rr

from orchestrator.telemetry.blueprint import (
    EVENTS,
    LAB,
    LAB_STATUS,
    SIM_TIME,
    TRIAL,
    TRIALS,
    bars_path,
    default_blueprint,
)
from orchestrator.telemetry.monitor import APPLICATION_ID, Monitor
from schemas.messages import ProgressEvent, TrialRecord
from schemas.specs import ExperimentSpec

#: Progress messages kept per flush (the rest are counted, not logged).
MAX_TEXTS = 200


@dataclass(frozen=True)
class LabStatus:
    """The lab at one moment, from the engine's in-memory index."""

    experiments_running: int
    workers_busy: int
    workers_idle: int


class _Count(Protocol):
    @property
    def busy(self) -> int: ...

    @property
    def idle(self) -> int: ...


class _Census(Protocol):
    def count(self, role: str = "sim", robot: str | None = None) -> _Count: ...


class _Index(Protocol):
    @property
    def specs(self) -> Mapping[str, tuple[ExperimentSpec, int]]: ...


class EngineView(Protocol):
    """What the lab view reads of the daemon's engine (:class:`orchestrator.server.engine.Engine` is one)."""

    @property
    def index(self) -> _Index: ...

    def census(self) -> _Census: ...

    def trial_records(self, exp_id: str) -> Sequence[TrialRecord]: ...


def lab_status(engine: EngineView) -> LabStatus:
    """Running experiments and busy / idle sim workers (alive ones), without touching the database."""
    sims = engine.census().count("sim")
    return LabStatus(len(engine.index.specs), sims.busy, sims.idle)


@dataclass
class _Buffer:
    """Rows of one experiment waiting for the next flush."""

    trials: list[int] = field(default_factory=list)
    costs: list[float] = field(default_factory=list)
    success: list[float] = field(default_factory=list)
    best: list[float] = field(default_factory=list)
    texts: list[tuple[int | None, str, str]] = field(default_factory=list)
    skipped_texts: int = 0
    bars: dict[int, float] = field(default_factory=dict)
    succeeded: set[int] = field(default_factory=set)
    expected: dict[int, float] = field(default_factory=dict)
    last_trial: int = 0
    dirty: bool = False
    last_flush: float = 0.0


def _stored_costs(engine: EngineView, exp_id: str) -> tuple[dict[int, float], set[int]]:
    """Total costs of the experiment's finished trials and the successful ones, from the database (once per
    experiment)."""
    try:
        done = [t for t in engine.trial_records(exp_id) if t.state == "done" and t.result is not None]
        return {t.index: t.result.total_cost for t in done if t.result}, {t.index for t in done
                                                                          if t.result and t.result.success}
    except Exception:  # best effort, like everything here
        return {}, set()


def _style(rec: rr.RecordingStream) -> None:
    rec.log(f"{TRIALS}/cost", rr.SeriesLines(colors=[[31, 119, 180]], names=["total cost"]), static=True)
    rec.log(f"{TRIALS}/success", rr.SeriesPoints(colors=[[44, 160, 44]], names=["success"]), static=True)
    rec.log(f"{TRIALS}/best_so_far", rr.SeriesLines(colors=[[214, 39, 40]], names=["best so far"]), static=True)
    rec.log(LAB_STATUS, rr.TextDocument("waiting for the first trial", media_type="text/markdown"), static=True)
    for name in ("experiments_running", "workers_busy", "workers_idle"):
        rec.log(f"{LAB}/{name}", rr.SeriesLines(names=[name.replace("_", " ")]), static=True)


class Telemetry:
    """Buffers the orchestrator's per-experiment data and hands it to the monitor in batches.

    Args:
        monitor: The orchestrator's sinks.
        flush_s: Longest time a row waits before it is handed over. One second keeps the viewer live
            for people and costs the engine little: at 0.25 s, 2 closed-loop workers completing
            ~1000 trivial trials/s saw a p99 trial latency of 4.3-5.3 ms, at 1 s 3.9-4.8 ms
            (``benchmarks/dispatch.py``, 3 alternating runs each).
    """

    def __init__(self, monitor: Monitor, flush_s: float = 1.0) -> None:
        self.monitor = monitor
        self.flush_s = flush_s
        self._buffers: dict[str, _Buffer] = {}

    def on_event(self, ev: ProgressEvent, engine: EngineView) -> None:
        """Record one published progress event (engine thread; cheap)."""
        buf = self._buffers.get(ev.experiment_id)
        if buf is None:
            buf = self._buffers[ev.experiment_id] = _Buffer()
            spec = engine.index.specs.get(ev.experiment_id)
            self._start(ev.experiment_id, spec[0] if spec else None)
            if ev.kind != "submitted":  # resumed after a restart: the bar chart starts from the stored trials
                costs, succeeded = _stored_costs(engine, ev.experiment_id)
                buf.bars.update(costs)
                buf.succeeded |= succeeded
        if ev.kind == "trial_done" and ev.trial_index is not None and ev.total_cost is not None:
            buf.trials.append(ev.trial_index)
            buf.costs.append(ev.total_cost)
            buf.success.append(1.0 if ev.success else 0.0)
            buf.best.append(ev.best_cost if ev.best_cost is not None else ev.total_cost)
            buf.bars[ev.trial_index] = ev.total_cost
            if ev.success:
                buf.succeeded.add(ev.trial_index)
        if ev.kind == "proposal" and ev.trial_index is not None and ev.expected_cost_after is not None:
            buf.expected[ev.trial_index] = ev.expected_cost_after
        if ev.trial_index is not None:
            buf.last_trial = max(buf.last_trial, ev.trial_index)
        if ev.kind == "trial_done":
            pass  # its cost and success are the trials/* series; a line per trial would only repeat them
        elif len(buf.texts) < MAX_TEXTS:
            level = "WARN" if ev.kind in ("trial_failed", "requeued") else "INFO"
            buf.texts.append((ev.trial_index, level, f"{ev.kind}: {ev.message}"))
        else:
            buf.skipped_texts += 1
        buf.dirty = True
        if ev.kind == "finished":
            self._flush(ev.experiment_id, buf, lab_status(engine))
            self.monitor.close_experiment(ev.experiment_id)
            del self._buffers[ev.experiment_id]

    def tick(self, engine: EngineView, now: float | None = None) -> None:
        """Hand over the rows of experiments whose oldest unsent row is older than ``flush_s``."""
        if not self._buffers:
            return
        now = time.monotonic() if now is None else now
        status: LabStatus | None = None
        for exp_id, buf in self._buffers.items():
            if buf.dirty and now - buf.last_flush >= self.flush_s:
                status = status or lab_status(engine)
                self._flush(exp_id, buf, status, now)

    def close(self) -> None:
        """Finalise every recording of this process (bounded in time)."""
        self.monitor.close()

    # ------------------------------------------------------------------ internals
    def _start(self, exp_id: str, spec: ExperimentSpec | None) -> None:
        blueprint = default_blueprint(spec) if spec is not None else None

        def op(rec: rr.RecordingStream) -> None:
            if blueprint is not None:
                rec.send_blueprint(blueprint, make_active=True, make_default=True)
            _style(rec)

        self.monitor.log(exp_id, op)

    def _flush(self, exp_id: str, buf: _Buffer, status: LabStatus, now: float | None = None) -> None:
        self.monitor.log(exp_id, _flush_op(buf, status))
        buf.trials, buf.costs, buf.success, buf.best, buf.texts = [], [], [], [], []
        buf.skipped_texts, buf.dirty = 0, False
        buf.last_flush = time.monotonic() if now is None else now


def warm_up() -> float:
    """Run each kind of operation the orchestrator logs once, on a throwaway in-memory stream.

    Rerun's Python SDK initialises its converters on first use (about 50 ms for the first bar chart
    and the first column batch, with the GIL held), which would otherwise stall the engine's first
    trials. The daemon calls this before it serves.

    Returns:
        The size (bytes) of the recording it made and dropped.
    """
    rec = rr.RecordingStream(APPLICATION_ID, recording_id="gplab-warm-up")
    memory = rec.memory_recording()
    buf = _Buffer(trials=[0, 1], costs=[1.0, 0.5], success=[0.0, 1.0], best=[1.0, 0.5],
                  texts=[(None, "INFO", "warm-up"), (1, "WARN", "warm-up")], skipped_texts=1, bars={0: 1.0, 1: 0.5})
    _style(rec)
    _flush_op(buf, LabStatus(1, 1, 0))(rec)
    rec.flush()
    size = len(memory.drain_as_bytes())  # read back, so that nothing is reported as dropped
    rec.disconnect()
    return size


def _bar_values(values: dict[int, float], length: int) -> np.ndarray:
    """A bar per trial index ``0 .. length - 1``: NaN where ``values`` has none (no bar is drawn there)."""
    out = np.full(length, np.nan)
    for i, v in values.items():
        if 0 <= i < length:
            out[i] = v
    return out


#: Bar colours: real cost, successful trials (drawn over it), the learner's prediction, best so far.
BAR_COLORS = {"real_cost": (31, 119, 180), "successful": (44, 160, 44), "predicted": (170, 170, 170),
              "best_so_far": (214, 39, 40)}


def _flush_op(buf: _Buffer, status: LabStatus) -> Callable[[rr.RecordingStream], None]:
    """The operation that logs ``buf``'s rows (built on the engine thread, run on a sink thread)."""
    trials = np.asarray(buf.trials, dtype=np.int64)
    cols = {"cost": np.asarray(buf.costs), "success": np.asarray(buf.success), "best_so_far": np.asarray(buf.best)}
    length = max([*buf.bars, *buf.expected], default=-1) + 1
    bars: dict[str, np.ndarray] = {}
    if length:
        cost = _bar_values(buf.bars, length)
        best = np.fmin.accumulate(np.where(np.isnan(cost), np.inf, cost))
        bars = {"real_cost": cost,
                "successful": np.where([i in buf.succeeded for i in range(length)], cost, np.nan),
                "predicted": _bar_values(buf.expected, length), "best_so_far": np.where(np.isinf(best), np.nan, best)}
    texts, skipped, last = list(buf.texts), buf.skipped_texts, buf.last_trial
    done = len(buf.bars)
    lab_line = (f"**{status.experiments_running}** experiment(s) running · sim workers **{status.workers_busy}** "
                f"busy, **{status.workers_idle}** idle · this experiment: {done} trial(s) done, "
                f"{len(buf.succeeded)} successful")

    def op(rec: rr.RecordingStream) -> None:
        if len(trials):
            index = [rr.TimeColumn(TRIAL, sequence=trials)]
            for name, values in cols.items():
                rec.send_columns(f"{TRIALS}/{name}", indexes=index, columns=rr.Scalars.columns(scalars=values))
        # a trial's bars: real cost left of the index, the prediction right of it, success drawn over the real one
        x = np.arange(length, dtype=np.float64)
        for name, values in bars.items():
            at, width = (x + 0.2, 0.4) if name == "predicted" else (x - 0.2, 0.4) if name != "best_so_far" else (x, 0.8)
            rec.log(bars_path(name), rr.BarChart(values, abscissa=at, widths=np.full(length, width),
                                                 color=BAR_COLORS[name]), static=True)
        rec.log(LAB_STATUS, rr.TextDocument(lab_line, media_type="text/markdown"), static=True)
        rec.set_time(TRIAL, sequence=last)
        rec.log(f"{LAB}/experiments_running", rr.Scalars(float(status.experiments_running)))
        rec.log(f"{LAB}/workers_busy", rr.Scalars(float(status.workers_busy)))
        rec.log(f"{LAB}/workers_idle", rr.Scalars(float(status.workers_idle)))
        for trial, level, text in texts:
            rec.set_time(TRIAL, sequence=last if trial is None else trial)
            rec.set_time(SIM_TIME, duration=0.0)
            rec.log(EVENTS, rr.TextLog(text, level=level))
        if skipped:
            rec.log(EVENTS, rr.TextLog(f"({skipped} progress message(s) not logged)", level="DEBUG"))

    return op
