"""Registry, seeding and policy/observation helpers of the learner strategies."""

from __future__ import annotations

import math
from typing import Any, Literal, get_args

import pytest

from schemas.algorithms import AlgorithmConfig, RandomSearchConfig
from schemas.base import Model
from schemas.errors import GplabError
from schemas.messages import Proposal
from schemas.specs import ExperimentSpec, LinearPolicySpec, RandomPolicySpec, TrialSpec
from workers.learner.strategies import (
    SEED_BOUND,
    PolicyLayout,
    RandomSearchStrategy,
    Strategy,
    StrategyError,
    TrialData,
    UnknownStrategyError,
    collect_observations,
    config_kind,
    derive_seed,
    get_strategy,
    params_to_policy,
    policy_layout,
    policy_to_params,
    register_strategy,
    strategy_kinds,
    stream_seed,
    trial_seeds,
    unregister_strategy,
)


class _EchoConfig(Model):
    kind: Literal["echo-test"] = "echo-test"


class _NoKindConfig(Model):
    name: str = "no kind"


class _Echo(Strategy[Any]):
    config_type = _EchoConfig

    def propose_for(self, job, config, data):
        return Proposal(iteration=job.iteration, trials=[], message="echo")


def test_builtins_are_registered():
    assert {"random", "bo"} <= set(strategy_kinds())
    assert isinstance(get_strategy("random"), RandomSearchStrategy)
    bo = get_strategy("bo")
    assert isinstance(bo, Strategy)
    assert bo.kind == "bo"


def test_unknown_kind_raises_a_clear_error():
    with pytest.raises(UnknownStrategyError, match=r"unknown strategy kind 'pilco-x'.*'bo'.*'random'"):
        get_strategy("pilco-x")
    assert issubclass(UnknownStrategyError, GplabError)


def test_register_replace_and_unregister():
    assert _Echo.kind == "echo-test"  # from the config type
    assert register_strategy(_EchoConfig, _Echo) == _Echo.kind
    try:
        assert _Echo.kind in strategy_kinds()
        assert isinstance(get_strategy(_Echo.kind), _Echo)
        register_strategy(_EchoConfig, _Echo)  # same factory again: idempotent
        with pytest.raises(StrategyError, match="already registered"):
            register_strategy(_EchoConfig, RandomSearchStrategy)
        register_strategy(_EchoConfig, RandomSearchStrategy, replace=True)
        assert isinstance(get_strategy(_Echo.kind), RandomSearchStrategy)
    finally:
        unregister_strategy(_Echo.kind)
    assert _Echo.kind not in strategy_kinds()
    with pytest.raises(StrategyError, match="_NoKindConfig names no kind"):
        register_strategy(_NoKindConfig, _Echo)


def test_a_strategy_kind_is_written_once_in_its_config():
    for kind in strategy_kinds():
        strategy = get_strategy(kind)
        assert strategy.kind == kind == config_kind(strategy.config_type)
    assert set(strategy_kinds()) == {config_kind(c) for c in get_args(get_args(AlgorithmConfig)[0])}
    with pytest.raises(TypeError, match="Twice sets kind"):
        class Twice(_Echo):
            kind = "echo-test"
    with pytest.raises(StrategyError, match="names no kind"):
        class NoKind(_Echo):
            config_type = _NoKindConfig


def test_strategy_refuses_a_job_of_another_kind(toy):
    job = toy.make_job(toy.make_spec("bo"), [])
    with pytest.raises(StrategyError, match="'random' cannot answer"):
        get_strategy("random").propose(job)


#: A minimal ``algorithm`` block per registered kind (a new strategy adds its entry here).
MINIMAL_ALGORITHMS = {"random": {"bounds": [[-1.0, 1.0]] * 4}, "bo": {"bounds": [[-1.0, 1.0]] * 4}, "pilco": {},
                      "gpmpc": {}, "gpmpc_meta": {}, "map_elites": {}, "ite": {}}


def spec_of(kind: str) -> ExperimentSpec:
    return ExperimentSpec.model_validate({"name": "base-test", "robot": {"name": "cartpole"},
                                          "task": {"name": "balance"},
                                          "algorithm": {"kind": kind, **MINIMAL_ALGORITHMS[kind]}})


def test_every_registered_kind_has_a_minimal_spec():
    assert set(strategy_kinds()) == set(MINIMAL_ALGORITHMS)


@pytest.mark.parametrize("kind", strategy_kinds())
def test_the_base_class_answers_a_wrong_kind_and_a_spent_budget(toy, kind):
    strategy = get_strategy(kind)
    for other in set(MINIMAL_ALGORITHMS) - {kind}:
        with pytest.raises(StrategyError, match=f"'{kind}' cannot answer a job whose algorithm.kind is '{other}'"):
            strategy.propose(toy.make_job(spec_of(other), []))
    for trials in ([], toy.run_loop(toy.make_spec("random"), 2)[0]):
        job = toy.make_job(spec_of(kind), trials, remaining=0)
        proposal = strategy.propose(job)
        assert proposal.stop and proposal.trials == [] and proposal.iteration == job.iteration
        assert proposal.message == f"{kind}: trial budget spent"


def test_the_base_class_narrows_the_config(toy):
    class EchoRandom(_Echo):
        config_type = RandomSearchConfig

    assert EchoRandom.kind == "random"
    with pytest.raises(StrategyError, match=r"'random' cannot answer .* 'bo' \(it expects a RandomSearchConfig\)"):
        EchoRandom().propose(toy.make_job(toy.make_spec("bo"), []))
    assert EchoRandom().propose(toy.make_job(toy.make_spec("random"), [])).message == "echo"  # reaches propose_for


def test_policy_round_trip_is_row_major(toy):
    layout = policy_layout(toy.make_spec("random"))
    assert layout == PolicyLayout("linear", 1, 4) and layout.size == 4
    policy = params_to_policy([1.0, 2.0, 3.0, 4.0, 5.0, 6.0], PolicyLayout("linear", 2, 3))
    assert policy.weights == [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]
    assert (policy.reference, policy.saturation, policy.bias) == ("target", "clip", None)
    assert policy_to_params(policy) == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    assert policy_to_params(RandomPolicySpec()) is None
    with pytest.raises(StrategyError, match="expected 4 policy parameters"):
        params_to_policy([1.0, 2.0], layout)


def test_trial_seeds_are_deterministic_distinct_and_in_range():
    a = trial_seeds(7, 3, 16)
    assert a == trial_seeds(7, 3, 16)
    assert a[:4] == trial_seeds(7, 3, 4)  # prefix-stable: a smaller batch gets the same first seeds
    pool = a + trial_seeds(7, 4, 16) + trial_seeds(8, 3, 16)
    assert len(set(pool)) == len(pool)
    assert all(0 <= s < SEED_BOUND for s in pool)
    TrialSpec(policy=RandomPolicySpec(), seed=max(pool))  # accepted by the contract
    assert derive_seed(1, 2, 3) == derive_seed(1, 2, 3) != derive_seed(1, 3, 2)
    assert stream_seed(0, 1, "a") != stream_seed(0, 1, "b")


def test_collect_observations_excludes_failed_trials(toy):
    ts = [TrialSpec(policy=params_to_policy([float(i)] * 4, PolicyLayout("linear", 1, 4)), seed=i) for i in range(7)]
    trials = [
        toy.record(0, ts[0], 1.0),
        toy.record(1, ts[1], 0.5, state="failed"),
        toy.record(2, ts[2], 0.1, failure_reason="diverged"),
        toy.record(3, ts[3], 3.0, state="cancelled"),
        toy.record(4, ts[4], None, state="running"),
        toy.record(5, TrialSpec(policy=RandomPolicySpec(), seed=5), 0.01),
        toy.record(6, ts[6], 2.0),
    ]
    trials[6] = trials[6].model_copy(update={"failure_reason": "worker lost"})
    obs = collect_observations(trials, 4)
    assert obs.indices == [0]
    assert obs.costs == [1.0]
    assert obs.pending == [[4.0] * 4]
    assert obs.excluded == 5
    assert obs.best() == 0
    with pytest.raises(ValueError, match="finite"):  # a non-finite cost cannot even enter the contract
        toy.record(3, ts[3], math.inf)
    assert collect_observations([], 4).best() is None
    assert isinstance(ts[0].policy, LinearPolicySpec)


def test_trial_data_is_a_plain_accessor():
    calls: list[int] = []

    def fetch(i: int) -> bytes:
        calls.append(i)
        return b"mcap-%d" % i

    data = TrialData(fetch=fetch)
    assert data.mcap(3) == b"mcap-3"
    assert calls == [3]
