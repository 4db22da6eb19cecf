"""Lease deadlines follow a monotonic clock: steps of the wall clock change nothing, and a restart of the
orchestrator keeps each lease's deadline (on the same boot of the host) instead of starting its TTL afresh."""

from __future__ import annotations

from pathlib import Path

import pytest

from orchestrator.server.artifacts import ArtifactStore
from orchestrator.server.engine import Engine
from orchestrator.server.store import Store
from schemas.messages import LeaseRequest, RenewRequest, WorkerDescriptor
from tests.helpers.engine import SIM, SIM2, Clock, propose, tx
from tests.helpers.specs import make_spec

SIM3 = WorkerDescriptor(worker_id="sim-3", role="sim", robot="cartpole")


def engines(tmp: Path) -> tuple[Engine, Clock, Clock]:
    wall, mono = Clock(), Clock()
    mono.t = 50.0
    return Engine(Store(tmp / "gplab.db"), ArtifactStore(tmp), lease_ttl_s=3.0, clock=wall, monotonic=mono), wall, mono


def test_a_forward_step_of_the_wall_clock_expires_no_healthy_lease(tmp_path: Path) -> None:
    e, wall, mono = engines(tmp_path)
    tx(e, e.submit, make_spec())
    propose(e, 1)
    lease = tx(e, e.lease, LeaseRequest(worker=SIM))
    for _ in range(5):  # a worker renewing every second while the wall clock jumps ahead by a minute each time
        wall.t += 60.0
        mono.t += 1.0
        assert tx(e, e.expire_leases) == 0
        tx(e, e.renew, RenewRequest(lease_id=lease.lease_id, worker_id=SIM.worker_id))
    assert len(e.index.leases) == 1


def test_a_backward_step_does_not_keep_a_hung_lease(tmp_path: Path) -> None:
    e, wall, mono = engines(tmp_path)
    tx(e, e.submit, make_spec())
    propose(e, 1)
    tx(e, e.lease, LeaseRequest(worker=SIM))
    wall.t -= 60.0  # the wall clock steps back a minute; the worker hangs
    mono.t += 2.9
    assert tx(e, e.expire_leases) == 0
    mono.t += 0.2  # the lease's 3 s are up in monotonic time, whatever the wall clock says
    assert tx(e, e.expire_leases) == 1
    assert e.next_deadline() is None


def test_a_rebuild_keeps_the_monotonic_deadlines(tmp_path: Path) -> None:
    e, wall, _ = engines(tmp_path)
    tx(e, e.submit, make_spec())
    propose(e, 1)
    tx(e, e.lease, LeaseRequest(worker=SIM))
    before = e.next_deadline()
    wall.t += 3600.0
    e.rebuild_index()  # after an unexpected error: the wall-clock deadline in the database is not used
    assert e.next_deadline() == before == 53.0


def restartable(tmp: Path, wall: Clock, mono: Clock, boot: str) -> Engine:
    return Engine(Store(tmp / "gplab.db"), ArtifactStore(tmp), lease_ttl_s=3.0, clock=wall, monotonic=mono,
                  restart_grace_s=5.0, boot=boot)


def two_leases_one_silent(tmp: Path, wall: Clock, mono: Clock) -> tuple[str, str]:
    """Two leases taken at monotonic 50 s (deadline 53 s); SIM's worker renews until 52.5 s (deadline 55.5 s),
    SIM2's stopped at once. Returns their lease ids; the engine's store is closed (the orchestrator stops)."""
    e = restartable(tmp, wall, mono, "boot-1")
    tx(e, e.submit, make_spec(budget={"max_trials": 2}))
    propose(e, 2)
    healthy = tx(e, e.lease, LeaseRequest(worker=SIM))
    silent = tx(e, e.lease, LeaseRequest(worker=SIM2))
    for step in (1.0, 1.0, 0.5):
        mono.t += step
        wall.t += step
        tx(e, e.renew, RenewRequest(lease_id=healthy.lease_id, worker_id=SIM.worker_id))
    e.store.close()
    return healthy.lease_id, silent.lease_id


def test_a_restart_keeps_a_silent_lease_s_deadline_and_gives_a_renewed_one_its_grace(tmp_path: Path) -> None:
    """Issue 25, item 7d: a restart does not start every TTL afresh. Down 1 s (and the wall clock steps back a
    minute meanwhile): the stopped worker's lease, whose deadline passed while the orchestrator was down, is
    requeued at once; the lease renewed to the end gets the grace from the restart, for its worker to come
    back."""
    wall, mono = Clock(), Clock()
    mono.t = 50.0
    healthy, silent = two_leases_one_silent(tmp_path, wall, mono)
    mono.t += 1.0  # 53.5: down for a second
    wall.t -= 60.0
    e = restartable(tmp_path, wall, mono, "boot-1")
    assert e.index.leases[silent].deadline == 53.0 and e.index.leases[healthy].deadline == 58.5
    assert tx(e, e.expire_leases) == 1 and set(e.index.leases) == {healthy}  # requeued at once, not at 58.5
    (job,) = e.store.jobs_in_state("queued")
    assert job.attempt == 2
    mono.t += 4.9  # the worker that survived renews within its grace: kept
    tx(e, e.renew, RenewRequest(lease_id=healthy, worker_id=SIM.worker_id))
    assert tx(e, e.expire_leases) == 0 and e.next_deadline() == 58.4 + 3.0


def test_a_short_restart_keeps_each_deadline_and_a_reboot_gives_every_lease_the_grace(tmp_path: Path) -> None:
    wall, mono = Clock(), Clock()
    mono.t = 50.0
    healthy, silent = two_leases_one_silent(tmp_path, wall, mono)
    mono.t += 0.2  # 52.7: back before the silent lease's deadline
    wall.t += 10.0
    e = restartable(tmp_path, wall, mono, "boot-1")
    assert (e.index.leases[silent].deadline, e.index.leases[healthy].deadline) == (53.0, 57.7)
    mono.t += 0.2
    assert tx(e, e.expire_leases) == 0  # its own deadline still holds: 53.0
    mono.t += 0.2
    assert tx(e, e.expire_leases) == 1  # 53.1: requeued at its TTL, as if nothing had restarted
    row = e.store.job_by_lease(healthy)
    assert row is not None and row.mono_deadline == 57.7 and row.deadline == pytest.approx(wall.t + 5.0)  # for people
    e.store.close()
    mono.t = 10.0  # the host rebooted: its monotonic clock starts again, the stored deadlines count for nothing
    e = restartable(tmp_path, wall, mono, "boot-2")
    assert e.index.leases[healthy].deadline == 15.0 and e.store.meta("boot_id") == "boot-2"


def test_a_worker_back_on_the_bus_after_a_restart_is_held_to_the_ttl_not_the_grace(tmp_path: Path) -> None:
    """Three leases renewed until the orchestrator stops (each gets the restart grace, to 58.0 s). Two workers'
    liveliness tokens come back at 53.5 s: from then each lease lives the TTL, so the one that renews is kept and
    the one that stopped after it reconnected is requeued at 56.5 s, not at the grace's end; the third, whose
    worker never came back, is requeued when the grace runs out, and its requeue says so."""
    wall, mono = Clock(), Clock()
    mono.t = 50.0
    e = restartable(tmp_path, wall, mono, "boot-1")
    tx(e, e.submit, make_spec(budget={"max_trials": 3}))
    propose(e, 3)
    workers = (SIM, SIM2, SIM3)
    ids = [tx(e, e.lease, LeaseRequest(worker=w)).lease_id for w in workers]
    for step in (1.0, 1.0, 0.5):  # all three renew until 52.5 s
        mono.t += step
        for w, lid in zip(workers, ids, strict=True):
            tx(e, e.renew, RenewRequest(lease_id=lid, worker_id=w.worker_id))
    e.store.close()
    mono.t += 0.5  # 53.0: back after half a second
    e = restartable(tmp_path, wall, mono, "boot-1")
    healthy, stopped, gone = ids
    assert {e.index.leases[lid].deadline for lid in ids} == {58.0}
    mono.t += 0.5  # 53.5: two workers reconnect; the third does not
    tx(e, e.worker_alive, SIM.worker_id)
    tx(e, e.worker_alive, SIM2.worker_id)
    assert [e.index.leases[lid].deadline for lid in (healthy, stopped, gone)] == [56.5, 56.5, 58.0]
    mono.t += 0.5  # 54.0: the healthy one renews; the other has stopped
    tx(e, e.renew, RenewRequest(lease_id=healthy, worker_id=SIM.worker_id))
    mono.t += 2.4  # 56.4
    assert tx(e, e.expire_leases) == 0
    tx(e, e.renew, RenewRequest(lease_id=healthy, worker_id=SIM.worker_id))
    mono.t += 0.2  # 56.6: the stopped worker's lease went at the TTL from its reconnection
    e.take_events()
    assert tx(e, e.expire_leases) == 1 and set(e.index.leases) == {healthy, gone}
    (ev,) = e.take_events()
    assert ev.kind == "requeued" and f"no renewal from {SIM2.worker_id} for 3 s" in (ev.message or "")
    mono.t += 1.5  # 58.1: the grace of the one that never came back has run out
    assert tx(e, e.expire_leases) == 1 and set(e.index.leases) == {healthy}
    (ev,) = e.take_events()
    assert "since the orchestrator restarted: its restart grace of 5 s ran out" in (ev.message or ""), ev.message
