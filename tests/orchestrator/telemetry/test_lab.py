"""The orchestrator's part of the recording: costs per trial, lab status, events, the blueprint."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from orchestrator.server.index import Presence
from orchestrator.telemetry.blueprint import default_blueprint, state_path
from orchestrator.telemetry.lab import Telemetry, lab_status, warm_up
from orchestrator.telemetry.monitor import Monitor, recording_files
from schemas.messages import ProgressEvent, WorkerDescriptor
from tests.helpers.rrd import read_rows, scalars
from tests.helpers.specs import make_spec


def fake_engine(spec: object, busy: int = 1, idle: int = 2) -> SimpleNamespace:
    sims = [f"w{i}" for i in range(busy + idle)]
    leases = {f"l{i}": SimpleNamespace(worker_id=f"w{i}") for i in range(busy)}
    presence = Presence(
        alive=set(sims) | {"learner-1"},
        descriptors={**{w: WorkerDescriptor(worker_id=w, role="sim", robot="cartpole") for w in sims},
                     "learner-1": WorkerDescriptor(worker_id="learner-1", role="learner")})
    return SimpleNamespace(index=SimpleNamespace(specs={"exp": (spec, 1)}, leases=leases),
                           census=lambda: presence.census(leases))  # type: ignore[arg-type]


def event(kind: str, trial: int | None = None, cost: float | None = None, **kw: object) -> ProgressEvent:
    return ProgressEvent(experiment_id="exp", kind=kind, time=0.0, trials_done=0, max_trials=4, trial_index=trial,
                         total_cost=cost, message=f"{kind} {trial}", **kw)  # type: ignore[arg-type]


def test_costs_success_best_and_lab(tmp_path: Path) -> None:
    spec = make_spec(algorithm={"kind": "bo", "bounds": [[0, 1]] * 4})
    eng = fake_engine(spec)
    st = lab_status(eng)  # type: ignore[arg-type]
    assert (st.experiments_running, st.workers_busy, st.workers_idle) == (1, 1, 2)
    tel = Telemetry(Monitor("orchestrator", tmp_path), flush_s=0.0)
    tel.on_event(event("submitted"), eng)  # type: ignore[arg-type]
    tel.on_event(event("proposal", 3, expected_cost_after=2.5), eng)  # type: ignore[arg-type]
    costs = {1: 3.0, 0: 5.0, 3: 1.5}
    best = math.inf
    for i, c in costs.items():
        best = min(best, c)
        tel.on_event(event("trial_done", i, c, success=i == 3, best_cost=best), eng)  # type: ignore[arg-type]
        tel.tick(eng)  # type: ignore[arg-type]
    tel.on_event(event("trial_failed", 2), eng)  # type: ignore[arg-type]
    tel.on_event(event("finished", state="done"), eng)  # type: ignore[arg-type]
    tel.close()
    files = recording_files(tmp_path, "exp")
    rows = read_rows(*files)
    assert scalars(rows["/trials/cost"], "trial") == sorted(costs.items())
    assert scalars(rows["/trials/success"], "trial") == [(0, 0.0), (1, 0.0), (3, 1.0)]
    assert scalars(rows["/trials/best_so_far"], "trial") == [(0, 3.0), (1, 3.0), (3, 1.5)]

    def bars(series: str) -> list[float]:
        return [r for r in rows[f"/trials/bars/{series}"] if r.static][-1].values["BarChart:values"][0]["buffer"]

    np.testing.assert_allclose(bars("real_cost"), [5.0, 3.0, np.nan, 1.5])  # trial 2 failed: no bar
    np.testing.assert_allclose(bars("successful"), [np.nan, np.nan, np.nan, 1.5])
    np.testing.assert_allclose(bars("predicted"), [np.nan, np.nan, np.nan, 2.5])  # the proposal's prediction
    np.testing.assert_allclose(bars("best_so_far"), [5.0, 3.0, 3.0, 1.5])
    lab = [r for r in rows["/lab/status"] if r.static][-1].values["TextDocument:text"][0]
    assert "1 successful" in lab and "**1** busy" in lab, lab
    busy = scalars(rows["/lab/workers_busy"], "trial")
    assert busy and all(v == 1.0 for _, v in busy)
    assert all(v == 2.0 for _, v in scalars(rows["/lab/workers_idle"], "trial"))
    assert all(v == 1.0 for _, v in scalars(rows["/lab/experiments_running"], "trial"))
    texts = [r.values["TextLog:text"][0] for r in rows["/events"]]
    assert "trial_failed: trial_failed 2" in texts and any(t.startswith("finished") for t in texts)
    # every event is on both timelines a view can open on (the events view is not empty on either)
    assert all({"trial", "sim_time"} <= set(r.times) for r in rows["/events"] if not r.static)
    assert RrdReader(files[0]).blueprints()  # the default blueprint travels with the recording


def test_blueprint_per_algorithm() -> None:
    for alg in ({"kind": "bo", "bounds": [[0, 1]] * 4}, {"kind": "random", "bounds": [[0, 1]] * 4}):
        bp = default_blueprint(make_spec(algorithm=alg))
        assert isinstance(bp, rrb.Blueprint)
    assert state_path("theta", 3, "mean") == "state/theta/trial_0003_mean"


def test_warm_up_runs_every_operation_in_memory(tmp_path: Path, monkeypatch) -> None:
    """The start-up warm-up logs each kind of row once and leaves no file behind."""
    monkeypatch.chdir(tmp_path)
    assert warm_up() > 1000  # bytes of the in-memory recording: every row kind was encoded
    assert list(tmp_path.iterdir()) == []
