"""Random search: the baseline's counts, bounds, determinism and handling of failed trials."""

from __future__ import annotations

import json

import pytest

from workers.learner.strategies import get_strategy

BOUNDS = [(-3.0, -1.0), (0.0, 0.5), (-10.0, 10.0), (2.0, 2.25)]


@pytest.mark.parametrize(
    ("batch_size", "parallelism", "remaining", "expected"),
    [(4, 1, 100, 4), (4, 8, 100, 4), (6, 2, 3, 3), (1, 4, 100, 1), (5, 1, 5, 5)],
)
@pytest.mark.parametrize("initial", [True, False])
def test_count_is_batch_size_capped_by_budget(toy, batch_size, parallelism, remaining, expected, initial):
    spec = toy.make_spec("random", bounds=BOUNDS, batch_size=batch_size)
    trials = [] if initial else toy.run_loop(toy.make_spec("random", bounds=BOUNDS), 4)[0]
    job = toy.make_job(spec, trials, parallelism=parallelism, remaining=remaining)
    proposal = get_strategy("random").propose(job)
    assert len(proposal.trials) == expected
    assert not proposal.stop
    assert all(t.iteration == job.iteration for t in proposal.trials)
    assert len({t.seed for t in proposal.trials}) == expected


def test_candidates_lie_in_bounds(toy):
    spec = toy.make_spec("random", bounds=BOUNDS, batch_size=64)
    rows = toy.params_of(get_strategy("random").propose(toy.make_job(spec, [])))
    assert len(rows) == 64
    for row in rows:
        assert all(lo <= v <= hi for v, (lo, hi) in zip(row, BOUNDS, strict=True))
    # spread over the box, not stuck in a corner
    for j, (lo, hi) in enumerate(BOUNDS):
        column = [r[j] for r in rows]
        assert max(column) - min(column) > 0.5 * (hi - lo)


def test_same_seed_same_proposal_other_seed_or_iteration_differs(toy):
    strategy = get_strategy("random")
    a = strategy.propose(toy.make_job(toy.make_spec("random", seed=3), []))
    b = get_strategy("random").propose(toy.make_job(toy.make_spec("random", seed=3), []))
    c = strategy.propose(toy.make_job(toy.make_spec("random", seed=4), []))
    d = strategy.propose(toy.make_job(toy.make_spec("random", seed=3), [], iteration=1))
    assert a.model_dump() == b.model_dump()
    assert toy.params_of(a) != toy.params_of(c)
    assert toy.params_of(a) != toy.params_of(d)
    assert {t.seed for t in a.trials}.isdisjoint({t.seed for t in c.trials} | {t.seed for t in d.trials})


def test_failed_trials_are_excluded_from_the_summary(toy):
    spec = toy.make_spec("random")
    trials, _ = toy.run_loop(spec, 8)
    best_ok = toy.best_cost(trials)
    trials[2] = trials[2].model_copy(update={"state": "failed"})
    trials[3] = toy.record(3, trials[3].spec, -1e9, failure_reason="simulation diverged")
    trials.append(toy.record(8, trials[0].spec, None, state="failed"))
    proposal = get_strategy("random").propose(toy.make_job(spec, trials))
    d = proposal.diagnostics
    assert d["n_observations"] == 6
    assert d["n_excluded"] == 3
    assert d["best_observed_cost"] >= best_ok
    assert d["best_observed_cost"] > -1e9
    assert proposal.predictions.model_dump()["incumbent"]["cost"] == d["best_observed_cost"]


def test_budget_spent_stops(toy):
    proposal = get_strategy("random").propose(toy.make_job(toy.make_spec("random"), [], remaining=0))
    assert proposal.stop
    assert proposal.trials == []


def test_proposal_is_json_serialisable(toy):
    spec = toy.make_spec("random")
    trials, _ = toy.run_loop(spec, 4)
    proposal = get_strategy("random").propose(toy.make_job(spec, trials))
    again = json.loads(proposal.model_dump_json())
    assert again["predictions"]["incumbent"]["params"] == proposal.predictions.model_dump()["incumbent"]["params"]
    json.dumps(proposal.predictions.model_dump(), allow_nan=False)
