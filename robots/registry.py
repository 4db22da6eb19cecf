"""Registry of robot classes by name: how a sim worker turns a rollout job's configs into a robot.

``gplab worker --robot cartpole`` (or ``arm``, ``biped``) checks the name with :func:`get_robot`; each
rollout then calls :func:`make_robot` with the job's robot and task configs. The robots are those with a
card (:mod:`robots.cards`): a robot's class is imported from its entry's ``module:Class`` the first time it
is asked for; :func:`register_robot` adds or replaces a class at run time (tests, plug-ins).
"""

from __future__ import annotations

import importlib
from typing import Any

from robots import cards
from robots.base import Robot
from schemas.specs import TaskConfig

_ROBOTS: dict[str, type[Robot]] = {}


def register_robot(cls: type[Robot], *, replace: bool = False) -> type[Robot]:
    """Add a robot class under its ``name``.

    Args:
        cls: A :class:`robots.base.Robot` subclass with its class attributes set.
        replace: Allow replacing a robot already registered under that name.

    Returns:
        ``cls``, so that this can be used as a class decorator.

    Raises:
        ValueError: if the name is taken and ``replace`` is false.
    """
    if cls.name in robot_names() and not replace and get_robot(cls.name) is not cls:
        raise ValueError(f"a robot named {cls.name!r} is already registered")
    _ROBOTS[cls.name] = cls
    return cls


def robot_names() -> tuple[str, ...]:
    """Names of every registered robot (a card's or a class registered here), sorted."""
    return tuple(sorted(set(_ROBOTS) | set(cards.robot_names())))


def get_robot(name: str) -> type[Robot]:
    """The robot class registered under ``name``.

    Raises:
        KeyError: with the known names, if ``name`` is not registered.
    """
    if name not in _ROBOTS:
        try:
            where = cards.entry(name).robot
        except KeyError:
            raise KeyError(f"unknown robot {name!r}; expected one of {robot_names()}") from None
        module, _, cls = where.partition(":")
        _ROBOTS[name] = getattr(importlib.import_module(module), cls)
    return _ROBOTS[name]


def make_robot(config: Any, task: TaskConfig) -> Robot:
    """Build a robot instance from its config (whose ``name`` picks the class) and a task config.

    Args:
        config: A robot config model, e.g. :class:`schemas.robots.CartPoleConfig` (a
            :class:`~schemas.robots.CustomRobotConfig` is validated into its robot's own config model).
        task: The task to run on it.

    Returns:
        A fresh robot; call ``reset(rng)`` before stepping it.
    """
    cls = get_robot(config.name)
    if config.name in cards.robot_names():
        config = cards.robot_config(config)
    return cls(config, task)
