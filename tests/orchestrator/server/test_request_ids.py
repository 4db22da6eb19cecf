"""Submit request ids are each identity's own, and one id names one spec (issue 25, item 7a): a retried
submit gets its experiment, the same id from another identity is a submit of its own, and the same identity's
id with another spec is refused with the id named; store version 6 keys the unique index by owner."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest
import zenoh

from orchestrator.client.bus import Client, client_config, wait_ready
from orchestrator.server.daemon import Orchestrator
from orchestrator.server.migrations import MIGRATIONS, SCHEMA, STORE_VERSION
from orchestrator.server.store import Store
from schemas import keys
from schemas.endpoints import STATUS, SUBMIT
from schemas.errors import ConflictError
from schemas.messages import StatusRequest, SubmitRequest
from tests.helpers.engine import Clock, open_engine, tx
from tests.helpers.specs import make_spec


def test_a_request_id_is_its_identity_s_own_and_names_one_spec(tmp_path: Path) -> None:
    e = open_engine(tmp_path, Clock())
    first = tx(e, e.submit, make_spec(), "submit-1", "alice")
    assert tx(e, e.submit, make_spec(), "submit-1", "alice") == first  # a retry: the same experiment
    bobs = tx(e, e.submit, make_spec(), "submit-1", "bob")  # bob's own id: his own experiment
    assert bobs != first and e.queries.experiment(bobs).owner == "bob"
    mine = tx(e, e.submit, make_spec(), "submit-1")  # in-process (no identity): an owner of its own too
    assert mine not in (first, bobs) and tx(e, e.submit, make_spec(), "submit-1") == mine
    with pytest.raises(ConflictError, match=f"request_id 'submit-1' was used by identity 'alice' for experiment "
                       f"{first} with another spec: .*nothing was submitted"):
        tx(e, e.submit, make_spec(priority=3), "submit-1", "alice")
    with pytest.raises(ConflictError, match="request_id 'submit-1' was used by this caller for experiment"):
        e.submitted_before("submit-1", None, make_spec(name="other"))
    assert len(e.status()) == 3 and e.submitted_before("submit-1", "carol") is None
    e.store.close()
    again = open_engine(tmp_path, Clock())  # kept across a restart
    assert (again.submitted_before("submit-1", "alice", make_spec()), again.submitted_before("submit-1", "bob")) == (
        first, bobs)


def test_a_version_5_database_keys_its_request_ids_by_owner(tmp_path: Path) -> None:
    """A database an orchestrator of store version 5 wrote (request ids unique over the lab) opens at version 6:
    its experiments keep their ids, and another owner may then use one of them."""
    path = tmp_path / "gplab.db"
    db = sqlite3.connect(str(path))
    db.executescript(SCHEMA)
    db.execute("INSERT INTO meta VALUES ('version', '5')")
    for version, steps in MIGRATIONS:
        if version <= 5:
            for step in steps:
                db.execute(step) if isinstance(step, str) else step(db)
    insert = ("INSERT INTO experiments (id, seq, name, spec, robot, algorithm, priority, state, created_at, request_id,"
              " owner) VALUES (?, ?, 'v5', '{}', 'cartpole', 'random', 0, 'done', 1.0, ?, ?)")
    db.execute(insert, ("v5-0001-abc", 1, "req-1", "alice"))
    with pytest.raises(sqlite3.IntegrityError):  # version 5: one id per lab
        db.execute(insert, ("v5-0002-def", 2, "req-1", "bob"))
    db.commit()
    db.close()
    s = Store(path)
    assert s.version == 5 and STORE_VERSION == 6
    assert s.experiment_by_request("req-1", "alice").id == "v5-0001-abc"  # type: ignore[union-attr]
    assert s.experiment_by_request("req-1", "bob") is None
    with s.transaction():
        s.insert_experiment("v6-0002-def", 2, "v6", "{}", "cartpole", "random", 0, 2.0, "req-1", "bob")
        s.insert_experiment("v6-0003-abc", 3, "v6", "{}", "cartpole", "random", 0, 2.0, "req-1", None)
    assert s.experiment_by_request("req-1", "bob").id == "v6-0002-def"  # type: ignore[union-attr]
    assert s.experiment_by_request("req-1").id == "v6-0003-abc"  # type: ignore[union-attr]
    with pytest.raises(sqlite3.IntegrityError), s.transaction():  # still one experiment per owner and id
        s.insert_experiment("v6-0004-abc", 4, "v6", "{}", "cartpole", "random", 0, 2.0, "req-1", "alice")
    with pytest.raises(sqlite3.IntegrityError), s.transaction():
        s.insert_experiment("v6-0005-abc", 5, "v6", "{}", "cartpole", "random", 0, 2.0, "req-1", None)
    plan = s.db.execute("EXPLAIN QUERY PLAN SELECT id FROM experiments WHERE COALESCE(owner, '')=? AND request_id=?",
                        ("bob", "req-1")).fetchall()
    assert "experiments_request" in str(plan)  # the lookup uses the index
    s.close()
    assert Store(path).version == STORE_VERSION


@pytest.mark.integration
def test_the_daemon_keys_request_ids_by_the_identity_in_the_key(tmp_path: Path, endpoint: str) -> None:
    orch = Orchestrator(tmp_path / "data", listen=[endpoint], monitor=False).start()
    alice = Client(zenoh.open(client_config([endpoint])), keys.DEFAULT_LAB, timeout=10.0, identity="alice")
    bob = Client(zenoh.open(client_config([endpoint])), keys.DEFAULT_LAB, timeout=10.0, identity="bob")
    try:
        wait_ready(alice.session, alice.lab)
        req = SubmitRequest(spec=make_spec(), request_id="submit-1")
        first = alice.call(SUBMIT, req)
        again = alice.call(SUBMIT, req)
        assert (again.experiment_id, again.existing, first.existing) == (first.experiment_id, True, False)
        bobs = bob.call(SUBMIT, req)  # the same id under bob's key: bob's own experiment
        assert bobs.experiment_id != first.experiment_id and not bobs.existing
        with pytest.raises(ConflictError, match="request_id 'submit-1' was used by identity 'alice' for experiment "
                           f"{first.experiment_id} with another spec"):
            alice.call(SUBMIT, SubmitRequest(spec=make_spec(name="changed"), request_id="submit-1"))
        owners = {st.experiment_id: st.owner for st in alice.call(STATUS, StatusRequest()).experiments}
        assert owners == {first.experiment_id: "alice", bobs.experiment_id: "bob"}
    finally:
        alice.close()
        bob.close()
        orch.close()
