"""End to end on loopback: a real orchestrator, cart-pole workers and a learner as separate processes.

These are the platform's promises: a BO experiment runs to completion over Zenoh; a worker killed
with SIGKILL mid-trial has its trial requeued and the experiment still ends with exactly the
budgeted trials; an orchestrator killed with SIGKILL and restarted on the same data dir resumes
with no trial lost or counted twice.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from orchestrator.client.sdk import Experiment, Lab
from robots.cards import spec_from_data
from tests.helpers.procs import ProcGroup, wait_ready
from workers.recording import read_trial_mcap

pytestmark = pytest.mark.integration

BOUNDS = [[0, 10], [0, 10], [-80, 0], [-20, 0]]


def bo_spec(max_trials: int, duration_s: float = 1.0, name: str = "e2e-bo") -> dict[str, object]:
    return {"name": name, "robot": {"name": "cartpole"}, "task": {"name": "balance", "duration_s": duration_s},
            "algorithm": {"kind": "bo", "bounds": BOUNDS, "initial_trials": 2, "batch_size": 2,
                          "num_restarts": 2, "raw_samples": 32},
            "budget": {"max_trials": max_trials}, "seed": 3}


def random_spec(max_trials: int, duration_s: float, name: str) -> dict[str, object]:
    return {"name": name, "robot": {"name": "cartpole"}, "task": {"name": "balance", "duration_s": duration_s},
            "algorithm": {"kind": "random", "bounds": BOUNDS, "batch_size": 2},
            "budget": {"max_trials": max_trials}, "seed": 5}


def wait_for(pred: Callable[[], bool], timeout: float, what: str, group: ProcGroup) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}\n{group.logs()}")


def assert_exact_trials(exp: Experiment, n: int) -> None:
    trials = exp.trials()
    assert [t.index for t in trials] == list(range(n))
    assert all(t.state == "done" and t.result is not None for t in trials), [(t.index, t.state) for t in trials]
    st = exp.status()
    assert st.state == "done" and st.trials_done == n and st.trials_failed == 0


def test_bo_experiment_completes_on_two_workers(tmp_path: Path, endpoint: str, group: ProcGroup) -> None:
    data = tmp_path / "data"
    group.orchestrator(endpoint, data)
    wait_ready(endpoint)
    group.worker(endpoint, "w1")
    group.worker(endpoint, "w2")
    group.learner(endpoint)
    with Lab.connect(endpoint) as lab:
        exp = lab.submit(spec_from_data(bo_spec(6)))
        final = exp.wait(timeout=240)
        assert final.state == "done", group.logs()
        assert_exact_trials(exp, 6)
        trials = exp.trials()
        assert {t.worker_id for t in trials} == {"w1", "w2"}  # both workers served the batches
        props = exp.proposals()
        assert [p.iteration for p in props] == [0, 1, 2]
        assert "best_cost" in props[-1].diagnostics or props[-1].diagnostics  # the GP reported on its fit
        # every trial's MCAP file is on the orchestrator's disk and matches the reported result
        for t in trials:
            assert t.result is not None and t.mcap_path is not None
            rec = read_trial_mcap(Path(t.mcap_path)).trajectory
            assert np.isclose(rec.costs.sum(), t.result.total_cost)
            assert rec.states.shape == (t.result.steps + 1, 4)
            assert read_trial_mcap(exp.trial_data(t.index)).trajectory.states.shape == rec.states.shape
        best = exp.best()
        assert best is not None and best.result is not None
        assert best.result.total_cost == min(t.result.total_cost for t in trials if t.result)
        assert sorted(w.descriptor.worker_id for w in lab.workers()) == ["learner", "w1", "w2"]


def test_worker_sigkill_mid_trial_is_requeued(tmp_path: Path, endpoint: str, group: ProcGroup) -> None:
    group.orchestrator(endpoint, tmp_path / "data", lease_ttl=2.0)
    wait_ready(endpoint)
    victim = group.worker(endpoint, "victim", realtime=1.0)  # 2 s trials, paced in real time
    group.learner(endpoint)
    with Lab.connect(endpoint) as lab:
        exp = lab.submit(spec_from_data(random_spec(4, duration_s=2.0, name="kill-worker")))
        wait_for(lambda: any(t.state == "running" and t.worker_id == "victim" for t in exp.trials()), 60,
                 "a trial running on the victim", group)
        time.sleep(0.5)
        victim.send_signal(signal.SIGKILL)
        victim.wait()
        # the liveliness token vanished: the trial goes back to the queue at once
        wait_for(lambda: any(t.state == "queued" and t.attempts == 1 for t in exp.trials()), 5,
                 "the killed worker's trial to be requeued", group)
        group.worker(endpoint, "rescuer")
        final = exp.wait(timeout=120)
        assert final.state == "done", group.logs()
        assert_exact_trials(exp, 4)
        retried = [t for t in exp.trials() if t.attempts == 2]
        assert len(retried) == 1 and retried[0].worker_id == "rescuer"


def test_orchestrator_sigkill_and_restart_resumes(tmp_path: Path, endpoint: str, group: ProcGroup) -> None:
    data = tmp_path / "data"
    orch = group.orchestrator(endpoint, data, name="orch-1")
    wait_ready(endpoint)
    group.worker(endpoint, "w1", realtime=2.0)
    group.worker(endpoint, "w2", realtime=2.0)
    group.learner(endpoint)
    with Lab.connect(endpoint) as lab:
        exp = lab.submit(spec_from_data(random_spec(8, duration_s=2.0, name="kill-orch")))
        exp_id = exp.id
        wait_for(lambda: exp.status().trials_done >= 2 and exp.status().trials_running >= 1, 90,
                 "progress before the crash", group)
    orch.send_signal(signal.SIGKILL)
    orch.wait()
    time.sleep(1.0)
    group.orchestrator(endpoint, data, name="orch-2")
    wait_ready(endpoint)
    with Lab.connect(endpoint) as lab:
        exp = lab.experiment(exp_id)
        final = exp.wait(timeout=180)
        assert final.state == "done", group.logs()
        assert_exact_trials(exp, 8)
        files = sorted((data / "experiments" / exp_id / "trials").glob("*.mcap"))
        assert len(files) == 8
