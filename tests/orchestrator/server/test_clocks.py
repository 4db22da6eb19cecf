"""Lease deadlines follow a monotonic clock: steps of the wall clock change nothing."""

from __future__ import annotations

from pathlib import Path

from orchestrator.server.artifacts import ArtifactStore
from orchestrator.server.engine import Engine
from orchestrator.server.store import Store
from schemas.messages import LeaseRequest, RenewRequest
from tests.helpers.engine import SIM, Clock, propose, tx
from tests.helpers.specs import make_spec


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
