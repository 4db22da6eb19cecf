"""The client layer of gplab: what workers, learners, the CLI and users import from ``orchestrator``.

* :mod:`~orchestrator.client.bus`: Zenoh session set-up and typed calls of the orchestrator's endpoints;
* :mod:`~orchestrator.client.sdk`: the Python SDK (:class:`~orchestrator.client.sdk.Lab`);
* :mod:`~orchestrator.client.console`: status and progress lines for terminals;
* :mod:`~orchestrator.client.live`: the live terminal panel of ``gplab watch`` and ``gplab demo``;
* :mod:`~orchestrator.client.monitor`: the Rerun sinks of a process (``.rrd`` files, live stream);
* :mod:`~orchestrator.client.blueprint`: the recording layout (entity paths, timelines, default blueprint).

Nothing here imports the daemon side (:mod:`orchestrator.server`), torch or MuJoCo.
"""
