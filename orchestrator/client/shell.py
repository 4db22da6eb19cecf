"""The process shell every gplab command and service shares: the common flags, exit codes, stop signals.

Where it sits: at the edge of each process, before the loop starts and after it ends. The flags that
every kind of process understands the same way (``--connect``, ``--lab``, ``--data-dir``,
``--rerun-url``, ``--log-level``) and their environment defaults are written here once
(:meth:`Settings.add_flags`), read back as one :class:`Settings`; ``gplab`` and its subcommands
(:mod:`orchestrator.cli`, :mod:`orchestrator.launcher`, :mod:`orchestrator.lab_commands`), the
workers' service shell (:mod:`workers.shell`) and ``gplab replay`` / ``gplab report`` use them.
:class:`ExitCode` names the exit statuses the CLI documents, and :class:`StopSignals` turns SIGTERM,
SIGINT and a vanished launcher (``GPLAB_PARENT_PID``) into one stop request.

``--connect`` is read as given (``None`` when absent): the bus resolves ``GPLAB_CONNECT`` and the
local default when it connects (:func:`orchestrator.client.bus.default_endpoint`).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path
from typing import Literal

from schemas import keys

ENV_CONNECT = "GPLAB_CONNECT"
ENV_LAB = "GPLAB_LAB"
ENV_DATA = "GPLAB_DATA"
ENV_LOG = "GPLAB_LOG"
ENV_RERUN_URL = "GPLAB_RERUN_URL"
ENV_PARENT = "GPLAB_PARENT_PID"
#: The log line of every gplab process.
LOG_FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"

Flag = Literal["connect", "lab", "data_dir", "rerun_url", "log_level"]

#: The help of each shared flag (a command may say more about what it does with it).
HELP: dict[Flag, str | None] = {
    "connect": f"orchestrator endpoint (default: ${ENV_CONNECT} or {keys.DEFAULT_ENDPOINT})",
    "lab": "lab name (key prefix)",
    "data_dir": None,  # no help line beyond the flag itself
    "rerun_url": f"also stream the Rerun recordings live to this gRPC server (rerun+http://HOST:PORT/proxy, "
                 f"HOST:PORT or a port; default ${ENV_RERUN_URL}); .rrd files are always saved",
    "log_level": None,
}


class ExitCode(IntEnum):
    """The exit statuses of every gplab command and service (documented; tests and scripts rely on them)."""

    OK = 0
    #: The experiment did not end ``done``, a check found a problem, or the engine thread died.
    FAILED = 1
    #: Refused: a bad option, spec or file, a refusal by the orchestrator, a worker id of another identity.
    REFUSED = 2
    #: The orchestrator did not answer.
    UNAVAILABLE = 3
    #: Interrupted (Ctrl-C).
    INTERRUPTED = 130


@dataclass(frozen=True)
class Settings:
    """What the shared flags said (or their environment defaults).

    Attributes:
        connect: The orchestrator endpoint as given (``None``: ``GPLAB_CONNECT`` or the local default).
        lab: The lab name (key prefix).
        data_dir: Where the process keeps its data and Rerun recordings.
        rerun_url: The Rerun gRPC server to stream to, as given (``None``: none).
        log_level: The logging level's name.
    """

    connect: str | None = None
    lab: str = keys.DEFAULT_LAB
    data_dir: Path = Path("data")
    rerun_url: str | None = None
    log_level: str = "INFO"

    @staticmethod
    def add_flags(parser: argparse.ArgumentParser, *flags: Flag, help: Mapping[Flag, str | None] | None = None,
                  log_level: str = "INFO") -> None:
        """Add the shared ``flags`` to ``parser``, in the given order, with their environment defaults.

        Args:
            parser: A parser or subparser.
            flags: Which of ``connect``, ``lab``, ``data_dir``, ``rerun_url``, ``log_level``.
            help: A command's own help for some of them (default :data:`HELP`).
            log_level: The level when ``GPLAB_LOG`` is unset (``gplab replay`` / ``report``: ``WARNING``).
        """
        env = os.environ
        defaults: dict[Flag, object] = {"connect": None, "lab": env.get(ENV_LAB, keys.DEFAULT_LAB),
                                        "data_dir": Path(env.get(ENV_DATA, "data")),
                                        "rerun_url": env.get(ENV_RERUN_URL) or None,
                                        "log_level": env.get(ENV_LOG, log_level)}
        for flag in flags:
            text = (help or {}).get(flag, HELP[flag])
            name = "--" + flag.replace("_", "-")
            if flag == "data_dir":
                parser.add_argument(name, default=defaults[flag], type=Path, help=text)
            else:
                parser.add_argument(name, default=defaults[flag], help=text)

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> Settings:
        """The settings of parsed arguments (a flag the parser did not take keeps its default)."""
        base = cls()
        return cls(connect=getattr(args, "connect", base.connect), lab=getattr(args, "lab", base.lab),
                   data_dir=Path(getattr(args, "data_dir", base.data_dir)),
                   rerun_url=getattr(args, "rerun_url", base.rerun_url),
                   log_level=getattr(args, "log_level", base.log_level))

    def endpoint(self) -> str:
        """The endpoint to connect to: ``--connect``, else ``GPLAB_CONNECT``, else the local default."""
        from orchestrator.client.bus import default_endpoint  # Zenoh loads only where a process connects

        return self.connect or default_endpoint()

    def live_url(self) -> str | None:
        """``--rerun-url`` as a full Rerun gRPC URL (``None``: no live stream).

        Raises:
            ValueError: for a URL Rerun does not accept (a refusal: :attr:`ExitCode.REFUSED`).
        """
        from orchestrator.telemetry.monitor import normalize_url  # Rerun loads only where a URL is read

        return normalize_url(self.rerun_url)

    def configure_logging(self) -> None:
        """The process's log lines at ``--log-level``, in the one gplab format."""
        logging.basicConfig(level=self.log_level.upper(), format=LOG_FORMAT)


class StopSignals:
    """SIGTERM, SIGINT and the disappearance of the launcher that started this process, as one stop request.

    Args:
        on_stop: Called (from the signal handler or the watcher thread) when a stop is requested.
        launched: Whether this process may have been started by a launcher (``False`` for the launcher
            itself: only the signals count).
    """

    def __init__(self, on_stop: Callable[[], None] | None = None, launched: bool = True) -> None:
        self._on_stop = on_stop
        self._flag = False
        parent = os.environ.get(ENV_PARENT) if launched else None
        #: The launcher's pid (``GPLAB_PARENT_PID``), or ``None`` when no launcher started this process.
        self.parent = int(parent) if parent else None

    def install(self) -> StopSignals:
        """Take SIGINT and SIGTERM (main thread only); returns ``self``."""
        signal.signal(signal.SIGINT, self._handler)
        signal.signal(signal.SIGTERM, self._handler)
        return self

    def _handler(self, signum: int, frame: object) -> None:
        self._flag = True
        if self._on_stop is not None:
            self._on_stop()

    def parent_gone(self) -> bool:
        """Whether the launcher that started this process has gone (never linger as an orphan)."""
        return self.parent is not None and os.getppid() != self.parent

    def requested(self) -> bool:
        """Whether a signal came or the launcher is gone (for a serve loop that polls)."""
        return self.parent_gone() or self._flag

    def watch_parent(self, wait: Callable[[float], bool], log: logging.Logger) -> None:
        """Call ``on_stop`` from a daemon thread once the launcher is gone; the thread ends when ``wait(1.0)``
        returns true (the process stopping by itself)."""
        if self.parent is None:
            return

        def watch() -> None:
            while not wait(1.0):
                if self.parent_gone():
                    log.warning("launcher %s is gone; stopping", self.parent)
                    if self._on_stop is not None:
                        self._on_stop()

        threading.Thread(target=watch, daemon=True).start()
