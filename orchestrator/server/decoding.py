"""The decoding process: large requests validated in a child process before the daemon parses them.

Where it sits: between the Zenoh callbacks and the engine thread, inside the receiver
(:mod:`orchestrator.server.receiver`). Parsing JSON and validating it with pydantic are single C calls
that hold the GIL from start to end: on the daemon's own threads, one 18 MB malformed submit held every
thread of the process (the engine's too) for seconds, long enough for a healthy lease to expire. So a
request of more than :data:`INLINE_BYTES` is validated first in a child process started with ``spawn`` (a
fresh interpreter: none of the parent's Zenoh threads; at a lower CPU priority, :data:`NICENESS`). Only raw
bytes cross the pipe, both ways (``send_bytes`` / ``recv_bytes``, never a pickle: the request came from the
wire): the child answers ``ok`` or the refusal's code and message as JSON. A refused request never touches
the daemon's threads; a valid one is then parsed once more on the pool's reader thread, which costs what a
valid request of that size always cost. A request of at most :data:`INLINE_BYTES` is decoded on the
receiver's thread: that costs at most a few milliseconds, less than a round trip to the child. The child
imports only the contract (:mod:`schemas`), no bus.
"""

from __future__ import annotations

import contextlib
import json
import logging
import multiprocessing
import os
import queue
import threading
from collections import deque
from concurrent.futures import Future
from multiprocessing.connection import Connection
from typing import Any

from pydantic import BaseModel

from schemas.endpoints import ENDPOINTS
from schemas.errors import GplabError, error_from_code

log = logging.getLogger("gplab.orchestrator")

#: Requests up to this size are decoded on the receiver's thread (a few ms at most); larger ones in the child.
INLINE_BYTES = 256 * 1024
#: How much lower the child's CPU priority is than the orchestrator's (``nice``): on a busy host a flood of big
#: messages takes the decoder's CPU time, not the engine's.
NICENESS = 10


def _lower_priority() -> None:
    """In the child, before its first request: a lower CPU priority than the daemon's threads."""
    with contextlib.suppress(OSError):
        os.nice(NICENESS)


def decode(name: str, data: bytes) -> BaseModel:
    """The request of endpoint ``name`` from its wire bytes (what the child runs; inline for small ones).

    Raises:
        GplabError: ``too_large`` or ``invalid``, with the reason (each offending field named).
    """
    request: BaseModel = ENDPOINTS[name].decode_request(data)
    return request


def _child(conn: Connection) -> None:
    """The child's loop: ``name\\n`` + wire bytes in; ``ok`` or ``er`` + the refusal as JSON out; bytes only."""
    _lower_priority()
    while True:
        try:
            msg = conn.recv_bytes()
        except (EOFError, OSError):
            return
        name, _, data = msg.partition(b"\n")
        try:
            decode(name.decode(), data)
            answer = b"ok"
        except GplabError as e:
            answer = b"er" + json.dumps({"code": e.code, "message": str(e)}).encode()
        except Exception as e:  # an error of ours: refused as invalid, with its kind
            answer = b"er" + json.dumps({"code": "invalid", "message": f"{type(e).__name__}: {e}"}).encode()
        conn.send_bytes(answer)


class BrokenDecoder(RuntimeError):
    """The decoding process died (killed, out of memory) with requests in it; the next request starts a new one."""


class DecodePool:
    """The child process that validates large requests; started at the first one, restarted if it dies.

    Requests go to the child in order, written by a writer thread (a pipe takes 64 KiB at a time: the caller
    never waits for the child to read), and its answers come back in the same order, on a reader thread that
    completes each request's future (the parsed request, or the refusal as the :class:`GplabError` it names).
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._proc: Any = None
        self._conn: Connection | None = None
        self._pending: deque[tuple[str, bytes, Future[Any]]] = deque()
        self._outbox: queue.SimpleQueue[tuple[Connection, bytes] | None] = queue.SimpleQueue()
        threading.Thread(target=self._write, name="gplab-decoder-writer", daemon=True).start()

    def _start(self) -> None:
        ctx = multiprocessing.get_context("spawn")
        parent, child = ctx.Pipe()
        self._proc = ctx.Process(target=_child, args=(child,), daemon=True, name="gplab-decoder")
        self._proc.start()
        child.close()
        self._conn = parent
        threading.Thread(target=self._read, args=(parent,), name="gplab-decoder-reader", daemon=True).start()

    def submit(self, name: str, data: bytes) -> Future[Any]:
        """Validate in the child; the future holds the request or the refusal it raised."""
        future: Future[Any] = Future()
        with self._lock:
            if self._conn is None:
                self._start()
            assert self._conn is not None
            self._pending.append((name, data, future))
            self._outbox.put((self._conn, name.encode() + b"\n" + data))
        return future

    def _write(self) -> None:
        """The writer thread: each request to its child's pipe (a dead child's reader refuses what it held)."""
        while (item := self._outbox.get()) is not None:
            conn, msg = item
            try:
                conn.send_bytes(msg)
            except OSError as e:
                log.warning("the decoding process is gone (%s); the next request starts a new one", e)
                with contextlib.suppress(OSError):
                    conn.close()

    def _read(self, conn: Connection) -> None:
        """The reader thread of one child: each answer completes the oldest pending request's future."""
        while True:
            try:
                answer = conn.recv_bytes()
            except (EOFError, OSError):
                break
            with self._lock:
                if not self._pending:
                    continue
                name, data, future = self._pending.popleft()
            if answer[:2] == b"ok":
                try:
                    future.set_result(decode(name, data))
                except Exception as e:  # valid in the child, refused here: the same refusal
                    future.set_exception(e)
            else:
                refusal = json.loads(answer[2:])
                future.set_exception(error_from_code(str(refusal["code"]), str(refusal["message"])))
        with self._lock:  # this child is gone: what it held is refused, retryably
            if self._conn is conn:
                self._conn = None
                lost = list(self._pending)
                self._pending.clear()
            else:
                lost = []
        for _, _, future in lost:
            future.set_exception(BrokenDecoder("the decoding process died"))

    def _stop(self) -> None:
        if self._conn is not None:
            with contextlib.suppress(OSError):
                self._conn.close()
            self._conn = None
        if self._proc is not None:
            self._proc.terminate()
            self._proc.join(1.0)
            self._proc = None

    def broken(self) -> None:
        """Forget a child that died, so the next request starts a new one."""
        with self._lock:
            self._stop()

    def close(self) -> None:
        with self._lock:
            self._stop()
        self._outbox.put(None)
