"""Engine transitions on a real SQLite file (no bus): leases, completion, failures, restart."""

from __future__ import annotations

import base64
from pathlib import Path

import pytest

from schemas.errors import ConflictError, SpecError, StaleLeaseError
from schemas.messages import Completion, LeaseRequest, Proposal, RenewRequest, WorkerDescriptor
from schemas.specs import RandomPolicySpec, TrialSpec
from tests.helpers.engine import LEARN, SIM, SIM2, Clock, open_engine, propose, result, tx
from tests.helpers.specs import make_spec
from tests.helpers.trial_files import file_for


def test_full_cycle_until_budget(tmp_path: Path) -> None:
    clock = Clock()
    e = open_engine(tmp_path, clock)
    exp = tx(e, e.submit, make_spec())
    propose(e, 3)  # budget 4: 3 created
    for k in range(3):
        lease = tx(e, e.lease, LeaseRequest(worker=SIM))
        assert lease is not None and lease.job.kind == "rollout" and lease.job.trial_index == k
        c = Completion(lease_id=lease.lease_id, worker_id=SIM.worker_id, outcome="done", result=result(5.0 - k),
                       mcap_b64=base64.b64encode(file_for(result(5.0 - k), seed=k)).decode())
        tx(e, e.complete, c)
    learn = tx(e, e.lease, LeaseRequest(worker=LEARN))
    too_many = Proposal(iteration=learn.job.iteration, trials=[TrialSpec(policy=RandomPolicySpec(), seed=k)
                                                               for k in range(3)])
    with pytest.raises(SpecError, match="asked for at most 1"):  # one is left of the budget: refused, nothing kept
        tx(e, e.complete, Completion(lease_id=learn.lease_id, worker_id=LEARN.worker_id, outcome="done",
                                     proposal=too_many))
    assert e.store.trial_count(exp) == 3
    ok = too_many.model_copy(update={"trials": too_many.trials[:1]})
    assert tx(e, e.complete, Completion(lease_id=learn.lease_id, worker_id=LEARN.worker_id, outcome="done",
                                        proposal=ok)).accepted
    assert e.store.trial_count(exp) == 4
    lease = tx(e, e.lease, LeaseRequest(worker=SIM))
    c = Completion(lease_id=lease.lease_id, worker_id=SIM.worker_id, outcome="done", result=result(0.5))
    tx(e, e.complete, c)
    st = e.status(exp)[0]
    assert st.state == "done" and st.trials_done == 4 and st.best_cost == 0.5 and st.best_trial == 3
    assert "budget" in (st.reason or "")
    assert e.trial_data(exp, 0) == file_for(result(5.0), seed=0)
    # duplicate completion is idempotent, never double-counted
    assert tx(e, e.complete, c).duplicate
    assert e.status(exp)[0].trials_done == 4


def test_stale_lease_refused_after_requeue(tmp_path: Path) -> None:
    clock = Clock()
    e = open_engine(tmp_path, clock)
    exp = tx(e, e.submit, make_spec())
    propose(e, 1)
    lease = tx(e, e.lease, LeaseRequest(worker=SIM))
    clock.t += 10  # no renewal: expired
    assert tx(e, e.expire_leases) == 1
    with pytest.raises(StaleLeaseError):
        tx(e, e.renew, RenewRequest(lease_id=lease.lease_id, worker_id=SIM.worker_id))
    lease2 = tx(e, e.lease, LeaseRequest(worker=SIM2))
    assert lease2.job.trial_index == lease.job.trial_index and lease2.attempt == 2
    late = Completion(lease_id=lease.lease_id, worker_id=SIM.worker_id, outcome="done", result=result())
    with pytest.raises(StaleLeaseError):
        tx(e, e.complete, late)
    tx(e, e.complete, Completion(lease_id=lease2.lease_id, worker_id=SIM2.worker_id, outcome="done",
                                 result=result()))
    assert e.status(exp)[0].trials_done == 1


def test_worker_lost_requeues_and_retries_are_bounded(tmp_path: Path) -> None:
    clock = Clock()
    e = open_engine(tmp_path, clock)
    exp = tx(e, e.submit, make_spec(max_attempts=2, budget={"max_trials": 1}))
    propose(e, 1)
    tx(e, e.worker_alive, SIM.worker_id)
    tx(e, e.lease, LeaseRequest(worker=SIM))
    assert tx(e, e.worker_lost, SIM.worker_id) == 1
    lease = tx(e, e.lease, LeaseRequest(worker=SIM2))
    assert lease.attempt == 2
    tx(e, e.complete, Completion(lease_id=lease.lease_id, worker_id=SIM2.worker_id, outcome="failed",
                                 failure_reason="boom"))
    st = e.status(exp)[0]
    assert st.trials_failed == 1 and st.state == "done"
    rec = e.trial_records(exp)[0]
    assert rec.state == "failed" and rec.failure_reason == "boom"


def test_fair_share_between_experiments(tmp_path: Path) -> None:
    e = open_engine(tmp_path, Clock())
    a = tx(e, e.submit, make_spec(name="a", budget={"max_trials": 10}))
    propose(e, 4)
    b = tx(e, e.submit, make_spec(name="b", budget={"max_trials": 10}))
    propose(e, 4)
    got = [tx(e, e.lease, LeaseRequest(worker=WorkerDescriptor(worker_id=f"w{k}", role="sim", robot="cartpole")))
           for k in range(4)]
    owners = sorted(g.job.experiment_id for g in got)
    assert owners == sorted([a, a, b, b])


def test_cancel_and_restart_resume(tmp_path: Path) -> None:
    clock = Clock()
    e = open_engine(tmp_path, clock)
    exp = tx(e, e.submit, make_spec(budget={"max_trials": 3}))
    propose(e, 2)
    lease = tx(e, e.lease, LeaseRequest(worker=SIM))
    e.store.close()
    # a restarted engine on the same file keeps the lease alive for a grace period and serves the rest
    e2 = open_engine(tmp_path, clock)
    tx(e2, e2.renew, RenewRequest(lease_id=lease.lease_id, worker_id=SIM.worker_id))
    tx(e2, e2.complete, Completion(lease_id=lease.lease_id, worker_id=SIM.worker_id, outcome="done",
                                   result=result()))
    assert e2.status(exp)[0].trials_done == 1
    other = tx(e2, e2.lease, LeaseRequest(worker=SIM2))
    assert other.job.trial_index == 1
    tx(e2, e2.cancel, exp)
    assert e2.status(exp)[0].state == "cancelled"
    assert tx(e2, e2.renew, RenewRequest(lease_id=other.lease_id, worker_id=SIM2.worker_id)).cancelled
    with pytest.raises(ConflictError):
        tx(e2, e2.cancel, exp)


def test_bad_completion_is_refused(tmp_path: Path) -> None:
    e = open_engine(tmp_path, Clock())
    tx(e, e.submit, make_spec())
    propose(e, 1)
    lease = tx(e, e.lease, LeaseRequest(worker=SIM))
    with pytest.raises(SpecError):
        tx(e, e.complete, Completion(lease_id=lease.lease_id, worker_id=SIM.worker_id, outcome="done"))
    with pytest.raises(SpecError):
        tx(e, e.complete, Completion(lease_id=lease.lease_id, worker_id=SIM.worker_id, outcome="done",
                                     result=result(), mcap_b64="***"))


def test_in_memory_stats_match_the_database(tmp_path: Path) -> None:
    """The engine's running aggregates equal what a rebuild from SQLite computes, after mixed transitions."""
    clock = Clock()
    e = open_engine(tmp_path, clock)
    exp = tx(e, e.submit, make_spec(budget={"max_trials": 8}))
    propose(e, 4)
    leases = [tx(e, e.lease, LeaseRequest(worker=w)) for w in (SIM, SIM2)]
    tx(e, e.complete, Completion(lease_id=leases[0].lease_id, worker_id=SIM.worker_id, outcome="done",
                                 result=result(2.0, success=True)))
    tx(e, e.complete, Completion(lease_id=leases[1].lease_id, worker_id=SIM2.worker_id, outcome="failed",
                                 failure_reason="x"))
    tx(e, e.lease, LeaseRequest(worker=SIM))
    live = e.index.stats[exp]
    e.rebuild_index()
    fresh = e.index.stats[exp]
    assert +live.counts == +fresh.counts
    assert (live.best, live.any_success, live.interaction_s, live.iteration, live.learn_open) == (
        fresh.best, fresh.any_success, fresh.interaction_s, fresh.iteration, fresh.learn_open)


def test_learner_failures_are_retried_then_fail_the_experiment(tmp_path: Path) -> None:
    e = open_engine(tmp_path, Clock())
    exp = tx(e, e.submit, make_spec(max_attempts=2))
    for attempt in (1, 2):
        lease = tx(e, e.lease, LeaseRequest(worker=LEARN))
        assert lease is not None and lease.attempt == attempt
        tx(e, e.complete, Completion(lease_id=lease.lease_id, worker_id=LEARN.worker_id, outcome="failed",
                                     failure_reason=f"RuntimeError: fit diverged ({attempt})"))
    st = e.status(exp)[0]
    assert st.state == "failed" and "learner failed after 2 attempt(s)" in (st.reason or "")
    assert "fit diverged (2)" in (st.reason or "")
    assert tx(e, e.lease, LeaseRequest(worker=LEARN)) is None


def test_empty_proposal_stops_the_experiment(tmp_path: Path) -> None:
    e = open_engine(tmp_path, Clock())
    exp = tx(e, e.submit, make_spec())
    propose(e, 0)
    st = e.status(exp)[0]
    assert st.state == "done" and "strategy" in (st.reason or "")


def test_three_equal_experiments_share_two_workers_in_thirds(tmp_path: Path) -> None:
    """End to end on the engine: 300 trials of three equal experiments leased by two workers in turn."""
    e = open_engine(tmp_path, Clock())
    exps = [tx(e, e.submit, make_spec(name=n, budget={"max_trials": 100})) for n in "abc"]
    for _ in exps:
        propose(e, 100)
    workers = [WorkerDescriptor(worker_id=f"w{k}", role="sim", robot="cartpole") for k in range(2)]
    held = [tx(e, e.lease, LeaseRequest(worker=w)) for w in workers]
    order: list[str] = []
    for k in range(300):
        w = workers[k % 2]
        lease = held[k % 2]
        assert lease is not None
        order.append(lease.job.experiment_id)
        tx(e, e.complete, Completion(lease_id=lease.lease_id, worker_id=w.worker_id, outcome="done", result=result()))
        held[k % 2] = tx(e, e.lease, LeaseRequest(worker=w))
    first = order[:90]
    assert {x: first.count(x) for x in exps} == dict.fromkeys(exps, 30)  # no experiment waits for another
    assert all(e.status(x)[0].trials_done == 100 for x in exps)


def test_a_retried_submit_returns_the_same_experiment(tmp_path: Path) -> None:
    e = open_engine(tmp_path, Clock())
    first = tx(e, e.submit, make_spec(), "submit-1")
    assert tx(e, e.submit, make_spec(), "submit-1") == first == e.submitted_before("submit-1")
    other = tx(e, e.submit, make_spec(), "submit-2")
    assert other != first and [s.experiment_id for s in e.status()] == [first, other]
    assert tx(e, e.submit, make_spec()) not in (first, other)  # no id: always a new experiment
    e.store.close()
    assert open_engine(tmp_path, Clock()).submitted_before("submit-1") == first  # kept across a restart
