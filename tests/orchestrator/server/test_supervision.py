"""A lab that no damaged record takes down: quarantine at start-up, and an engine that dies ends the process."""

from __future__ import annotations

import sqlite3
import threading
import time
from pathlib import Path

import pytest

from orchestrator.cli import serve
from schemas.errors import GplabError, UnreadableError
from schemas.messages import Completion, LeaseRequest, WorkerDescriptor
from tests.helpers.engine import LEARN, SIM, Clock, open_engine, propose, result, tx
from tests.helpers.specs import make_spec


def damage(db_path: Path, sql: str, *args: object) -> None:
    db = sqlite3.connect(str(db_path))
    db.execute(sql, args)
    db.commit()
    db.close()


def test_unreadable_experiments_are_quarantined_and_the_rest_of_the_lab_starts(tmp_path: Path) -> None:
    e = open_engine(tmp_path, Clock())
    bad_spec = tx(e, e.submit, make_spec(name="a"))
    bad_trial = tx(e, e.submit, make_spec(name="b"))
    good = tx(e, e.submit, make_spec(name="c"))
    for _ in range(3):
        propose(e, 2)
    lease = tx(e, e.lease, LeaseRequest(worker=SIM))
    tx(e, e.complete, Completion(lease_id=lease.lease_id, worker_id=SIM.worker_id, outcome="done", result=result()))
    e.store.close()
    db = tmp_path / "gplab.db"
    damage(db, "UPDATE experiments SET spec=? WHERE id=?", '{"name": "a", "robot": "toaster"}', bad_spec)
    damage(db, "UPDATE trials SET spec=? WHERE experiment_id=? AND idx=0", '{"policy": {"kind": "random"}, '
           '"seed": NaN}', bad_trial)  # the NaN a pre-contract orchestrator could have stored
    damage(db, "UPDATE workers SET descriptor='{not json' WHERE id=?", SIM.worker_id)
    e2 = open_engine(tmp_path, Clock())  # starts: no exception for damaged rows
    assert sorted(x for x, _ in e2.quarantined) == sorted([bad_spec, bad_trial])
    st = {s.experiment_id: s for s in e2.queries.status()}
    assert st[bad_spec].state == st[bad_trial].state == "quarantined" and st[good].state == "running"
    assert "robot" in (st[bad_spec].reason or "") and "seed" in (st[bad_trial].reason or "")
    with pytest.raises(UnreadableError, match="cannot be read") as info:
        e2.queries.trial_records(bad_trial)
    assert isinstance(info.value, GplabError)  # refused like any bad request, no index rebuild
    assert set(e2.index.specs) == {good}
    got = {tx(e2, e2.lease, LeaseRequest(worker=SIM)).job.experiment_id for _ in range(2)}
    assert got == {good}  # the healthy experiment is served
    assert tx(e2, e2.lease, LeaseRequest(worker=LEARN)) is None
    rows = {w.id: w for w in e2.store.workers()}  # the unreadable row was forgotten; the worker registered again
    assert WorkerDescriptor.model_validate_json(rows[SIM.worker_id].descriptor) == SIM


class FakeOrchestrator:
    def __init__(self) -> None:
        self.crashed: BaseException | None = None
        self.closed = False

    def close(self) -> None:
        self.closed = True


def test_serve_exits_non_zero_soon_after_the_engine_dies() -> None:
    orch = FakeOrchestrator()
    threading.Timer(0.3, lambda: setattr(orch, "crashed", RuntimeError("boom"))).start()
    t0 = time.monotonic()
    assert serve(orch, lambda: False, poll_s=0.05) == 1
    assert orch.closed and time.monotonic() - t0 < 1.0
    calm = FakeOrchestrator()
    stop_at = time.monotonic() + 0.2
    assert serve(calm, lambda: time.monotonic() > stop_at, poll_s=0.05) == 0 and calm.closed


def test_the_engine_thread_records_what_killed_it(daemon, monkeypatch) -> None:
    orch, _client = daemon

    def broken() -> float:
        raise RuntimeError("a bug in the engine loop")

    monkeypatch.setattr(orch, "_next_timeout", broken)
    orch.inbox.put(("alive", "nobody"))  # wakes the loop
    deadline = time.monotonic() + 3.0
    while orch.crashed is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert isinstance(orch.crashed, RuntimeError) and "bug" in str(orch.crashed)
