"""Registry of robots by name: how a sim worker turns a rollout job's configs into a robot.

``gplab worker --robot cartpole`` (or ``arm``, ``biped``) checks the name with :func:`get_robot`; each
rollout then calls :func:`make_robot` with the job's robot and task configs. Robots live one per folder
under ``robots/`` and are listed here; :func:`register_robot` adds one at run time (tests, plug-ins).
"""

from __future__ import annotations

from typing import Any

from robots.arm import Arm
from robots.base import Robot
from robots.biped import Biped
from robots.cartpole import CartPole
from schemas.specs import TaskConfig

_ROBOTS: dict[str, type[Robot]] = {cls.name: cls for cls in (CartPole, Arm, Biped)}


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
    if cls.name in _ROBOTS and not replace and _ROBOTS[cls.name] is not cls:
        raise ValueError(f"a robot named {cls.name!r} is already registered")
    _ROBOTS[cls.name] = cls
    return cls


def robot_names() -> tuple[str, ...]:
    """Names of every registered robot, sorted."""
    return tuple(sorted(_ROBOTS))


def get_robot(name: str) -> type[Robot]:
    """The robot class registered under ``name``.

    Raises:
        KeyError: with the known names, if ``name`` is not registered.
    """
    try:
        return _ROBOTS[name]
    except KeyError:
        raise KeyError(f"unknown robot {name!r}; expected one of {robot_names()}") from None


def make_robot(config: Any, task: TaskConfig) -> Robot:
    """Build a robot instance from its config (whose ``name`` picks the class) and a task config.

    Args:
        config: A robot config model, e.g. :class:`schemas.specs.CartPoleConfig`.
        task: The task to run on it.

    Returns:
        A fresh robot; call ``reset(rng)`` before stepping it.
    """
    return get_robot(config.name)(config, task)
