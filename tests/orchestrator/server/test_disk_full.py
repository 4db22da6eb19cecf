"""A full data disk is a state, not a crash: on a real small tmpfs, completions are refused "storage full"
(retryably), nothing is leased, status says so, no temporary file is left, and it all resumes by itself; a
worker holding a finished result keeps its lease through it, so the result lands once (issue 25, item 3); a submit
it rolled back is not logged as submitted (item 7b)."""

from __future__ import annotations

import base64
import contextlib
import logging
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
from schemas.endpoints import COMPLETE, LEASE, RENEW, STATUS, SUBMIT, TRIALS
from schemas.errors import StorageFullError
from schemas.messages import (
    Completion,
    Lease,
    LeaseRequest,
    Proposal,
    RenewRequest,
    RolloutJob,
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
#: A trial file that fits in the disk reserve's space (1 MiB).
SMALL_RESULT, SMALL_FILE = sized_file(100_000)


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


def fill(mnt: Path, leave: int, name: str = "filler") -> Path:
    """Fill the disk but ``leave`` bytes (or until it is full: the orchestrator may write meanwhile)."""
    st = os.statvfs(mnt)
    filler = mnt / name
    with contextlib.suppress(OSError), open(filler, "wb") as f:
        f.write(b"\0" * max(0, st.f_bavail * st.f_frsize - leave))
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


def test_a_submit_rolled_back_for_a_full_disk_is_not_logged_as_submitted(small_disk: Path, endpoint: str,
                                                                         caplog: pytest.LogCaptureFixture) -> None:
    """Issue 25, item 7b: the log says "submitted" only for a submit that was committed; a submit the full disk
    rolled back is logged as rolled back, and nothing of it is stored."""
    caplog.set_level(logging.INFO, logger="gplab.orchestrator")
    data = small_disk / "data"
    orch = Orchestrator(data, listen=[endpoint], monitor=False).start()
    c = Client.connect(endpoint, timeout=10.0)
    try:
        wait_ready(c.session, c.lab)
        filler = fill(small_disk, leave=0)
        accepted: set[str] = set()
        refused = 0
        for k in range(20):
            try:
                req = SubmitRequest(spec=make_spec(name=f"s{k}"), request_id=f"r{k}")
                accepted.add(c.call(SUBMIT, req).experiment_id)
            except StorageFullError:
                refused += 1
        assert refused > 0
        filler.unlink()
        deadline = time.monotonic() + 10
        while c.call(STATUS, StatusRequest()).storage_full and time.monotonic() < deadline:
            time.sleep(0.2)
        stored = {st.experiment_id for st in c.call(STATUS, StatusRequest()).experiments}
        said = [r.getMessage().split() for r in caplog.records if r.name == "gplab.orchestrator"]
        logged = [m[1] for m in said if m[0] == "submitted"]
        rolled_back = {m[2] for m in said if m[:2] == ["submit", "of"] and "rolled back" in " ".join(m)}
        assert sorted(logged) == sorted(stored) and stored == accepted  # logged once each, the committed only
        assert rolled_back.isdisjoint(stored) and len(rolled_back) <= refused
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


def test_a_silent_lease_is_requeued_on_time_while_the_disk_is_full(small_disk: Path, endpoint: str) -> None:
    """Issue 25, item 7d: a worker that stopped (it never renews) loses its lease at the TTL even while the disk
    is full and every other commit fails (a user keeps submitting): the requeue commits in a transaction of its
    own, which the failing bursts do not roll back."""
    data = small_disk / "data"
    ttl = 1.0
    orch = Orchestrator(data, listen=[endpoint], lease_ttl_s=ttl, monitor=False).start()
    c = Client.connect(endpoint, timeout=10.0)
    stop = threading.Event()
    submitter: threading.Thread | None = None
    try:
        wait_ready(c.session, c.lab)
        exp = c.call(SUBMIT, SubmitRequest(spec=make_spec(budget={"max_trials": 1}))).experiment_id
        learn = c.call(LEASE, LeaseRequest(worker=LEARN, wait_s=0)).lease
        assert learn is not None
        one = [TrialSpec(policy=RandomPolicySpec(), seed=0)]
        c.call(COMPLETE, Completion(lease_id=learn.lease_id, worker_id=LEARN.worker_id, outcome="done",
                                    proposal=Proposal(iteration=0, trials=one)))
        lease = c.call(LEASE, LeaseRequest(worker=SIM, wait_s=0)).lease  # then the worker stops: never renewed
        assert lease is not None
        t0 = time.monotonic()
        filler = fill(small_disk, leave=0)

        def keep_submitting() -> None:  # every burst but the expiry's own transaction fails for the full disk
            k = 0
            while not stop.is_set():
                k += 1
                with contextlib.suppress(StorageFullError):
                    c.call(SUBMIT, SubmitRequest(spec=make_spec(name=f"more{k}"), request_id=f"more{k}"))
                time.sleep(0.01)

        submitter = threading.Thread(target=keep_submitting, daemon=True)
        submitter.start()
        state = "running"
        while state != "queued" and time.monotonic() < t0 + ttl + 3.0:
            time.sleep(0.05)
            with contextlib.suppress(StorageFullError):  # a read in a burst the full disk rolled back: read again
                (trial,) = c.call(TRIALS, TrialsRequest(experiment_id=exp)).trials
                state = trial.state
        waited = time.monotonic() - t0
        assert state == "queued" and waited < ttl + 0.5, waited  # requeued on time, the disk still full
        assert orch.engine.storage_full and filler.exists()
        stop.set()
        submitter.join(10)
        filler.unlink()
        deadline = time.monotonic() + 10
        while c.call(STATUS, StatusRequest()).storage_full and time.monotonic() < deadline:
            time.sleep(0.2)
        again = c.call(LEASE, LeaseRequest(worker=SIM2, wait_s=0)).lease  # the requeued trial's second attempt
        assert again is not None and again.attempt == 2 and orch.crashed is None
    finally:
        stop.set()
        if submitter is not None:
            submitter.join(10)
        c.close()
        orch.close()


def test_an_orchestrator_restarted_on_a_full_disk_starts_and_resumes(small_disk: Path, endpoint: str) -> None:
    """The start-up recovery commits (each live lease's deadline): on a full disk it commits in the space of the
    reserve, the lab starts in the storage-full state, and resumes (its reserve held again) when space returns."""
    data = small_disk / "data"
    orch = Orchestrator(data, listen=[endpoint], monitor=False).start()
    c = Client.connect(endpoint, timeout=10.0)
    try:
        wait_ready(c.session, c.lab)
        c.call(SUBMIT, SubmitRequest(spec=make_spec(budget={"max_trials": 1})))
        assert c.call(LEASE, LeaseRequest(worker=LEARN, wait_s=0)).lease is not None  # live across the restart
    finally:
        c.close()
        orch.close()
    filler = fill(small_disk, leave=0)
    orch = Orchestrator(data, listen=[endpoint], monitor=False).start()
    c = Client.connect(endpoint, timeout=10.0)
    try:
        wait_ready(c.session, c.lab)
        assert c.call(STATUS, StatusRequest()).storage_full and not orch.reserve.held
        filler.unlink()
        deadline = time.monotonic() + 10
        while c.call(STATUS, StatusRequest()).storage_full and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not c.call(STATUS, StatusRequest()).storage_full and orch.reserve.held and orch.crashed is None
        assert len(orch.engine.index.leases) == 1
    finally:
        c.close()
        orch.close()


def test_two_full_disks_in_a_row_each_requeue_a_silent_lease_on_time(small_disk: Path, endpoint: str) -> None:
    """The reserve is held again as soon as space returns, and kept for requeues while it is out: the disk fills,
    a silent lease is requeued in the reserve's space, a completion whose trial file would take what is left of
    that space is refused "storage full" (its lease kept); space returns for only 0.3 s (as between two full
    disks of the chaos soak) and the disk fills again; a second lease, renewed until then, goes silent and is
    requeued on time too, in the reserve held again in between (before, the daemon looked for space once a
    second, so the second requeue waited for space)."""
    data = small_disk / "data"
    ttl = 1.0
    orch = Orchestrator(data, listen=[endpoint], lease_ttl_s=ttl, monitor=False).start()
    c = Client.connect(endpoint, timeout=10.0)
    renewing = threading.Event()
    renewer: threading.Thread | None = None
    try:
        wait_ready(c.session, c.lab)
        exp = c.call(SUBMIT, SubmitRequest(spec=make_spec(budget={"max_trials": 2}))).experiment_id
        learn = c.call(LEASE, LeaseRequest(worker=LEARN, wait_s=0)).lease
        assert learn is not None
        two = [TrialSpec(policy=RandomPolicySpec(), seed=k) for k in range(2)]
        c.call(COMPLETE, Completion(lease_id=learn.lease_id, worker_id=LEARN.worker_id, outcome="done",
                                    proposal=Proposal(iteration=0, trials=two)))
        first_leased = time.monotonic()
        first = c.call(LEASE, LeaseRequest(worker=SIM, wait_s=0)).lease  # its worker stops at once
        second = c.call(LEASE, LeaseRequest(worker=SIM2, wait_s=0)).lease  # renewed until the second full disk
        assert first is not None and second is not None and orch.reserve.held
        assert isinstance(first.job, RolloutJob) and isinstance(second.job, RolloutJob)
        trial_of = {first.lease_id: first.job.trial_index, second.lease_id: second.job.trial_index}
        last_renewal = [time.monotonic()]

        def renew() -> None:
            while renewing.is_set():
                sent = time.monotonic()
                with contextlib.suppress(StorageFullError):  # refused, yet the deadline in memory is extended
                    c.call(RENEW, RenewRequest(lease_id=second.lease_id, worker_id=SIM2.worker_id))
                last_renewal[0] = sent
                time.sleep(ttl / 3)

        renewing.set()
        renewer = threading.Thread(target=renew, daemon=True)
        renewer.start()

        def requeued_within(trial_idx: int, since: float) -> float:
            """Seconds from ``since`` until the trial is queued again (or past the target when it is not)."""
            while time.monotonic() < since + ttl + 3.0:
                with contextlib.suppress(StorageFullError):  # a read in a burst the full disk rolled back
                    if c.call(TRIALS, TrialsRequest(experiment_id=exp)).trials[trial_idx].state == "queued":
                        return time.monotonic() - since
                time.sleep(0.05)
            return float("inf")

        filler = fill(small_disk, leave=0)
        waited = requeued_within(trial_of[first.lease_id], since=first_leased)
        assert waited < ttl + 0.5, waited  # in the reserve's space
        assert orch.engine.storage_full and not orch.reserve.held
        small = Completion(lease_id=second.lease_id, worker_id=SIM2.worker_id, outcome="done", result=SMALL_RESULT,
                           mcap_b64=base64.b64encode(SMALL_FILE).decode())
        with pytest.raises(StorageFullError):  # its file would take the space the reserve freed: refused, still leased
            c.call(COMPLETE, small)
        filler.unlink()  # space returns, briefly
        time.sleep(0.3)
        filler = fill(small_disk, leave=0)  # full again
        held_again = orch.reserve.held
        renewing.clear()
        renewer.join(10)
        assert held_again, "the reserve was not held again while there was space"
        waited = requeued_within(trial_of[second.lease_id], since=last_renewal[0])
        assert waited < ttl + 0.5, waited  # in the reserve held again in between
        assert filler.exists() and orch.crashed is None
    finally:
        renewing.clear()
        if renewer is not None:
            renewer.join(10)
        c.close()
        orch.close()


def test_an_orchestrator_restarted_on_a_full_disk_with_its_reserve_spent_starts_when_space_returns(
        small_disk: Path, endpoint: str) -> None:
    """An orchestrator whose reserve went to a requeue is killed while the disk is still full: the next one has
    no reserve to release for its start-up commit. It waits for space (it used to exit, and in the chaos soak the
    lab stayed down until the next restart) and starts once space returns, its reserve held again."""
    data = small_disk / "data"
    orch = Orchestrator(data, listen=[endpoint], lease_ttl_s=0.5, monitor=False).start()
    c = Client.connect(endpoint, timeout=10.0)
    try:
        wait_ready(c.session, c.lab)
        c.call(SUBMIT, SubmitRequest(spec=make_spec(budget={"max_trials": 1})))
        assert c.call(LEASE, LeaseRequest(worker=LEARN, wait_s=0)).lease is not None  # never renewed
        filler = fill(small_disk, leave=0)
        deadline = time.monotonic() + 10
        while orch.reserve.held and time.monotonic() < deadline:  # the expiry commits in the reserve's space
            time.sleep(0.05)
        assert not orch.reserve.held
    finally:
        c.close()
        orch.close()
    rest = fill(small_disk, leave=0, name="rest")  # what the requeue left of the reserve's space goes too
    started: list[Orchestrator] = []
    failed: list[BaseException] = []

    def start() -> None:
        try:
            started.append(Orchestrator(data, listen=[endpoint], monitor=False).start())
        except BaseException as e:
            failed.append(e)

    starter = threading.Thread(target=start, daemon=True)
    starter.start()
    starter.join(2.0)
    assert not failed, failed  # it did not give up on the full disk
    assert starter.is_alive()  # it waits for space
    filler.unlink()
    rest.unlink()
    starter.join(20)
    assert started and not failed, failed
    orch = started[0]
    c = Client.connect(endpoint, timeout=10.0)
    try:
        wait_ready(c.session, c.lab)
        assert not c.call(STATUS, StatusRequest()).storage_full and orch.reserve.held and orch.crashed is None
        assert c.call(LEASE, LeaseRequest(worker=LEARN, wait_s=0)).lease is not None  # the requeued learn job
    finally:
        c.close()
        orch.close()
