"""Poison at the orchestrator: a real completion's trial file whose records break the contract is refused.

The daemon in this process on real Zenoh and SQLite; the trial file is a real rollout of the leased job,
recorded by the real recorder, then poisoned (a step cost of ``Infinity``, a state entry of ``1e308``, a total
that the records do not sum to). Each is refused with the record and the field named, nothing is stored and
the trial is not done; the unpoisoned file of the same rollout is accepted and served back. A worker whose
file is refused fails the attempt at once, with the refusal as its reason.
"""

from __future__ import annotations

import threading
import time

import pytest

from orchestrator.client.bus import Client
from orchestrator.server.daemon import Orchestrator
from schemas.endpoints import COMPLETE, LEASE, SUBMIT, TRIAL_DATA, TRIALS
from schemas.errors import SpecError
from schemas.messages import (
    Completion,
    Lease,
    LeaseRequest,
    Proposal,
    RolloutJob,
    SubmitRequest,
    TrialDataRequest,
    TrialsRequest,
)
from schemas.specs import RandomPolicySpec, TrialSpec
from tests.helpers.engine import LEARN, SIM
from tests.helpers.specs import make_spec
from tests.helpers.trial_files import b64, poisoned
from workers.recording import write_trial_mcap
from workers.runtime import JobContext, LeaseLoop
from workers.sim.rollout import run_rollout


def _one_rollout_leased(c: Client, n: int = 1, max_attempts: int = 3) -> tuple[str, Lease]:
    exp = c.call(SUBMIT, SubmitRequest(spec=make_spec(budget={"max_trials": n}, max_attempts=max_attempts)))
    learn = c.call(LEASE, LeaseRequest(worker=LEARN, wait_s=0)).lease
    assert learn is not None
    trials = [TrialSpec(policy=RandomPolicySpec(), seed=k) for k in range(n)]
    assert c.call(COMPLETE, Completion(lease_id=learn.lease_id, worker_id=LEARN.worker_id, outcome="done",
                                       proposal=Proposal(iteration=0, trials=trials))).accepted
    lease = c.call(LEASE, LeaseRequest(worker=SIM, wait_s=0)).lease
    assert lease is not None and isinstance(lease.job, RolloutJob)
    return exp.experiment_id, lease


def test_a_poisoned_trial_file_is_refused_naming_record_and_field(daemon: tuple[Orchestrator, Client]) -> None:
    orch, c = daemon
    exp, lease = _one_rollout_leased(c)
    assert isinstance(lease.job, RolloutJob)
    traj = run_rollout(lease.job)  # the real rollout of the leased job
    assert traj.result is not None and traj.steps >= 4
    good = write_trial_mcap(lease.job, traj)
    done = Completion(lease_id=lease.lease_id, worker_id=SIM.worker_id, outcome="done", result=traj.result,
                      mcap_b64=b64(good))
    step2_record = 2  # /trial/step records are numbered in file order: step k is record k
    cases = [
        (poisoned(lease.job, traj, 2, "cost", "Infinity"), f"/trial/step record {step2_record} (step 2): cost"),
        (poisoned(lease.job, traj, 3, "state", "1e308", entry=1), "(step 3): state[1]"),
        (poisoned(lease.job, traj, 1, "cost", "1e300"), "(step 1): cost"),
        (poisoned(lease.job, traj, 2, "cost", "0.123456"), "the step costs sum to"),
        (b"not an mcap file at all", "not a readable MCAP file"),
        (good[: len(good) // 2], "MCAP"),
    ]
    for data, named in cases:
        with pytest.raises(SpecError) as info:
            c.call(COMPLETE, done.model_copy(update={"mcap_b64": b64(data)}))
        assert "the trial file is refused, nothing was stored" in str(info.value)
        assert named in str(info.value), str(info.value)
        assert sorted((orch.data_dir / "incoming").iterdir()) == []
        assert not orch.engine.artifacts.trial_path(exp, lease.job.trial_index).exists()
    other = traj.result.model_copy(update={"total_cost": traj.result.total_cost + 1.0})
    with pytest.raises(SpecError, match=r"the step costs sum to|differs from the completion's result"):
        c.call(COMPLETE, done.model_copy(update={"result": other}))  # the file disagrees with the result
    (trial,) = c.call(TRIALS, TrialsRequest(experiment_id=exp)).trials
    assert trial.state == "running" and trial.result is None  # nothing of the refused completions was kept
    assert c.call(COMPLETE, done).accepted  # the same rollout's own file passes
    assert c.call(TRIAL_DATA, TrialDataRequest(experiment_id=exp, index=lease.job.trial_index)) == good
    assert orch.crashed is None


def test_a_worker_whose_file_is_refused_fails_the_attempt_at_once(daemon: tuple[Orchestrator, Client]) -> None:
    orch, c = daemon
    exp = c.call(SUBMIT, SubmitRequest(spec=make_spec(budget={"max_trials": 1}, max_attempts=1))).experiment_id
    learn = c.call(LEASE, LeaseRequest(worker=LEARN, wait_s=0)).lease
    assert learn is not None
    c.call(COMPLETE, Completion(lease_id=learn.lease_id, worker_id=LEARN.worker_id, outcome="done",
                                proposal=Proposal(iteration=0, trials=[TrialSpec(policy=RandomPolicySpec(), seed=0)])))

    def poisoning_worker(lease: Lease, ctx: JobContext) -> Completion:
        assert isinstance(lease.job, RolloutJob)
        traj = run_rollout(lease.job)
        assert traj.result is not None
        return Completion(lease_id=lease.lease_id, worker_id=SIM.worker_id, outcome="done", result=traj.result,
                          mcap_b64=b64(poisoned(lease.job, traj, 1, "cost", "Infinity")))

    loop = LeaseLoop(SIM, poisoning_worker, c, wait_s=0.5, max_jobs=1)
    worker = threading.Thread(target=loop.run, daemon=True)
    worker.start()
    worker.join(20)
    assert not worker.is_alive()
    deadline = time.monotonic() + 10
    while (trial := c.call(TRIALS, TrialsRequest(experiment_id=exp)).trials[0]).state == "running":
        assert time.monotonic() < deadline
        time.sleep(0.1)
    assert trial.state == "failed" and trial.attempts == 1  # at once, long before the lease's TTL
    assert trial.failure_reason is not None and "the trial file is refused" in trial.failure_reason
    assert "cost" in trial.failure_reason
    assert not orch.engine.artifacts.trial_path(exp, 0).exists()
    assert orch.crashed is None
