"""Bounded resources: beyond each bound a clear "busy" (or a refusal), never unbounded memory or rows."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from orchestrator.client.bus import Client, wait_ready
from orchestrator.server.artifacts import ArtifactStore
from orchestrator.server.daemon import Orchestrator
from orchestrator.server.engine import Engine
from orchestrator.server.limits import Limits
from orchestrator.server.store import Store
from schemas.endpoints import LEASE, STATUS
from schemas.errors import BusyError
from schemas.messages import Completion, LearnJob, LeaseRequest, StatusRequest, WorkerDescriptor
from tests.helpers.engine import LEARN, SIM, Clock, propose, result, tx
from tests.helpers.specs import make_spec


def engine(tmp: Path, clock: Clock, **limits: float) -> Engine:
    return Engine(Store(tmp / "gplab.db"), ArtifactStore(tmp), clock=clock, monotonic=clock,
                  limits=Limits(**limits))  # type: ignore[arg-type]


def test_running_experiments_are_bounded(tmp_path: Path) -> None:
    e = engine(tmp_path, Clock(), max_running_experiments=2)
    tx(e, e.submit, make_spec(name="a"), "r-a")
    tx(e, e.submit, make_spec(name="b"))
    with pytest.raises(BusyError, match="2 experiments are running"):
        tx(e, e.submit, make_spec(name="c"))
    assert tx(e, e.submit, make_spec(name="a"), "r-a")  # a retry of a stored submit still answers
    assert len(e.queries.status()) == 2


def test_worker_rows_are_bounded_and_stale_ones_expire(tmp_path: Path) -> None:
    clock = Clock()
    e = engine(tmp_path, clock, max_workers=2, worker_ttl_s=100.0)
    tx(e, e.submit, make_spec())
    for k in range(2):
        tx(e, e.lease, LeaseRequest(worker=WorkerDescriptor(worker_id=f"w{k}", role="sim", robot="cartpole")))
    made_up = WorkerDescriptor(worker_id="x" * 128, role="sim", robot="cartpole")
    with pytest.raises(BusyError, match="2 workers are registered"):
        tx(e, e.lease, LeaseRequest(worker=made_up))
    for k in range(1000):  # a flood of liveliness tokens does not grow the presence set past the bound
        tx(e, e.worker_alive, f"token-{k}")
    assert len(e.workers.presence.alive) <= 2
    clock.t += 101.0
    assert tx(e, e.expire_workers) == 2  # neither alive nor seen for the ttl: forgotten
    assert e.store.workers() == []
    assert tx(e, e.lease, LeaseRequest(worker=made_up)) is None  # room again


def test_a_learn_job_carries_only_the_trials_its_learner_has_not_seen(tmp_path: Path) -> None:
    clock = Clock()
    e = engine(tmp_path, clock)
    exp = tx(e, e.submit, make_spec(budget={"max_trials": 6}))
    for _batch in range(2):
        propose(e, 2)
        for _ in range(2):
            lease = tx(e, e.lease, LeaseRequest(worker=SIM))
            tx(e, e.complete, Completion(lease_id=lease.lease_id, worker_id=SIM.worker_id, outcome="done",
                                         result=result()))
    learn = tx(e, e.lease, LeaseRequest(worker=LEARN))
    job = learn.job
    assert isinstance(job, LearnJob) and job.first_trial == 2 and [t.index for t in job.trials] == [2, 3]
    e.store.close()
    e2 = engine(tmp_path, clock)  # restarted: the trials are final, a new learner pages through orch/trials
    e2.rebuild_index()
    clock.t += 10
    tx(e2, e2.expire_leases)
    again = tx(e2, e2.lease, LeaseRequest(worker=LEARN)).job
    assert isinstance(again, LearnJob) and again.first_trial == 4 and again.trials == [] and exp


def test_parked_polls_one_per_worker_and_bounded(tmp_path: Path, endpoint: str) -> None:
    orch = Orchestrator(tmp_path / "data", listen=[endpoint], monitor=False, limits=Limits(max_parked=1)).start()
    client = Client.connect(endpoint, timeout=10.0)
    try:
        wait_ready(client.session, client.lab)
        answers: list[object] = []

        def poll(w: WorkerDescriptor) -> None:
            try:
                answers.append(client.call(LEASE, LeaseRequest(worker=w, wait_s=3.0), timeout=8.0))
            except BusyError as exc:
                answers.append(exc)

        first = threading.Thread(target=poll, args=(SIM,))
        first.start()
        time.sleep(0.5)
        t0 = time.monotonic()
        poll(SIM)  # the same worker again: its older poll is answered (empty) at once, this one parks
        first.join(5)
        assert time.monotonic() - t0 >= 2.5 and answers[0].lease is None  # type: ignore[union-attr]
        other = WorkerDescriptor(worker_id="sim-other", role="sim", robot="cartpole")
        blocker = threading.Thread(target=poll, args=(SIM,))
        blocker.start()
        time.sleep(0.5)
        poll(other)  # a second worker while one poll is parked: the bound of 1 answers busy
        blocker.join(5)
        assert any(isinstance(a, BusyError) and "waiting already" in str(a) for a in answers)
        assert client.call(STATUS, StatusRequest()).experiments == []  # the daemon serves on
    finally:
        client.close()
        orch.close()
