"""Through the daemon on real Zenoh and SQLite: a ``record: summary`` experiment's rollout job asks for a summary
file, the real summary file of the real rollout (smaller than its steps file) passes the receiver's trial-file
check, is stored and served back; and the trials endpoint pages over the bus, a limit beyond its cap refused."""

from __future__ import annotations

import pytest

from orchestrator.client.bus import Client
from orchestrator.client.pages import all_trials
from orchestrator.server.daemon import Orchestrator
from schemas.endpoints import COMPLETE, LEASE, SUBMIT, TRIAL_DATA, TRIALS
from schemas.errors import GplabError
from schemas.messages import (
    MAX_TRIALS_PAGE,
    Completion,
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
from tests.helpers.trial_files import b64
from workers.recording import read_trial_mcap, write_trial_mcap
from workers.sim.rollout import run_rollout


def test_a_summary_trial_file_is_checked_stored_and_served(daemon: tuple[Orchestrator, Client]) -> None:
    orch, c = daemon
    spec = make_spec(budget={"max_trials": 5}, record="summary",
                     algorithm={"kind": "random", "bounds": [[-1, 1]] * 4, "batch_size": 5})
    exp = c.call(SUBMIT, SubmitRequest(spec=spec)).experiment_id
    learn = c.call(LEASE, LeaseRequest(worker=LEARN, wait_s=0)).lease
    assert learn is not None
    trials = [TrialSpec(policy=RandomPolicySpec(), seed=k) for k in range(5)]
    assert c.call(COMPLETE, Completion(lease_id=learn.lease_id, worker_id=LEARN.worker_id, outcome="done",
                                       proposal=Proposal(iteration=0, trials=trials))).accepted
    lease = c.call(LEASE, LeaseRequest(worker=SIM, wait_s=0)).lease
    assert lease is not None and isinstance(lease.job, RolloutJob) and lease.job.record_mode == "summary"
    traj = run_rollout(lease.job)
    assert traj.result is not None
    summary = write_trial_mcap(lease.job, traj)
    steps = write_trial_mcap(lease.job.model_copy(update={"record_mode": "steps"}), traj)
    assert len(summary) < len(steps)
    done = Completion(lease_id=lease.lease_id, worker_id=SIM.worker_id, outcome="done", result=traj.result,
                      mcap_b64=b64(summary))
    assert c.call(COMPLETE, done).accepted
    served = c.call(TRIAL_DATA, TrialDataRequest(experiment_id=exp, index=lease.job.trial_index))
    assert served == summary and read_trial_mcap(served).record == "summary"
    assert read_trial_mcap(served).result == traj.result

    def call(req: TrialsRequest):  # type: ignore[no-untyped-def]
        return c.call(TRIALS, req)

    assert [t.index for t in all_trials(call, exp)] == [0, 1, 2, 3, 4]
    page = c.call(TRIALS, TrialsRequest(experiment_id=exp, since=1, limit=2, proposals_limit=0))
    assert [t.index for t in page.trials] == [1, 2] and page.next_since == 3 and page.proposals == []
    bad = TrialsRequest.model_construct(experiment_id=exp, since=0, limit=MAX_TRIALS_PAGE + 1, proposals_since=0,
                                        proposals_limit=1)
    with pytest.raises(GplabError, match="limit"):
        c.call(TRIALS, bad)
    assert orch.crashed is None
