"""A bad trial among good ones is quarantined with a reason and the learn job still proposes (PILCO, BO, GP-MPC).

The trials are real cart-pole rollouts recorded by the real recorder (PILCO, GP-MPC); one file is then
poisoned (a step cost of ``Infinity``, a state entry of ``1e308``: what a store written before the
orchestrator checked its files may hold). For BO the poison is in the record: a total cost of ``+-1e308``
(a store written before the magnitude caps, here a record built without validation).
"""

from __future__ import annotations

import logging
import math
from typing import Any

import pytest

from schemas.messages import Completion, LearnJob, Lease, RolloutJob, TrialRecord, TrialResult
from schemas.specs import ExperimentSpec
from tests.helpers.pilco_loop import Loop
from tests.helpers.trial_files import poisoned
from workers.learner.service import learn_handler
from workers.learner.strategies import dynamics as dynamics_module
from workers.learner.strategies import get_strategy, screening
from workers.runtime import JobContext
from workers.sim.rollout import run_rollout

STEPS = 10


def pilco_spec(**alg: Any) -> ExperimentSpec:
    algorithm = {"kind": "pilco", "n_basis": 6, "optimiser_iters": 4, "gp_iters": 15, "gp_restarts": 1,
                 "initial_random_trials": 3} | alg
    return ExperimentSpec.model_validate({
        "name": "poison", "robot": {"name": "cartpole"}, "task": {"name": "swingup", "duration_s": STEPS * 0.1},
        "algorithm": algorithm, "budget": {"max_trials": 10}, "seed": 4})


@pytest.fixture(autouse=True)
def _fresh_cache():
    dynamics_module.clear_trajectory_cache()
    yield
    dynamics_module.clear_trajectory_cache()


def poison_file(loop: Loop, index: int, step: int, field: str, raw: str, entry: int | None = None) -> None:
    """Replace trial ``index``'s file by the same rollout's file, recorded again with one value poisoned."""
    t = loop.trials[index]
    job = RolloutJob(experiment_id=loop.experiment_id, trial_index=index, robot=loop.spec.robot,
                     task=loop.spec.task, trial=t.spec)
    traj = run_rollout(job)
    assert traj.result == t.result  # the same rollout
    loop.data.files[index] = poisoned(job, traj, step, field, raw, entry)


@pytest.mark.parametrize(("field", "raw", "entry", "named"), [
    ("cost", "Infinity", None, "(step 3): cost"),
    ("state", "1e308", 2, "(step 3): state[2]"),
])
def test_pilco_quarantines_a_poisoned_trial_file_and_proposes(field, raw, entry, named):
    loop = Loop(pilco_spec())
    loop.step()  # three random trials, real rollouts and files
    assert len(loop.trials) == 3
    poison_file(loop, 1, 3, field, raw, entry)
    p = get_strategy("pilco").propose(loop.job(), loop.data.accessor)
    assert len(p.trials) == 1 and p.trials[0].policy.kind == "pilco"  # it proposed a learned policy
    d = p.diagnostics
    assert d["quarantined_trials"] == 1.0 and d["quarantined_trial_1"] == 1.0
    assert d["n_trials_used"] == 2 and d["n_points"] == 2 * STEPS  # learned from the two good trials only
    assert all(math.isfinite(v) for v in d.values())
    assert "trial 1 quarantined" in p.message and named in p.message


def test_the_learner_service_completes_done_and_logs_the_quarantine(caplog):
    loop = Loop(pilco_spec())
    loop.step()
    poison_file(loop, 0, 2, "cost", "Infinity")
    files = loop.data.files

    class Link:  # the orchestrator's trial-data endpoint, as the service's fetcher calls it
        lab = "test"

        def call(self, endpoint, request, timeout=None):
            return files[request.index]

    handler = learn_handler("learner-1", lambda: Link())  # type: ignore[arg-type, return-value]
    job = loop.job()
    lease = Lease(lease_id="l-1", job_id=1, attempt=1, ttl_s=30.0, job=job)
    with caplog.at_level(logging.WARNING, logger="gplab.learner"):
        c = handler(lease, JobContext(lease))
    assert isinstance(c, Completion) and c.outcome == "done" and c.proposal is not None
    assert c.proposal.diagnostics["quarantined_trials"] == 1.0
    assert any("quarantined" in r.message and "trial 0" in r.message for r in caplog.records)


def _poison_record(trials: list[TrialRecord], index: int, cost: float) -> list[TrialRecord]:
    """The records with trial ``index``'s total cost replaced (built without validation, as an old store's)."""
    out = []
    for t in trials:
        if t.index == index:
            assert t.result is not None
            bad = TrialResult.model_construct(**dict(t.result.model_dump(), total_cost=cost))
            t = t.model_copy(update={"result": bad})
        out.append(t)
    return out


@pytest.mark.parametrize("cost", [1e308, -1e308, math.inf])
def test_bo_quarantines_a_trial_with_an_extreme_cost_and_proposes(toy, cost):
    spec = toy.make_spec("random", seed=5, bounds=toy.BOX, batch_size=6)
    trials = toy.run_loop(spec, 6)[0]
    bo = toy.make_spec("bo", bounds=toy.BOX, initial_trials=4, batch_size=2)
    job = toy.make_job(bo, _poison_record(trials, 2, cost), parallelism=2)
    p = get_strategy("bo").propose(job)
    assert len(p.trials) == 2
    rows = toy.params_of(p)
    assert all(math.isfinite(v) and lo <= v <= hi for r in rows for v, (lo, hi) in zip(r, toy.BOX, strict=True))
    assert p.diagnostics["quarantined_trials"] == 1.0 and p.diagnostics["quarantined_trial_2"] == 1.0
    assert "trial 2 quarantined (result.total_cost" in p.message


def test_bo_learns_through_costs_at_the_cap(toy):
    """The caps are where the numerics still hold: a cost of +-1e12 (the cap) is data, not poison."""
    spec = toy.make_spec("random", seed=6, bounds=toy.BOX, batch_size=6)
    trials = toy.run_loop(spec, 6)[0]
    bo = toy.make_spec("bo", bounds=toy.BOX, initial_trials=4, batch_size=2)
    trials = _poison_record(_poison_record(trials, 1, 1e12), 3, -1e12)
    p = get_strategy("bo").propose(toy.make_job(bo, trials, parallelism=2))
    assert len(p.trials) == 2 and "quarantined_trials" not in p.diagnostics
    assert all(math.isfinite(v) for r in toy.params_of(p) for v in r)


def test_screen_leaves_good_jobs_alone_and_quarantines_once_per_process():
    loop = Loop(pilco_spec())
    loop.step()
    poison_file(loop, 2, 1, "cost", "Infinity")
    job: LearnJob = loop.job()
    first = screening.screen(job, loop.data.accessor)
    assert set(first.quarantined) == {2} and first.quarantined[2].startswith("trial file: ")
    (bad,) = [t for t in first.job.trials if t.index == 2]
    assert bad.state == "failed" and bad.result is None and bad.failure_reason is not None
    assert bad.failure_reason.startswith(screening.Screened.PREFIX)
    fetched = len(loop.data.fetches)
    again = screening.screen(job, loop.data.accessor)
    assert again.quarantined == first.quarantined and len(loop.data.fetches) == fetched  # each file fetched once
    assert screening.screen(job, None).quarantined == {}  # records only: these records are fine
    p = first.report(get_strategy("pilco").propose(job, loop.data.accessor))
    assert p.diagnostics["quarantined_trials"] == 1.0
