"""``orch/trials`` pages over a real SQLite store: the boundaries, a trial added between two pages, the proposals'
own cursor, limits refused beyond their cap, the client's paging (SDK and ``gplab trials``), and a summary-record
experiment's rollout jobs."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from types import SimpleNamespace

import pytest
from pydantic import ValidationError

from orchestrator.cli import print_trials
from orchestrator.client.pages import all_proposals, all_trials, pages
from orchestrator.client.sdk import Experiment
from orchestrator.server.engine import Engine
from orchestrator.server.queries import Queries
from schemas.endpoints import TRIALS
from schemas.messages import (
    MAX_PROPOSALS_PAGE,
    MAX_TRIALS_PAGE,
    TRIALS_PAGE,
    Completion,
    LearnJob,
    LeaseRequest,
    RolloutJob,
    TrialsReply,
    TrialsRequest,
)
from schemas.specs import RandomPolicySpec, TrialSpec
from tests.helpers.engine import LEARN, SIM, Clock, open_engine, propose, result, tx
from tests.helpers.specs import make_spec


def _engine(tmp: Path, trials: int, **spec: object) -> tuple[Engine, str]:
    e = open_engine(tmp, Clock())
    exp = tx(e, e.submit, make_spec(name="pages", budget={"max_trials": 1000},
                                    algorithm={"kind": "random", "bounds": [[-1, 1]] * 4, "batch_size": trials},
                                    **spec))
    propose(e, trials)
    return e, exp


def _add_trial(e: Engine, exp: str, idx: int) -> None:
    spec = TrialSpec(policy=RandomPolicySpec(), seed=idx, iteration=1)
    tx(e, e.store.insert_trial, exp, idx, spec.model_dump_json(), 1)


def _call(e: Engine, log: list[TrialsRequest] | None = None):  # type: ignore[no-untyped-def]
    def call(req: TrialsRequest) -> TrialsReply:
        req = TrialsRequest.model_validate_json(req.model_dump_json())  # as the endpoint parses it
        if log is not None:
            log.append(req)
        return TrialsReply.model_validate_json(e.queries.trials_page(req).model_dump_json())
    return call


def test_pages_cover_every_trial_once_with_exact_boundaries(tmp_path: Path) -> None:
    e, exp = _engine(tmp_path, 7)
    page = e.queries.trials_page
    first = page(TrialsRequest(experiment_id=exp, limit=3))
    assert [t.index for t in first.trials] == [0, 1, 2] and first.next_since == 3
    second = page(TrialsRequest(experiment_id=exp, since=3, limit=3))
    assert [t.index for t in second.trials] == [3, 4, 5] and second.next_since == 6
    last = page(TrialsRequest(experiment_id=exp, since=6, limit=3))
    assert [t.index for t in last.trials] == [6] and last.next_since is None
    exact = page(TrialsRequest(experiment_id=exp, limit=7))  # the page ends exactly at the last trial
    assert len(exact.trials) == 7 and exact.next_since is None
    assert page(TrialsRequest(experiment_id=exp, since=7)).trials == []
    assert page(TrialsRequest(experiment_id=exp, since=7)).next_since is None
    assert page(TrialsRequest(experiment_id=exp)).trials == e.queries.trial_records(exp)  # default page: all 7
    none = page(TrialsRequest(experiment_id=exp, limit=0))
    assert none.trials == [] and none.next_since == 0


def test_a_trial_added_between_pages_comes_in_a_later_page(tmp_path: Path) -> None:
    e, exp = _engine(tmp_path, 4)
    got: list[int] = []
    log: list[TrialsRequest] = []
    for reply in pages(_call(e, log), exp, limit=2, proposals=False):
        got += [t.index for t in reply.trials]
        if len(log) == 1:
            _add_trial(e, exp, 4)  # the learner's next batch lands while the client pages
    assert got == [0, 1, 2, 3, 4] and [r.since for r in log] == [0, 2, 4]
    assert [t.index for t in all_trials(_call(e), exp, since=3)] == [3, 4]


def test_proposals_page_on_their_own_cursor(tmp_path: Path) -> None:
    e, exp = _engine(tmp_path, 2)
    body = e.store.proposals(exp)[0].body
    for k in range(1, 5):
        tx(e, e.store.insert_proposal, exp, k, json.dumps({**json.loads(body), "iteration": k}), 1.0)
    r = e.queries.trials_page(TrialsRequest(experiment_id=exp, limit=1, proposals_limit=2))
    assert [p.iteration for p in r.proposals] == [0, 1] and r.next_proposals_since == 2 and r.next_since == 1
    assert e.queries.trials_page(TrialsRequest(experiment_id=exp, proposals_limit=0)).proposals == []
    log: list[TrialsRequest] = []
    assert [p.iteration for p in all_proposals(_call(e, log), exp)] == [0, 1, 2, 3, 4]
    assert all(r.limit == 0 for r in log)  # paging the proposals fetches no trial
    both = list(pages(_call(e), exp, limit=1, proposals_limit=3))
    assert [len(r.trials) for r in both] == [1, 1] and [len(r.proposals) for r in both] == [3, 2]


def test_limits_beyond_their_cap_are_refused() -> None:
    TrialsRequest(experiment_id="e", limit=MAX_TRIALS_PAGE, proposals_limit=MAX_PROPOSALS_PAGE)
    for bad in ({"limit": MAX_TRIALS_PAGE + 1}, {"proposals_limit": MAX_PROPOSALS_PAGE + 1}, {"limit": -1},
                {"since": -1}, {"proposals_since": 2**63}):
        with pytest.raises(ValidationError):
            TrialsRequest.model_validate({"experiment_id": "e", **bad})
    assert TrialsRequest(experiment_id="e").limit == TRIALS_PAGE  # a request that names no limit gets a page
    with pytest.raises(ValueError, match="page limits >= 1"):
        next(pages(lambda r: TrialsReply(trials=[]), "e", limit=0))


def test_a_reply_whose_cursor_does_not_move_stops_the_paging() -> None:
    def stuck(req: TrialsRequest) -> TrialsReply:
        return TrialsReply(trials=[], next_since=req.since)
    with pytest.raises(ValueError, match="did not move on"):
        all_trials(stuck, "e")


def _experiment(e: Engine, exp: str) -> Experiment:
    call = _call(e)
    lab = SimpleNamespace(client=SimpleNamespace(call=lambda endpoint, req: call(req) if endpoint is TRIALS else None))
    return Experiment(lab, exp)  # type: ignore[arg-type]


def test_the_sdk_and_gplab_trials_page_through(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    e, exp = _engine(tmp_path, 5)
    handle = _experiment(e, exp)
    assert [t.index for t in handle.trials()] == list(range(5))
    assert [[t.index for t in p] for p in handle.trial_pages(since=1, limit=2)] == [[1, 2], [3, 4]]
    lab = SimpleNamespace(experiment=lambda exp_id: handle)

    def run(**kw: object) -> list[str]:
        args = argparse.Namespace(experiment_id=exp, json=False, since=0, limit=None, page=2)
        for k, v in kw.items():
            setattr(args, k, v)
        code = print_trials(lab, args)  # type: ignore[arg-type]
        assert code == 0, code
        return capsys.readouterr().out.splitlines()

    assert [int(line.split()[0]) for line in run()] == [0, 1, 2, 3, 4]
    out = run(since=1, limit=3)
    assert [int(line.split()[0]) for line in out[:-1]] == [1, 2, 3]
    assert out[-1] == f"... more trials from 4: gplab trials {exp} --since 4"
    assert [t["index"] for t in json.loads("\n".join(run(json=True, limit=2)))] == [0, 1]
    assert [int(line.split()[0]) for line in run(limit=4)] == [0, 1, 2, 3]  # a limit at a page's end: no tail
    args = argparse.Namespace(experiment_id=exp, json=False, since=0, limit=None, page=MAX_TRIALS_PAGE + 1)
    assert print_trials(lab, args) == 2  # type: ignore[arg-type]
    assert "--page must be 1 to" in capsys.readouterr().err


def test_a_summary_experiment_leases_summary_rollouts(tmp_path: Path) -> None:
    e, _ = _engine(tmp_path, 2, record="summary")
    lease = tx(e, e.lease, LeaseRequest(worker=SIM))
    assert lease is not None and isinstance(lease.job, RolloutJob) and lease.job.record_mode == "summary"
    e2, _ = _engine(tmp_path / "b", 2)
    lease2 = tx(e2, e2.lease, LeaseRequest(worker=SIM))
    assert lease2 is not None and isinstance(lease2.job, RolloutJob) and lease2.job.record_mode == "steps"


def test_after_a_restart_a_learn_job_sends_the_trials_from_the_first_open_one(tmp_path: Path) -> None:
    e, exp = _engine(tmp_path, 3)
    for _ in range(2):  # trials 0 and 1 done, trial 2 still queued
        lease = tx(e, e.lease, LeaseRequest(worker=SIM))
        assert lease is not None
        tx(e, e.complete, Completion(lease_id=lease.lease_id, worker_id=SIM.worker_id, outcome="done",
                                     result=result()))
    assert e.store.first_open_trial(exp) == 2
    e.store.close()
    e2 = open_engine(tmp_path, Clock())
    assert e2.index.stats[exp].seen_by_learner == 2  # 0 and 1 are final: a learner that lacks them pages
    lease = tx(e2, e2.lease, LeaseRequest(worker=SIM))
    assert lease is not None
    tx(e2, e2.complete, Completion(lease_id=lease.lease_id, worker_id=SIM.worker_id, outcome="done",
                                   result=result()))
    assert e2.store.first_open_trial(exp) is None
    learn = tx(e2, e2.lease, LeaseRequest(worker=LEARN))
    assert learn is not None and isinstance(learn.job, LearnJob)
    assert learn.job.first_trial == 2 and [t.index for t in learn.job.trials] == [2]


def test_a_running_status_comes_from_the_index_and_agrees_with_sql(tmp_path: Path) -> None:
    e, exp = _engine(tmp_path, 4)
    for cost in (3.0, 1.0):
        lease = tx(e, e.lease, LeaseRequest(worker=SIM))
        assert lease is not None
        tx(e, e.complete, Completion(lease_id=lease.lease_id, worker_id=SIM.worker_id, outcome="done",
                                     result=result(cost, success=cost < 2)))
    sql = Queries(e.store, e.artifacts)  # no index: counts and aggregates in SQL
    fast = e.queries.status(exp)[0]
    assert fast == sql.status(exp)[0]
    assert (fast.trials_done, fast.trials_running, fast.trials_queued) == (2, 0, 2)
    assert (fast.best_cost, fast.best_trial, fast.any_success, fast.interaction_s) == (1.0, 1, True, 2.0)
    e.store.db.execute("UPDATE trials SET total_cost=-9 WHERE experiment_id=?", (exp,))  # the index reads no row
    assert e.queries.status(exp)[0].best_cost == 1.0
    tx(e, e.cancel, exp, None)
    done = e.queries.status(exp)[0]
    assert done.state == "cancelled" and done == sql.status(exp)[0] and done.best_cost == -9
    e.store.db.execute("UPDATE trials SET total_cost=-5 WHERE experiment_id=?", (exp,))
    assert e.queries.status(exp)[0] == done  # a finished experiment's status is read once
