"""Which robot a sim worker serves, from its options, and the pre-flight that refuses one it cannot run.

Where it sits: before the worker joins the lab (step 3 of the loop). ``gplab worker`` takes one of

* ``--robot NAME``: a robot with a card (``cartpole``, ``arm``, ``biped``, ``mjcf``, ``gym`` or an installed
  plug-in's, :mod:`robots.plugins`); its simulation class is imported now, so a plug-in whose class does not
  import is refused here, not at its first trial;
* ``--robot gym:ENV_ID``: a Gymnasium worker, checked by making ``ENV_ID`` once
  (:func:`robots.user.gym_facts.check_env`: it must exist and have ``Box`` spaces);
* ``--robot-card FILE``: a YAML or JSON file holding a robot config (a spec's ``robot:`` section, or a whole spec,
  whose ``robot`` is taken), completed like a spec's (an MJCF ``model:`` read relative to the file, a Gymnasium
  environment's facts read from it), its card built and the robot made and reset once per task.

The worker's robot, its scheduling key, is the config's ``name`` (``spec.robot.name``): ``mjcf`` for any MJCF
robot, ``gym`` for any Gymnasium environment, since each job carries its own model or environment id. A ``gym``
worker given a job whose environment it cannot make fails that trial, not retryably, with the reason. A refusal
is one line on stderr and the exit code ``REFUSED``; nothing connects.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import TypeAdapter, ValidationError

from robots import cards
from schemas.errors import SpecError
from schemas.robots import GymRobotConfig, RobotConfig
from schemas.specs import TaskConfig

_ROBOT_CONFIG: TypeAdapter[Any] = TypeAdapter(RobotConfig)


@dataclass(frozen=True)
class WorkerRobot:
    """The robot a worker serves.

    Attributes:
        name: Its scheduling key (``spec.robot.name`` of the jobs it leases).
        refusal: Why the worker cannot serve it (the line to print), or ``None``.
        config: The robot config of ``--robot-card`` (``None`` otherwise).
    """

    name: str
    refusal: str | None = None
    config: Any = None


def worker_robot(robot: str | None, card_file: str | Path | None) -> WorkerRobot:
    """Resolve ``--robot`` / ``--robot-card`` (exactly one is given) and pre-flight it; see the module docstring."""
    if (robot is None) == (card_file is None):
        return WorkerRobot("", "give either --robot NAME (or gym:ENV_ID) or --robot-card FILE")
    if card_file is not None:
        return _from_card(Path(card_file))
    assert robot is not None
    if robot.startswith("gym:"):
        return _gym(robot.removeprefix("gym:"))
    return _named(robot)


def _named(name: str) -> WorkerRobot:
    if not cards.known(name):
        return WorkerRobot(name, cards.unknown_robot(name))
    from robots.registry import get_robot

    try:
        get_robot(name)
    except Exception as e:  # a plug-in's simulation class that does not import
        return WorkerRobot(name, f"robot {name!r}: its simulation class {cards.entry(name).robot} does not load: "
                                 f"{type(e).__name__}: {e}")
    return WorkerRobot(name)


def _gym(env_id: str) -> WorkerRobot:
    if not env_id:
        return WorkerRobot("gym", "--robot gym:ENV_ID names no environment")
    named = _named("gym")
    if named.refusal is not None:
        return named
    from robots.user.gym_facts import check_env

    why = check_env(env_id, {})
    return WorkerRobot("gym", None if why is None else f"gym:{env_id}: {why}")


def read_card(path: Path) -> Any:
    """The robot config of a ``--robot-card`` file, completed as a spec's robot is.

    Raises:
        SpecError: the file is missing or not YAML/JSON, holds no robot config, or the config is not valid (one
            ``robot.<field>: message`` line each).
    """
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise SpecError(f"{path}: cannot read the robot card: {e.strerror or e}") from None
    try:
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (ValueError, yaml.YAMLError) as e:
        raise SpecError(f"{path}: not a YAML or JSON file: {str(e).splitlines()[0]}") from None
    if isinstance(data, dict) and isinstance(data.get("robot"), dict):
        data = data["robot"]
    if not isinstance(data, dict) or not isinstance(data.get("name"), str):
        raise SpecError(f"{path}: a robot card is a mapping with the robot's name (name: mjcf, gym, ...)")
    from robots.user.loading import complete_robot

    data = complete_robot({"robot": data}, path.parent)["robot"]  # an MJCF model file read into the config
    try:
        config = _ROBOT_CONFIG.validate_python(data)
    except ValidationError as e:
        raise SpecError("\n".join(f"robot.{'.'.join(str(p) for p in err['loc'][1:])}: {err['msg']}"
                                  for err in e.errors())) from None
    if isinstance(config, GymRobotConfig) and not config.complete:  # the facts the card leaves to the environment
        from robots.user.gym_facts import complete_config

        config = complete_config(config)
    return config


def _from_card(path: Path) -> WorkerRobot:
    try:
        config = read_card(path)
    except SpecError as e:
        return WorkerRobot("", f"--robot-card {path}: {e}")
    named = _named(config.name)
    if named.refusal is not None:
        return WorkerRobot(config.name, f"--robot-card {path}: {named.refusal}", config)
    try:
        card = cards.card_for(config)
    except (SpecError, ValidationError, KeyError) as e:
        return WorkerRobot(config.name, f"--robot-card {path}: {e}", config)
    from robots.registry import make_robot

    for task in card.task_names:  # pre-flight: the model compiles, the environment is made, each task resets
        robot: Any = None
        try:
            robot = make_robot(config, TaskConfig(name=task))
            robot.reset(np.random.default_rng(0))
        except Exception as e:
            return WorkerRobot(config.name, f"--robot-card {path}: task {task!r} cannot run: "
                                            f"{type(e).__name__}: {e}", config)
        finally:
            close = getattr(robot, "close", None)
            if callable(close):
                close()
    return WorkerRobot(config.name, None, config)
