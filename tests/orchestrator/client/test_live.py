"""The live terminal display: what a person sees while an experiment runs, and the plain lines elsewhere."""

from __future__ import annotations

import io
from typing import Any

from rich.console import Console

from orchestrator.client.live import LiveView, follow
from schemas.messages import ExperimentStatus, ProgressEvent, WorkerDescriptor, WorkerStatus

STATUS = ExperimentStatus(experiment_id="pilco-0001-abc", name="pilco", state="running", robot="cartpole",
                          algorithm="pilco", trials_done=0, trials_failed=0, trials_running=0, trials_queued=1,
                          max_trials=15, iteration=0, created_at=0.0)


def event(kind: str, **kw: Any) -> ProgressEvent:
    return ProgressEvent(experiment_id=STATUS.experiment_id, kind=kind, time=0.0, max_trials=15,  # type: ignore[arg-type]
                         **({"trials_done": 0} | kw))


def workers() -> list[WorkerStatus]:
    return [WorkerStatus(descriptor=WorkerDescriptor(worker_id="cartpole-1", role="sim", robot="cartpole"),
                         alive=True, busy=True, leases=1, last_seen=0.0, jobs_done=3),
            WorkerStatus(descriptor=WorkerDescriptor(worker_id="learner-1", role="learner"), alive=False, busy=False,
                         leases=0, last_seen=0.0, jobs_done=2)]


def text_of(view: LiveView) -> str:
    console = Console(record=True, width=110, file=io.StringIO())
    console.print(view)
    return console.export_text()


def test_the_panel_shows_progress_the_learners_step_and_the_workers() -> None:
    calls: list[float] = []
    now = [0.0]

    def ask() -> list[WorkerStatus]:
        calls.append(now[0])
        return workers()

    view = LiveView(STATUS, ask, workers_every_s=2.0, clock=lambda: now[0])
    view.on_event(event("proposal", message="pilco: J 30.0 -> 26.7 (iteration 1, n=30)",
                        expected_cost_before=29.95, expected_cost_after=26.69, trials_done=1, best_cost=30.0))
    now[0] = 1.0
    view.on_event(event("trial_done", trial_index=1, total_cost=23.293, trials_done=2, best_cost=23.293))
    text = text_of(view)
    assert "pilco-0001-abc" in text and "pilco on cartpole" in text and "2/15 trials" in text
    assert "best 23.293" in text and "29.95 -> 26.69" in text and "23.293" in text.split("real cost")[1]
    assert "pilco: J 30.0 -> 26.7" in text and "trial 1 done: cost 23.29" in text
    cells = [line.strip("│ ").split() for line in text.splitlines()]
    rows = {c[0]: c[1:] for c in cells if c and c[0] in ("cartpole-1", "learner-1")}
    assert rows == {"cartpole-1": ["sim", "cartpole", "busy", "3"], "learner-1": ["learner", "-", "gone", "2"]}
    assert calls == [0.0]  # asked once at the start, not again within 2 s
    now[0] = 2.5
    view.on_event(event("trial_started", trials_done=2))
    assert calls == [0.0, 2.5]
    # a new proposal starts a new iteration: its trials' real costs start over
    view.on_event(event("proposal", message="next", expected_cost_before=20.0, expected_cost_after=15.0,
                        trials_done=2))
    assert "waiting for its trials" in text_of(view) and "20.00 -> 15.00" in text_of(view)


def test_an_unreachable_worker_list_keeps_the_last_one() -> None:
    answers: list[Any] = [workers(), RuntimeError("bus down")]

    def ask() -> list[WorkerStatus]:
        a = answers.pop(0)
        if isinstance(a, Exception):
            raise a
        return a  # type: ignore[no-any-return]

    view = LiveView(STATUS, ask, workers_every_s=0.0)
    view.refresh_workers()
    assert "cartpole-1" in text_of(view)


class Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def fake_wait(events: list[ProgressEvent]) -> Any:
    def wait(on_event: Any, **_: Any) -> ExperimentStatus:
        for ev in events:
            on_event(ev)
        return STATUS.model_copy(update={"state": "done", "trials_done": 2})
    return wait


def test_follow_draws_a_panel_on_a_terminal_and_lines_elsewhere() -> None:
    evs = [event("proposal", message="gpmpc: GP on n=30", expected_cost_after=12.5, trials_done=1),
           event("trial_done", trial_index=1, total_cost=9.0, trials_done=2, success=True)]
    lines: list[str] = []
    out = io.StringIO()
    final = follow(fake_wait(evs), LiveView(STATUS), out, lambda ev: lines.append(ev.kind))
    assert final.state == "done" and lines == ["proposal", "trial_done"] and out.getvalue() == ""
    tty = Tty()
    lines.clear()
    follow(fake_wait(evs), LiveView(STATUS), tty, lambda ev: lines.append(ev.kind))
    drawn = tty.getvalue()
    assert lines == [] and "trial 1 done: cost 9.00 (success)" in drawn and "- -> 12.50" in drawn
    lines.clear()
    follow(fake_wait(evs), LiveView(STATUS), Tty(), lambda ev: lines.append(ev.kind), live=False)
    assert lines == ["proposal", "trial_done"]  # --verbose: the logs share the terminal, so plain lines
