"""The orchestrator daemon: Zenoh router, queryables, liveliness, and the engine thread.

Zenoh callbacks never do work: they count the query's bytes in flight and hand it to the receiver
(:mod:`orchestrator.server.receiver`), which decodes and validates every request off the engine thread
(a large one in a child process, :mod:`orchestrator.server.decoding`), refuses one that does not decode
with its reason, makes a completion's trial file durable, and puts the parsed request on the one inbox
queue. A single engine thread takes a burst of parsed requests, handles each inside its own SAVEPOINT,
commits the burst once, and only then replies and publishes progress events (group commit: durable
and fast). Each request is handled by the function the handler table binds to its endpoint
(:data:`orchestrator.server.handlers.HANDLERS`), and its reply encoded in one place (:func:`_send`).
Lease requests that find no work are parked (long poll,
:class:`~orchestrator.server.callers.LongPolls`) and answered when work is queued or their wait runs out.
A lease is bound to the identity in the key that took it, an experiment to the one that submitted it
(:mod:`orchestrator.server.callers` reads it from the key; the engine records it in the database). A
malformed request is refused with a readable error; an unexpected error rolls back that one request,
rebuilds the in-memory index from the database, and the daemon keeps serving.
Each published event also goes to :class:`~orchestrator.telemetry.lab.Telemetry` (the
experiment's Rerun recording), which only buffers on this thread and never raises into it.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import queue
import sqlite3
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh
from pydantic import BaseModel

from orchestrator.client.bus import check_listen, listen_endpoints, router_config
from orchestrator.security.acl import acl_file_roles
from orchestrator.server.artifacts import ArtifactStore, disk_full
from orchestrator.server.callers import Callers, LongPolls, Reply
from orchestrator.server.check import data_dir_lock, recover_incoming
from orchestrator.server.engine import Engine
from orchestrator.server.handlers import HANDLERS, Call
from orchestrator.server.limits import Limits
from orchestrator.server.receiver import BURST, InFlight, Prepared, Receiver
from orchestrator.server.receiver import send_reply as _send
from orchestrator.server.reserve import SpaceReserve
from orchestrator.server.store import Store
from orchestrator.telemetry.lab import Telemetry, warm_up
from orchestrator.telemetry.monitor import Monitor
from schemas import keys
from schemas.endpoints import ENDPOINTS, encode
from schemas.errors import GplabError
from schemas.messages import (
    ErrorReply,
    ProgressEvent,
)

log = logging.getLogger("gplab.orchestrator")

SWITCH_INTERVAL_S = 0.0002
#: While the disk is full or the reserve not held: how often the daemon looks for space (a ``statvfs``; the
#: reserve's write only once there is room). Space may come back for well under a second between two fills.
PROBE_S = 0.1


class Orchestrator:
    """Owns the router session, the database and the engine thread."""

    def __init__(self, data_dir: Path, listen: list[str] | None = None, lab: str = keys.DEFAULT_LAB,
                 lease_ttl_s: float = 3.0, zenoh_config: str | None = None, synchronous: str = "FULL",
                 rerun_url: str | None = None, monitor: bool = True, limits: Limits | None = None,
                 insecure: bool = False, acl_file: str | None = None) -> None:
        self.limits = limits or Limits()
        self.data_dir = Path(data_dir)
        self.lab = lab
        self.listen = listen_endpoints(listen, zenoh_config)  # the config file's endpoints, then --listen
        check_listen(self.listen, zenoh_config, insecure)  # no open bind by accident: before anything is opened
        #: Identity -> certificate role from the access rules (empty without ``--acl``): a lease's kind follows it.
        self.roles = acl_file_roles(acl_file) if acl_file is not None else {}
        self._lock = contextlib.ExitStack()
        self._lock.enter_context(data_dir_lock(self.data_dir))  # one orchestrator per data dir
        artifacts = ArtifactStore(self.data_dir)
        artifacts.grouped = True  # trial and model files join the burst's group commit (publish before COMMIT)
        swept = artifacts.sweep_temporary()
        if swept:
            log.warning("removed %d orphan temporary file(s) of writes cut off before a restart", len(swept))
        #: Space held back for requeues on a full disk (released by :meth:`_expire`, held by :meth:`_watch_storage`).
        self.reserve = SpaceReserve(self.data_dir / "reserve.bin")
        if not self.reserve.hold():
            log.warning("no room for the disk reserve (%d bytes) in %s: on a full disk requeues wait for space",
                        self.reserve.size, self.data_dir)
        self.store, self.engine = self._start(artifacts, synchronous, lease_ttl_s)
        self.inbox: queue.Queue[tuple[str, Any]] = queue.Queue(self.limits.max_inbox)
        self._presence: collections.deque[tuple[str, Any]] = collections.deque(maxlen=self.limits.max_workers)
        self.refused_busy = 0
        self.polls = LongPolls(self.limits.max_parked)  # lease requests waiting for work
        self.callers = Callers(lab)  # the identities in the endpoints' keys
        self._stop = threading.Event()
        self._telemetry_warned = False
        self.telemetry = Telemetry(Monitor("orchestrator", self.data_dir, rerun_url)) if monitor else None
        if self.telemetry is not None:
            try:
                t0 = time.perf_counter()
                warm_up()
                log.debug("rerun warm-up took %.3f s", time.perf_counter() - t0)
            except Exception as e:  # best effort, like all monitoring
                log.debug("rerun warm-up failed: %s", e)
        self._thread = threading.Thread(target=self._run, name="gplab-engine", daemon=True)
        #: The bytes of the requests between their arrival and their answer (``Limits.max_inflight_bytes``).
        self.inflight = InFlight(self.limits.max_inflight_bytes)
        #: Every request reaches the inbox through it, decoded (a completion's trial file already durable).
        self.receiver = Receiver(artifacts, self.inbox, self.limits.max_inbox, self._stop, self.inflight,
                                 lambda: self.engine.storage_full)
        self._crashed: BaseException | None = None
        self._next_sweep = time.monotonic() + 60.0
        self._storage_logged = False
        self._expire_retry_at = 0.0  # after an expiry that could not commit: when to try again
        self._next_probe = 0.0
        # The queryables last, once everything their callbacks use exists: a query that came in between (a
        # client retrying through a restart) hit a missing receiver, got no reply and read "nothing serves it".
        self.session = zenoh.open(router_config(self.listen, zenoh_config, acl_file))
        self._decls: list[Any] = []
        for ep in keys.ORCH_ENDPOINTS:
            self._decls.append(self.session.declare_queryable(keys.orch_served(lab, ep), self._enqueue(ep)))
        self._decls.append(self.session.liveliness().declare_subscriber(
            keys.alive_all(lab), self._on_liveliness, history=True))
        for exp_id, reason in self.engine.quarantined:
            log.error("experiment %s quarantined: %s", exp_id, reason)

    def _start(self, artifacts: ArtifactStore, synchronous: str, lease_ttl_s: float) -> tuple[Store, Engine]:
        """Open the database and start the engine, whose start-up recovery commits; on a full disk, once more
        in the reserve's space (the lab then starts in the storage-full state: a restart during a full disk is
        no crash). With no reserve to release (it went to a requeue before a restart on the same full disk),
        wait for space, looking every :data:`PROBE_S`, hold the reserve again, and start then: exiting would
        leave the lab without an orchestrator until someone restarts it."""
        waited = released = False
        while True:
            store: Store | None = None
            try:
                store = Store(self.data_dir / "gplab.db", synchronous)
                moved, removed = recover_incoming(artifacts, store)
                for line in moved:
                    log.warning("%s (its rename was lost before a restart)", line)
                if removed:
                    log.info("removed %d received trial file(s) of completions that were never committed",
                             len(removed))
                engine = Engine(store, artifacts, lease_ttl_s=lease_ttl_s, limits=self.limits, roles=self.roles)
                engine.storage_full = released  # started in the reserve's space
                return store, engine
            except Exception as e:
                if store is not None:
                    store.close()
                if not (disk_full(e) or (isinstance(e, sqlite3.OperationalError) and "disk I/O error" in str(e))):
                    raise
            if not released and self.reserve.release():
                released = True
                log.warning("the data disk is full: released its reserve (%d bytes) to start", self.reserve.size)
                continue
            if not waited:
                waited = True
                log.error("the data disk (%s) is full and its reserve is spent: the orchestrator starts when "
                          "space returns", self.data_dir)
            while not (artifacts.has_space(self.reserve.size + (1 << 20)) and self.reserve.hold()):
                time.sleep(PROBE_S)
            released = False
            log.info("the data disk has space again: starting")

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> Orchestrator:
        # Zenoh delivers every request on its own threads, which must take the GIL from the engine
        # thread; the default 5 ms switch interval would then dominate the request latency.
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        self._thread.start()
        self.receiver.start()
        log.info("orchestrator for lab %r listening on %s, data in %s", self.lab, ", ".join(self.listen),
                 self.data_dir)
        return self

    def wait(self) -> None:
        while self._thread.is_alive():
            self._thread.join(0.5)

    def close(self) -> None:
        self._stop.set()
        with contextlib.suppress(queue.Full):  # a full inbox wakes the loop by itself
            self.inbox.put_nowait(("stop", None))
        if self._thread.is_alive():
            self._thread.join(10)
        self.receiver.join(10)
        for d in self._decls:
            with contextlib.suppress(Exception):
                d.undeclare()
        self.session.close()
        self.store.close()
        self._lock.close()
        if self.telemetry is not None:
            self.telemetry.close()

    def _enqueue(self, endpoint: str) -> Any:
        def callback(query: zenoh.Query) -> None:
            if (refusal := self.callers.refusal(endpoint, query)) is not None:  # a wildcard, a malformed identity
                _send(query, refusal)
                return
            if (refusal := self.receiver.offer(endpoint, query)) is not None:  # too many bytes or requests waiting
                self.refused_busy += 1
                _send(query, refusal)

        return callback

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        kind = "alive" if sample.kind == zenoh.SampleKind.PUT else "lost"
        item = (kind, keys.worker_from_alive(str(sample.key_expr)))
        try:
            self.inbox.put_nowait(item)
        except queue.Full:  # never block a Zenoh thread: presence waits beside the full inbox
            self._presence.append(item)

    # ------------------------------------------------------------------ engine thread
    @property
    def crashed(self) -> BaseException | None:
        """What killed the engine thread, or ``None`` while it runs (or after a clean stop)."""
        return self._crashed or self.receiver.crashed

    def _run(self) -> None:
        try:
            self._serve()
        except BaseException as e:  # the engine is the daemon: without it, exit so a supervisor restarts us
            self._crashed = e
            log.critical("the engine thread died (%s: %s); the orchestrator exits", type(e).__name__, e,
                         exc_info=True)

    def _serve(self) -> None:
        while not self._stop.is_set():
            timeout = self._next_timeout()
            try:
                items = [self.inbox.get(timeout=timeout)]
            except queue.Empty:
                items = []
            while len(items) < BURST:
                try:
                    items.append(self.inbox.get_nowait())
                except queue.Empty:
                    break
            while self._presence:
                items.append(self._presence.popleft())
            if self._stop.is_set() or any(k == "stop" for k, _ in items):
                for _kind, obj in items:  # refuse what came with the stop: clients retry at the next orchestrator
                    if isinstance(obj, Prepared):
                        obj.finish()
                        _send(obj.query, ErrorReply(code="unavailable", message="the orchestrator is stopping"))
                break
            self._burst(items)
            self._tick_telemetry()
            if time.monotonic() >= self._next_sweep:
                self._sweep()
        self.polls.reply_empty()

    def _watch_storage(self) -> None:
        """Log a full disk once; while it lasts, or while the reserve is not held, look for space every
        :data:`PROBE_S`: hold the reserve again as soon as there is room for it (a disk that fills again
        right after it frees then finds the reserve held), and resume leasing."""
        full = self.engine.storage_full
        if not full and self.reserve.held:
            return
        now = time.monotonic()
        if full and not self._storage_logged:
            self._storage_logged = True
            self._next_probe = now + PROBE_S
            log.error("the data disk (%s) is full: completions are refused 'storage full' and nothing is leased "
                      "until space returns", self.data_dir)
        elif now >= self._next_probe:
            self._next_probe = now + PROBE_S
            if not self.engine.artifacts.has_space(self.reserve.size + (1 << 20)) or not self.reserve.hold():
                return
            if full:
                self.engine.storage_full = self._storage_logged = False
                log.info("the data disk has space again: leasing resumes")

    def _sweep(self) -> None:
        """Once a minute: forget stale worker rows (the bound on worker rows holds over weeks)."""
        self._next_sweep = time.monotonic() + 60.0
        try:
            with self.store.transaction():
                n = self.engine.expire_workers()
            if n:
                log.info("forgot %d worker row(s) not seen for %g s", n, self.limits.worker_ttl_s)
        except Exception as e:  # the store is busy or full: next minute
            log.debug("worker sweep failed: %s", e)

    def _next_timeout(self) -> float:
        now = time.monotonic()
        times = self.polls.deadlines()
        dl = self.engine.next_deadline()
        if dl is not None:
            times.append(max(dl, self._expire_retry_at))
        if self.engine.storage_full or not self.reserve.held:  # the next look for space
            times.append(self._next_probe)
        return max(0.0, min(times) - now) + 0.001 if times else 0.5

    def _expire(self) -> None:
        """Requeue the overdue leases in a transaction of their own, before the burst's: a small update that
        a burst the full disk rolls back (a submit, a trial file) cannot take with it. On a full disk the
        reserve is released for it (:mod:`orchestrator.server.reserve`); if it fails even so, its events go
        and it is tried again 0.1 s later (the index keeps the deadlines)."""
        if time.monotonic() < self._expire_retry_at or not self.engine.index.overdue(self.engine.ledger.monotonic()):
            return
        for _ in range(2):  # once, and once more in the reserve's space
            events, deadlines = self.engine.ledger.events_mark(), self.engine.ledger.deadlines()
            try:
                with self.store.transaction():
                    self.engine.expire_leases()
                return
            except Exception as e:
                self.engine.ledger.drop_events(events)
                self.engine.rebuild_index(deadlines)  # still overdue: not a fresh grace
                self._expire_retry_at = time.monotonic() + 0.1
                if not disk_full(e):
                    log.exception("expiring leases failed; trying again")
                    return
                self.engine.storage_full = True
                if not self.reserve.release():
                    return
                log.warning("the data disk is full: released its reserve (%d bytes) to requeue overdue leases",
                            self.reserve.size)

    def _burst(self, items: list[tuple[str, Any]]) -> None:
        replies: list[Reply] = []
        self._expire()
        deadlines = self.engine.ledger.deadlines()  # what a rolled-back burst leaves each lease
        try:
            with self.store.transaction():
                for kind, obj in items:
                    replies.extend(self._one(kind, obj))
                replies.extend(self.polls.serve(self.engine))
                self.engine.artifacts.publish()  # every file of the burst durable before the commit
        except Exception as e:
            self.engine.artifacts.discard()
            lost = [ev for ev in self.engine.take_events() if ev.kind == "submitted"]
            self.engine.rebuild_index(deadlines)
            if disk_full(e):
                self.engine.storage_full = True
                refusal = ErrorReply(code="storage_full", message="the orchestrator's disk is full; retry later")
            else:
                log.exception("commit failed; refusing this burst")
                refusal = ErrorReply(code="internal", message="the orchestrator could not commit; retry")
            for ev in lost:
                log.warning("submit of %s rolled back (%s): nothing of it was stored", ev.experiment_id,
                            "the disk is full" if disk_full(e) else "the commit failed")
            replies = [(q, refusal) for q, _ in replies]
        self._watch_storage()
        for q, body in replies:
            _send(q, body)
        for ev in self.engine.take_events():
            if ev.kind == "submitted":  # logged once it is committed, never for a submit that rolled back
                log.info("submitted %s (%s)", ev.experiment_id, ev.message)
            self._publish(ev)

    def _one(self, kind: str, obj: Any) -> list[Reply]:
        if kind in ("alive", "lost"):
            identity, worker_id = obj
            with self.store.savepoint():
                if kind == "alive":
                    self.engine.worker_alive(worker_id, identity)
                else:
                    n = self.engine.worker_lost(worker_id, identity)
                    if n:
                        log.warning("worker %s lost; %d lease(s) requeued", worker_id, n)
            return []
        prepared: Prepared = obj
        try:
            return self._request(kind, prepared)
        finally:
            prepared.finish()  # refused, a duplicate, or rolled back: its received file goes; its bytes leave

    def _request(self, kind: str, prepared: Prepared) -> list[Reply]:
        q = prepared.query
        mark, events = self.engine.artifacts.mark(), self.engine.ledger.events_mark()
        try:
            with self.store.savepoint():
                body = self._dispatch(kind, prepared)
        except GplabError as e:
            self.engine.artifacts.discard(mark)  # the request rolled back: so do its files and its events
            self.engine.ledger.drop_events(events)
            return [(q, ErrorReply(code=e.code, message=str(e)))]
        except Exception as e:
            self.engine.artifacts.discard(mark)
            self.engine.ledger.drop_events(events)
            self.engine.rebuild_index()
            if disk_full(e):  # SQLite could not grow its file: this request is refused, retryably
                self.engine.storage_full = True
                return [(q, ErrorReply(code="storage_full", message="the orchestrator's disk is full; retry later"))]
            log.exception("unexpected error handling %s", kind)
            return [(q, ErrorReply(code="error", message=f"unexpected error handling {kind}: {e}"))]
        return [] if body is None else [(q, body)]

    def _dispatch(self, kind: str, prepared: Prepared) -> BaseModel | bytes | None:
        """Run the handler of the request's endpoint (``None``: the query was parked).

        The request comes decoded and validated by the receiver (a completion with its trial file received).
        """
        endpoint = ENDPOINTS.get(kind)
        handler = HANDLERS.get(endpoint) if endpoint is not None else None
        if endpoint is None or handler is None:
            raise GplabError(f"unknown endpoint {kind}")
        q = prepared.query
        call = Call(q, self.callers.identity(endpoint.name, q), self.polls, prepared.incoming)
        return handler(self.engine, call, prepared.request)

    def _publish(self, ev: ProgressEvent) -> None:
        try:
            self.session.put(keys.events(self.lab, ev.experiment_id), encode(ev))
        except Exception as e:
            log.debug("event publish failed: %s", e)
        if self.telemetry is not None:
            try:
                self.telemetry.on_event(ev, self.engine)
            except Exception as e:  # monitoring is best effort: never let it disturb the engine
                self._telemetry_failed(e)

    def _tick_telemetry(self) -> None:
        if self.telemetry is not None:
            try:
                self.telemetry.tick(self.engine)
            except Exception as e:
                self._telemetry_failed(e)

    def _telemetry_failed(self, e: Exception) -> None:
        if not self._telemetry_warned:
            self._telemetry_warned = True
            log.warning("rerun telemetry failed (%s); it goes on best effort, further failures are not logged", e)
