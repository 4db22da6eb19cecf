"""Rerun sinks of one gplab process: one recording per experiment, an ``.rrd`` file always, live when asked.

Where it sits: every process that feeds an experiment's Rerun recording (the orchestrator, each sim
worker, each learner, ``gplab replay``) owns one :class:`Monitor`. The recording id is the experiment
id and the application id is ``gplab``, so the viewer merges what all processes send about one
experiment. Each process writes its part to ``<data-dir>/experiments/<id>/rerun/<process>.rrd``
and, when a URL is given (``--rerun-url`` / ``GPLAB_RERUN_URL``), streams the same data to a Rerun
gRPC server (a viewer or the hub that ``gplab up --viewer`` starts).

Logging is best effort and never stalls the caller. Callers hand over *operations*
(``op(stream)`` callables that log to a :class:`rerun.RecordingStream`); :meth:`Monitor.log` only puts
them on bounded queues. One thread per sink runs them: the file thread on a file-only stream, the
live thread on a separate gRPC-only stream, so a dead or slow viewer (whose connection attempts
take seconds and whose full channel blocks ``log`` forever) can only delay the live thread, never
the file nor the caller. A full queue drops the operation; every failure is logged once and
swallowed. Rerun's own exit hook (which flushes every stream and would wait forever for a slow
viewer) is replaced by :meth:`Monitor.close`, bounded in time.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import queue
import re
import socket
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from pathlib import Path
from urllib.parse import urlsplit

import rerun as rr
from rerun.chunk import Chunk

log = logging.getLogger("gplab.monitor")

APPLICATION_ID = "gplab"
#: Default port of a Rerun gRPC server (viewer or hub).
DEFAULT_PORT = 9876

Op = Callable[[rr.RecordingStream], None]
#: Builds the chunks of a batch of columns (``Chunk.from_columns``); run once, sent to every sink.
Build = Callable[[], Iterable[Chunk]]
_STOP = object()
_SAFE = re.compile(r"[^A-Za-z0-9_.-]+")
_shutdown_replaced = False


def normalize_url(url: str | None) -> str | None:
    """A Rerun gRPC URL from ``url``: a full ``rerun+http://HOST:PORT/proxy`` URL, ``HOST:PORT`` or a port.

    Returns:
        The URL, or ``None`` for an empty value.

    Raises:
        ValueError: for a scheme Rerun does not accept.
    """
    if url is None or not url.strip():
        return None
    url = url.strip()
    if url.isdigit():
        return f"rerun+http://127.0.0.1:{url}/proxy"
    if "://" not in url:
        return f"rerun+http://{url}/proxy"
    if not url.startswith(("rerun://", "rerun+http://", "rerun+https://")):
        raise ValueError(f"--rerun-url {url!r}: expected rerun+http://HOST:PORT/proxy, HOST:PORT or a port")
    return url if url.rstrip("/").endswith("/proxy") else url.rstrip("/") + "/proxy"


def reachable(url: str, timeout: float = 0.5) -> bool:
    """Whether a TCP connection to the URL's host and port opens (a quick probe, not a handshake)."""
    parts = urlsplit(url)
    try:
        with socket.create_connection((parts.hostname or "127.0.0.1", parts.port or DEFAULT_PORT), timeout=timeout):
            return True
    except OSError:
        return False


def safe_name(text: str) -> str:
    """``text`` reduced to a file-name-safe chunk (letters, digits, ``_.-``)."""
    return _SAFE.sub("-", text).strip(".-") or "x"


def rerun_dir(data_dir: Path, experiment_id: str) -> Path:
    """Where the processes save their ``.rrd`` parts of one experiment."""
    return Path(data_dir) / "experiments" / safe_name(experiment_id) / "rerun"


def recording_files(data_dir: Path, experiment_id: str) -> list[Path]:
    """The ``.rrd`` files saved for one experiment, sorted by name."""
    d = rerun_dir(data_dir, experiment_id)
    return sorted(d.glob("*.rrd")) if d.is_dir() else []


def fresh_path(directory: Path, process: str) -> Path:
    """``<directory>/<process>.rrd``, or ``<process>.<n>.rrd`` if taken (a restart never overwrites)."""
    directory.mkdir(parents=True, exist_ok=True)
    base = safe_name(process)
    path = directory / f"{base}.rrd"
    n = 1
    while path.exists():
        path = directory / f"{base}.{n}.rrd"
        n += 1
    return path


class _Sink:
    """One thread and one bounded queue running operations on per-experiment streams of one kind."""

    def __init__(self, name: str, attach: Callable[[rr.RecordingStream, str], None], queue_size: int,
                 max_open: int, detach: Callable[[str], None] | None = None, idle_s: float = 300.0) -> None:
        self.name = name
        self._attach = attach
        self._detach = detach
        #: Where built chunks go next (the live sink), set by the monitor.
        self.forward: _Sink | None = None
        self._q: queue.Queue[object] = queue.Queue(queue_size)
        self._streams: OrderedDict[str, rr.RecordingStream] = OrderedDict()
        #: Finalised streams, kept to be reused when their experiment logs again: Rerun never frees a Python
        #: RecordingStream (its two threads live on after disconnect, rerun-io/rerun#2116), so a new one per
        #: reopening would leak two threads each time.
        self._spare: dict[str, rr.RecordingStream] = {}
        self._once: dict[str, set[str]] = {}
        self._used: dict[str, float] = {}
        self._idle_s = idle_s
        self._max_open = max_open
        self._warned: set[str] = set()
        self.dropped = 0
        self.failures = 0
        self._thread = threading.Thread(target=self._run, name=f"gplab-rerun-{name}", daemon=True)
        self._thread.start()

    def warn_once(self, what: str, exc: BaseException | str) -> None:
        self.failures += 1
        if what not in self._warned:
            self._warned.add(what)
            log.warning("rerun %s sink: %s failed (%s); monitoring goes on best effort, further failures "
                        "of this kind are not logged", self.name, what, exc)

    def put(self, item: object) -> bool:
        try:
            self._q.put_nowait(item)
            return True
        except queue.Full:
            self.dropped += 1
            if "queue" not in self._warned:
                self.warn_once("queue", f"{self.name} queue full; dropping monitoring data")
            return False

    def stop(self, timeout: float) -> bool:
        """Ask the thread to finish its streams; wait up to ``timeout`` s. Returns whether it did."""
        deadline = time.monotonic() + timeout
        while True:  # the stop marker must get in even when the queue is full
            try:
                self._q.put(_STOP, timeout=0.05)
                break
            except queue.Full:
                if time.monotonic() >= deadline:
                    return False
        self._thread.join(max(0.0, deadline - time.monotonic()))
        return not self._thread.is_alive()

    # ------------------------------------------------------------------ thread
    def _stream(self, experiment_id: str) -> rr.RecordingStream:
        self._used[experiment_id] = time.monotonic()
        rec = self._streams.get(experiment_id)
        if rec is not None:
            self._streams.move_to_end(experiment_id)
            return rec
        rec = self._spare.pop(experiment_id, None) or rr.RecordingStream(APPLICATION_ID, recording_id=experiment_id)
        self._attach(rec, experiment_id)
        self._streams[experiment_id] = rec
        while len(self._streams) > self._max_open:
            self._close(next(iter(self._streams)))
        return rec

    def _close(self, experiment_id: str) -> None:
        rec = self._streams.pop(experiment_id, None)
        self._once.pop(experiment_id, None)
        self._used.pop(experiment_id, None)
        if rec is None:
            return
        try:
            rec.flush(timeout_sec=2.0)
        except Exception as e:
            self.warn_once("flush", e)
        try:
            rec.disconnect()  # finalises a file sink (footer)
        except Exception as e:
            self.warn_once("close", e)
        self._spare[experiment_id] = rec
        if self._detach is not None:
            self._detach(experiment_id)

    def _close_idle(self) -> None:
        """Finalise recordings nothing was logged to for ``idle_s`` (e.g. of finished experiments)."""
        now = time.monotonic()
        for exp_id in [e for e, t in self._used.items() if now - t > self._idle_s]:
            self._close(exp_id)

    def _run(self) -> None:
        check = min(60.0, self._idle_s)
        checked = time.monotonic()
        while True:
            try:
                item = self._q.get(timeout=check)
            except queue.Empty:
                item = None
            if time.monotonic() - checked >= check:
                checked = time.monotonic()
                self._close_idle()
            if item is None:
                continue
            if item is _STOP:
                for exp_id in list(self._streams):
                    self._close(exp_id)
                return
            assert isinstance(item, tuple)
            kind, exp_id, arg = item
            try:
                if kind == "close":
                    self._close(exp_id)
                elif kind == "mark":
                    arg.set()
                else:
                    rec = self._stream(exp_id)
                    if kind == "build":  # build once, send here, hand the same chunks to the next sink
                        chunks = list(arg())
                        rec.send_chunks(chunks)
                        if self.forward is not None:
                            self.forward.put(("chunks", exp_id, chunks))
                        continue
                    if kind == "chunks":
                        rec.send_chunks(arg)
                        continue
                    if kind == "once":
                        key, arg = arg
                        done = self._once.setdefault(exp_id, set())
                        if key in done:
                            continue
                        done.add(key)
                    rec.reset_time()
                    arg(rec)
            except Exception as e:
                self.warn_once("close" if kind == "close" else "logging", e)


class Monitor:
    """The Rerun sinks of one process.

    Args:
        process: Name of this process's part, e.g. ``orchestrator`` or ``worker-<id>``; the file name.
        data_dir: Data dir holding ``experiments/<id>/rerun/``; ``None`` with ``file_for`` unset: no files.
        url: Rerun gRPC URL for the live stream (``None``: no live stream).
        file_for: Overrides where an experiment's file goes (``None`` from it: no file).
        queue_size: Operations each sink holds before it drops new ones.
        max_open: Recordings kept open per sink; the least recently used one is finalised beyond.
        idle_s: A recording nothing was logged to for this long is finalised (a later op opens a
            new part), so the files of finished experiments get their footer while the process runs.
            15 minutes: longer than a learn iteration takes, so a slow learner's part stays one file.
    """

    def __init__(self, process: str, data_dir: Path | None = None, url: str | None = None, *,
                 file_for: Callable[[str], Path | None] | None = None, queue_size: int = 20000,
                 max_open: int = 16, idle_s: float = 900.0) -> None:
        _replace_rerun_shutdown()
        self.process = process
        self.data_dir = Path(data_dir) if data_dir is not None else None
        self.url = normalize_url(url)
        self._file_for = file_for
        self.files: dict[str, Path] = {}
        self.written: list[Path] = []
        self._paths_lock = threading.Lock()
        self._closed = False
        self._file = _Sink("file", self._attach_file, queue_size, max_open, self._forget, idle_s)
        self._live = _Sink("live", self._attach_live, queue_size, max_open, idle_s=idle_s) if self.url else None
        self._file.forward = self._live
        atexit.register(self.close)

    def path_for(self, experiment_id: str) -> Path | None:
        """The ``.rrd`` file this process writes for ``experiment_id`` (chosen when first used)."""
        with self._paths_lock:
            if experiment_id in self.files:
                return self.files[experiment_id]
            if self._file_for is not None:
                path = self._file_for(experiment_id)
            elif self.data_dir is not None:
                path = fresh_path(rerun_dir(self.data_dir, experiment_id), self.process)
            else:
                path = None
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                self.files[experiment_id] = path
                self.written.append(path)
            return path

    def _forget(self, experiment_id: str) -> None:
        with self._paths_lock:
            self.files.pop(experiment_id, None)

    def _attach_file(self, rec: rr.RecordingStream, experiment_id: str) -> None:
        path = self.path_for(experiment_id)
        if path is None:
            rec.set_sinks()  # nothing kept: do not buffer in memory
        else:
            rec.set_sinks(rr.FileSink(path))

    def _attach_live(self, rec: rr.RecordingStream, experiment_id: str) -> None:
        if self._live is not None and not reachable(str(self.url)):
            self._live.warn_once("connect", f"nothing answers at {self.url} now; Rerun keeps trying in the background")
        rec.set_sinks(rr.GrpcSink(self.url))  # may wait seconds for a dead viewer: only this thread waits

    # ------------------------------------------------------------------ API
    def log(self, experiment_id: str, op: Op) -> None:
        """Run ``op(stream)`` on this experiment's recording, in the background, on every sink.

        ``op`` runs once per sink, each time on a different stream, so it must only read what it
        captured. The time of the stream is reset before each op (set the timelines inside it).
        """
        if self._closed:
            return
        self._file.put(("op", experiment_id, op))
        if self._live is not None:
            self._live.put(("op", experiment_id, op))

    def send(self, experiment_id: str, build: Build) -> None:
        """Send the chunks ``build()`` makes (columns of many rows) to every sink, building them once.

        The cheap way to log batches: ``build`` runs on the file sink's thread and the same chunks go
        to the live sink, so a live stream costs almost nothing extra.
        """
        if not self._closed:
            self._file.put(("build", experiment_id, build))

    def log_once(self, experiment_id: str, key: str, op: Op) -> None:
        """Like :meth:`log`, but ``op`` runs only once per ``key`` on each open stream (static data).

        A stream that was closed and is opened again (a new file part) runs it again.
        """
        if self._closed:
            return
        self._file.put(("once", experiment_id, (key, op)))
        if self._live is not None:
            self._live.put(("once", experiment_id, (key, op)))

    def close_experiment(self, experiment_id: str) -> None:
        """Finalise this experiment's file (a later op reopens it as a new part)."""
        self._file.put(("close", experiment_id, None))
        if self._live is not None:
            self._live.put(("close", experiment_id, None))

    def flush(self, timeout: float = 10.0) -> bool:
        """Wait until the file sink has run everything logged so far; returns whether it did in time."""
        done = threading.Event()
        if not self._file.put(("mark", "", done)):
            return False
        return done.wait(timeout)

    @property
    def dropped(self) -> int:
        """Operations dropped by a full queue, over all sinks."""
        return self._file.dropped + (self._live.dropped if self._live else 0)

    def close(self, timeout: float = 8.0, live_timeout: float = 2.0) -> None:
        """Finalise every file (waits up to ``timeout`` s) and give the live stream ``live_timeout`` s."""
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(Exception):
            atexit.unregister(self.close)
        if not self._file.stop(timeout):
            log.warning("rerun file sink of %s did not finish within %g s", self.process, timeout)
        if self._live is not None and not self._live.stop(live_timeout):
            log.info("rerun live stream to %s abandoned at exit (viewer unreachable or slow)", self.url)
        if self.dropped:
            log.warning("rerun monitoring of %s dropped %d operation(s) (queues full)", self.process, self.dropped)


def _replace_rerun_shutdown() -> None:
    """Take Rerun's exit hook away: it flushes every stream without a bound, hanging on a slow viewer."""
    global _shutdown_replaced
    if not _shutdown_replaced:
        _shutdown_replaced = True
        with contextlib.suppress(Exception):
            rr.unregister_shutdown()
