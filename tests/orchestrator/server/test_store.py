"""The SQLite store: typed rows for every table, the on-disk format, a database written before them opens."""

from __future__ import annotations

import json
import sqlite3
from dataclasses import fields
from pathlib import Path

import pytest

from orchestrator.server.migrations import MIGRATIONS, SCHEMA, STORE_VERSION
from orchestrator.server.rows import (
    ExperimentRow,
    JobRow,
    ModelPinRow,
    NamedModelRow,
    ProposalRow,
    TrialAggregates,
    TrialRow,
    WorkerRow,
)
from orchestrator.server.store import Store
from tests.helpers.specs import make_spec

#: The on-disk format (store version 6): changing a column needs a migration and a new version.
COLUMNS = {
    "experiments": ("id", "seq", "name", "spec", "robot", "algorithm", "priority", "state", "iteration",
                    "strategy_stop", "created_at", "finished_at", "reason", "request_id", "owner", "max_trials"),
    "trials": ("experiment_id", "idx", "state", "spec", "iteration", "result", "attempts", "worker_id", "mcap_path",
               "failure_reason", "total_cost", "success", "interaction_s", "mcap_size", "mcap_sha256"),
    "jobs": ("id", "experiment_id", "kind", "capability", "trial_idx", "iteration", "state", "attempt", "lease_id",
             "worker_id", "deadline", "reason", "created_at", "updated_at", "holder", "mono_deadline"),
    "job_failures": ("job_id", "attempt", "worker_id", "reason", "at"),
    "proposals": ("experiment_id", "iteration", "body", "created_at"),
    "workers": ("id", "descriptor", "alive", "last_seen", "jobs_done", "identity"),
    "named_models": ("name", "experiment_id", "iteration", "sha256", "size", "robot", "algorithm", "created_at",
                     "updated_at"),
    "model_pins": ("experiment_id", "name", "source_experiment", "iteration", "sha256", "size", "created_at"),
    "meta": ("key", "value"),
}
ROWS = {"experiments": ExperimentRow, "trials": TrialRow, "jobs": JobRow, "proposals": ProposalRow,
        "workers": WorkerRow, "named_models": NamedModelRow, "model_pins": ModelPinRow}


def columns(db: sqlite3.Connection, table: str) -> tuple[str, ...]:
    return tuple(str(r[1]) for r in db.execute(f"PRAGMA table_info({table})"))


def test_the_on_disk_format_is_unchanged_and_each_row_type_names_its_columns(tmp_path: Path) -> None:
    s = Store(tmp_path / "gplab.db")
    assert STORE_VERSION == 6 and s.version == 1  # a new database starts at 1 and migrates
    tables = {str(r[0]) for r in s.db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert tables - {"sqlite_sequence"} == set(COLUMNS)
    for table, cols in COLUMNS.items():
        assert columns(s.db, table) == cols, table
    for table, row_type in ROWS.items():
        names = tuple(f.name for f in fields(row_type))
        if row_type is JobRow:  # the bookkeeping columns stay in the database only
            assert names == tuple(c for c in COLUMNS[table] if c not in ("reason", "created_at", "updated_at"))
        else:
            assert names == COLUMNS[table], table
    s.close()


def test_typed_rows_round_trip(tmp_path: Path) -> None:
    s = Store(tmp_path / "gplab.db")
    with s.transaction():
        s.insert_experiment("e-0001-abc", 1, "e", '{"spec": 1}', "cartpole", "bo", 3, 10.0)
        s.insert_trial("e-0001-abc", 0, '{"trial": 0}', 0)
        s.insert_trial("e-0001-abc", 1, '{"trial": 1}', 0)
        s.complete_trial("e-0001-abc", 1, {"total_cost": 2.5, "success": True, "interaction_s": 4.0}, "/x.mcap", "w")
        jid = s.insert_job("e-0001-abc", "rollout", "cartpole", 0, 0, 11.0)
        s.lease_job(jid, "lease-1", "w", 14.0, 11.0, "host-w")
        s.insert_proposal("e-0001-abc", 0, '{"p": 0}', 12.0)
        s.upsert_worker("w", '{"worker_id": "w"}', True, 13.0)
        s.count_worker_job("w")
        s.set_iteration("e-0001-abc", 1, True)
    assert s.experiment("e-0001-abc") == ExperimentRow(
        "e-0001-abc", 1, "e", '{"spec": 1}', "cartpole", "bo", 3, "running", 1, True, 10.0, None, None, None)
    assert s.experiments() == s.experiments("running") == [s.experiment("e-0001-abc")]
    assert s.experiment("nope") is None and s.experiments("done") == []
    queued, done = s.trials("e-0001-abc")
    assert queued == TrialRow("e-0001-abc", 0, "queued", '{"trial": 0}', 0, None, 0, None, None, None, None, None,
                              None)
    assert done.state == "done" and done.success is True and done.total_cost == 2.5 and done.mcap_path == "/x.mcap"
    assert json.loads(done.result or "") == {"total_cost": 2.5, "success": True, "interaction_s": 4.0}
    assert s.trial("e-0001-abc", 1) == done and s.trial("e-0001-abc", 7) is None
    assert s.job(jid) == s.job_by_lease("lease-1") == JobRow(jid, "e-0001-abc", "rollout", "cartpole", 0, 0,
                                                              "leased", 1, "lease-1", "w", 14.0, "host-w")
    assert s.proposals("e-0001-abc") == [ProposalRow("e-0001-abc", 0, '{"p": 0}', 12.0)]
    assert s.workers() == [WorkerRow("w", '{"worker_id": "w"}', True, 13.0, 1)]
    assert isinstance(s.workers()[0].alive, bool) and isinstance(s.experiments()[0].strategy_stop, bool)
    assert s.trial_aggregates("e-0001-abc") == TrialAggregates(2.5, 1, True, 4.0)
    assert s.trial_aggregates("nope") == TrialAggregates(None, None, False, 0.0)
    with pytest.raises(AttributeError):
        s.workers()[0].alive = False  # type: ignore[misc]  # frozen
    s.close()


def test_a_database_written_with_plain_sql_opens(tmp_path: Path) -> None:
    """A database of store version 1 written by an earlier orchestrator (here: the schema and raw SQL) opens."""
    path = tmp_path / "gplab.db"
    db = sqlite3.connect(str(path))
    db.executescript(SCHEMA)
    db.execute("INSERT INTO meta VALUES ('version', '1')")
    db.execute("INSERT INTO experiments VALUES ('old-0001-abc', 1, 'old', '{}', 'cartpole', 'bo', 0, 'done', 2, 1,"
               " 1.0, 2.0, 'trial budget of 1 spent')")
    db.execute("INSERT INTO trials VALUES ('old-0001-abc', 0, 'done', '{}', 0, '{}', 1, 'w', NULL, NULL, 1.5, 0,"
               " 2.0)")
    db.execute("INSERT INTO workers VALUES ('w', '{}', 0, 3.0, 1)")
    db.commit()
    db.close()
    s = Store(path)
    assert s.version == 1  # migrated to version 3 on opening
    (exp,) = s.experiments()
    assert (exp.state, exp.iteration, exp.strategy_stop, exp.finished_at, exp.reason, exp.request_id) == (
        "done", 2, True, 2.0, "trial budget of 1 spent", None)
    (trial,) = s.trials("old-0001-abc")
    assert (trial.success, trial.total_cost, trial.mcap_path, trial.mcap_sha256) == (False, 1.5, None, None)
    assert s.workers()[0].alive is False
    assert s.named_models() == [] and s.pin("old-0001-abc") is None  # the tables of version 3 are there, empty
    s.close()
    assert Store(path).version == STORE_VERSION  # and stays migrated


def test_another_store_version_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "gplab.db"
    Store(path).close()
    db = sqlite3.connect(str(path))
    db.execute("UPDATE meta SET value='99' WHERE key='version'")
    db.commit()
    db.close()
    with pytest.raises(RuntimeError, match="store version 99 is newer"):
        Store(path)


def test_a_version_2_database_gains_the_named_model_tables(tmp_path: Path) -> None:
    """A database an orchestrator of store version 2 wrote opens; names and pins round trip as typed rows."""
    path = tmp_path / "gplab.db"
    db = sqlite3.connect(str(path))
    db.executescript(SCHEMA)
    db.execute("INSERT INTO meta VALUES ('version', '2')")
    for statement in MIGRATIONS[0][1]:  # what version 2 added
        db.execute(statement)
    db.execute("INSERT INTO experiments VALUES ('v2-0001-abc', 1, 'v2', '{}', 'cartpole', 'bo', 0, 'done', 1, 0,"
               " 1.0, 2.0, 'spent', 'req-1')")
    db.commit()
    db.close()
    s = Store(path)
    assert s.version == 2 and s.experiment("v2-0001-abc") is not None
    with s.transaction():
        s.hold_model_name("cp-meta", "v2-0001-abc", "cartpole", "gpmpc", 5.0)
        assert s.point_model_name("cp-meta", "other-0002-def", 1, "a" * 64, 10, 6.0) == 0  # not its name
        assert s.point_model_name("cp-meta", "v2-0001-abc", 1, "a" * 64, 10, 7.0) == 1
        s.insert_pin(ModelPinRow("new-0002-def", "cp-meta", "v2-0001-abc", 1, "a" * 64, 10, 8.0))
    assert s.named_models() == [s.named_model("cp-meta")] == [
        NamedModelRow("cp-meta", "v2-0001-abc", 1, "a" * 64, 10, "cartpole", "gpmpc", 5.0, 7.0)]
    assert s.pin("new-0002-def") == ModelPinRow("new-0002-def", "cp-meta", "v2-0001-abc", 1, "a" * 64, 10, 8.0)
    assert s.named_model("nope") is None and s.pin("v2-0001-abc") is None
    s.close()
    assert Store(path).version == STORE_VERSION


def test_a_version_4_database_gains_each_experiments_trial_budget(tmp_path: Path) -> None:
    """A database an orchestrator of store version 4 wrote (its schema: version 1 and the migrations to 4)
    opens at version 5 with ``max_trials`` filled from each stored spec, 0 where a spec no longer validates;
    ``gplab status`` then reads the budget without parsing a spec."""
    path = tmp_path / "gplab.db"
    db = sqlite3.connect(str(path))
    db.executescript(SCHEMA)
    db.execute("INSERT INTO meta VALUES ('version', '4')")
    for version, steps in MIGRATIONS:
        if version <= 4:
            for step in steps:
                assert isinstance(step, str)  # versions 2-4 were plain SQL
                db.execute(step)
    assert "max_trials" not in columns(db, "experiments")
    good = make_spec(name="v4", budget={"max_trials": 7})
    db.execute("INSERT INTO experiments (id, seq, name, spec, robot, algorithm, priority, state, created_at) VALUES"
               " ('v4-0001-abc', 1, 'v4', ?, 'cartpole', 'random', 0, 'running', 1.0)", (good.model_dump_json(),))
    db.execute("INSERT INTO experiments (id, seq, name, spec, robot, algorithm, priority, state, created_at) VALUES"
               " ('v4-0002-def', 2, 'bad', '{\"robot\": \"toaster\"}', 'toaster', 'bo', 0, 'done', 1.0)")
    db.commit()
    db.close()
    s = Store(path)
    assert s.version == 4 and columns(s.db, "experiments") == COLUMNS["experiments"]
    assert [(r.id, r.max_trials) for r in s.experiments()] == [("v4-0001-abc", 7), ("v4-0002-def", 0)]
    with s.transaction():
        s.insert_experiment("new-0003-abc", 3, "new", "{}", "cartpole", "bo", 0, 2.0, max_trials=3)
    assert s.experiment("new-0003-abc").max_trials == 3  # type: ignore[union-attr]
    s.close()
    assert Store(path).version == STORE_VERSION


def test_a_status_reads_the_trial_budget_from_its_column_and_parses_no_spec(tmp_path: Path,
                                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    from orchestrator.server.artifacts import ArtifactStore
    from orchestrator.server.queries import Queries
    from schemas.specs import ExperimentSpec

    s = Store(tmp_path / "gplab.db")
    spec = make_spec(budget={"max_trials": 5})
    with s.transaction():
        s.insert_experiment("e-0001-abc", 1, "e", spec.model_dump_json(), "cartpole", "random", 0, 1.0,
                            max_trials=spec.budget.max_trials)

    def refuse(*_: object, **__: object) -> ExperimentSpec:
        raise AssertionError("a status parsed a stored spec")

    monkeypatch.setattr(ExperimentSpec, "model_validate_json", refuse)
    (st,) = Queries(s, ArtifactStore(tmp_path)).status()
    assert st.max_trials == 5 and st.state == "running"
    s.close()
