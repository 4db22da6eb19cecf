"""Several perturbed starts per candidate (``starts_per_evaluation``): batches, budget, incumbent, learning.

A candidate run from ``k`` starts is ``k`` trials with the same parameter row and distinct seeds; the
budget counts every start. The toy objective here is the bowl plus a start-dependent term drawn from
the trial's seed, so a lucky start can look better than the candidate is.
"""

from __future__ import annotations

import statistics

import numpy as np
import pytest
from pydantic import ValidationError

from schemas.messages import TrialRecord
from workers.learner.strategies import get_strategy, policy_to_params
from workers.learner.strategies.observations import (
    Observations,
    best_candidate,
    collect_observations,
    group_candidates,
    observation_summary,
)
from workers.learner.strategies.params import candidate_count, proposed_candidates, repeat_rows

BOUNDS = [(-3.0, -1.0), (0.0, 0.5), (-10.0, 10.0), (2.0, 2.25)]


def obs_of(rows: list[list[float]], costs: list[float]) -> Observations:
    return Observations(X=rows, costs=costs, indices=list(range(len(costs))))


# ------------------------------------------------------------------------------------------ pure helpers

@pytest.mark.parametrize(("wanted", "starts", "remaining", "expected"),
                         [(4, 1, 100, 4), (4, 2, 100, 4), (4, 2, 5, 3), (4, 3, 2, 1), (4, 2, 0, 0), (0, 2, 9, 1)])
def test_candidate_count_counts_starts_against_the_budget(wanted, starts, remaining, expected):
    assert candidate_count(wanted, starts, remaining) == expected


def test_candidate_helpers_refuse_nonsense():
    with pytest.raises(ValueError, match="starts >= 1"):
        candidate_count(2, 0, 10)
    with pytest.raises(ValueError, match="starts >= 1"):
        repeat_rows([[0.0]], 0, 3)
    with pytest.raises(ValueError, match="non-negative"):
        candidate_count(2, 1, -1)


def test_repeat_rows_repeats_each_candidate_and_cuts_to_the_budget():
    assert repeat_rows([[1.0], [2.0]], 3, 100) == [[1.0]] * 3 + [[2.0]] * 3
    assert repeat_rows([[1.0], [2.0]], 3, 4) == [[1.0]] * 3 + [[2.0]]  # only the last loses starts
    assert repeat_rows([[1.0, 2.0]], 1, 5) == [[1.0, 2.0]]


def test_group_and_best_candidate_use_the_mean_over_starts():
    rows = [[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [2.0, 0.0]]
    costs = [-10.0, 8.0, -3.0, -2.0, -20.0]  # candidate 0: one lucky start; candidate 2: one start only
    obs = obs_of(rows, costs)
    groups = group_candidates(obs)
    assert [g.params for g in groups] == [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]
    assert [g.starts for g in groups] == [2, 2, 1] and groups[0].mean_cost == pytest.approx(-1.0)
    assert groups[1].positions == [2, 3] and groups[1].indices == [2, 3]
    best = best_candidate(obs, 2)
    assert best is not None and best.params == [1.0, 0.0] and best.mean_cost == pytest.approx(-2.5)
    one = best_candidate(obs, 1)  # one start per candidate: the lowest single cost, as before
    assert one is not None and one.params == [2.0, 0.0]
    assert best_candidate(obs_of(rows[4:], costs[4:]), 2).params == [2.0, 0.0]  # nobody has 2 starts yet
    assert best_candidate(Observations(), 2) is None
    with pytest.raises(ValueError, match="at least one start"):
        best_candidate(obs, 0)


def test_observation_summary_reports_the_mean_incumbent_with_starts():
    rows = [[0.0], [0.0], [1.0], [1.0]]
    obs = obs_of(rows, [-10.0, 8.0, -3.0, -2.0])
    diag1, inc1 = observation_summary(obs)
    assert inc1 is not None and diag1["best_observed_cost"] == -10.0 and inc1.trial_index == 0
    assert "n_candidates" not in diag1 and inc1.starts is None and "starts" not in inc1.model_dump()
    diag2, inc2 = observation_summary(obs, 2)
    assert diag2["best_observed_cost"] == pytest.approx(-2.5) and diag2["n_candidates"] == 2
    assert inc2 is not None and inc2.model_dump() == {"trial_index": 2, "trial_indices": [2, 3], "params": [1.0],
                                                      "cost": -2.5, "starts": 2}


# ----------------------------------------------------------------------------------------------- schema

def test_starts_per_evaluation_is_validated(toy):
    assert toy.make_spec("bo").algorithm.starts_per_evaluation == 1  # the default: one start, as before
    assert toy.make_spec("random").algorithm.starts_per_evaluation == 1
    for kind in ("bo", "random"):
        with pytest.raises(ValidationError, match="starts_per_evaluation"):
            toy.make_spec(kind, starts_per_evaluation=0)
        with pytest.raises(ValidationError, match="starts_per_evaluation"):
            toy.make_spec(kind, starts_per_evaluation=17)
    spec = toy.make_spec("bo", starts_per_evaluation=3).model_dump(mode="json")
    spec["budget"]["max_trials"] = 2
    from schemas.specs import ExperimentSpec

    with pytest.raises(ValidationError, match=r"starts_per_evaluation is 3, but budget.max_trials \(2\) counts every"):
        ExperimentSpec.model_validate(spec)


# --------------------------------------------------------------------------------------------- strategy

def rows_and_seeds(proposal) -> tuple[list[list[float]], list[int]]:
    rows = [policy_to_params(t.policy) for t in proposal.trials]
    return rows, [t.seed for t in proposal.trials]  # type: ignore[return-value]


def assert_replicated(rows: list[list[float]], seeds: list[int], k: int) -> list[list[float]]:
    """Rows come in runs of ``k`` identical rows; all seeds differ. Returns the distinct rows."""
    assert len(set(seeds)) == len(seeds)
    distinct = [rows[i] for i in range(0, len(rows), k)]
    for i, row in enumerate(rows):
        assert row == distinct[i // k]
    assert len({tuple(r) for r in distinct}) == len(distinct)
    return distinct


@pytest.mark.parametrize("kind", ["bo", "random"])
def test_initial_batch_runs_each_candidate_from_k_starts(toy, kind):
    extra = {"initial_trials": 4} if kind == "bo" else {"batch_size": 4}
    spec = toy.make_spec(kind, bounds=BOUNDS, starts_per_evaluation=3, **extra)
    proposal = get_strategy(kind).propose(toy.make_job(spec, [], remaining=100))
    rows, seeds = rows_and_seeds(proposal)
    assert len(rows) == 12
    assert len(assert_replicated(rows, seeds, 3)) == 4
    cut = get_strategy(kind).propose(toy.make_job(spec, [], remaining=7))  # the budget counts starts
    rows, seeds = rows_and_seeds(cut)
    assert len(rows) == 7 and len(assert_replicated(rows, seeds, 3)) == 3


def finish(toy, proposal, start: int, cost) -> list[TrialRecord]:
    return [toy.record(start + i, t, cost(policy_to_params(t.policy), t.seed)) for i, t in enumerate(proposal.trials)]


def test_gp_batch_holds_q_candidates_of_k_starts_and_the_sobol_sequence_continues(toy):
    spec = toy.make_spec("bo", bounds=BOUNDS, initial_trials=3, batch_size=4, starts_per_evaluation=2)
    strategy = get_strategy("bo")
    first = strategy.propose(toy.make_job(spec, [], remaining=40))
    trials = finish(toy, first, 0, lambda p, s: float(sum(p)))
    # live workers 4 // 2 starts = 2 candidates per batch, 4 trials
    proposal = strategy.propose(toy.make_job(spec, trials, parallelism=4, remaining=34))
    rows, seeds = rows_and_seeds(proposal)
    assert len(rows) == 4 and len(assert_replicated(rows, seeds, 2)) == 2
    assert "2 candidate(s) x 2 starts" in proposal.message
    pred = proposal.predictions.model_dump()
    assert pred["kind"] == "bo" and pred["incumbent"]["starts"] == 2 and len(pred["candidates"]) == 2
    assert len(pred["posterior_mean_cost"]) == 2
    assert proposed_candidates(trials) == 3
    # one usable candidate only: Sobol continues after the 3 candidates, not after the 6 trials
    one = [t if i < 2 else t.model_copy(update={"state": "failed", "result": None}) for i, t in enumerate(trials)]
    more = strategy.propose(toy.make_job(spec, one, parallelism=4, remaining=34))
    assert "Sobol" in more.message
    whole = strategy.propose(toy.make_job(spec.model_copy(deep=True), [], remaining=40))
    spec5 = toy.make_spec("bo", bounds=BOUNDS, initial_trials=5, starts_per_evaluation=2)
    five = assert_replicated(*rows_and_seeds(strategy.propose(toy.make_job(spec5, [], remaining=40))), 2)
    assert assert_replicated(*rows_and_seeds(more), 2) == five[3:5]
    assert assert_replicated(*rows_and_seeds(whole), 2) == five[:3]


def test_incumbent_is_the_best_mean_not_the_luckiest_start(toy):
    """Candidate A has one brilliant and one disastrous start; B is steady. The BO proposal names B."""
    spec = toy.make_spec("bo", bounds=BOUNDS, initial_trials=4, starts_per_evaluation=2, num_restarts=2,
                         raw_samples=32)
    first = get_strategy("bo").propose(toy.make_job(spec, [], remaining=40))
    rows = assert_replicated(*rows_and_seeds(first), 2)
    costs = {tuple(rows[0]): (-10.0, 9.0), tuple(rows[1]): (-2.0, -2.5), tuple(rows[2]): (1.0, 1.5),
             tuple(rows[3]): (2.0, 2.0)}
    trials = [toy.record(i, t, costs[tuple(policy_to_params(t.policy))][i % 2]) for i, t in enumerate(first.trials)]
    proposal = get_strategy("bo").propose(toy.make_job(spec, trials, parallelism=4, remaining=32))
    inc = proposal.predictions.model_dump()["incumbent"]
    assert inc["params"] == rows[1] and inc["cost"] == pytest.approx(-2.25) and inc["trial_indices"] == [2, 3]
    assert proposal.diagnostics["best_observed_cost"] == pytest.approx(-2.25)
    assert proposal.predictions.model_dump()["slices"]["incumbent"] == pytest.approx(rows[1])


def start_noise(seed: int) -> float:
    """The start's share of the cost: most starts are harmless, one in four costs a lot (a fall)."""
    u = float(np.random.default_rng(seed).random())
    return 1.0 if u < 0.25 else -0.1 * u


def risky_bowl(toy):
    """Bowl with its minimum at X_STAR, plus start noise whose harm grows with ``x0`` (falls are likelier
    on one side of the box): the expected cost's minimum moves towards low ``x0``."""
    def cost(params, seed):
        risk = 0.5 * (1.0 + np.tanh(2.0 * params[0]))
        return toy.bowl(params) + risk * start_noise(seed)
    return cost


def expected_cost(toy, params) -> float:
    """The expected cost over starts of :func:`risky_bowl`, by a large fixed sample of start seeds."""
    noise = float(np.mean([start_noise(s) for s in range(4000)]))
    return toy.bowl(params) + 0.5 * (1.0 + np.tanh(2.0 * params[0])) * noise


def run_starts_loop(toy, spec, budget, cost, parallelism=4):
    strategy = get_strategy(spec.algorithm.kind)
    trials: list[TrialRecord] = []
    iteration = 0
    while len(trials) < budget:
        proposal = strategy.propose(toy.make_job(spec, list(trials), iteration, parallelism, budget - len(trials)))
        assert proposal.trials and len(proposal.trials) <= budget - len(trials)
        trials += finish(toy, proposal, len(trials), cost)
        iteration += 1
    return trials


def test_bo_with_two_starts_learns_and_beats_random_search_at_equal_starts(toy):
    """32 simulated starts each: BO with 2 starts per candidate (16 candidates) against random search with
    one start per candidate (32 candidates). The BO incumbent's expected cost over starts is low, and
    better than random search's over three seeds."""
    cost = risky_bowl(toy)
    bo, rnd = [], []
    for seed in (0, 1, 2):
        spec = toy.make_spec("bo", seed=seed, initial_trials=4, batch_size=2, starts_per_evaluation=2,
                             num_restarts=4, raw_samples=128)
        trials = run_starts_loop(toy, spec, 32, cost)
        assert len(trials) == 32 and proposed_candidates(trials) == 16
        best = best_candidate(collect_observations(trials, 4), 2)
        assert best is not None and best.starts == 2
        bo.append(expected_cost(toy, best.params))
        rtrials = run_starts_loop(toy, toy.make_spec("random", seed=seed, batch_size=4), 32, cost)
        rbest = best_candidate(collect_observations(rtrials, 4), 1)
        assert rbest is not None
        rnd.append(expected_cost(toy, rbest.params))
    assert statistics.median(bo) < 1.0, (bo, rnd)  # measured 0.66 (random search 0.98)
    assert statistics.median(bo) < statistics.median(rnd), (bo, rnd)


# ------------------------------------------------------------------------- replicate: survivors (adaptive)

def horizon_of(spec) -> int:
    return spec.task.steps(spec.robot.dt)


def run(toy, spec, index, row, cost, survived=True, state="done"):
    """A trial of ``row``: finished with ``cost`` (full horizon if ``survived``, else a third of it), or
    queued/running without a result."""
    from schemas.messages import TrialResult
    from workers.learner.strategies import make_trials

    trial = make_trials([row], spec, iteration=index)[0]
    if state != "done":
        return TrialRecord(index=index, state=state, spec=trial)
    h = horizon_of(spec)
    result = TrialResult(total_cost=cost, success=False, steps=h if survived else h // 3, interaction_s=1.0)
    return TrialRecord(index=index, state="done", spec=trial, result=result)


def test_survivors_to_confirm_picks_the_best_standing_candidates(toy):
    from workers.learner.strategies.observations import survivors_to_confirm

    spec = toy.make_spec("bo", starts_per_evaluation=3, replicate="survivors")
    a, b, c, d, e = ([float(i), 0.0, 0.0, 0.0] for i in range(5))
    trials = [run(toy, spec, 0, a, -5.0), run(toy, spec, 1, a, -4.0),  # 2 starts, stood: qualifies
              run(toy, spec, 2, b, -9.0), run(toy, spec, 3, b, 3.0, survived=False),  # fell once: never again
              run(toy, spec, 4, c, -1.0), run(toy, spec, 5, c, -1.0), run(toy, spec, 6, c, -1.0),  # has 3
              run(toy, spec, 7, d, -6.0), run(toy, spec, 8, d, 0.0, state="running"),  # 1 done + 1 running
              run(toy, spec, 9, e, -2.0)]
    h = horizon_of(spec)
    assert survivors_to_confirm(trials, 4, 3, h, 5) == [d, a, e]  # by mean cost: d -6, a -4.5, e -2
    assert survivors_to_confirm(trials, 4, 3, h, 1) == [d]
    assert survivors_to_confirm(trials, 4, 2, h, 5) == [e]  # a and d (with its running start) have 2
    failed = [*trials, run(toy, spec, 10, e, 0.0).model_copy(update={"state": "failed", "result": None})]
    assert survivors_to_confirm(failed, 4, 3, h, 5) == [d, a]  # a start that failed is no proof it stands
    with pytest.raises(ValueError, match="slots"):
        survivors_to_confirm(trials, 4, 3, h, 0)


def test_survivors_needs_two_starts(toy):
    with pytest.raises(ValidationError, match=r"replicate 'survivors'.*needs starts_per_evaluation >= 2"):
        toy.make_spec("bo", replicate="survivors")
    with pytest.raises(ValidationError, match="replicate"):
        toy.make_spec("random", replicate="sometimes", starts_per_evaluation=2)


@pytest.mark.parametrize("kind", ["bo", "random"])
def test_survivor_batches_rerun_the_best_standing_candidates_first(toy, kind):
    extra = {"initial_trials": 4, "num_restarts": 2, "raw_samples": 32} if kind == "bo" else {}
    spec = toy.make_spec(kind, bounds=BOUNDS, batch_size=4, starts_per_evaluation=3, replicate="survivors",
                         replicate_slots=2, **extra)
    strategy = get_strategy(kind)
    first = strategy.propose(toy.make_job(spec, [], remaining=40))
    rows, seeds = rows_and_seeds(first)
    assert len(rows) == 4 and len({tuple(r) for r in rows}) == 4  # new candidates: one start each
    costs, stood = [-3.0, 5.0, -8.0, -1.0], [True, False, True, True]
    trials = [run(toy, spec, i, r, c, s) for i, (r, c, s) in enumerate(zip(rows, costs, stood, strict=True))]
    job = toy.make_job(spec, trials, iteration=1, parallelism=4, remaining=36)
    proposal = strategy.propose(job)
    new_rows, new_seeds = rows_and_seeds(proposal)
    assert len(new_rows) == 4
    assert new_rows[:2] == [rows[2], rows[0]]  # the two best that stood, best first
    assert proposal.predictions.model_dump()["confirm"] == [rows[2], rows[0]]
    fresh = new_rows[2:]
    assert len({tuple(r) for r in fresh}) == 2 and not {tuple(r) for r in fresh} & {tuple(r) for r in rows}
    assert not set(new_seeds) & set(seeds)
    assert "2 more start(s) of surviving candidates" in proposal.message
    # the incumbent needs as many starts as any candidate has: rows[2] (-8, 2 starts) once confirmed
    trials += [run(toy, spec, 4, rows[2], -7.0), run(toy, spec, 5, rows[0], 2.0, survived=False)]
    later = strategy.propose(toy.make_job(spec, trials, iteration=2, parallelism=4, remaining=34))
    assert later.predictions.model_dump()["incumbent"]["params"] == rows[2]
    assert later.predictions.model_dump()["incumbent"]["cost"] == pytest.approx(-7.5)
    assert later.predictions.model_dump()["confirm"] == [rows[2], rows[3]]  # rows[0] fell on its second start
