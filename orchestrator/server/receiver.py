"""The receiver: every request decoded and validated off the engine thread, trial files durable before their turn.

Where it sits: between the Zenoh callbacks and the engine thread. A callback only counts the query's
bytes against the bound of bytes in flight (:class:`InFlight`, ``Limits.max_inflight_bytes``; beyond
it the query is refused ``busy`` at once) and puts it on :attr:`Receiver.arriving`. This thread decodes
and validates each request through its endpoint (:mod:`orchestrator.server.decoding`: a small one here,
a large one in the decoding process, whose answer comes back on the same queue), so the engine sees only
parsed requests of bounded size: a request that does not decode is refused here with its reason and
never reaches the engine. A completion that carries a trial file has its MCAP's records checked
(:mod:`orchestrator.server.trial_check`: a file that fails is refused here with the record and field
named, and nothing is written), written under ``incoming/`` and made durable with one sync per batch
(:meth:`ArtifactStore.receive`; not while the disk is full: the space a file could find then is the
disk reserve's) before it goes to the engine as a :class:`Prepared`; the engine only
renames the file into place in the burst that commits its trial. A file this stage cannot take (bad
base64, over the bound, a full disk) goes to the engine without its file, which refuses it or writes the
file itself with the reasons it always gives.
A request's bytes count as in flight until the engine has answered it (:meth:`Prepared.finish`).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import queue
import threading
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

import zenoh
from pydantic import BaseModel

from orchestrator.server import codec
from orchestrator.server.artifacts import ArtifactStore, Incoming
from orchestrator.server.decoding import INLINE_BYTES, DecodePool, decode
from orchestrator.server.trial_check import check_trial_file, refusal
from schemas.endpoints import encode
from schemas.errors import GplabError, SpecError
from schemas.messages import Completion, ErrorReply

log = logging.getLogger("gplab.orchestrator")

#: Most requests taken in one go (by the engine's burst and by this receiver's batch).
BURST = 512


def send_reply(q: zenoh.Query, body: BaseModel | bytes) -> None:
    """Answer a query, once, and release it: an :class:`ErrorReply` as an error reply, bytes as they are."""
    try:
        payload = body if isinstance(body, bytes) else encode(body)
        if isinstance(body, ErrorReply):
            q.reply_err(payload)
        else:
            q.reply(q.key_expr, payload)  # zenoh ignores (and deprecates) a congestion_control argument here
    except Exception as e:
        log.debug("reply failed: %s", e)
    finally:
        q.drop()


def busy(max_inbox: int) -> ErrorReply:
    return ErrorReply(code="busy", message=f"{max_inbox} requests are waiting at the orchestrator; retry shortly")


def busy_bytes(limit: int) -> ErrorReply:
    return ErrorReply(code="busy", message=f"the orchestrator holds its bound of {limit / 2**20:g} MiB of requests "
                                           "in flight; retry shortly")


class InFlight:
    """The bytes of the requests between their arrival and their answer, bounded (thread-safe).

    One request is always let in when nothing is in flight, so a message of the largest size the
    contract allows passes even under a bound below it.
    """

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.held = 0
        self._lock = threading.Lock()

    def take(self, n: int) -> bool:
        """Count ``n`` more bytes in flight, or refuse (``False``) when that would pass the bound."""
        with self._lock:
            if self.held and self.held + n > self.limit:
                return False
            self.held += n
            return True

    def give(self, n: int) -> None:
        with self._lock:
            self.held -= n


@dataclass
class Arrival:
    """A query as it arrived: its endpoint, and its payload's size (counted in flight)."""

    endpoint: str
    query: zenoh.Query
    nbytes: int


@dataclass
class Prepared:
    """A request this stage decoded (a completion with its trial file already durable under ``incoming/``)."""

    endpoint: str
    query: zenoh.Query
    request: BaseModel
    inflight: InFlight
    nbytes: int
    incoming: Incoming | None = None
    _finished: bool = field(default=False, repr=False)

    def drop_file(self) -> None:
        """Remove the received file unless the engine moved it to its trial."""
        if self.incoming is not None and not self.incoming.adopted:
            with contextlib.suppress(OSError):
                self.incoming.path.unlink()

    def finish(self) -> None:
        """The engine is done with it: its received file goes (unless adopted), its bytes leave the count."""
        self.drop_file()
        if not self._finished:
            self._finished = True
            self.inflight.give(self.nbytes)


class Receiver:
    """The receiver thread between the queryables and the engine's inbox."""

    def __init__(self, artifacts: ArtifactStore, inbox: queue.Queue[tuple[str, Any]], max_inbox: int,
                 stop: threading.Event, inflight: InFlight, full: Callable[[], bool] = lambda: False) -> None:
        self.artifacts, self.inbox, self.max_inbox, self.stop = artifacts, inbox, max_inbox, stop
        self.inflight = inflight
        #: Whether the data disk is full: then no trial file is written here (the space it could find is the
        #: disk reserve's, freed for requeues); the engine refuses the completion "storage full".
        self.full = full
        self.arriving: queue.Queue[Arrival | tuple[Arrival, Future[Any]]] = queue.Queue(max_inbox)
        self.pool = DecodePool()
        self.refused_busy = 0
        #: Requests refused here because they did not decode (never seen by the engine).
        self.refused_invalid = 0
        #: What killed the thread (as fatal as the engine's death: nothing would be served any more).
        self.crashed: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="gplab-receiver", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def join(self, timeout: float) -> None:
        if self._thread.is_alive():
            self._thread.join(timeout)
        self.pool.close()

    def offer(self, endpoint: str, query: zenoh.Query) -> ErrorReply | None:
        """On a Zenoh thread: count the query in flight and queue it; the ``busy`` refusal when it cannot be."""
        n = len(query.payload) if query.payload is not None else 0
        if not self.inflight.take(n):
            self.refused_busy += 1
            return busy_bytes(self.inflight.limit)
        try:
            self.arriving.put_nowait(Arrival(endpoint, query, n))
        except queue.Full:  # the receiver is behind: refuse at once, without waiting
            self.inflight.give(n)
            self.refused_busy += 1
            return busy(self.max_inbox)
        return None

    def _run(self) -> None:
        try:
            while not self.stop.is_set():
                try:
                    batch = [self.arriving.get(timeout=0.2)]
                except queue.Empty:
                    continue
                while len(batch) < BURST:
                    try:
                        batch.append(self.arriving.get_nowait())
                    except queue.Empty:
                        break
                self.receive(batch)
            while True:  # stopping: what is still arriving goes to the next orchestrator
                try:
                    item = self.arriving.get_nowait()
                except queue.Empty:
                    break
                arrival = item if isinstance(item, Arrival) else item[0]
                self._refuse(arrival, ErrorReply(code="unavailable", message="the orchestrator is stopping"))
        except BaseException as e:
            self.crashed = e
            log.critical("the receiver died (%s: %s); the orchestrator exits", type(e).__name__, e, exc_info=True)

    def _refuse(self, arrival: Arrival, body: ErrorReply) -> None:
        self.inflight.give(arrival.nbytes)
        send_reply(arrival.query, body)

    def _decoded(self, item: Arrival | tuple[Arrival, Future[Any]]) -> Prepared | None:
        """The request decoded (inline, or the child's answer), or ``None`` when refused or sent to the child."""
        if isinstance(item, Arrival):
            arrival = item
            q = arrival.query
            data = q.payload.to_bytes() if q.payload is not None else b""
            if len(data) > INLINE_BYTES:  # the child decodes it; its answer comes back on the queue
                try:
                    future = self.pool.submit(arrival.endpoint, data)
                except Exception as e:
                    self._refuse(arrival, ErrorReply(code="internal", message=f"could not decode the request: {e}"))
                    return None
                future.add_done_callback(functools.partial(self._returned, arrival))
                return None
            try:
                request = decode(arrival.endpoint, data)
            except Exception as e:
                self._invalid(arrival, e)
                return None
        else:
            arrival, future = item
            try:
                request = future.result()
            except Exception as e:
                self._invalid(arrival, e)
                return None
        return Prepared(arrival.endpoint, arrival.query, request, self.inflight, arrival.nbytes)

    def _returned(self, arrival: Arrival, future: Future[Any]) -> None:
        """On the decoding pool's thread: the child's answer goes back on the queue, never waiting."""
        try:
            self.arriving.put_nowait((arrival, future))
        except queue.Full:
            self.refused_busy += 1
            self._refuse(arrival, busy(self.max_inbox))

    def _invalid(self, arrival: Arrival, e: BaseException) -> None:
        self.refused_invalid += 1
        if isinstance(e, GplabError):
            body = ErrorReply(code=e.code, message=str(e))
        else:  # the child died (killed, out of memory) or an error of ours: refused, retryably
            if "Broken" in type(e).__name__:
                self.pool.broken()
            log.warning("decoding a %s request failed: %s: %s", arrival.endpoint, type(e).__name__, e)
            body = ErrorReply(code="internal", message=f"the {arrival.endpoint} request could not be decoded "
                                                       f"({type(e).__name__}); retry")
        self._refuse(arrival, body)

    def receive(self, batch: list[Arrival | tuple[Arrival, Future[Any]]]) -> None:
        """Decode a batch, write and sync its completions' trial files in one go, pass the requests to the engine."""
        ready: list[Prepared] = []
        blobs: list[bytes] = []
        owners: list[Prepared] = []
        for item in batch:
            prepared = self._decoded(item)
            if prepared is None:
                continue
            req = prepared.request
            if not isinstance(req, Completion) or req.mcap_b64 is None:
                ready.append(prepared)
                continue
            try:
                data = codec.decode_b64(req.mcap_b64, "mcap_b64")
                if len(data) > self.artifacts.max_bytes:
                    raise ValueError("too large")
            except Exception:  # the engine refuses it with its reason
                ready.append(prepared)
                continue
            if reasons := check_trial_file(data, req):  # poison never reaches the store (nor the learner)
                self.refused_invalid += 1
                prepared.finish()
                send_reply(prepared.query, ErrorReply(code=SpecError.code, message=refusal(reasons)))
                continue
            blobs.append(data)
            owners.append(prepared)
        if blobs and not self.full():
            try:
                received = self.artifacts.receive(blobs)
            except Exception as e:
                log.debug("receiving %d trial file(s) failed (%s); the engine writes them", len(blobs), e)
            else:
                for prepared, inc in zip(owners, received, strict=True):
                    prepared.incoming = inc
        ready += owners  # a file not received goes with its completion: the engine writes it or refuses it
        for prepared in ready:
            try:
                self.inbox.put_nowait((prepared.endpoint, prepared))
            except queue.Full:
                self.refused_busy += 1
                prepared.finish()
                send_reply(prepared.query, busy(self.max_inbox))

