"""The daemon side of the orchestrator: imported only by the orchestrator's own entry points.

* :mod:`~orchestrator.server.daemon`: the Zenoh router, queryables, liveliness and the engine thread;
* :mod:`~orchestrator.server.engine`: every state transition of experiments, trials, jobs and leases;
* :mod:`~orchestrator.server.index`: the in-memory mirror of the database (rebuilt from it);
* :mod:`~orchestrator.server.queries`: reads of the database as messages;
* :mod:`~orchestrator.server.store`: SQLite, typed rows;
* :mod:`~orchestrator.server.scheduler`: the pure scheduling rules;
* :mod:`~orchestrator.server.artifacts`: trial files on disk.

The orchestrator's rows in each experiment's Rerun recording are :mod:`orchestrator.telemetry.lab`.
"""
