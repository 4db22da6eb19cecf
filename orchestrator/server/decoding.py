"""The decoding process: large requests parsed and validated in a child process, never on the daemon's threads.

Where it sits: between the Zenoh callbacks and the engine thread, inside the receiver
(:mod:`orchestrator.server.receiver`). Parsing JSON and validating it with pydantic are single C calls
that hold the GIL from start to end: on the daemon's own threads, one 18 MB malformed submit held every
thread of the process (the engine's too) for seconds, long enough for a healthy lease to expire. So a
request of more than :data:`INLINE_BYTES` is decoded here, in a child process started with ``spawn`` (a
fresh interpreter: none of the parent's Zenoh threads; at a lower CPU priority, :data:`NICENESS`), and
only the validated message (a pickle) comes back; a refusal comes back as the
:class:`~schemas.errors.GplabError` it raised. A request of at most :data:`INLINE_BYTES` is decoded on the
receiver's thread: that costs at most a few milliseconds, less than a round trip to the child. The child
imports only the contract (:mod:`schemas`), no bus.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import threading
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from pydantic import BaseModel

from schemas.endpoints import ENDPOINTS

log = logging.getLogger("gplab.orchestrator")

#: Requests up to this size are decoded on the receiver's thread (a few ms at most); larger ones in the child.
INLINE_BYTES = 256 * 1024
#: Child processes decoding at once (one: the bytes in flight are bounded, and the lab's cores are for its work).
PROCESSES = 1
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


class DecodePool:
    """The child process that decodes large requests; started at the first one, restarted if it dies."""

    def __init__(self, processes: int = PROCESSES) -> None:
        self.processes = processes
        self._pool: ProcessPoolExecutor | None = None
        self._lock = threading.Lock()

    def submit(self, name: str, data: bytes) -> Future[Any]:
        """Decode in the child; the future holds the request or the refusal it raised."""
        with self._lock:
            for _ in range(2):
                if self._pool is None:
                    self._pool = ProcessPoolExecutor(self.processes, mp_context=multiprocessing.get_context("spawn"),
                                                     initializer=_lower_priority)
                try:
                    return self._pool.submit(decode, name, data)
                except (BrokenProcessPool, RuntimeError) as e:  # the child died (killed, out of memory): a new one
                    log.warning("the decoding process is gone (%s); starting a new one", e)
                    self._pool.shutdown(wait=False, cancel_futures=True)
                    self._pool = None
            raise BrokenProcessPool("the decoding process could not be started")

    def broken(self) -> None:
        """Forget a pool whose child died, so the next request starts a new one."""
        with self._lock:
            if self._pool is not None:
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = None

    def close(self) -> None:
        with self._lock:
            if self._pool is not None:
                self._pool.shutdown(wait=True, cancel_futures=True)
                self._pool = None
