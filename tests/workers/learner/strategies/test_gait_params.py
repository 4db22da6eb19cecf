"""Gait parameter vectors <-> GaitPolicySpec, and the strategies proposing gaits for the biped."""

from __future__ import annotations

from pathlib import Path

import pytest

from robots.biped.card import GAIT_BOUNDS
from robots.cards import load_spec
from schemas.algorithms import BOConfig
from schemas.predictions import BOPredictions
from schemas.specs import GAIT_PARAMS, ExperimentSpec, GaitPolicySpec, LinearPolicySpec
from workers.learner.strategies import (
    PolicyLayout,
    collect_observations,
    get_strategy,
    make_trials,
    params_to_policy,
    policy_layout,
    policy_to_params,
)

ROOT = Path(__file__).resolve().parents[4]


def biped_spec(kind: str = "bo", **alg: object) -> ExperimentSpec:
    return ExperimentSpec.model_validate({
        "name": "gait-test",
        "robot": {"name": "biped"},
        "task": {"name": "walk", "duration_s": 2.0},
        "algorithm": {"kind": kind, "policy": "gait", "bounds": [list(b) for b in GAIT_BOUNDS], **alg},
        "budget": {"max_trials": 40},
    })


def test_layout_of_a_gait_spec(toy) -> None:
    layout = policy_layout(biped_spec())
    assert layout == PolicyLayout("gait", actions=4, states=14) and layout.size == GAIT_PARAMS
    linear = policy_layout(toy.make_spec("random"))
    assert linear == PolicyLayout("linear", actions=1, states=4) and linear.size == 4


def test_params_map_onto_a_gait_and_back() -> None:
    values = [0.2, 0.1, 1.0, 0.3, 0.0, 0.5, 0.2, 1.0]
    policy = params_to_policy(values, policy_layout(biped_spec()))
    assert isinstance(policy, GaitPolicySpec) and policy.params == values
    assert policy_to_params(policy) == values
    from workers.learner.strategies import StrategyError

    with pytest.raises(StrategyError, match="8 finite gait"):
        params_to_policy(values[:7], policy_layout(biped_spec()))
    with pytest.raises(StrategyError, match="8 finite gait"):
        params_to_policy([float("nan")] * 8, policy_layout(biped_spec()))
    # the same eight values on a linear layout are a 2x4 gain matrix
    linear = params_to_policy(values, PolicyLayout("linear", 2, 4))
    assert isinstance(linear, LinearPolicySpec) and linear.weights == [values[:4], values[4:]]


def test_trials_carry_gait_policies_and_observations_read_them(toy) -> None:
    spec = biped_spec()
    rows = [[lo + 0.5 * (hi - lo) for lo, hi in GAIT_BOUNDS], [lo for lo, _ in GAIT_BOUNDS]]
    trials = make_trials(rows, spec, iteration=0)
    assert all(isinstance(t.policy, GaitPolicySpec) for t in trials)
    records = [toy.record(0, trials[0], -1.5), toy.record(1, trials[1], None, state="running")]
    obs = collect_observations(records, GAIT_PARAMS)
    observed = obs.X
    assert observed == [rows[0]]
    assert obs.costs == [-1.5]
    assert obs.pending == [rows[1]]


@pytest.mark.parametrize("kind", ["random", "bo"])
def test_strategies_propose_gaits_in_the_box(kind: str, toy) -> None:
    spec = biped_spec(kind, batch_size=4)
    proposal = get_strategy(kind).propose(toy.make_job(spec, [], remaining=40))
    assert proposal.trials
    for t in proposal.trials:
        assert isinstance(t.policy, GaitPolicySpec)
        assert all(lo <= v <= hi for v, (lo, hi) in zip(t.policy.params, GAIT_BOUNDS, strict=True))


def test_bo_fits_on_gait_trials(toy) -> None:
    spec = biped_spec("bo", batch_size=2, initial_trials=4, num_restarts=2, raw_samples=32)
    first = get_strategy("bo").propose(toy.make_job(spec, [], remaining=40))
    walked = [0.5, -2.0, 4.8, 1.0]  # total costs of the four Sobol gaits
    trials = [toy.record(i, t, c) for i, (t, c) in enumerate(zip(first.trials, walked, strict=True))]
    nxt = get_strategy("bo").propose(toy.make_job(spec, trials, iteration=1, parallelism=2, remaining=36))
    assert len(nxt.trials) == 2 and all(isinstance(t.policy, GaitPolicySpec) for t in nxt.trials)
    assert nxt.diagnostics["n_observations"] == 4.0
    assert isinstance(nxt.predictions, BOPredictions) and nxt.predictions.incumbent is not None
    assert nxt.predictions.incumbent.trial_index == 1


def test_biped_example_uses_the_published_bounds() -> None:
    spec = load_spec(ROOT / "examples" / "biped-bo-gait.yaml")
    assert isinstance(spec.algorithm, BOConfig)
    assert spec.algorithm.policy == "gait" and spec.algorithm.batch_size == 2
    assert spec.algorithm.starts_per_evaluation == 4 and spec.algorithm.replicate == "survivors"  # robust to the start
    assert [tuple(b) for b in spec.algorithm.bounds] == list(GAIT_BOUNDS)
    assert spec.robot.name == "biped" and spec.task.name == "walk"
