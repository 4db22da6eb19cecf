"""The client layer of gplab: what workers, learners, the CLI and users import from ``orchestrator``.

* :mod:`~orchestrator.client.bus`: Zenoh session set-up and typed calls of the orchestrator's endpoints;
* :mod:`~orchestrator.client.sdk`: the Python SDK (:class:`~orchestrator.client.sdk.Lab`);
* :mod:`~orchestrator.client.pages`: paging through ``orch/trials`` (every trial and proposal, a page at a time);
* :mod:`~orchestrator.client.console`: status and progress lines for terminals;
* :mod:`~orchestrator.client.live`: the live progress display of ``gplab demo``;
* :mod:`~orchestrator.client.shell`: the process shell: the shared flags (:class:`~orchestrator.client.shell.Settings`),
  exit codes, stop signals.

The Rerun sinks and the recording layout are the telemetry layer, :mod:`orchestrator.telemetry`.

Nothing here imports the daemon side (:mod:`orchestrator.server`), torch or MuJoCo.
"""
