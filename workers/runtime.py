"""The worker runtime: the lease loop shared by sim workers and learners (steps 3-5 of the loop).

A worker declares a liveliness token (its presence), long-polls the orchestrator for a lease,
renews the lease from a background thread while a handler runs the job and until its completion is
acknowledged (retries of a refused completion keep the lease), and completes it. Any
exception in the handler becomes a ``failed`` completion with the reason (this is the process's one
error boundary). A completion is retried until the orchestrator answers: it is idempotent on the
lease id, so a retry after a lost reply is never counted twice, and a stale lease is refused.

The loop talks to the orchestrator only through a :class:`~orchestrator.client.bus.Client` (typed
calls of ``lease``, ``renew`` and ``complete``, and the presence token), so its logic is unit-tested
against a fake client; :func:`workers.shell.run_service` opens the real one. The client's bus identity (its
certificate's CN, its ``usrpwd`` user, or ``anonymous``) ends the key of each of those three calls,
``orch/lease/<identity>``: the orchestrator binds a lease to the identity that took it, and refuses a
renewal or completion from any other (as for a stale lease, the loop then abandons the job). The
process around the loop (options, sinks, signals) is :mod:`workers.shell`.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
import uuid
from collections.abc import Callable
from typing import Any, Protocol

from schemas import keys
from schemas.endpoints import COMPLETE, LEASE, MODEL_DATA, RENEW, Endpoint
from schemas.errors import ConflictError, ForbiddenError, GplabError, SpecError, StaleLeaseError, UnavailableError
from schemas.messages import Completion, Lease, LeaseRequest, ModelDataRequest, RenewRequest, WorkerDescriptor

log = logging.getLogger("gplab.worker")


class JobContext:
    """Given to a handler: the lease, and whether the job should be abandoned (cancelled/lost)."""

    def __init__(self, lease: Lease) -> None:
        self.lease = lease
        self.cancelled = threading.Event()
        self.lost = False

    def should_stop(self) -> bool:
        return self.cancelled.is_set()


Handler = Callable[[Lease, JobContext], Completion]


class OrchestratorLink(Protocol):
    """What the lease loop needs of a :class:`~orchestrator.client.bus.Client` (a fake in unit tests)."""

    lab: str

    def call(self, endpoint: Endpoint[Any, Any], body: Any, timeout: float | None = None) -> Any: ...

    def declare_presence(self, worker_id: str) -> Any: ...

    def close(self) -> None: ...


def new_worker_id(prefix: str) -> str:
    return f"{prefix}-{socket.gethostname()[:20]}-{os.getpid()}-{uuid.uuid4().hex[:4]}".replace("_", "-")


def model_fetcher(client: OrchestratorLink) -> Callable[[str, int], bytes]:
    """``fetch(experiment_id, iteration) -> bytes``: a model artifact the orchestrator stored (``orch/model-data``)."""
    def fetch(experiment_id: str, iteration: int) -> bytes:
        data: bytes = client.call(MODEL_DATA, ModelDataRequest(experiment_id=experiment_id, iteration=iteration),
                                  timeout=30.0)
        return data

    return fetch


class LeaseLoop:
    """Run ``handler`` on every job the orchestrator leases to this worker until :meth:`stop`.

    Args:
        descriptor: Who this worker is (id, role, robot).
        handler: Runs one leased job and returns its completion.
        client: The link to the orchestrator; its presence token is declared here.
        wait_s: Seconds one lease request waits at the orchestrator for work (long poll).
        max_jobs: Stop after this many jobs (tests); ``None``: serve until stopped.
        own_client: Close ``client`` in :meth:`close` (the loop opened it).
    """

    def __init__(self, descriptor: WorkerDescriptor, handler: Handler, client: OrchestratorLink,
                 wait_s: float = 2.0, max_jobs: int | None = None, own_client: bool = False) -> None:
        self.descriptor = descriptor
        self.handler = handler
        self.client = client
        self.lab = client.lab
        self.wait_s = wait_s
        self.max_jobs = max_jobs
        self._own_client = own_client
        self.token = client.declare_presence(descriptor.worker_id)
        self._stop = threading.Event()
        #: Seconds a stopping loop still retries an unacknowledged completion.
        self.stop_grace_s = 10.0
        self.jobs_done = 0
        #: Why the loop stopped by itself (its worker id belongs to another identity), or ``None``.
        self.fatal: str | None = None
        self._next: Lease | None = None
        #: The bus identity in this loop's lease keys (as the lab's access rules know it).
        self.identity: str = getattr(client, "identity", keys.ANONYMOUS)
        #: Seconds of unanswered lease requests before the loop says so (once per outage).
        self.quiet_warn_s = 30.0
        self._quiet_since: float | None = None
        self._quiet_warned = False

    @property
    def stopped(self) -> bool:
        """Whether :meth:`stop` was called."""
        return self._stop.is_set()

    def wait_stopped(self, timeout: float) -> bool:
        """Wait up to ``timeout`` seconds for :meth:`stop`; returns whether it was called."""
        return self._stop.wait(timeout)

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        self._stop.set()
        try:
            self.token.undeclare()
        finally:
            if self._own_client:
                self.client.close()

    def run(self) -> None:
        log.info("worker %s (%s%s) ready, bus identity %s", self.descriptor.worker_id, self.descriptor.role,
                 f", {self.descriptor.robot}" if self.descriptor.robot else "", self.identity)
        while not self._stop.is_set():
            if self.max_jobs is not None and self.jobs_done >= self.max_jobs:
                return
            lease = self._next or self._lease()
            self._next = None
            if lease is None:
                continue
            self._work(lease)
            self.jobs_done += 1

    # ------------------------------------------------------------------ steps
    def _lease(self) -> Lease | None:
        req = LeaseRequest(worker=self.descriptor, wait_s=self.wait_s)
        try:
            reply = self.client.call(LEASE, req, timeout=self.wait_s + 5)
        except UnavailableError as e:
            self._unanswered(e)
            self._stop.wait(0.5)  # orchestrator away (restarting?): poll again shortly
            return None
        except ForbiddenError as e:  # the same request can never succeed: stop, and say why
            log.error("lease refused, stopping: %s", e)
            self.fatal = str(e)
            self._stop.set()
            return None
        except GplabError as e:
            self._quiet_since = None
            log.error("lease refused: %s", e)
            self._stop.wait(1.0)
            return None
        self._quiet_since = None
        lease: Lease | None = reply.lease
        return lease

    def _unanswered(self, e: UnavailableError) -> None:
        """Say once when lease requests go unanswered for :attr:`quiet_warn_s`: the orchestrator is away, or
        the lab's access rules (``gplab acl``) do not let this identity query its lease key."""
        now = time.monotonic()
        if self._quiet_since is None:
            self._quiet_since, self._quiet_warned = now, False
        elif not self._quiet_warned and now - self._quiet_since >= self.quiet_warn_s:
            self._quiet_warned = True
            log.warning("no answer to lease requests for %.0f s (bus identity %s): %s", now - self._quiet_since,
                        self.identity, e)

    def _work(self, lease: Lease) -> None:
        """Run one job and deliver its completion. The renewer keeps the lease from the job's start until the
        completion is acknowledged or given up (a finished result waiting out a full disk keeps its lease)."""
        ctx = JobContext(lease)
        delivered = threading.Event()
        renewer = threading.Thread(target=self._renew_loop, args=(lease, ctx, delivered), daemon=True)
        renewer.start()
        try:
            try:
                completion = self.handler(lease, ctx)
            except Exception as e:
                log.exception("job %s failed", lease.job_id)
                completion = Completion(lease_id=lease.lease_id, worker_id=self.descriptor.worker_id,
                                        outcome="failed", failure_reason=f"{type(e).__name__}: {e}", retryable=True)
            finally:
                lost = ctx.lost
                ctx.cancelled.set()  # the handler is done with the job
            if lost:
                log.info("job %s was cancelled by the orchestrator", lease.job_id)
            self._complete(completion)
        finally:
            delivered.set()  # stops the renewer

    def _renew_loop(self, lease: Lease, ctx: JobContext, delivered: threading.Event) -> None:
        """Renew ``lease`` every third of its TTL until ``delivered`` (or until the lease is lost or cancelled)."""
        period = max(0.05, lease.ttl_s / 3)
        while not delivered.wait(period):
            try:
                reply = self.client.call(RENEW, RenewRequest(lease_id=lease.lease_id,
                                                             worker_id=self.descriptor.worker_id),
                                         timeout=max(1.0, lease.ttl_s))
            except UnavailableError:
                continue  # keep working; the orchestrator may be restarting
            except StaleLeaseError:
                if not delivered.is_set():  # (a renewal that crossed the acknowledged completion is no news)
                    log.warning("lease %s is no longer ours; abandoning job %s", lease.lease_id, lease.job_id)
                ctx.cancelled.set()
                ctx.lost = True
                return
            except GplabError as e:
                log.warning("renew refused: %s", e)
                continue
            if reply.cancelled:
                ctx.cancelled.set()
                ctx.lost = True
                return

    def _complete(self, c: Completion) -> None:
        """Deliver a completion; ask for the next job with it.

        A transient failure (no answer, a Zenoh timeout, "busy", "could not commit", "storage full":
        :attr:`GplabError.retryable`) is retried with the same lease id and back-off (0.1 s doubling to
        2 s): the orchestrator counts a lease's completion once, so a retry after a lost reply is safe,
        and a finished trial is thrown away only when its lease was really lost (a stale-lease or
        conflict refusal). After :meth:`stop` the retries go on for :attr:`stop_grace_s` more seconds. The
        lease is renewed all the while (:meth:`_work`), so a refusal that says "retry" (a full disk for
        minutes) never costs the lease, and so an attempt. A result whose trial file the orchestrator refuses
        as invalid (its records fail the contract's check) becomes a failed, retryable completion with the
        refusal as its reason, so the attempt ends at once instead of when the lease expires.
        """
        more = not self._stop.is_set() and (self.max_jobs is None or self.jobs_done + 1 < self.max_jobs)
        if more:
            c = c.model_copy(update={"next_lease": LeaseRequest(worker=self.descriptor, wait_s=0)})
        delay, stopping_since = 0.1, None
        while True:
            try:
                reply = self.client.call(COMPLETE, c, timeout=30.0)
                self._next = reply.lease
                return
            except GplabError as e:
                if not e.retryable:
                    level = logging.WARNING if isinstance(e, StaleLeaseError | ConflictError) else logging.ERROR
                    log.log(level, "completion of lease %s refused: %s", c.lease_id, e)
                    if isinstance(e, SpecError) and c.outcome == "done" and c.mcap_b64 is not None:
                        # its trial file was refused: the attempt fails now with the reason (not at the TTL)
                        self._complete(c.model_copy(update={
                            "outcome": "failed", "result": None, "mcap_b64": None, "retryable": True,
                            "failure_reason": f"the orchestrator refused the result: {e}"}))
                    return
                if self._stop.is_set():
                    stopping_since = stopping_since or time.monotonic()
                    if time.monotonic() - stopping_since > self.stop_grace_s:
                        log.error("stopping with an unacknowledged completion of lease %s (%s)", c.lease_id, e)
                        return
                log.info("completion of lease %s not acknowledged (%s); retrying in %.1f s", c.lease_id, e, delay)
                time.sleep(delay)
                delay = min(2.0, delay * 2)
