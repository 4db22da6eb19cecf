"""The daemon side of the orchestrator: imported only by the orchestrator's own entry points.

* :mod:`~orchestrator.server.daemon`: the Zenoh router, queryables, liveliness and the engine thread;
* :mod:`~orchestrator.server.handlers`: one handler per endpoint, and the parked long polls;
* :mod:`~orchestrator.server.holders`: the identity in a lease endpoint's key, and that a lease is its taker's;
* :mod:`~orchestrator.server.receiver`: the file receiver (trial files synced before the engine sees them);
* :mod:`~orchestrator.server.engine`: every state transition of experiments, trials, jobs and leases;
* :mod:`~orchestrator.server.changes`: each kind of change to the store and the index together, and its events;
* :mod:`~orchestrator.server.registry`: worker liveliness, worker rows and the identity owning each worker id;
* :mod:`~orchestrator.server.startup`: quarantine, lease grace and worker rows at start-up;
* :mod:`~orchestrator.server.models`: named models (meta-RL): holders, artifacts, what an experiment starts from;
* :mod:`~orchestrator.server.index`: the in-memory mirror of the database (rebuilt from it);
* :mod:`~orchestrator.server.queries`: reads of the database as messages;
* :mod:`~orchestrator.server.store`: SQLite, typed rows; :mod:`~orchestrator.server.migrations`: its on-disk
  format and the migrations between versions;
* :mod:`~orchestrator.server.scheduler`: the pure scheduling rules;
* :mod:`~orchestrator.server.limits`: the bounds of the daemon's resources (beyond one: "busy");
* :mod:`~orchestrator.server.artifacts`: trial files and model artifacts on disk;
* :mod:`~orchestrator.server.check`: ``gplab orchestrator --check`` (database, files, orphan sweep);
* :mod:`~orchestrator.server.telemetry`: the orchestrator's rows in each experiment's Rerun recording.
"""
