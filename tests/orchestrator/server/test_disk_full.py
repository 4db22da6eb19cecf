"""A full data disk is a state, not a crash: on a real small tmpfs, completions are refused "storage full"
(retryably), nothing is leased, status says so, no temporary file is left, and it all resumes by itself; a
worker holding a finished result keeps its lease through it, so the result lands once (issue 25, item 3)."""

from __future__ import annotations

import base64
import os
import subprocess
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from orchestrator.client.bus import Client, wait_ready
from orchestrator.server.daemon import Orchestrator
from schemas.endpoints import COMPLETE, LEASE, STATUS, SUBMIT, TRIALS
from schemas.errors import StorageFullError
from schemas.messages import (
    Completion,
    Lease,
    LeaseRequest,
    Proposal,
    StatusRequest,
    SubmitRequest,
    TrialsRequest,
)
from schemas.specs import RandomPolicySpec, TrialSpec
from tests.helpers.engine import LEARN, SIM, SIM2
from tests.helpers.specs import make_spec
from tests.helpers.trial_files import sized_file
from workers.runtime import JobContext, LeaseLoop

pytestmark = pytest.mark.integration
#: A real trial file of 600 kB (the orchestrator checks a file's records before it stores it) and its result.
BIG_RESULT, BIG_FILE = sized_file(600_000)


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
    data = small_disk / "data"  # the lease outlives the wait for space: this test does not renew it
    orch = Orchestrator(data, listen=[endpoint], monitor=False, lease_ttl_s=30.0).start()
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
        done = Completion(lease_id=lease.lease_id, worker_id=SIM.worker_id, outcome="done", result=BIG_RESULT,
                          mcap_b64=base64.b64encode(BIG_FILE).decode())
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
        assert (data / "experiments" / exp / "trials" / "00000.mcap").stat().st_size == len(BIG_FILE)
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


@pytest.mark.parametrize("leave", [200_000, 0], ids=["files-full", "sqlite-full-too"])
def test_a_finished_result_outlives_a_full_disk_longer_than_the_lease(small_disk: Path, endpoint: str,
                                                                      leave: int) -> None:
    """The disk is full for over three lease TTLs (for the trial file, or for SQLite's pages too) while a real
    worker loop holds a finished trial of an experiment with ``max_attempts: 1``: its renewals keep the lease
    (a renewal whose commit fails still extends the deadline the engine holds in memory), and once space
    returns the trial is done, counted once, with its file; no attempt was spent."""
    data = small_disk / "data"
    ttl = 1.0
    orch = Orchestrator(data, listen=[endpoint], lease_ttl_s=ttl, monitor=False).start()
    c = Client.connect(endpoint, timeout=10.0)
    w = Client.connect(endpoint, timeout=10.0)
    fillers: list[Path] = []
    loop: LeaseLoop | None = None
    try:
        wait_ready(c.session, c.lab)
        exp = c.call(SUBMIT, SubmitRequest(spec=make_spec(budget={"max_trials": 1}, max_attempts=1))).experiment_id
        learn = c.call(LEASE, LeaseRequest(worker=LEARN, wait_s=0)).lease
        assert learn is not None
        one = [TrialSpec(policy=RandomPolicySpec(), seed=0)]
        c.call(COMPLETE, Completion(lease_id=learn.lease_id, worker_id=LEARN.worker_id, outcome="done",
                                    proposal=Proposal(iteration=0, trials=one)))

        def finish_on_a_full_disk(lease: Lease, ctx: JobContext) -> Completion:
            fillers.append(fill(small_disk, leave=leave))  # the disk fills while the trial runs
            return Completion(lease_id=lease.lease_id, worker_id=SIM.worker_id, outcome="done", result=BIG_RESULT,
                              mcap_b64=base64.b64encode(BIG_FILE).decode())

        loop = LeaseLoop(SIM, finish_on_a_full_disk, w, wait_s=0.5, max_jobs=1)
        worker = threading.Thread(target=loop.run, daemon=True)
        worker.start()
        deadline = time.monotonic() + 10
        while not c.call(STATUS, StatusRequest()).storage_full and time.monotonic() < deadline:
            time.sleep(0.1)
        assert c.call(STATUS, StatusRequest()).storage_full  # the completion was refused "storage full"
        time.sleep(3.5 * ttl)  # full for longer than the lease lives without renewal
        assert worker.is_alive()  # still holding its finished result
        (trial,) = c.call(TRIALS, TrialsRequest(experiment_id=exp)).trials
        assert trial.state == "running" and trial.attempts == 1  # its lease is still live
        fillers[0].unlink()  # space returns
        worker.join(20)
        assert not worker.is_alive() and orch.crashed is None
        (trial,) = c.call(TRIALS, TrialsRequest(experiment_id=exp)).trials
        assert trial.state == "done" and trial.attempts == 1 and trial.failure_reason is None
        st = c.call(STATUS, StatusRequest(experiment_id=exp)).experiments[0]
        assert st.trials_done == 1 and st.trials_failed == 0 and st.state != "failed"
        assert (data / "experiments" / exp / "trials" / "00000.mcap").stat().st_size == len(BIG_FILE)
    finally:
        if loop is not None:
            loop.close()
        w.close()
        c.close()
        orch.close()
