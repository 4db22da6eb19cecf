"""A full data disk is a state, not a crash: on a real small tmpfs, completions are refused "storage full"
(retryably), nothing is leased, status says so, no temporary file is left, and it all resumes by itself."""

from __future__ import annotations

import base64
import os
import subprocess
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from orchestrator.client.bus import Client, wait_ready
from orchestrator.server.daemon import Orchestrator
from schemas.endpoints import COMPLETE, LEASE, STATUS, SUBMIT
from schemas.errors import StorageFullError
from schemas.messages import Completion, LeaseRequest, Proposal, StatusRequest, SubmitRequest, TrialResult
from schemas.specs import RandomPolicySpec, TrialSpec
from tests.helpers.engine import LEARN, SIM, SIM2
from tests.helpers.specs import make_spec

pytestmark = pytest.mark.integration


@pytest.fixture
def small_disk() -> Iterator[Path]:
    """A 4 MiB tmpfs mounted for this test (the suite runs as root) and unmounted after it."""
    mnt = Path(f"/tmp/gplab-full-{os.getpid()}-{uuid.uuid4().hex[:6]}")
    mnt.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "gplab-test", str(mnt)], check=True)
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)
        mnt.rmdir()


def fill(mnt: Path, leave: int) -> Path:
    """Fill the disk but ``leave`` bytes."""
    st = os.statvfs(mnt)
    filler = mnt / "filler"
    filler.write_bytes(b"\0" * max(0, st.f_bavail * st.f_frsize - leave))
    return filler


def test_a_full_disk_pauses_the_lab_and_it_resumes_by_itself(small_disk: Path, endpoint: str) -> None:
    data = small_disk / "data"
    orch = Orchestrator(data, listen=[endpoint], monitor=False).start()
    c = Client.connect(endpoint, timeout=10.0)
    try:
        wait_ready(c.session, c.lab)
        exp = c.call(SUBMIT, SubmitRequest(spec=make_spec(budget={"max_trials": 2}))).experiment_id
        learn = c.call(LEASE, LeaseRequest(worker=LEARN, wait_s=0)).lease
        assert learn is not None
        trials = [TrialSpec(policy=RandomPolicySpec(), seed=k) for k in range(2)]
        c.call(COMPLETE, Completion(lease_id=learn.lease_id, worker_id=LEARN.worker_id, outcome="done",
                                    proposal=Proposal(iteration=0, trials=trials)))
        lease = c.call(LEASE, LeaseRequest(worker=SIM, wait_s=0)).lease
        assert lease is not None
        filler = fill(small_disk, leave=200_000)  # room for SQLite's pages, not for a 600 kB trial file
        done = Completion(lease_id=lease.lease_id, worker_id=SIM.worker_id, outcome="done",
                          result=TrialResult(total_cost=1.0, success=False, steps=10, interaction_s=1.0),
                          mcap_b64=base64.b64encode(os.urandom(600_000)).decode())
        with pytest.raises(StorageFullError) as info:
            c.call(COMPLETE, done)
        assert info.value.retryable
        assert not list(data.rglob("*.tmp"))  # the cut-off write left nothing behind
        assert c.call(STATUS, StatusRequest()).storage_full
        assert c.call(LEASE, LeaseRequest(worker=SIM2, wait_s=0)).lease is None  # nothing new is leased
        assert orch.crashed is None
        filler.unlink()  # space returns: the orchestrator notices by itself
        deadline = time.monotonic() + 10
        while c.call(STATUS, StatusRequest()).storage_full and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not c.call(STATUS, StatusRequest()).storage_full
        assert c.call(COMPLETE, done).accepted  # the worker's retry of the same lease now lands
        st = c.call(STATUS, StatusRequest(experiment_id=exp)).experiments[0]
        assert st.trials_done == 1
        assert (data / "experiments" / exp / "trials" / "00000.mcap").stat().st_size == 600_000
        assert c.call(LEASE, LeaseRequest(worker=SIM2, wait_s=0)).lease is not None  # leasing resumed
    finally:
        c.close()
        orch.close()


def test_sqlite_itself_out_of_space_is_the_same_state(small_disk: Path, endpoint: str) -> None:
    data = small_disk / "data"
    orch = Orchestrator(data, listen=[endpoint], monitor=False).start()
    c = Client.connect(endpoint, timeout=10.0)
    try:
        wait_ready(c.session, c.lab)
        filler = fill(small_disk, leave=0)
        refused = 0
        for k in range(20):  # the database file and its WAL cannot grow: refused retryably, never a crash
            try:
                c.call(SUBMIT, SubmitRequest(spec=make_spec(name=f"s{k}"), request_id=f"r{k}"))
            except StorageFullError:
                refused += 1
        assert refused > 0 and orch.crashed is None
        filler.unlink()
        deadline = time.monotonic() + 10
        while c.call(STATUS, StatusRequest()).storage_full and time.monotonic() < deadline:
            time.sleep(0.2)
        exp = c.call(SUBMIT, SubmitRequest(spec=make_spec(name="after"))).experiment_id
        assert c.call(STATUS, StatusRequest(experiment_id=exp)).experiments[0].state == "running"
    finally:
        c.close()
        orch.close()
