"""Learner strategies: where a learn job's spec meets the numerics (step 5 of the loop).

Importing this package registers the built-in strategies: ``random`` (uniform search, the baseline)
and ``bo`` (BoTorch Bayesian optimisation; its module, and BoTorch with it, loads on first use). The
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


register_strategy(RandomSearchStrategy.kind, RandomSearchStrategy)
register_strategy("bo", _bo_factory)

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
