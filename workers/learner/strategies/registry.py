"""The strategy registry: ``algorithm.kind`` -> strategy (step 5 of the loop, before a job is answered).

The learner service calls ``get_strategy(job.spec.algorithm.kind)`` for each learn job. Importing
:mod:`workers.learner.strategies` registers the built-ins (``random``, ``bo``, ``pilco``, ``gpmpc``,
``gpmpc_meta``); a new strategy joins with one :func:`register_strategy` call that names its config
model, whose ``kind`` field is the one place its kind is written
(:func:`~workers.learner.strategies.base.config_kind`). Factories are zero-argument callables, so a
strategy's heavy imports (BoTorch, MuJoCo) can wait until it is first asked for.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from schemas.base import Model
from workers.learner.strategies.base import Strategy, StrategyError, UnknownStrategyError, config_kind

StrategyFactory = Callable[[], Strategy[Any]]
_REGISTRY: dict[str, StrategyFactory] = {}


def register_strategy(config_type: type[Model], factory: StrategyFactory, *, replace: bool = False) -> str:
    """Register ``factory`` (a zero-argument callable returning a :class:`Strategy`) for ``config_type``.

    Args:
        config_type: The config model of the ``spec.algorithm`` the strategy answers; its ``kind`` field
            names the kind it is registered under.
        factory: Builds a fresh strategy instance (whose ``config_type`` is this one).
        replace: Allow replacing a different factory already registered under that kind.

    Returns:
        The kind registered.

    Raises:
        StrategyError: ``config_type`` names no kind, or its kind is taken by another factory and
            ``replace`` is false.
    """
    kind = config_kind(config_type)
    current = _REGISTRY.get(kind)
    if current is not None and current is not factory and not replace:
        raise StrategyError(f"strategy kind {kind!r} is already registered; pass replace=True to override")
    _REGISTRY[kind] = factory
    return kind


def unregister_strategy(kind: str) -> None:
    """Remove ``kind`` from the registry (no error when absent)."""
    _REGISTRY.pop(kind, None)


def strategy_kinds() -> tuple[str, ...]:
    """The registered kinds, sorted."""
    return tuple(sorted(_REGISTRY))


def get_strategy(kind: str) -> Strategy[Any]:
    """Build the strategy registered under ``kind``.

    Raises:
        UnknownStrategyError: Nothing is registered under ``kind``; the message lists what is.
    """
    factory = _REGISTRY.get(kind)
    if factory is None:
        known = ", ".join(repr(k) for k in strategy_kinds()) or "none"
        raise UnknownStrategyError(f"unknown strategy kind {kind!r}; registered kinds: {known}")
    return factory()
