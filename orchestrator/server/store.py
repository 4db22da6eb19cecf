"""SQLite store of the orchestrator: experiments, trials, jobs, leases, workers, proposals.

Only the orchestrator's engine thread opens this database. It runs in WAL mode with
``synchronous=FULL`` by default (a commit survives power loss; ``NORMAL`` survives a crash of
the process but may lose the last commits on power loss); the engine groups the transitions of a
burst of requests into one commit (each transition inside its own SAVEPOINT, so one bad request
rolls back alone) and replies only after the commit, so nothing that was acknowledged is lost.

Every read returns frozen row dataclasses (:mod:`orchestrator.server.rows`), selected by an explicit
column list: the row type's field names, in order. The schema and :data:`STORE_VERSION` are the on-disk
format (:mod:`orchestrator.server.migrations`); changing either needs a migration.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import fields
from pathlib import Path
from typing import Any

from orchestrator.server.migrations import migrate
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


def _columns(row_type: type) -> str:
    """The SELECT list of a row type: its field names, in order (each row is built positionally)."""
    return ", ".join(f.name for f in fields(row_type))


_EXPERIMENT_COLS = _columns(ExperimentRow)
_TRIAL_COLS = _columns(TrialRow)
_JOB_COLS = _columns(JobRow)
_PROPOSAL_COLS = _columns(ProposalRow)
_WORKER_COLS = _columns(WorkerRow)
_NAMED_MODEL_COLS = _columns(NamedModelRow)
_PIN_COLS = _columns(ModelPinRow)


class Store:
    """Thin typed access to the database; callers group calls with :meth:`transaction`."""

    def __init__(self, path: Path, synchronous: str = "FULL") -> None:
        if synchronous.upper() not in ("FULL", "NORMAL"):
            raise ValueError(f"synchronous must be FULL or NORMAL, got {synchronous!r}")
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.db = sqlite3.connect(str(path), isolation_level=None, check_same_thread=False)
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute(f"PRAGMA synchronous={synchronous.upper()}")
        self.db.execute("PRAGMA foreign_keys=ON")
        self.version = migrate(self.db, str(path))
        self._sp = 0

    def close(self) -> None:
        self.db.close()

    # ------------------------------------------------------------------ transactions
    @contextmanager
    def transaction(self) -> Iterator[None]:
        """One commit for a group of transitions (BEGIN IMMEDIATE ... COMMIT)."""
        self.db.execute("BEGIN IMMEDIATE")
        try:
            yield
        except BaseException:
            self.db.execute("ROLLBACK")
            raise
        self.db.execute("COMMIT")

    @contextmanager
    def savepoint(self) -> Iterator[None]:
        """One transition inside a group commit: rolled back alone if it raises."""
        self._sp += 1
        name = f"sp{self._sp}"
        self.db.execute(f"SAVEPOINT {name}")
        try:
            yield
        except BaseException:
            self.db.execute(f"ROLLBACK TO {name}")
            self.db.execute(f"RELEASE {name}")
            raise
        self.db.execute(f"RELEASE {name}")

    # ------------------------------------------------------------------ experiments
    def next_seq(self) -> int:
        row = self.db.execute("SELECT COALESCE(MAX(seq), 0) + 1 FROM experiments").fetchone()
        return int(row[0])

    def insert_experiment(self, exp_id: str, seq: int, name: str, spec_json: str, robot: str,
                          algorithm: str, priority: int, now: float, request_id: str | None = None,
                          owner: str | None = None, max_trials: int = 0) -> None:
        self.db.execute(
            "INSERT INTO experiments (id, seq, name, spec, robot, algorithm, priority, state, created_at, request_id,"
            " owner, max_trials) VALUES (?, ?, ?, ?, ?, ?, ?, 'running', ?, ?, ?, ?)",
            (exp_id, seq, name, spec_json, robot, algorithm, priority, now, request_id, owner, max_trials),
        )

    def experiment_by_request(self, request_id: str, owner: str | None = None) -> ExperimentRow | None:
        """The experiment a submit with this client request id created for ``owner``, if any (request ids are
        each identity's own: the unique index is on the owner and the id, ``None`` an owner of its own)."""
        row = self.db.execute(f"SELECT {_EXPERIMENT_COLS} FROM experiments WHERE COALESCE(owner, '')=?"
                              " AND request_id=?", (owner or "", request_id)).fetchone()
        return ExperimentRow(*row) if row else None

    def experiment(self, exp_id: str) -> ExperimentRow | None:
        row = self.db.execute(f"SELECT {_EXPERIMENT_COLS} FROM experiments WHERE id=?", (exp_id,)).fetchone()
        return ExperimentRow(*row) if row else None

    def experiments(self, state: str | None = None) -> list[ExperimentRow]:
        """Every experiment (or those in ``state``), oldest first."""
        if state is None:
            rows = self.db.execute(f"SELECT {_EXPERIMENT_COLS} FROM experiments ORDER BY seq")
        else:
            rows = self.db.execute(f"SELECT {_EXPERIMENT_COLS} FROM experiments WHERE state=? ORDER BY seq", (state,))
        return [ExperimentRow(*r) for r in rows]

    def finish_experiment(self, exp_id: str, state: str, reason: str, now: float) -> None:
        self.db.execute("UPDATE experiments SET state=?, reason=?, finished_at=? WHERE id=?",
                        (state, reason, now, exp_id))

    def set_iteration(self, exp_id: str, iteration: int, strategy_stop: bool) -> None:
        self.db.execute("UPDATE experiments SET iteration=?, strategy_stop=? WHERE id=?",
                        (iteration, int(strategy_stop), exp_id))

    # ------------------------------------------------------------------ trials
    def insert_trial(self, exp_id: str, idx: int, spec_json: str, iteration: int) -> None:
        self.db.execute(
            "INSERT INTO trials (experiment_id, idx, state, spec, iteration) VALUES (?, ?, 'queued', ?, ?)",
            (exp_id, idx, spec_json, iteration),
        )

    def trial_count(self, exp_id: str) -> int:
        return int(self.db.execute("SELECT COUNT(*) FROM trials WHERE experiment_id=?", (exp_id,)).fetchone()[0])

    def trial(self, exp_id: str, idx: int) -> TrialRow | None:
        row = self.db.execute(f"SELECT {_TRIAL_COLS} FROM trials WHERE experiment_id=? AND idx=?",
                              (exp_id, idx)).fetchone()
        return TrialRow(*row) if row else None

    def trials(self, exp_id: str, since: int = 0, limit: int | None = None) -> list[TrialRow]:
        """The trials with index ``>= since`` in index order, at most ``limit`` (a range of the primary key)."""
        return [TrialRow(*r) for r in self.db.execute(
            f"SELECT {_TRIAL_COLS} FROM trials WHERE experiment_id=? AND idx>=? ORDER BY idx LIMIT ?",
            (exp_id, since, -1 if limit is None else limit))]

    def set_trial_state(self, exp_id: str, idx: int, state: str, worker_id: str | None = None,
                        attempts: int | None = None, reason: str | None = None) -> None:
        self.db.execute(
            "UPDATE trials SET state=?, worker_id=COALESCE(?, worker_id), attempts=COALESCE(?, attempts),"
            " failure_reason=COALESCE(?, failure_reason) WHERE experiment_id=? AND idx=?",
            (state, worker_id, attempts, reason, exp_id, idx),
        )

    def complete_trial(self, exp_id: str, idx: int, result: dict[str, Any], mcap_path: str | None,
                       worker_id: str, mcap_size: int | None = None, mcap_sha256: str | None = None) -> None:
        self.db.execute(
            "UPDATE trials SET state='done', result=?, mcap_path=?, worker_id=?, total_cost=?, success=?,"
            " interaction_s=?, failure_reason=?, mcap_size=?, mcap_sha256=? WHERE experiment_id=? AND idx=?",
            (json.dumps(result), mcap_path, worker_id, result["total_cost"], int(result["success"]),
             result["interaction_s"], result.get("failure_reason"), mcap_size, mcap_sha256, exp_id, idx),
        )

    def first_open_trial(self, exp_id: str) -> int | None:
        """The lowest index of a trial still queued or running (``None``: every trial is final)."""
        row = self.db.execute("SELECT MIN(idx) FROM trials WHERE experiment_id=? AND state IN ('queued', 'running')",
                              (exp_id,)).fetchone()
        return None if row[0] is None else int(row[0])

    def next_proposal_iteration(self, exp_id: str) -> int:
        """One past the highest iteration of a stored proposal (0: none)."""
        row = self.db.execute("SELECT MAX(iteration) FROM proposals WHERE experiment_id=?", (exp_id,)).fetchone()
        return 0 if row[0] is None else int(row[0]) + 1

    def trial_counts(self, exp_id: str) -> dict[str, int]:
        rows = self.db.execute("SELECT state, COUNT(*) FROM trials WHERE experiment_id=? GROUP BY state",
                               (exp_id,))
        return {str(r[0]): int(r[1]) for r in rows}

    def trial_aggregates(self, exp_id: str) -> TrialAggregates:
        """Best cost and its trial (ties: the lower index), any success and interaction seconds of the done trials."""
        best = self.db.execute(
            "SELECT total_cost, idx FROM trials WHERE experiment_id=? AND state='done'"
            " AND failure_reason IS NULL ORDER BY total_cost ASC, idx ASC LIMIT 1", (exp_id,)).fetchone()
        agg = self.db.execute(
            "SELECT COALESCE(MAX(success), 0), COALESCE(SUM(interaction_s), 0) FROM trials"
            " WHERE experiment_id=? AND state='done'", (exp_id,)).fetchone()
        if best is None:
            return TrialAggregates(None, None, bool(agg[0]), float(agg[1]))
        return TrialAggregates(float(best[0]), int(best[1]), bool(agg[0]), float(agg[1]))

    # ------------------------------------------------------------------ jobs
    def insert_job(self, exp_id: str, kind: str, capability: str, trial_idx: int | None,
                   iteration: int | None, now: float) -> int:
        cur = self.db.execute(
            "INSERT INTO jobs (experiment_id, kind, capability, trial_idx, iteration, state, created_at,"
            " updated_at) VALUES (?, ?, ?, ?, ?, 'queued', ?, ?)",
            (exp_id, kind, capability, trial_idx, iteration, now, now),
        )
        assert cur.lastrowid is not None
        return cur.lastrowid

    def job(self, job_id: int) -> JobRow | None:
        row = self.db.execute(f"SELECT {_JOB_COLS} FROM jobs WHERE id=?", (job_id,)).fetchone()
        return JobRow(*row) if row else None

    def job_by_lease(self, lease_id: str) -> JobRow | None:
        row = self.db.execute(f"SELECT {_JOB_COLS} FROM jobs WHERE lease_id=?", (lease_id,)).fetchone()
        return JobRow(*row) if row else None

    def jobs_in_state(self, state: str) -> list[JobRow]:
        return [JobRow(*r) for r in self.db.execute(f"SELECT {_JOB_COLS} FROM jobs WHERE state=? ORDER BY id",
                                                    (state,))]

    def jobs_of(self, exp_id: str, states: tuple[str, ...]) -> list[JobRow]:
        marks = ",".join("?" * len(states))
        return [JobRow(*r) for r in self.db.execute(
            f"SELECT {_JOB_COLS} FROM jobs WHERE experiment_id=? AND state IN ({marks}) ORDER BY id",
            (exp_id, *states))]

    def open_jobs(self, exp_id: str, kind: str) -> int:
        return int(self.db.execute(
            "SELECT COUNT(*) FROM jobs WHERE experiment_id=? AND kind=? AND state IN ('queued', 'leased')",
            (exp_id, kind)).fetchone()[0])

    def lease_job(self, job_id: int, lease_id: str, worker_id: str, deadline: float, now: float,
                  holder: str | None = None, mono_deadline: float | None = None) -> None:
        self.db.execute(
            "UPDATE jobs SET state='leased', lease_id=?, worker_id=?, deadline=?, holder=?, updated_at=?,"
            " mono_deadline=? WHERE id=?", (lease_id, worker_id, deadline, holder, now, mono_deadline, job_id),
        )

    def bind_holder(self, job_id: int, holder: str) -> None:
        """Record the identity of a lease taken before version 4 (by its first accepted renewal or completion)."""
        self.db.execute("UPDATE jobs SET holder=? WHERE id=? AND holder IS NULL", (holder, job_id))

    def renew_job(self, job_id: int, deadline: float, mono_deadline: float | None = None) -> None:
        """A lease's new deadline: wall-clock (for people) and monotonic (what a restart keeps)."""
        self.db.execute("UPDATE jobs SET deadline=?, mono_deadline=? WHERE id=?", (deadline, mono_deadline, job_id))

    def finish_job(self, job_id: int, state: str, now: float, reason: str | None = None) -> None:
        self.db.execute("UPDATE jobs SET state=?, reason=?, updated_at=? WHERE id=?",
                        (state, reason, now, job_id))

    def requeue_job(self, job_id: int, attempt: int, now: float) -> None:
        self.db.execute(
            "UPDATE jobs SET state='queued', attempt=?, lease_id=NULL, worker_id=NULL, deadline=NULL,"
            " mono_deadline=NULL, updated_at=? WHERE id=?", (attempt, now, job_id))

    def record_failure(self, job_id: int, attempt: int, worker_id: str | None, reason: str, now: float) -> None:
        self.db.execute("INSERT INTO job_failures VALUES (?, ?, ?, ?, ?)", (job_id, attempt, worker_id, reason, now))

    def meta(self, key: str) -> str | None:
        """A value of the ``meta`` table (``None``: not set)."""
        row = self.db.execute("SELECT value FROM meta WHERE key=?", (key,)).fetchone()
        return None if row is None else str(row[0])

    def set_meta(self, key: str, value: str) -> None:
        self.db.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, value))

    # ------------------------------------------------------------------ proposals
    def insert_proposal(self, exp_id: str, iteration: int, body: str, now: float) -> None:
        self.db.execute("INSERT OR REPLACE INTO proposals VALUES (?, ?, ?, ?)", (exp_id, iteration, body, now))

    def proposals(self, exp_id: str, since: int = 0, limit: int | None = None) -> list[ProposalRow]:
        """The proposals of iteration ``>= since`` in iteration order, at most ``limit``."""
        return [ProposalRow(*r) for r in self.db.execute(
            f"SELECT {_PROPOSAL_COLS} FROM proposals WHERE experiment_id=? AND iteration>=? ORDER BY iteration"
            " LIMIT ?", (exp_id, since, -1 if limit is None else limit))]

    # ------------------------------------------------------------------ workers
    def upsert_worker(self, worker_id: str, descriptor_json: str, alive: bool, now: float,
                      identity: str | None = None) -> None:
        """Insert or update a worker's row; its identity, once recorded, is kept."""
        self.db.execute(
            "INSERT INTO workers (id, descriptor, alive, last_seen, identity) VALUES (?, ?, ?, ?, ?)"
            " ON CONFLICT(id) DO UPDATE SET descriptor=excluded.descriptor, alive=excluded.alive,"
            " last_seen=excluded.last_seen, identity=COALESCE(workers.identity, excluded.identity)",
            (worker_id, descriptor_json, int(alive), now, identity))

    def set_worker_alive(self, worker_id: str, alive: bool, now: float) -> None:
        self.db.execute("UPDATE workers SET alive=?, last_seen=? WHERE id=?", (int(alive), now, worker_id))

    def delete_worker(self, worker_id: str) -> None:
        self.db.execute("DELETE FROM workers WHERE id=?", (worker_id,))

    def count_worker_job(self, worker_id: str) -> None:
        self.db.execute("UPDATE workers SET jobs_done=jobs_done+1 WHERE id=?", (worker_id,))

    def workers(self) -> list[WorkerRow]:
        return [WorkerRow(*r) for r in self.db.execute(f"SELECT {_WORKER_COLS} FROM workers ORDER BY id")]

    # ------------------------------------------------------------------ named models
    def named_model(self, name: str) -> NamedModelRow | None:
        row = self.db.execute(f"SELECT {_NAMED_MODEL_COLS} FROM named_models WHERE name=?", (name,)).fetchone()
        return NamedModelRow(*row) if row else None

    def named_models(self) -> list[NamedModelRow]:
        """Every model name, by name."""
        return [NamedModelRow(*r) for r in self.db.execute(
            f"SELECT {_NAMED_MODEL_COLS} FROM named_models ORDER BY name")]

    def hold_model_name(self, name: str, exp_id: str, robot: str, algorithm: str, now: float) -> None:
        """Give ``name`` to ``exp_id``, pointing at no artifact yet (replaces an earlier holder's row)."""
        self.db.execute(
            "INSERT OR REPLACE INTO named_models (name, experiment_id, iteration, sha256, size, robot, algorithm,"
            " created_at, updated_at) VALUES (?, ?, NULL, NULL, NULL, ?, ?, ?, ?)",
            (name, exp_id, robot, algorithm, now, now))

    def point_model_name(self, name: str, exp_id: str, iteration: int, sha256: str, size: int, now: float) -> int:
        """Point the name ``exp_id`` holds at one of its artifacts; returns the rows changed (0: not its name)."""
        cur = self.db.execute(
            "UPDATE named_models SET iteration=?, sha256=?, size=?, updated_at=? WHERE name=? AND experiment_id=?",
            (iteration, sha256, size, now, name, exp_id))
        return cur.rowcount

    def insert_pin(self, pin: ModelPinRow) -> None:
        self.db.execute(f"INSERT INTO model_pins ({_PIN_COLS}) VALUES (?, ?, ?, ?, ?, ?, ?)",
                        (pin.experiment_id, pin.name, pin.source_experiment, pin.iteration, pin.sha256, pin.size,
                         pin.created_at))

    def pin(self, exp_id: str) -> ModelPinRow | None:
        """The named model artifact ``exp_id`` was pinned to at submit, if it starts from one."""
        row = self.db.execute(f"SELECT {_PIN_COLS} FROM model_pins WHERE experiment_id=?", (exp_id,)).fetchone()
        return ModelPinRow(*row) if row else None
