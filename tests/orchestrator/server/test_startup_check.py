"""The start-up check reads each stored row once per contract: the final trials and the proposals a check read
are not read again at the next start-up (so 10^5 trials do not cost a full scan each time), the rows after
them are, and a changed contract (an upgrade) reads every row again."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import pytest

from orchestrator.server import startup
from orchestrator.server.engine import Engine
from schemas.messages import Completion, LeaseRequest
from tests.helpers.engine import SIM, Clock, open_engine, propose, result, tx
from tests.helpers.specs import make_spec

BAD_SPEC = '{"policy": {"kind": "random"}, "seed": NaN}'  # what a pre-contract orchestrator could have stored


def _damage(db: Path, exp: str, idx: int) -> None:
    conn = sqlite3.connect(str(db))
    conn.execute("UPDATE trials SET spec=? WHERE experiment_id=? AND idx=?", (BAD_SPEC, exp, idx))
    conn.commit()
    conn.close()


def _run(e: Engine, n: int) -> None:
    for _ in range(n):
        lease = tx(e, e.lease, LeaseRequest(worker=SIM))
        assert lease is not None
        tx(e, e.complete, Completion(lease_id=lease.lease_id, worker_id=SIM.worker_id, outcome="done",
                                     result=result()))


def _opened(tmp: Path, trials: int, done: int) -> str:
    e = open_engine(tmp, Clock())
    exp = tx(e, e.submit, make_spec(budget={"max_trials": 20},
                                    algorithm={"kind": "random", "bounds": [[-1, 1]] * 4, "batch_size": trials}))
    propose(e, trials)
    _run(e, done)
    e.store.close()
    e2 = open_engine(tmp, Clock())  # the check reads every row and marks the final ones
    assert e2.quarantined == []
    mark = json.loads(e2.store.meta(startup.CHECKED_KEY + exp) or "{}")
    assert mark["trial"] == done and mark["iteration"] == 1 and mark["contract"] == startup.contract_fingerprint()
    e2.store.close()
    return str(exp)


def test_rows_after_the_mark_are_checked_again(tmp_path: Path) -> None:
    exp = _opened(tmp_path, trials=4, done=2)
    _damage(tmp_path / "gplab.db", exp, 2)  # trial 2 was still open at the last check
    e = open_engine(tmp_path, Clock())
    assert [x for x, _ in e.quarantined] == [exp] and "seed" in e.quarantined[0][1]


def test_a_final_row_already_checked_is_not_read_again(tmp_path: Path) -> None:
    exp = _opened(tmp_path, trials=4, done=2)
    _damage(tmp_path / "gplab.db", exp, 1)  # a hand edit of a final row the last check read
    e = open_engine(tmp_path, Clock())
    assert e.quarantined == []  # not read at start-up: a page that holds it is refused, like any bad row
    assert startup.checked_rows(e.store, exp, startup.contract_fingerprint()) == (2, 1)


def test_a_changed_contract_reads_every_row_again(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    exp = _opened(tmp_path, trials=4, done=2)
    _damage(tmp_path / "gplab.db", exp, 0)
    monkeypatch.setattr(startup, "contract_fingerprint", lambda: "an-upgrade")
    e = open_engine(tmp_path, Clock())
    assert [x for x, _ in e.quarantined] == [exp]


def test_a_mark_that_does_not_parse_checks_everything(tmp_path: Path) -> None:
    e = open_engine(tmp_path, Clock())
    for bad in ("not json", '{"contract": "x"}', '["a"]', '{"contract": "C", "trial": "z", "iteration": 0}'):
        e.store.set_meta(startup.CHECKED_KEY + "exp", bad)
        assert startup.checked_rows(e.store, "exp", "C") == (0, 0)
    e.store.set_meta(startup.CHECKED_KEY + "exp", '{"contract": "C", "trial": 7, "iteration": 3}')
    assert startup.checked_rows(e.store, "exp", "C") == (7, 3) and startup.checked_rows(e.store, "exp", "D") == (0, 0)
