"""The daemon in this process on real Zenoh and SQLite: every endpoint answered through the endpoint table."""

from __future__ import annotations

import base64
import threading
import time

import pytest

from orchestrator.client.bus import Client
from orchestrator.server.daemon import Orchestrator
from orchestrator.server.handlers import HANDLERS
from schemas.endpoints import CANCEL, COMPLETE, ENDPOINTS, LEASE, RENEW, STATUS, SUBMIT, TRIAL_DATA, TRIALS, WORKERS
from schemas.errors import ConflictError, NotFoundError, SpecError, StaleLeaseError
from schemas.messages import (
    CancelRequest,
    Completion,
    LeaseReply,
    LeaseRequest,
    Proposal,
    RenewRequest,
    StatusRequest,
    SubmitRequest,
    TrialDataRequest,
    TrialResult,
    TrialsRequest,
    WorkerDescriptor,
    WorkersRequest,
)
from schemas.specs import RandomPolicySpec, TrialSpec
from tests.helpers.specs import make_spec
from tests.helpers.trial_files import file_for

SIM = WorkerDescriptor(worker_id="sim-1", role="sim", robot="cartpole")
LEARN = WorkerDescriptor(worker_id="learn-1", role="learner")


def test_every_endpoint_has_one_handler() -> None:
    assert set(HANDLERS) == set(ENDPOINTS.values())


def test_the_loop_through_every_endpoint(daemon: tuple[Orchestrator, Client]) -> None:
    _, c = daemon
    exp = c.call(SUBMIT, SubmitRequest(spec=make_spec(budget={"max_trials": 1}))).experiment_id
    (st,) = c.call(STATUS, StatusRequest(experiment_id=exp)).experiments
    assert st.state == "running" and st.max_trials == 1
    learn = c.call(LEASE, LeaseRequest(worker=LEARN, wait_s=0)).lease
    assert learn is not None and learn.job.kind == "learn"

    # a sim worker parks (long poll) until the proposal queues its rollout
    parked: list[LeaseReply] = []
    waiter = threading.Thread(target=lambda: parked.append(c.call(LEASE, LeaseRequest(worker=SIM, wait_s=8))))
    waiter.start()
    time.sleep(0.3)
    t0 = time.monotonic()
    proposal = Proposal(iteration=0, trials=[TrialSpec(policy=RandomPolicySpec(), seed=0)])
    ack = c.call(COMPLETE, Completion(lease_id=learn.lease_id, worker_id=LEARN.worker_id, outcome="done",
                                      proposal=proposal, next_lease=LeaseRequest(worker=LEARN)))
    assert ack.accepted and not ack.duplicate and ack.lease is None  # piggybacked: no learn job while a trial runs
    waiter.join(5.0)
    assert parked and parked[0].lease is not None and time.monotonic() - t0 < 5.0
    rollout = parked[0].lease
    assert rollout.job.kind == "rollout" and rollout.job.trial_index == 0

    assert c.call(RENEW, RenewRequest(lease_id=rollout.lease_id, worker_id=SIM.worker_id)).ttl_s > 0
    (busy,) = [w for w in c.call(WORKERS, WorkersRequest()).workers if w.descriptor.worker_id == SIM.worker_id]
    assert busy.busy and busy.leases == 1 and not busy.alive  # no liveliness token in this test
    result = TrialResult(total_cost=1.5, success=False, steps=10, interaction_s=1.0)
    mcap = file_for(result)  # a real trial file: the orchestrator checks its records before it stores it
    done = Completion(lease_id=rollout.lease_id, worker_id=SIM.worker_id, outcome="done", result=result,
                      mcap_b64=base64.b64encode(mcap).decode())
    assert c.call(COMPLETE, done).accepted
    assert c.call(COMPLETE, done).duplicate  # exactly once
    assert c.call(TRIAL_DATA, TrialDataRequest(experiment_id=exp, index=0)) == mcap  # raw bytes pass through
    trials = c.call(TRIALS, TrialsRequest(experiment_id=exp))
    assert [t.state for t in trials.trials] == ["done"] and [p.iteration for p in trials.proposals] == [0]
    assert c.call(STATUS, StatusRequest()).experiments[0].state == "done"  # budget of one trial spent
    with pytest.raises(ConflictError):
        c.call(CANCEL, CancelRequest(experiment_id=exp))


def test_refusals_and_an_empty_long_poll(daemon: tuple[Orchestrator, Client]) -> None:
    _, c = daemon
    exp = c.call(SUBMIT, SubmitRequest(spec=make_spec())).experiment_id
    t0 = time.monotonic()
    assert c.call(LEASE, LeaseRequest(worker=SIM, wait_s=0.3)).lease is None  # parked, then answered empty
    assert time.monotonic() - t0 >= 0.25
    with pytest.raises(StaleLeaseError):
        c.call(RENEW, RenewRequest(lease_id="nope", worker_id=SIM.worker_id))
    with pytest.raises(NotFoundError):
        c.call(TRIAL_DATA, TrialDataRequest(experiment_id=exp, index=0))
    with pytest.raises(NotFoundError):
        c.call(STATUS, StatusRequest(experiment_id="nope-0001-abc"))
    with pytest.raises(SpecError):
        c.call(LEASE, LeaseRequest(worker=WorkerDescriptor(worker_id="x", role="sim"), wait_s=0))
    (st,) = c.call(CANCEL, CancelRequest(experiment_id=exp)).experiments
    assert st.state == "cancelled"


def test_trial_files_are_received_ahead_and_refused_ones_leave_nothing(daemon: tuple[Orchestrator, Client]) -> None:
    orch, c = daemon
    incoming = orch.data_dir / "incoming"
    exp = c.call(SUBMIT, SubmitRequest(spec=make_spec(budget={"max_trials": 2}))).experiment_id
    learn = c.call(LEASE, LeaseRequest(worker=LEARN, wait_s=0)).lease
    assert learn is not None
    proposal = Proposal(iteration=0, trials=[TrialSpec(policy=RandomPolicySpec(), seed=k) for k in range(2)])
    assert c.call(COMPLETE, Completion(lease_id=learn.lease_id, worker_id=LEARN.worker_id, outcome="done",
                                       proposal=proposal)).accepted
    result = TrialResult(total_cost=1.0, success=False, steps=10, interaction_s=1.0)
    first = c.call(LEASE, LeaseRequest(worker=SIM, wait_s=0)).lease
    assert first is not None
    data = file_for(result, seed=1)
    done = Completion(lease_id=first.lease_id, worker_id=SIM.worker_id, outcome="done", result=result,
                      mcap_b64=base64.b64encode(data).decode())
    assert c.call(COMPLETE, done).accepted and c.call(COMPLETE, done).duplicate  # the duplicate's copy is dropped
    assert orch.engine.artifacts.trial_path(exp, first.job.trial_index).read_bytes() == data  # type: ignore[union-attr]
    # refused: a forged lease, bad base64, another worker's lease -- each refused, no file stays behind
    second = c.call(LEASE, LeaseRequest(worker=SIM, wait_s=0)).lease
    assert second is not None
    for bad, error in ((done.model_copy(update={"lease_id": "forged-lease"}), StaleLeaseError),
                       (done.model_copy(update={"lease_id": second.lease_id, "mcap_b64": "not*base64"}), SpecError),
                       (done.model_copy(update={"lease_id": second.lease_id, "worker_id": "sim-2"}), StaleLeaseError)):
        with pytest.raises(error):
            c.call(COMPLETE, bad)
    assert sorted(incoming.iterdir()) == []
    second_file = file_for(result, seed=2)
    ok = done.model_copy(update={"lease_id": second.lease_id, "mcap_b64": base64.b64encode(second_file).decode()})
    assert c.call(COMPLETE, ok).accepted
    assert c.call(TRIAL_DATA, TrialDataRequest(experiment_id=exp, index=second.job.trial_index)) == second_file  # type: ignore[union-attr]
    assert sorted(incoming.iterdir()) == []
