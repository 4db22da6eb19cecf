"""Learner strategies: where a learn job's spec meets the numerics (step 5 of the loop).

Importing this package registers the built-in strategies: ``random`` (uniform search, the baseline),
``bo`` (BoTorch Bayesian optimisation) and ``pilco`` (GP dynamics + policy search); the modules of the
last two, and BoTorch / MuJoCo / the numerics with them, load on first use. The
learner service calls ``get_strategy(job.spec.algorithm.kind).propose(job, data)``.
"""

from __future__ import annotations

from workers.learner.strategies.base import (
    Strategy,
    StrategyError,
    TrialData,
    UnknownStrategyError,
    get_strategy,
    params_to_policy,
    policy_to_params,
    register_strategy,
    strategy_kinds,
    trial_seeds,
    unregister_strategy,
)
from workers.learner.strategies.random import RandomSearchStrategy


def _bo_factory() -> Strategy:
    from workers.learner.strategies.bo import BOStrategy

    return BOStrategy()


def _pilco_factory() -> Strategy:
    from workers.learner.strategies.pilco import PilcoStrategy

    return PilcoStrategy()


register_strategy(RandomSearchStrategy.kind, RandomSearchStrategy)
register_strategy("bo", _bo_factory)
register_strategy("pilco", _pilco_factory)

__all__ = [
    "RandomSearchStrategy",
    "Strategy",
    "StrategyError",
    "TrialData",
    "UnknownStrategyError",
    "get_strategy",
    "params_to_policy",
    "policy_to_params",
    "register_strategy",
    "strategy_kinds",
    "trial_seeds",
    "unregister_strategy",
]
