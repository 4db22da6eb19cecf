"""A lease's keys name its caller, and a lease is its taker's: the identity parsed from a key, and the holder
recorded with the job (in the database, so a restart keeps it)."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from orchestrator.server.engine import Engine
from schemas import keys
from schemas.errors import ForbiddenError, StaleLeaseError
from schemas.messages import Completion, Lease, LeaseRequest, RenewRequest
from tests.helpers.engine import SIM, SIM2, Clock, open_engine, propose, result, tx
from tests.helpers.specs import make_spec


def test_the_key_of_a_lease_endpoint_names_its_caller() -> None:
    assert keys.orch_as("lab1", "lease", "w1") == "gplab/lab1/orch/lease/w1"
    assert keys.orch_as("lab1", "complete") == "gplab/lab1/orch/complete/anonymous"
    assert keys.orch_as("lab1", "status", "w1") == "gplab/lab1/orch/status"  # other endpoints: their exact key
    assert keys.orch_served("lab1", "renew") == "gplab/lab1/orch/renew/**"
    assert keys.orch_served("lab1", "submit") == "gplab/lab1/orch/submit/**"  # an experiment's owner in its key
    assert keys.orch_served("lab1", "status") == "gplab/lab1/orch/status"
    assert keys.caller("lab1", "lease", "gplab/lab1/orch/lease/w1") == "w1"
    assert keys.caller("lab1", "lease", "gplab/lab1/orch/lease") == keys.ANONYMOUS  # the bare key
    assert keys.caller("lab1", "submit", "gplab/lab1/orch/submit/alice") == "alice"
    assert keys.caller("lab1", "status", "gplab/lab1/orch/status") == ""
    with pytest.raises(ValueError, match="not allowed"):
        keys.orch_as("lab1", "lease", "w 1")


@pytest.mark.parametrize(("endpoint", "key", "why"), [
    ("lease", "gplab/lab1/orch/lease/" + "x" * 65, "identity 'x+' is not allowed: use 1-64"),
    ("lease", "gplab/lab1/orch/lease/bad@name", "identity 'bad@name' is not allowed"),
    ("lease", "gplab/lab1/orch/lease/*", r"identity '\*' is not allowed"),
    ("renew", "gplab/lab1/orch/renew/w1/extra", "one chunk after gplab/lab1/orch/renew/"),
    ("complete", "gplab/lab1/orch/**", "is not a key of endpoint complete: query gplab/lab1/orch/complete/<identity>"),
    ("submit", "gplab/lab1/orch/*", "wildcards are refused"),
    ("cancel", "gplab/lab1/orch/cancel/*", r"identity '\*' is not allowed"),
    ("status", "gplab/lab1/orch/sta$*", "query gplab/lab1/orch/status itself"),
])
def test_a_wildcard_or_a_malformed_identity_is_refused_with_the_reason(endpoint: str, key: str, why: str) -> None:
    with pytest.raises(ValueError, match=why):
        keys.caller("lab1", endpoint, key)


def leased(tmp: Path, clock: Clock, identity: str | None) -> tuple[Engine, str, Lease]:
    e = open_engine(tmp, clock)
    exp = tx(e, e.submit, make_spec(budget={"max_trials": 2}))
    propose(e, 2)
    lease = tx(e, e.lease, LeaseRequest(worker=SIM), identity)
    assert lease is not None
    return e, exp, lease


def done(lease: Lease, worker_id: str = SIM.worker_id) -> Completion:
    return Completion(lease_id=lease.lease_id, worker_id=worker_id, outcome="done", result=result(-1e9, True))


def test_a_lease_is_renewed_and_completed_by_the_identity_that_took_it_only(tmp_path: Path) -> None:
    clock = Clock()
    e, exp, lease = leased(tmp_path, clock, "w1")
    renew = RenewRequest(lease_id=lease.lease_id, worker_id=SIM.worker_id)  # the worker id and lease id both right
    with pytest.raises(StaleLeaseError, match=f"lease {lease.lease_id} was taken by identity 'w1', not 'w2': its "
                       "renewal is refused and nothing changed"):
        tx(e, e.renew, renew, "w2")
    with pytest.raises(StaleLeaseError, match="'w1', not 'mallory': its completion is refused"):
        tx(e, e.complete, done(lease), None, "mallory")
    assert e.workers.refused_identity == 2 and e.status(exp)[0].trials_done == 0
    tx(e, e.renew, renew, "w1")
    assert tx(e, e.complete, done(lease), None, "w1").accepted  # the holder's own result still counts
    assert e.status(exp)[0].trials_done == 1
    with pytest.raises(StaleLeaseError, match="taken by identity 'w1'"):  # not even told it is a duplicate
        tx(e, e.complete, done(lease), None, "w2")
    assert tx(e, e.complete, done(lease), None, "w1").duplicate


def test_the_holder_is_kept_across_a_restart_of_the_orchestrator(tmp_path: Path) -> None:
    clock = Clock()
    e, exp, lease = leased(tmp_path, clock, "w1")
    e.store.close()
    e2 = open_engine(tmp_path, clock)  # a restart: the lease is live for its grace period, still w1's
    with pytest.raises(StaleLeaseError, match="taken by identity 'w1', not 'w2'"):
        tx(e2, e2.renew, RenewRequest(lease_id=lease.lease_id, worker_id=SIM.worker_id), "w2")
    with pytest.raises(StaleLeaseError, match="taken by identity 'w1', not 'w2'"):
        tx(e2, e2.complete, done(lease), None, "w2")
    assert tx(e2, e2.complete, done(lease), None, "w1").accepted
    assert e2.status(exp)[0].trials_done == 1


def test_a_lease_taken_before_holders_were_recorded_is_bound_by_its_first_accepted_renewal(tmp_path: Path) -> None:
    clock = Clock()
    e, _, lease = leased(tmp_path, clock, None)  # as a version-3 store left it: no holder
    renew = RenewRequest(lease_id=lease.lease_id, worker_id="someone-else")
    with pytest.raises(StaleLeaseError, match="no longer current"):  # refused by the engine: binds nothing
        tx(e, e.renew, renew, "w2")
    tx(e, e.renew, RenewRequest(lease_id=lease.lease_id, worker_id=SIM.worker_id), "w1")
    with pytest.raises(StaleLeaseError, match="taken by identity 'w1', not 'w2'"):
        tx(e, e.complete, done(lease), None, "w2")
    e.store.close()
    with sqlite3.connect(tmp_path / "gplab.db") as db:
        assert db.execute("SELECT holder FROM jobs WHERE lease_id=?", (lease.lease_id,)).fetchone() == ("w1",)


def test_a_requeued_job_is_bound_to_its_new_taker(tmp_path: Path) -> None:
    clock = Clock()
    e, exp, lease = leased(tmp_path, clock, "w1")
    clock.t += 10
    assert tx(e, e.expire_leases) == 1
    again = tx(e, e.lease, LeaseRequest(worker=SIM2), "w2")  # the same trial, attempt 2, now w2's
    assert again.job.trial_index == lease.job.trial_index and again.attempt == 2
    with pytest.raises(StaleLeaseError, match="taken by identity 'w2', not 'w1'"):
        tx(e, e.complete, done(again, SIM2.worker_id), None, "w1")
    assert tx(e, e.complete, done(again, SIM2.worker_id), None, "w2").accepted
    assert e.status(exp)[0].trials_done == 1


def test_an_experiment_is_cancelled_by_the_identity_that_submitted_it_only_also_after_a_restart(
        tmp_path: Path) -> None:
    clock = Clock()
    e = open_engine(tmp_path, clock)
    exp = tx(e, e.submit, make_spec(), None, "alice")
    e.store.close()
    e2 = open_engine(tmp_path, clock)
    with pytest.raises(ForbiddenError, match="submitted by identity 'alice', not 'bob'"):
        tx(e2, e2.cancel, exp, "bob")
    assert e2.status(exp)[0].state == "running" and e2.status(exp)[0].owner == "alice"
    tx(e2, e2.cancel, exp, "alice")
    assert e2.status(exp)[0].reason == "cancelled by alice"
    anyone = tx(e2, e2.submit, make_spec())  # in-process, no identity: owned by nobody, anyone may cancel
    tx(e2, e2.cancel, anyone, "bob")


def test_a_worker_id_is_the_first_leasing_identity_s_and_other_tokens_for_it_are_not_heeded(tmp_path: Path) -> None:
    clock = Clock()
    e, _, lease = leased(tmp_path, clock, "w1")  # w1 registered SIM's worker id by leasing under it
    e.worker_alive(SIM.worker_id, "w1")
    with pytest.raises(ForbiddenError, match=f"worker id '{SIM.worker_id}' is registered by identity 'w1', not "
                       "'w2': give this worker another --id"):
        tx(e, e.lease, LeaseRequest(worker=SIM), "w2")
    # w2 declares a token under its own name for w1's worker and drops it: w1's lease stays
    e.worker_alive(SIM.worker_id, "w2")
    assert tx(e, e.worker_lost, SIM.worker_id, "w2") == 0 and e.workers.ignored_tokens == 2
    assert SIM.worker_id in e.census().alive and lease.lease_id in e.index.leases
    e.store.close()
    e2 = open_engine(tmp_path, clock)  # the binding is in the database
    with pytest.raises(ForbiddenError, match="registered by identity 'w1'"):
        tx(e2, e2.lease, LeaseRequest(worker=SIM), "w2")
    assert tx(e2, e2.worker_lost, SIM.worker_id, "w1") == 1  # its own token's loss requeues its lease
