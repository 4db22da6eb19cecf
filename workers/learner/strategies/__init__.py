"""Learner strategies: where a learn job's spec meets the numerics (step 5 of the loop).

Importing this package registers the built-in strategies: ``random`` (uniform search, the baseline),
``bo`` (BoTorch Bayesian optimisation), ``pilco`` (GP dynamics + policy search) and ``gpmpc`` (GP
dynamics + model-predictive control planned on the worker) and ``gpmpc_meta`` (meta-RL across robot
configurations with a latent-variable GP, and its baselines, on GP-MPC), and quality diversity's
``map_elites`` (the behaviour map) and ``ite`` (Intelligent Trial and Error from a map); the modules of all
but ``random``, and BoTorch / MuJoCo / the numerics with them, load on first use.
The learner service calls ``get_strategy(job.spec.algorithm.kind).propose(job, data)``.

Each strategy's kind is written once, in its config model's ``kind`` field (:func:`config_kind`): the
strategy class and the registry read it from the config type.

Modules: ``base`` (the :class:`Strategy` template and errors), ``registry`` (kind -> strategy),
``seeding`` (seeds of every random stream and trial), ``params`` (parameter vectors <-> policy specs),
``observations`` (a job's usable data), ``screening`` (the data loader: a bad trial's record or file
quarantined with a reason), ``dynamics`` (the GP dynamics model from trial files, shared by
PILCO and GP-MPC), and one module per strategy (``random``, ``bo``, ``pilco``, ``gpmpc``, ``meta``,
``map_elites``, ``ite``).
"""

from __future__ import annotations

from typing import Any

from schemas.algorithms import BOConfig, PilcoConfig, RandomSearchConfig
from schemas.gpmpc import GPMPCConfig, MetaGPMPCConfig
from schemas.qd import IteConfig, MapElitesConfig
from workers.learner.strategies.base import (
    Strategy,
    StrategyError,
    TrialData,
    UnknownStrategyError,
    config_kind,
    stop_proposal,
)
from workers.learner.strategies.observations import (
    Observations,
    collect_observations,
    is_usable,
    observation_summary,
)
from workers.learner.strategies.params import (
    PolicyLayout,
    make_trials,
    params_to_policy,
    policy_layout,
    policy_to_params,
)
from workers.learner.strategies.random import RandomSearchStrategy
from workers.learner.strategies.registry import (
    StrategyFactory,
    get_strategy,
    register_strategy,
    strategy_kinds,
    unregister_strategy,
)
from workers.learner.strategies.seeding import SEED_BOUND, derive_seed, stream_seed, trial_seeds


def _bo_factory() -> Strategy[Any]:
    from workers.learner.strategies.bo import BOStrategy

    return BOStrategy()


def _pilco_factory() -> Strategy[Any]:
    from workers.learner.strategies.pilco import PilcoStrategy

    return PilcoStrategy()


def _gpmpc_factory() -> Strategy[Any]:
    from workers.learner.strategies.gpmpc import GPMPCStrategy

    return GPMPCStrategy()


def _meta_factory() -> Strategy[Any]:
    from workers.learner.strategies.meta import MetaGPMPCStrategy

    return MetaGPMPCStrategy()


def _map_elites_factory() -> Strategy[Any]:
    from workers.learner.strategies.map_elites import MapElitesStrategy

    return MapElitesStrategy()


def _ite_factory() -> Strategy[Any]:
    from workers.learner.strategies.ite import IteStrategy

    return IteStrategy()


register_strategy(RandomSearchConfig, RandomSearchStrategy)
register_strategy(BOConfig, _bo_factory)
register_strategy(PilcoConfig, _pilco_factory)
register_strategy(GPMPCConfig, _gpmpc_factory)
register_strategy(MetaGPMPCConfig, _meta_factory)
register_strategy(MapElitesConfig, _map_elites_factory)
register_strategy(IteConfig, _ite_factory)

__all__ = [
    "SEED_BOUND",
    "Observations",
    "PolicyLayout",
    "RandomSearchStrategy",
    "Strategy",
    "StrategyError",
    "StrategyFactory",
    "TrialData",
    "UnknownStrategyError",
    "collect_observations",
    "config_kind",
    "derive_seed",
    "get_strategy",
    "is_usable",
    "make_trials",
    "observation_summary",
    "params_to_policy",
    "policy_layout",
    "policy_to_params",
    "register_strategy",
    "stop_proposal",
    "strategy_kinds",
    "stream_seed",
    "trial_seeds",
    "unregister_strategy",
]
