"""The on-disk format of the orchestrator's database: the tables, and the migrations between versions.

Where it sits: :class:`orchestrator.server.store.Store` calls :func:`migrate` when it opens the file.
A new database gets the version-1 tables and then every migration in order, an old one only the
migrations it lacks, each in one transaction with its version number; a database of a newer version
than this code knows is refused (an older orchestrator must not write to it).

Versions:

1. experiments, trials, jobs, job failures, proposals, workers.
2. ``experiments.request_id`` (unique: a retried submit finds its experiment), ``trials.mcap_size`` and
   ``trials.mcap_sha256`` (recorded at commit; ``gplab orchestrator --check`` verifies the files).
3. ``named_models`` (a model name, the experiment holding it and the artifact it points to: experiment,
   iteration, sha256, size; the robot and algorithm that made it) and ``model_pins`` (per experiment that
   starts from a named model: the artifact it was pinned to at submit).
4. ``jobs.holder``: the bus identity that took a job's current lease (its certificate's CN or its
   ``usrpwd`` user); a renewal or completion from another identity is refused, also after a restart.
   ``experiments.owner``: the identity that submitted it; a cancel from another identity is refused.
   ``workers.identity``: the identity that registered a worker id; another identity's lease under that
   id is refused, and its liveliness token under another identity is not heeded.
5. ``experiments.max_trials``: the spec's trial budget, so that ``gplab status`` reads it without parsing
   every experiment's spec; filled for the experiments already stored (``0`` where a stored spec no longer
   validates, as ``gplab status`` showed it before). A migration step is an SQL statement or, where SQL
   cannot compute it, a function of the connection (:func:`_fill_max_trials`).
6. Request ids are each identity's own: the unique index ``experiments_request`` is on
   ``(COALESCE(owner, ''), request_id)`` instead of ``request_id`` alone, so another identity's submit
   with the same id is a submit of its own (the ids stored so far were unique, so they still are).
   ``jobs.mono_deadline``: a lease's deadline on the host's monotonic clock, and ``meta.boot_id`` the
   boot it counts from, so a restarted orchestrator keeps each lease's deadline instead of starting
   every TTL afresh (:func:`orchestrator.server.startup.lease_deadlines`); ``NULL`` for the leases
   stored before, which get the restart grace as before.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Callable

from orchestrator.server.codec import max_trials_of

#: The version-1 tables (later versions add to them through :data:`MIGRATIONS`).
SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS experiments (
  id TEXT PRIMARY KEY, seq INTEGER NOT NULL, name TEXT NOT NULL, spec TEXT NOT NULL,
  robot TEXT NOT NULL, algorithm TEXT NOT NULL, priority INTEGER NOT NULL, state TEXT NOT NULL,
  iteration INTEGER NOT NULL DEFAULT 0, strategy_stop INTEGER NOT NULL DEFAULT 0, created_at REAL NOT NULL,
  finished_at REAL, reason TEXT
);
CREATE TABLE IF NOT EXISTS trials (
  experiment_id TEXT NOT NULL, idx INTEGER NOT NULL, state TEXT NOT NULL, spec TEXT NOT NULL,
  iteration INTEGER NOT NULL, result TEXT, attempts INTEGER NOT NULL DEFAULT 0, worker_id TEXT,
  mcap_path TEXT, failure_reason TEXT, total_cost REAL, success INTEGER, interaction_s REAL,
  PRIMARY KEY (experiment_id, idx)
);
CREATE TABLE IF NOT EXISTS jobs (
  id INTEGER PRIMARY KEY AUTOINCREMENT, experiment_id TEXT NOT NULL, kind TEXT NOT NULL,
  capability TEXT NOT NULL, trial_idx INTEGER, iteration INTEGER, state TEXT NOT NULL,
  attempt INTEGER NOT NULL DEFAULT 1, lease_id TEXT, worker_id TEXT, deadline REAL,
  reason TEXT, created_at REAL NOT NULL, updated_at REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS jobs_state ON jobs (state, capability);
CREATE INDEX IF NOT EXISTS jobs_lease ON jobs (lease_id);
CREATE INDEX IF NOT EXISTS jobs_exp ON jobs (experiment_id, kind, state);
CREATE TABLE IF NOT EXISTS job_failures (
  job_id INTEGER NOT NULL, attempt INTEGER NOT NULL, worker_id TEXT, reason TEXT NOT NULL, at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS proposals (
  experiment_id TEXT NOT NULL, iteration INTEGER NOT NULL, body TEXT NOT NULL, created_at REAL NOT NULL,
  PRIMARY KEY (experiment_id, iteration)
);
CREATE TABLE IF NOT EXISTS workers (
  id TEXT PRIMARY KEY, descriptor TEXT NOT NULL, alive INTEGER NOT NULL, last_seen REAL NOT NULL,
  jobs_done INTEGER NOT NULL DEFAULT 0
);
"""



def _fill_max_trials(db: sqlite3.Connection) -> None:
    """Version 5: each stored experiment's trial budget, read from its spec once."""
    rows = db.execute("SELECT id, spec FROM experiments").fetchall()
    db.executemany("UPDATE experiments SET max_trials=? WHERE id=?", [(max_trials_of(spec), i) for i, spec in rows])


#: One step of a migration: an SQL statement, or a function of the connection (in the same transaction).
Step = str | Callable[[sqlite3.Connection], None]

#: ``(version reached, steps)`` in order.
MIGRATIONS: list[tuple[int, list[Step]]] = [
    (2, ["ALTER TABLE experiments ADD COLUMN request_id TEXT",
         "CREATE UNIQUE INDEX IF NOT EXISTS experiments_request ON experiments (request_id)",
         "ALTER TABLE trials ADD COLUMN mcap_size INTEGER",
         "ALTER TABLE trials ADD COLUMN mcap_sha256 TEXT"]),
    (3, ["CREATE TABLE named_models (name TEXT PRIMARY KEY, experiment_id TEXT NOT NULL, iteration INTEGER,"
         " sha256 TEXT, size INTEGER, robot TEXT NOT NULL, algorithm TEXT NOT NULL, created_at REAL NOT NULL,"
         " updated_at REAL NOT NULL)",
         "CREATE INDEX named_models_experiment ON named_models (experiment_id)",
         "CREATE TABLE model_pins (experiment_id TEXT PRIMARY KEY, name TEXT NOT NULL,"
         " source_experiment TEXT NOT NULL, iteration INTEGER NOT NULL, sha256 TEXT NOT NULL, size INTEGER NOT NULL,"
         " created_at REAL NOT NULL)"]),
    (4, ["ALTER TABLE jobs ADD COLUMN holder TEXT", "ALTER TABLE experiments ADD COLUMN owner TEXT",
         "ALTER TABLE workers ADD COLUMN identity TEXT"]),
    (5, ["ALTER TABLE experiments ADD COLUMN max_trials INTEGER NOT NULL DEFAULT 0", _fill_max_trials]),
    (6, ["DROP INDEX IF EXISTS experiments_request",
         "CREATE UNIQUE INDEX experiments_request ON experiments (COALESCE(owner, ''), request_id)",
         "ALTER TABLE jobs ADD COLUMN mono_deadline REAL"]),
]
#: The version this code reads and writes.
STORE_VERSION = MIGRATIONS[-1][0]


def migrate(db: sqlite3.Connection, name: str = "database") -> int:
    """Bring ``db`` to :data:`STORE_VERSION`; returns the version it had.

    Raises:
        RuntimeError: the database is of a newer version than this code.
    """
    db.executescript(SCHEMA)
    row = db.execute("SELECT value FROM meta WHERE key='version'").fetchone()
    if row is None:
        db.execute("INSERT INTO meta VALUES ('version', '1')")
        found = 1
    else:
        found = int(row[0])
    if found > STORE_VERSION:
        raise RuntimeError(f"{name}: store version {found} is newer than this orchestrator's ({STORE_VERSION})")
    for version, steps in MIGRATIONS:
        if version <= found:
            continue
        db.execute("BEGIN IMMEDIATE")
        try:
            for step in steps:
                if isinstance(step, str):
                    db.execute(step)
                else:
                    step(db)
            db.execute("UPDATE meta SET value=? WHERE key='version'", (str(version),))
        except BaseException:
            db.execute("ROLLBACK")
            raise
        db.execute("COMMIT")
    return found
