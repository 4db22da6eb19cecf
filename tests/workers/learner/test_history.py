"""The learner fills in the trials a learn job leaves out (those an earlier job of the experiment showed)."""

from __future__ import annotations

from schemas.messages import LearnJob, TrialRecord, TrialResult
from schemas.specs import RandomPolicySpec, TrialSpec
from tests.helpers.specs import make_spec
from workers.learner.service import TrialHistory


def rec(i: int) -> TrialRecord:
    return TrialRecord(index=i, state="done", spec=TrialSpec(policy=RandomPolicySpec(), seed=i),
                       result=TrialResult(total_cost=float(i), success=False, steps=1, interaction_s=0.1))


def job(first: int, trials: list[int], iteration: int = 1) -> LearnJob:
    return LearnJob(experiment_id="e", iteration=iteration, spec=make_spec(), trials=[rec(i) for i in trials],
                    first_trial=first, remaining_trials=5)


def test_known_trials_are_filled_in_and_unknown_ones_fetched_once() -> None:
    fetched: list[str] = []

    def fetch_all(exp_id: str) -> list[TrialRecord]:
        fetched.append(exp_id)
        return [rec(i) for i in range(4)]

    h = TrialHistory(fetch_all)
    full = h.complete(job(0, [0, 1]))
    assert [t.index for t in full.trials] == [0, 1] and full.first_trial == 0 and fetched == []
    full = h.complete(job(2, [2, 3], iteration=2))  # seen before: filled in from the first job
    assert [t.index for t in full.trials] == [0, 1, 2, 3] and fetched == []
    fresh = TrialHistory(fetch_all)  # a restarted learner: fetches the history once
    full = fresh.complete(job(4, [4, 5], iteration=3))
    assert [t.index for t in full.trials] == [0, 1, 2, 3, 4, 5] and fetched == ["e"]
    assert [t.index for t in fresh.complete(job(6, [6], iteration=4)).trials] == list(range(7)) and fetched == ["e"]
