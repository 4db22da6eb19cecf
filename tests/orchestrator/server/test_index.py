"""The in-memory index against the database it mirrors, and the one census of alive / busy workers."""

from __future__ import annotations

from pathlib import Path

from orchestrator.server.engine import Engine
from orchestrator.server.index import Census, Index, LiveLease, Presence, capability
from orchestrator.telemetry.lab import lab_status
from schemas.messages import Completion, Lease, LeaseRequest, RenewRequest, WorkerDescriptor
from tests.helpers.engine import LEARN, SIM, SIM2, Clock, open_engine, propose, result, tx
from tests.helpers.specs import make_spec

SIM3 = WorkerDescriptor(worker_id="sim-3", role="sim", robot="cartpole")


def assert_mirrors_the_database(e: Engine) -> None:
    """The incrementally maintained index equals one rebuilt from SQLite, part by part."""
    live, fresh = e.index.snapshot(), e.ledger.rebuilt_index().snapshot()
    for part in live:
        assert live[part] == fresh[part], part


def lease(e: Engine, w: WorkerDescriptor) -> Lease:
    got = tx(e, e.lease, LeaseRequest(worker=w))
    assert got is not None
    return got


def done(e: Engine, got: Lease, w: WorkerDescriptor, cost: float = 1.0) -> None:
    assert tx(e, e.complete, Completion(lease_id=got.lease_id, worker_id=w.worker_id, outcome="done",
                                        result=result(cost))).accepted


def test_rebuild_equals_the_incremental_index_after_every_transition(tmp_path: Path) -> None:
    clock = Clock()
    e = open_engine(tmp_path, clock)
    check = assert_mirrors_the_database
    a = tx(e, e.submit, make_spec(name="a", max_attempts=2, budget={"max_trials": 6}))
    check(e)
    propose(e, 3)
    check(e)
    b = tx(e, e.submit, make_spec(name="b", budget={"max_trials": 6}))
    propose(e, 2)
    check(e)
    for w in (SIM, SIM2):
        tx(e, e.worker_alive, w.worker_id)
    la, lb = lease(e, SIM), lease(e, SIM2)  # fair share: one job of each experiment
    assert {la.job.experiment_id, lb.job.experiment_id} == {a, b}
    check(e)
    clock.t += 1.0
    tx(e, e.renew, RenewRequest(lease_id=la.lease_id, worker_id=SIM.worker_id))
    check(e)
    done(e, la, SIM, 2.0)
    check(e)
    tx(e, e.complete, Completion(lease_id=lb.lease_id, worker_id=SIM2.worker_id, outcome="failed",
                                 failure_reason="flaky", retryable=True))  # requeued, attempt 2
    check(e)
    lost = lease(e, SIM2)
    assert tx(e, e.worker_lost, SIM2.worker_id) == 1  # requeued again
    check(e)
    overdue = lease(e, SIM)
    clock.t += 10.0
    assert tx(e, e.expire_leases) >= 1
    check(e)
    again = lease(e, SIM)
    tx(e, e.complete, Completion(lease_id=again.lease_id, worker_id=SIM.worker_id, outcome="failed",
                                 failure_reason="broken", retryable=False))  # failed for good
    check(e)
    tx(e, e.cancel, b)
    check(e)
    assert b not in e.index.specs and all(b not in q for q in e.index.queued.values())
    while not e.index.has_work("learner"):  # finish a's batch (which trials are left depends on the fair share)
        done(e, lease(e, SIM), SIM)
        check(e)
    learn = lease(e, LEARN)
    tx(e, e.complete, Completion(lease_id=learn.lease_id, worker_id=LEARN.worker_id, outcome="failed",
                                 failure_reason="fit diverged"))  # a learn job requeued
    check(e)
    while e.status(a)[0].state == "running":  # the rest of a's budget
        if e.index.has_work("learner"):
            propose(e, 3)
        else:
            done(e, lease(e, SIM), SIM)
        check(e)
    assert [st.state for st in e.status()] == ["done", "cancelled"]
    assert not e.index.snapshot()["leases"] and not e.index.snapshot()["specs"]
    assert {lost.job.experiment_id, overdue.job.experiment_id} <= {a, b}


def test_presence_survives_a_rebuild(tmp_path: Path) -> None:
    e = open_engine(tmp_path, Clock())
    tx(e, e.submit, make_spec())
    tx(e, e.worker_alive, SIM.worker_id)
    e.rebuild_index()
    assert e.census().is_alive(SIM.worker_id)


def test_one_census_behind_workers_lab_status_and_parallelism(tmp_path: Path) -> None:
    e = open_engine(tmp_path, Clock())
    tx(e, e.submit, make_spec(budget={"max_trials": 6}))
    for w in (SIM, SIM2, LEARN):
        tx(e, e.worker_alive, w.worker_id)
    propose(e, 3)
    lease(e, SIM)  # alive and busy
    tx(e, e.lease, LeaseRequest(worker=SIM2))
    tx(e, e.worker_lost, SIM2.worker_id)  # not alive, its lease requeued: idle
    tx(e, e.worker_alive, SIM2.worker_id)  # back: alive and idle
    lease(e, SIM3)  # busy but without a liveliness token: not alive
    census = e.census()
    workers = {w.descriptor.worker_id: w for w in e.queries.workers(census)}  # the `workers` endpoint's answer
    assert set(workers) == {SIM.worker_id, SIM2.worker_id, SIM3.worker_id, LEARN.worker_id}
    for wid, w in workers.items():
        assert (w.alive, w.busy, w.leases) == (census.is_alive(wid), census.is_busy(wid), census.leases_of(wid))
    assert [(w.alive, w.busy) for w in (workers[SIM.worker_id], workers[SIM2.worker_id], workers[SIM3.worker_id])] \
        == [(True, True), (True, False), (False, True)]
    sims = census.count("sim")
    assert (sims.alive, sims.busy, sims.idle) == (2, 1, 1)
    assert sims.busy == sum(1 for w in workers.values() if w.descriptor.role == "sim" and w.alive and w.busy)
    st = lab_status(e)
    assert (st.experiments_running, st.workers_busy, st.workers_idle) == (1, sims.busy, sims.idle)


def test_a_learn_job_is_told_how_many_sim_workers_of_its_robot_are_alive(tmp_path: Path) -> None:
    e = open_engine(tmp_path, Clock())
    tx(e, e.submit, make_spec())
    arm = WorkerDescriptor(worker_id="arm-1", role="sim", robot="arm")
    for w in (SIM, SIM2, SIM3, arm):
        assert tx(e, e.lease, LeaseRequest(worker=w)) is None  # seen: nothing queued for sim workers yet
    for w in (SIM, SIM2, arm):
        tx(e, e.worker_alive, w.worker_id)
    learn = lease(e, LEARN)
    assert learn.job.kind == "learn"
    assert learn.job.parallelism == e.census().count("sim", "cartpole").alive == 2


def test_census_counts_by_role_and_robot() -> None:
    arm = WorkerDescriptor(worker_id="arm-1", role="sim", robot="arm")
    p = Presence()
    for w in (SIM, SIM2, arm, LEARN):
        assert p.see(w) and not p.see(w)  # new, then unchanged
        p.set_alive(w.worker_id, True)
    assert not p.set_alive("stranger", True)  # not known to the store
    leases = {"l1": LiveLease(1, "x", SIM.worker_id, 0.0), "l2": LiveLease(2, "x", SIM.worker_id, 0.0),
              "l3": LiveLease(3, "x", LEARN.worker_id, 0.0)}
    c: Census = p.census(leases)
    assert c.leases_of(SIM.worker_id) == 2 and c.is_busy(SIM.worker_id) and not c.is_busy(SIM2.worker_id)
    assert (c.count("sim").alive, c.count("sim").busy) == (3, 1)
    assert (c.count("sim", "cartpole").alive, c.count("sim", "arm").alive) == (2, 1)
    assert (c.count("learner").alive, c.count("learner").busy) == (1, 1)
    assert capability(LEARN) == "learner" and capability(arm) == "arm"


def test_snapshot_ignores_empty_queues_and_zero_counts() -> None:
    spec = make_spec()
    x, y = Index(), Index()
    for idx in (x, y):
        idx.add_experiment("e", spec, 1)
    x.queue("cartpole", "e", 7)
    x.take("cartpole", "e")
    x.add_lease("l", LiveLease(7, "e", "w", 1.0))
    x.drop_lease("l")
    x.stats["e"].move(None, "queued")
    x.stats["e"].move("queued", "cancelled")
    y.stats["e"].move(None, "cancelled")
    assert x.snapshot() == y.snapshot()
    x.queue("cartpole", "e", 8, front=True)
    assert x.snapshot() != y.snapshot() and x.has_work("cartpole") and not y.has_work("cartpole")
