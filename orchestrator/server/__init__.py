"""The daemon side of the orchestrator: imported only by the orchestrator's own entry points.

The daemon side, which holds the bus (Zenoh):

* :mod:`~orchestrator.server.daemon`: the Zenoh router, queryables, liveliness and the engine thread;
* :mod:`~orchestrator.server.handlers`: one function per endpoint, bound in a typed table;
* :mod:`~orchestrator.server.callers`: the identity in a query's key, and the parked long polls;
* :mod:`~orchestrator.server.receiver`: every request decoded off the engine thread, its bytes in flight bounded,
  trial files written and synced before their completion's turn;
* :mod:`~orchestrator.server.decoding`: the child process that decodes large requests;
* :mod:`~orchestrator.server.reserve`: space held back on the data disk, so a requeue commits on a full disk.

The state machine, which imports no bus (an import-linter contract says so):

* :mod:`~orchestrator.server.engine`: every state transition, over the parts below, composed;
* :mod:`~orchestrator.server.course`: what a done trial, a proposal or a failed attempt leads to;
* :mod:`~orchestrator.server.ledger`: the store and the in-memory index changed together, and the events;
* :mod:`~orchestrator.server.registry`: worker presence and identities;
* :mod:`~orchestrator.server.startup`: start-up recovery (quarantine, lease grace, workers reloaded);
* :mod:`~orchestrator.server.index`: the in-memory mirror of the database (rebuilt from it);
* :mod:`~orchestrator.server.scheduler`: the pure scheduling rules;
* :mod:`~orchestrator.server.queries`: reads of the database as messages;
* :mod:`~orchestrator.server.models`: named models (meta-RL) and their pins;
* :mod:`~orchestrator.server.limits`: the lab's bounds.

Storage:

* :mod:`~orchestrator.server.store`: SQLite access;
* :mod:`~orchestrator.server.rows`: its typed rows;
* :mod:`~orchestrator.server.codec`: the row codec (each stored message parsed in one place) and base64;
* :mod:`~orchestrator.server.migrations`: the on-disk format and its migrations;
* :mod:`~orchestrator.server.artifacts`: trial files and model artifacts on disk;
* :mod:`~orchestrator.server.trial_check`: a trial file's records checked before it is stored;
* :mod:`~orchestrator.server.check`: ``gplab orchestrator --check`` and the data dir's lock.

The orchestrator's rows in each experiment's Rerun recording are :mod:`orchestrator.telemetry.lab`.
"""
