"""The lease loop's logic against a scripted link (no bus): leasing, renewing, completing, retrying."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import pytest

from schemas.endpoints import Endpoint
from schemas.errors import (
    BusyError,
    ConflictError,
    ForbiddenError,
    InternalError,
    SpecError,
    StaleLeaseError,
    StorageFullError,
    UnavailableError,
)
from schemas.messages import (
    Completion,
    CompletionReply,
    Lease,
    LeaseReply,
    LeaseRequest,
    RenewReply,
    RenewRequest,
    RolloutJob,
    TrialResult,
    WorkerDescriptor,
)
from schemas.robots import CartPoleConfig
from schemas.specs import RandomPolicySpec, TaskConfig, TrialSpec
from workers.runtime import JobContext, LeaseLoop

DESC = WorkerDescriptor(worker_id="w1", role="sim", robot="cartpole")
Answer = Callable[[Any], Any]


class Token:
    def __init__(self) -> None:
        self.undeclared = False

    def undeclare(self) -> None:
        self.undeclared = True


class FakeLink:
    """Answers each endpoint from a script: a list of replies or exceptions, then a default."""

    def __init__(self, **script: list[Any] | Answer) -> None:
        self.lab = "default"
        self.script = script
        self.calls: list[tuple[str, Any]] = []
        self.tokens: list[tuple[str, Token]] = []
        self.closed = False
        self.lock = threading.Lock()

    def call(self, endpoint: Endpoint[Any, Any], body: Any, timeout: float | None = None) -> Any:
        with self.lock:
            self.calls.append((endpoint.name, body))
            answer = self.script.get(endpoint.name.replace("-", "_"))
            if callable(answer):
                out = answer(body)
            elif answer:
                out = answer.pop(0)
            else:
                out = {"lease": LeaseReply(), "renew": RenewReply(ttl_s=1.0),
                       "complete": CompletionReply(accepted=True)}[endpoint.name]
        if isinstance(out, BaseException):
            raise out
        return out

    def declare_presence(self, worker_id: str) -> Token:
        tok = Token()
        self.tokens.append((worker_id, tok))
        return tok

    def close(self) -> None:
        self.closed = True

    def sent(self, name: str) -> list[Any]:
        return [b for n, b in self.calls if n == name]


def lease(n: int = 0, ttl: float = 3.0) -> Lease:
    job = RolloutJob(experiment_id="exp", trial_index=n, robot=CartPoleConfig(), task=TaskConfig(name="balance"),
                     trial=TrialSpec(policy=RandomPolicySpec(), seed=n))
    return Lease(lease_id=f"lease-{n}", job_id=n + 1, attempt=1, ttl_s=ttl, job=job)


def done(ls: Lease, ctx: JobContext) -> Completion:
    return Completion(lease_id=ls.lease_id, worker_id=DESC.worker_id, outcome="done",
                      result=TrialResult(total_cost=1.0, success=False, steps=1, interaction_s=0.1))


def test_presence_is_declared_and_undeclared_and_the_link_closed_only_when_owned() -> None:
    link = FakeLink()
    loop = LeaseLoop(DESC, done, link)
    assert [w for w, _ in link.tokens] == ["w1"] and loop.lab == "default"
    loop.close()
    assert link.tokens[0][1].undeclared and not link.closed and loop.stopped
    link2 = FakeLink()
    LeaseLoop(DESC, done, link2, own_client=True).close()
    assert link2.closed


def test_a_leased_job_is_run_and_completed_with_the_next_lease_request_piggybacked() -> None:
    link = FakeLink(lease=[LeaseReply(lease=lease(0)), LeaseReply(lease=lease(1))])
    loop = LeaseLoop(DESC, done, link, wait_s=0.5, max_jobs=2)
    loop.run()
    comps = link.sent("complete")
    assert [c.lease_id for c in comps] == ["lease-0", "lease-1"] and loop.jobs_done == 2
    assert isinstance(comps[0].next_lease, LeaseRequest) and comps[0].next_lease.wait_s == 0
    assert comps[1].next_lease is None  # the last job (max_jobs) asks for nothing more
    assert all(r.wait_s == 0.5 and r.worker == DESC for r in link.sent("lease"))


def test_the_job_in_a_completion_reply_is_run_without_another_lease_call() -> None:
    link = FakeLink(lease=[LeaseReply(lease=lease(0))],
                    complete=[CompletionReply(accepted=True, lease=lease(1)), CompletionReply(accepted=True)])
    LeaseLoop(DESC, done, link, max_jobs=2).run()
    assert len(link.sent("lease")) == 1 and [c.lease_id for c in link.sent("complete")] == ["lease-0", "lease-1"]


def test_a_handler_that_raises_becomes_a_failed_retryable_completion() -> None:
    def boom(ls: Lease, ctx: JobContext) -> Completion:
        raise ValueError("the robot exploded")

    link = FakeLink(lease=[LeaseReply(lease=lease(0))])
    LeaseLoop(DESC, boom, link, max_jobs=1).run()
    (c,) = link.sent("complete")
    assert c.outcome == "failed" and c.retryable and c.failure_reason == "ValueError: the robot exploded"


def test_a_completion_is_retried_with_the_same_lease_until_the_orchestrator_answers() -> None:
    link = FakeLink(lease=[LeaseReply(lease=lease(0))],
                    complete=[UnavailableError("away"), UnavailableError("away"), CompletionReply(accepted=True)])
    t0 = time.monotonic()
    LeaseLoop(DESC, done, link, max_jobs=1).run()
    comps = link.sent("complete")
    assert len(comps) == 3 and {c.lease_id for c in comps} == {"lease-0"}
    assert time.monotonic() - t0 >= 0.1 + 0.2  # back-off between the tries


@pytest.mark.parametrize("refusal", [StaleLeaseError("lease is no longer current"), ConflictError("cancelled")])
def test_a_refused_completion_is_given_up_and_the_loop_goes_on(refusal: Exception) -> None:
    link = FakeLink(lease=[LeaseReply(lease=lease(0)), LeaseReply(lease=lease(1))],
                    complete=[refusal, CompletionReply(accepted=True)])
    loop = LeaseLoop(DESC, done, link, max_jobs=2)
    loop.run()
    assert [c.lease_id for c in link.sent("complete")] == ["lease-0", "lease-1"] and loop.jobs_done == 2


def test_lease_polls_again_after_the_orchestrator_was_away() -> None:
    link = FakeLink(lease=[UnavailableError("restarting"), LeaseReply(), LeaseReply(lease=lease(0))])
    LeaseLoop(DESC, done, link, max_jobs=1).run()
    assert len(link.sent("lease")) == 3 and len(link.sent("complete")) == 1


def test_a_worker_id_of_another_identity_stops_the_loop_with_the_reason() -> None:
    link = FakeLink(lease=[ForbiddenError("worker id 'w1' is registered by identity 'h1', not 'h2'")])
    loop = LeaseLoop(DESC, done, link, max_jobs=5)
    loop.run()  # returns by itself: the same request can never succeed
    assert len(link.sent("lease")) == 1 and loop.fatal is not None and "registered by identity 'h1'" in loop.fatal


def run_one(renew: list[Any], ttl: float = 0.15) -> tuple[JobContext, FakeLink]:
    """Run one job whose handler waits until told to stop (or 3 s); returns its context."""
    seen: list[JobContext] = []

    def wait(ls: Lease, ctx: JobContext) -> Completion:
        seen.append(ctx)
        deadline = time.monotonic() + 3.0
        while not ctx.should_stop() and time.monotonic() < deadline:
            time.sleep(0.01)
        return done(ls, ctx)

    link = FakeLink(lease=[LeaseReply(lease=lease(0, ttl=ttl))], renew=renew)
    LeaseLoop(DESC, wait, link, max_jobs=1).run()
    return seen[0], link


def test_renewals_run_while_the_job_runs_and_a_stale_lease_stops_it() -> None:
    t0 = time.monotonic()
    ctx, link = run_one([RenewReply(ttl_s=0.15), UnavailableError("away"), StaleLeaseError("requeued")])
    assert ctx.lost and ctx.should_stop() and time.monotonic() - t0 < 2.0
    renews = link.sent("renew")
    assert len(renews) == 3 and all(r == RenewRequest(lease_id="lease-0", worker_id="w1") for r in renews)


def test_a_cancelled_experiment_is_told_at_the_next_renewal() -> None:
    ctx, link = run_one([RenewReply(ttl_s=0.15, cancelled=True)])
    assert ctx.lost and len(link.sent("renew")) == 1
    assert len(link.sent("complete")) == 1  # it still reports; the orchestrator refuses or ignores it


def test_stop_finishes_the_current_job_and_asks_for_no_more() -> None:
    link = FakeLink(lease=lambda req: LeaseReply(lease=lease(len(link.sent("lease")) - 1)))
    holder: list[LeaseLoop] = []

    def second_stops(ls: Lease, ctx: JobContext) -> Completion:
        if ls.lease_id == "lease-1":
            holder[0].stop()  # SIGTERM arrives during the second job
        return done(ls, ctx)

    loop = LeaseLoop(DESC, second_stops, link)
    holder.append(loop)
    th = threading.Thread(target=loop.run)
    th.start()
    th.join(5)
    assert not th.is_alive() and loop.jobs_done == 2
    comps = link.sent("complete")
    assert [c.lease_id for c in comps] == ["lease-0", "lease-1"] and comps[1].next_lease is None


@pytest.mark.parametrize("transient", [InternalError("the orchestrator could not commit; retry"),
                                       BusyError("inbox full"), StorageFullError("disk full"),
                                       UnavailableError("no answer on .../complete within 30 s (timed out)")])
def test_transient_refusals_are_retried_with_the_same_lease(transient: Exception) -> None:
    link = FakeLink(lease=[LeaseReply(lease=lease(0))], complete=[transient, CompletionReply(accepted=True)])
    LeaseLoop(DESC, done, link, max_jobs=1).run()
    assert [c.lease_id for c in link.sent("complete")] == ["lease-0", "lease-0"]


def test_a_permanent_refusal_is_not_retried() -> None:
    link = FakeLink(lease=[LeaseReply(lease=lease(0))], complete=[SpecError("result.total_cost: finite"),
                                                                  CompletionReply(accepted=True)])
    LeaseLoop(DESC, done, link, max_jobs=1).run()
    assert len(link.sent("complete")) == 1


def test_a_stopping_worker_still_delivers_within_its_grace() -> None:
    link = FakeLink(lease=[LeaseReply(lease=lease(0))],
                    complete=[UnavailableError("restarting")] * 3 + [CompletionReply(accepted=True)])
    holder: list[LeaseLoop] = []

    def stop_then_done(ls: Lease, ctx: JobContext) -> Completion:
        holder[0].stop()
        return done(ls, ctx)

    loop = LeaseLoop(DESC, stop_then_done, link)
    holder.append(loop)
    loop.run()
    assert len(link.sent("complete")) == 4  # not dropped at the first failure after SIGTERM
    loop2 = LeaseLoop(DESC, stop_then_done, FakeLink(lease=[LeaseReply(lease=lease(0))],
                                                     complete=lambda c: UnavailableError("gone")))
    holder[0] = loop2
    loop2.stop_grace_s = 0.3
    t0 = time.monotonic()
    loop2.run()
    assert time.monotonic() - t0 < 3.0  # gives up after its grace


def test_a_completion_refused_for_a_full_disk_keeps_its_lease_renewed_and_lands_once() -> None:
    """A refusal that says "retry" (storage full) lasting several lease TTLs: the renewals go on, so the lease
    is still live when space returns, and the finished result is counted once (issue 25, item 3)."""
    ttl, full_for = 0.5, 2.0  # the disk is full for four TTLs
    t0 = time.monotonic()
    deadline = [t0 + ttl]  # the fake orchestrator's lease deadline, renewals extend it
    accepted: list[str] = []
    renew_times: list[float] = []

    def renew(req: RenewRequest) -> Any:
        now = time.monotonic()
        if now > deadline[0] or accepted:
            return StaleLeaseError(f"lease {req.lease_id} is no longer current")
        renew_times.append(now)
        deadline[0] = now + ttl
        return RenewReply(ttl_s=ttl)

    def complete(c: Completion) -> Any:
        now = time.monotonic()
        if now > deadline[0]:
            return StaleLeaseError(f"lease {c.lease_id} expired")  # the attempt would be spent
        if now < t0 + full_for:
            return StorageFullError("the orchestrator's disk is full: nothing was stored; retry when space returns")
        accepted.append(c.lease_id)
        return CompletionReply(accepted=True)

    link = FakeLink(lease=[LeaseReply(lease=lease(0, ttl=ttl))], renew=renew, complete=complete)
    LeaseLoop(DESC, done, link, max_jobs=1).run()
    assert accepted == ["lease-0"]
    assert len(link.sent("complete")) > 2  # retried while the disk was full
    assert sum(1 for t in renew_times if t > t0 + ttl) >= 3  # renewed past the first TTL, during the retries
    time.sleep(2 * ttl)
    assert not [t for t in renew_times if t > time.monotonic() - ttl]  # and no more once acknowledged
