"""The one service shell of the sim workers and the learners: parse, log, monitor, connect, lease, stop.

Where it sits: around the lease loop (steps 3-5 of the loop). ``gplab worker`` and ``gplab learner``
differ only in their handler (:func:`workers.sim.service.rollout_handler`,
:func:`workers.learner.service.learn_handler`) and a few facts (:class:`Service`); everything else a
service process does is here, once: the shared flags (:class:`orchestrator.client.shell.Settings`, plus
``--id``), the log format, the Rerun sinks (:class:`~orchestrator.telemetry.monitor.Monitor`, saved under
``--data-dir``, live to ``--rerun-url``), the client session that waits for the router forever, the
:class:`~workers.runtime.LeaseLoop`, SIGTERM / SIGINT and a vanished launcher
(:class:`~orchestrator.client.shell.StopSignals`), and the closing of the session and the recordings.
A refused option exits :attr:`~orchestrator.client.shell.ExitCode.REFUSED` before anything connects.
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from orchestrator.client.bus import Client
from orchestrator.client.shell import ExitCode, Settings, StopSignals
from orchestrator.telemetry.monitor import Monitor
from schemas.messages import WorkerDescriptor
from workers.runtime import Handler, LeaseLoop, OrchestratorLink, new_worker_id

log = logging.getLogger("gplab.worker")

#: ``handler_of(worker_id, client, monitor)``: the service's handler of leased jobs.
HandlerOf = Callable[[str, OrchestratorLink, Monitor], Handler]


def service_parser(prog: str, description: str, role: str) -> argparse.ArgumentParser:
    """The options every worker and learner process takes (``--connect``, ``--lab``, ``--id``, ...)."""
    ap = argparse.ArgumentParser(prog=prog, description=description)
    Settings.add_flags(ap, "connect", "lab", help={"connect": "orchestrator endpoint (default $GPLAB_CONNECT or local)",
                                                   "lab": None})
    ap.add_argument("--id", default=None, help=f"{role} id (default: derived from host and pid)")
    Settings.add_flags(ap, "data_dir", "rerun_url", "log_level", help={
        "data_dir": f"where this {role} saves its Rerun recordings (experiments/<id>/rerun/; default data)",
        "rerun_url": "also stream to this Rerun gRPC server (default $GPLAB_RERUN_URL)"})
    return ap


@dataclass(frozen=True)
class Service:
    """What tells one kind of service process from another.

    Attributes:
        prog: Its command, the prefix of its refusals (``gplab worker``).
        name: Its name in the log (``worker``, ``learner``).
        role: Its descriptor's role.
        handler_of: Builds its handler once the session and the sinks are open.
        id_prefix: The start of a derived worker id.
        part_of: The name of its Rerun recording part from its worker id.
        robot: The robot it simulates (sim workers).
        prepare: Run once the options are accepted, before anything connects; a non-``None`` exit code
            stops the process there (an unknown robot).
    """

    prog: str
    name: str
    role: Literal["sim", "learner"]
    handler_of: HandlerOf
    id_prefix: str
    part_of: Callable[[str], str]
    robot: str | None = None
    prepare: Callable[[], int | None] | None = None


def run_service(service: Service, args: argparse.Namespace) -> int:
    """Run ``service`` with the parsed options until stopped; returns the process's exit code.

    Serves until SIGTERM / SIGINT (or the launcher vanishes), then closes the session and the
    recordings: 0, or 2 when the loop stopped by itself (its worker id belongs to another identity).
    """
    settings = Settings.from_args(args)
    settings.configure_logging()
    try:
        url = settings.live_url()
    except ValueError as e:
        print(f"{service.prog}: {e}", file=sys.stderr)
        return ExitCode.REFUSED
    if service.prepare is not None:
        refused = service.prepare()
        if refused is not None:
            return refused
    worker_id = getattr(args, "id", None) or new_worker_id(service.id_prefix)
    desc = WorkerDescriptor(worker_id=worker_id, role=service.role, robot=service.robot, host=socket.gethostname(),
                            pid=os.getpid())
    monitor = Monitor(service.part_of(worker_id), settings.data_dir, url)
    client = Client.connect(settings.connect, settings.lab, wait_forever=True)
    loop = LeaseLoop(desc, service.handler_of(worker_id, client, monitor), client, own_client=True)
    return serve_loop(loop, monitor, f"{service.name} {worker_id}")


def serve_loop(loop: LeaseLoop, monitor: Monitor, name: str) -> int:
    """Serve until SIGTERM/SIGINT (or the launcher vanishes), then close the session and the recordings."""
    signals = StopSignals(loop.stop).install()
    signals.watch_parent(loop.wait_stopped, log)
    try:
        loop.run()
    finally:
        try:
            loop.close()
        finally:  # the recordings are closed even when the session's close fails
            monitor.close()
            log.info("%s stopped", name)
    return ExitCode.REFUSED if loop.fatal else ExitCode.OK
