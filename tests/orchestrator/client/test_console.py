"""Terminal lines: status, progress, trials and workers read at a glance."""

from __future__ import annotations

import io

from orchestrator.client.console import (
    format_models,
    format_status,
    format_trial,
    format_worker,
    progress_line,
    watch,
)
from schemas.messages import WorkerDescriptor, WorkerStatus
from schemas.specs import RandomPolicySpec, TrialSpec
from tests.helpers.stub import EXP, event, named, status, trial


def test_status_line_shows_counts_best_and_the_reason_once_ended() -> None:
    running = status().model_copy(update={"best_cost": 1.23456, "best_trial": 2, "reason": "ignored while running"})
    line = format_status(running)
    assert line.startswith(EXP) and "running" in line and "0/4 done" in line and "best 1.235 (trial 2)" in line
    assert "ignored" not in line
    ended = status("done", 4).model_copy(update={"reason": "trial budget of 4 spent"})
    assert format_status(ended).endswith("best -; trial budget of 4 spent")


def test_progress_line_bar_and_expected_costs() -> None:
    ev = event("proposal", 2, message="pilco: J 30.0 -> 26.7", expected_cost_before=29.95, expected_cost_after=26.69)
    line = progress_line(ev, 9.8765, width=10)
    assert line == "[#####.....] 2/4 best 9.877  pilco: J 30.0 -> 26.7 [expected cost 29.95 -> 26.69]"
    assert progress_line(event("submitted", 0, message="go"), None, width=4) == "[....] 0/4 best -  go"


def test_trial_and_worker_lines() -> None:
    assert format_trial(trial(3, 2.5)) == "   3 done      it 0   random  cost 2.500"
    failed = trial(4, None, "failed").model_copy(update={"failure_reason": "lease expired"})
    assert format_trial(failed).endswith("cost -  (lease expired)")
    w = WorkerStatus(descriptor=WorkerDescriptor(worker_id="cartpole-1", role="sim", robot="cartpole"), alive=True,
                     busy=True, leases=1, last_seen=0.0, jobs_done=7)
    assert format_worker(w).split() == ["cartpole-1", "sim", "cartpole", "busy", "jobs", "7"]
    gone = w.model_copy(update={"alive": False})
    assert format_worker(gone).split()[3] == "gone"


def test_a_trial_of_a_variant_shows_it_and_what_it_overrides() -> None:
    t = trial(2, 1.25).model_copy(update={"spec": TrialSpec(policy=RandomPolicySpec(), seed=0, variant=1),
                                          "variant_overrides": {"pole_mass": 0.4, "pole_length": 0.6}})
    assert format_trial(t) == "   2 done      it 0   random  variant 1 (pole_mass=0.4,pole_length=0.6) cost 1.250"
    base = t.model_copy(update={"variant_overrides": {}})
    assert "variant 1 (base) cost" in format_trial(base)


def test_models_table() -> None:
    header, full, held = format_models([named(), named("cp-next", None)])
    assert header.split() == ["name", "experiment", "iteration", "robot", "algorithm", "size", "updated"]
    assert full.split()[:7] == ["cp-meta", EXP, "2", "cartpole", "gpmpc", "4096", "B"]
    assert held.split()[:6] == ["cp-next", EXP, "-", "cartpole", "gpmpc", "-"]  # held, no model shipped yet
    assert full.index(EXP) == header.index("experiment")  # the columns line up


class FakeExperiment:
    def __init__(self) -> None:
        self.events = [event("trial_started", 0, message="trial 0 started"),
                       event("trial_done", 1, total_cost=2.0, best_cost=2.0, message="trial 0: cost 2.000"),
                       event("finished", 1, state="done", message="budget spent")]

    def status(self):  # type: ignore[no-untyped-def]
        return status()

    def wait(self, on_event):  # type: ignore[no-untyped-def]
        for ev in self.events:
            on_event(ev)
        return status("done", 1)


class FakeLab:
    def experiment(self, experiment_id: str) -> FakeExperiment:
        return FakeExperiment()


def test_watch_prints_a_line_per_trial_and_the_final_status() -> None:
    out = io.StringIO()  # not a terminal: every event gets its own line
    final = watch(FakeLab(), EXP, out)  # type: ignore[arg-type]
    lines = out.getvalue().splitlines()
    assert final.state == "done" and len(lines) == 5
    assert "trial 0: cost 2.000" in lines[2] and "best 2.000" in lines[2] and lines[-1].startswith(EXP)
