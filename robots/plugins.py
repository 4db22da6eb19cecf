"""Robots of installed packages: the ``gplab.robots`` entry points, found once, on the first need of them.

Where it sits: beside :mod:`robots.cards`, which asks this module to look (:func:`load`) the first time a robot
name it does not know is looked up or the robot names are listed, so the daemon, the learner, the clients and a
worker see a plug-in's robot exactly as a built-in one. A package outside the repository declares its robot in
its ``pyproject.toml``::

    [project.entry-points."gplab.robots"]
    pendulum = "my_lab.card:ENTRY"     # a robots.cards.RobotEntry, or a function of no arguments returning one

The entry point's name is the robot's name (the spec's ``robot.name``, lower case, ``[a-z][a-z0-9_]*``) and must
equal the entry's ``name``; the entry's ``config_type`` is a pydantic model whose defaults make a valid robot,
its ``card`` builds the robot's :class:`~schemas.robots.RobotCard` and its ``robot`` names the simulation class
(``"my_lab.robot:Pendulum"``, a :class:`robots.base.Robot`), which only :mod:`robots.registry` imports, in a
worker. Loading imports the plug-in's card module (keep it light: no MuJoCo) and builds its default card once.

A plug-in that cannot join (its module does not import, it names something that is not a ``RobotEntry``, its
name differs from the entry's or clashes with a robot already known, its default card fails) is left out with
its reason: logged as a warning on the ``gplab.robots`` logger and kept in :func:`problems`, which the
unknown-robot refusals quote (``gplab worker --robot NAME``, a spec's ``robot.name``). It never raises.
"""

from __future__ import annotations

import importlib.metadata
import logging
import re
import threading
from typing import Any

from pydantic import BaseModel

from robots import cards
from schemas.robots import RobotCard

#: The entry-point group a package lists its robots under.
GROUP = "gplab.robots"

log = logging.getLogger("gplab.robots")

_NAME = re.compile(r"^[a-z][a-z0-9_]*$")
_WHERE = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$")
_lock = threading.RLock()
_looked = False
_problems: dict[str, str] = {}
_loaded: dict[str, str] = {}


def load(*, again: bool = False) -> dict[str, str]:
    """Register every robot of the ``gplab.robots`` entry points (once per process unless ``again``).

    Args:
        again: Look again (a package installed since, a test's distribution put on ``sys.path``); robots
            already registered from a plug-in are kept.

    Returns:
        The plug-ins left out, ``{entry point name: reason}``.
    """
    global _looked
    with _lock:
        if _looked and not again:
            return dict(_problems)
        _looked = True
        importlib.invalidate_caches()
        try:
            found = list(importlib.metadata.entry_points(group=GROUP))
        except Exception as e:  # a broken installation's metadata: no plug-ins, said once
            _problem("*", f"the installed packages' entry points cannot be read: {e}")
            return dict(_problems)
        for ep in found:
            if ep.name in _loaded:
                if _loaded[ep.name] != ep.value:
                    _problem(ep.name, f"{ep.value} names it too; {_loaded[ep.name]} already provides it")
                continue
            reason = _join(ep)
            if reason is None:
                _loaded[ep.name] = ep.value
                _problems.pop(ep.name, None)
                log.info("plug-in robot %r from %s", ep.name, ep.value)
            else:
                _problem(ep.name, reason)
        return dict(_problems)


def problems() -> dict[str, str]:
    """The plug-ins left out so far, ``{entry point name: reason}`` (empty before :func:`load`)."""
    with _lock:
        return dict(_problems)


def problem_line(name: str) -> str | None:
    """``plug-in robot NAME: REASON`` when the plug-in of robot ``name`` was left out, else ``None``."""
    with _lock:
        reason = _problems.get(name)
    return None if reason is None else f"plug-in robot {name!r}: {reason}"


def loaded() -> dict[str, str]:
    """The plug-in robots registered, ``{name: "module:attr"}`` of their entry points."""
    with _lock:
        return dict(_loaded)


def forget(name: str) -> None:
    """Unregister plug-in robot ``name`` and what was said of it (a test's distribution taken off the path)."""
    with _lock:
        if _loaded.pop(name, None) is not None:
            cards.unregister_card(name)
        _problems.pop(name, None)


def _problem(name: str, reason: str) -> None:
    _problems[name] = reason
    log.warning("plug-in robot %r left out: %s", name, reason)


def _join(ep: importlib.metadata.EntryPoint) -> str | None:
    """Register the robot of ``ep``; the reason when it cannot join."""
    if not _NAME.match(ep.name):
        return f"the entry point's name must be a robot name ([a-z][a-z0-9_]*), got {ep.name!r}"
    if ep.name in cards.builtin_names():
        return f"{ep.name!r} is the name of a robot the lab already has; rename the entry point"
    try:
        obj: Any = ep.load()
        if not isinstance(obj, cards.RobotEntry) and callable(obj) and not isinstance(obj, type):
            obj = obj()
    except Exception as e:
        return f"{ep.value} does not load: {type(e).__name__}: {e}"
    if not isinstance(obj, cards.RobotEntry):
        return f"{ep.value} is a {type(obj).__name__}, not a robots.cards.RobotEntry (or a function returning one)"
    if obj.name != ep.name:
        return f"the entry point is named {ep.name!r} but its RobotEntry is named {obj.name!r}"
    if not (isinstance(obj.config_type, type) and issubclass(obj.config_type, BaseModel)):
        return f"its config_type must be a pydantic model class, got {obj.config_type!r}"
    if not isinstance(obj.robot, str) or not _WHERE.match(obj.robot):
        return f"its robot must name the simulation class as 'package.module:Class', got {obj.robot!r}"
    try:
        config = obj.config_type()
        card = obj.card(config)
    except Exception as e:
        return f"its card of the default config fails: {type(e).__name__}: {e}"
    if getattr(config, "name", None) != ep.name:
        return f"its config's name must default to {ep.name!r}, got {getattr(config, 'name', None)!r}"
    if not isinstance(card, RobotCard):
        return f"its card function returns a {type(card).__name__}, not a schemas.robots.RobotCard"
    if ep.name in cards.registered_names():
        return f"{ep.name!r} is the name of a robot the lab already has; rename the entry point"
    cards.register_card(obj)
    return None
