"""The robot cards by name: which robots the lab has, their facts, and the robot checks of a spec.

Where it sits: below everything that needs a robot's facts without simulating it (the orchestrator's submit
path, the SDK and CLI before they send a spec, the launcher, the learner's strategies, the blueprint) and
above :mod:`schemas`. Each robot is a :class:`RobotEntry`: its name, its config model, the function that
builds its :class:`~schemas.robots.RobotCard` from a config (``robots/<name>/card.py``) and where its
simulation class lives (a ``module:Class`` string, imported only by :mod:`robots.registry`). This module and
the card modules import no MuJoCo, torch or Gymnasium.

:func:`check_spec` refuses a spec that does not fit its robot's card, one line per bad field: an unknown
robot, a task the robot lacks, a wall on a robot without a track, search bounds that do not match the
policy layout (``S * U`` gains, or the gait's 8 parameters), constraint rows of the wrong length, and a
quality-diversity spec (``map_elites``, ``ite``) on a robot without a behaviour descriptor or the gait policy, on
a task the learner cannot score (one with a cost model instead of its own score), with a grid of too many niches,
or an ``ite`` spec that names no map (``model.meta``).
:func:`spec_from_data`, :func:`parse_spec` and :func:`load_spec` are :mod:`schemas.specs`' loaders followed
by that check: what the examples, the tests and the clients load specs with. Before the schema sees a spec they
complete its robot section from the lab's files (:mod:`robots.user.loading`: an MJCF model file is read into the
spec, relative to the spec file's folder).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from robots.arm.card import card as arm_card
from robots.biped.card import card as biped_card
from robots.cartpole.card import card as cartpole_card
from robots.user.cards import gym_card, mjcf_card
from robots.user.loading import complete_robot
from schemas import specs
from schemas.algorithms import BOConfig, RandomSearchConfig
from schemas.base import Model
from schemas.errors import SpecError
from schemas.gpmpc import GPMPCConfig, MetaGPMPCConfig
from schemas.qd import IteConfig, MapElitesConfig
from schemas.robots import ArmConfig, BipedConfig, CartPoleConfig, GymRobotConfig, RobotCard
from schemas.specs import ExperimentSpec
from schemas.user_robots import MjcfRobotConfig


@dataclass(frozen=True)
class RobotEntry:
    """One robot of the lab.

    Attributes:
        name: The robot's name, equal to its config's ``name``.
        config_type: Its pydantic config model (the defaults give a valid robot).
        card: ``card(config) -> RobotCard``.
        robot: Where its simulation class lives, ``"package.module:Class"`` (a :class:`robots.base.Robot`).
    """

    name: str
    config_type: type[Model]
    card: Callable[[Any], RobotCard]
    robot: str


_ENTRIES: dict[str, RobotEntry] = {e.name: e for e in (
    RobotEntry("cartpole", CartPoleConfig, cartpole_card, "robots.cartpole.robot:CartPole"),
    RobotEntry("arm", ArmConfig, arm_card, "robots.arm.robot:Arm"),
    RobotEntry("biped", BipedConfig, biped_card, "robots.biped.robot:Biped"),
    RobotEntry("mjcf", MjcfRobotConfig, mjcf_card, "robots.user.mjcf:MjcfRobot"),
    RobotEntry("gym", GymRobotConfig, gym_card, "robots.user.gym:GymRobot"),
)}


def register_card(entry: RobotEntry, *, replace: bool = False) -> RobotEntry:
    """Add a robot (a lab's own, a test's toy) under ``entry.name``.

    Raises:
        ValueError: the name is taken and ``replace`` is false.
    """
    if entry.name in _ENTRIES and not replace and _ENTRIES[entry.name] != entry:
        raise ValueError(f"a robot named {entry.name!r} is already registered")
    _ENTRIES[entry.name] = entry
    return entry


def unregister_card(name: str) -> None:
    """Remove robot ``name`` (a test's toy, a plug-in being unloaded); no error when there is none."""
    _ENTRIES.pop(name, None)


def robot_names() -> tuple[str, ...]:
    """Names of every robot with a card, sorted."""
    return tuple(sorted(_ENTRIES))


def entry(name: str) -> RobotEntry:
    """The entry of robot ``name``.

    Raises:
        KeyError: with the known names, if there is no such robot.
    """
    try:
        return _ENTRIES[name]
    except KeyError:
        raise KeyError(f"unknown robot {name!r}; expected one of {robot_names()}") from None


def robot_config(config: Any) -> Any:
    """``config`` as its robot's own config model (a :class:`~schemas.robots.CustomRobotConfig` of a lab's robot
    is validated into that robot's model; a built-in config is returned as it is).

    Raises:
        KeyError: unknown robot. ValidationError: the parameters are not a valid config of the robot.
    """
    e = entry(config.name)
    return config if isinstance(config, e.config_type) else e.config_type.model_validate(config.model_dump())


def card_for(config: Any) -> RobotCard:
    """The card of the robot ``config`` configures (its ``name`` picks the robot)."""
    return entry(config.name).card(robot_config(config))


def default_card(name: str) -> RobotCard:
    """The card of robot ``name`` with its config's defaults (the facts no parameter changes: names, tasks)."""
    e = entry(name)
    return e.card(e.config_type())


# ---------------------------------------------------------------------------------------- spec checks


def spec_problems(spec: ExperimentSpec) -> list[str]:
    """What in ``spec`` does not fit its robot's card, one ``field: message`` line per problem (none: it fits)."""
    name = spec.robot.name
    if name not in _ENTRIES:
        return [f"robot.name: unknown robot {name!r}; expected one of {robot_names()}"]
    try:
        card = card_for(spec.robot)
    except ValidationError as e:
        return [f"robot.{'.'.join(str(p) for p in err['loc'])}: {err['msg']}" for err in e.errors()]
    except SpecError as e:  # a lab robot's card that does not fit its model or its tasks (robots.user.cards)
        return str(e).splitlines()
    out: list[str] = []
    if spec.task.name not in card.task_names:
        out.append(f"task.name: task {spec.task.name!r} is not available on {name}; expected one of {card.task_names}")
    if spec.task.wall_x is not None and card.wall("wall_x") is None:
        tracks = [n for n in robot_names() if default_card(n).wall("wall_x") is not None]
        out.append(f"task.wall_x: a wall on a track (robots with one: {', '.join(tracks)}); {name} has no track")
    alg = spec.algorithm
    if isinstance(alg, RandomSearchConfig | BOConfig):
        layout = card.policy(alg.policy)
        if layout is None:
            having = [n for n in robot_names() if default_card(n).policy(alg.policy) is not None]
            out.append(f"algorithm.policy: {alg.policy!r} needs the {' or the '.join(having)}, not {name}")
        else:
            want = len(layout.params) if layout.params else card.state_dim * card.action_dim
            if len(alg.bounds) != want:
                what = f"the {layout.kind} controller has" if layout.params else f"a linear policy on {name} has"
                out.append(f"algorithm.bounds: algorithm.bounds has {len(alg.bounds)} entries; {what} {want} "
                           "parameters")
    if isinstance(alg, GPMPCConfig | MetaGPMPCConfig):
        for i, c in enumerate(alg.constraints):
            if len(c.coeffs) != card.state_dim:
                out.append(f"algorithm.constraints[{i}].coeffs: algorithm.constraints[{i}].coeffs has "
                           f"{len(c.coeffs)} entries; the state of {name} has {card.state_dim} "
                           f"({', '.join(card.state_names)})")
    if isinstance(alg, MapElitesConfig | IteConfig):
        out.extend(_qd_problems(spec, alg, card))
    return out


#: Most niches of a map_elites grid and most descriptor dimensions it spans (``workers.algorithms.qd.MAX_NICHES``,
#: ``MAX_DESCRIPTOR_DIMS``).
MAX_QD_NICHES, MAX_QD_DIMS = 100_000, 8


def _qd_problems(spec: ExperimentSpec, alg: MapElitesConfig | IteConfig, card: RobotCard) -> list[str]:
    """What keeps a ``map_elites`` / ``ite`` spec off its robot and task, one line each."""
    name, kind = spec.robot.name, alg.kind
    having = [n for n in robot_names() if default_card(n).descriptor is not None
              and default_card(n).policy("gait") is not None]
    if card.descriptor is None or card.policy("gait") is None:
        return [f"algorithm.kind: {kind} maps gaits over a behaviour descriptor; {name} has "
                f"{'no behaviour descriptor' if card.descriptor is None else 'no gait policy'} "
                f"(robots with both: {', '.join(having) or 'none'})"]
    out: list[str] = []
    if spec.task.name in card.task_names and card.task(spec.task.name).cost is not None:
        scoring = [t.name for t in card.tasks if t.cost is None]
        out.append(f"task.name: {kind} scores each trial by its task's own score; {spec.task.name!r} on {name} has "
                   f"a cost model instead (tasks that score trials: {', '.join(scoring) or 'none'})")
    if isinstance(alg, MapElitesConfig):
        gait = card.policy("gait")
        assert gait is not None
        if alg.bounds is not None and len(alg.bounds) != len(gait.params):
            out.append(f"algorithm.bounds: algorithm.bounds has {len(alg.bounds)} entries; the gait controller has "
                       f"{len(gait.params)} parameters")
        d = len(card.descriptor.names)
        if spec.budget.max_trials < 2:
            out.append("budget.max_trials: map_elites keeps the last trial of the budget back for the learn job that "
                       f"ships the final map; expected at least 2, got {spec.budget.max_trials}")
        if d > MAX_QD_DIMS:
            out.append(f"algorithm.kind: a map_elites grid spans at most {MAX_QD_DIMS} descriptor dimensions; {name} "
                       f"reports {d}")
        elif alg.cells**d > MAX_QD_NICHES:
            out.append(f"algorithm.cells: {alg.cells} cells on each of the {d} descriptor dimensions make "
                       f"{alg.cells**d} niches; at most {MAX_QD_NICHES}")
    elif spec.model is None or spec.model.meta is None:
        out.append("model.meta: ite adapts from a behaviour map: name a map_elites model (model: {meta: NAME})")
    return out


def check_spec(spec: ExperimentSpec) -> ExperimentSpec:
    """Refuse ``spec`` unless it fits its robot's card (see :func:`spec_problems`).

    Returns:
        ``spec``, unchanged.

    Raises:
        SpecError: ``invalid experiment spec:`` and one line per problem.
    """
    problems = spec_problems(spec)
    if problems:
        raise SpecError("invalid experiment spec:\n" + "\n".join(problems))
    return spec


def _unknown_robot(read: Callable[[], Any]) -> str | None:
    """The unknown-robot line of a spec the schemas refused (its robot name is not one with a card), if any."""
    try:
        data = read()
    except Exception:
        return None
    robot = data.get("robot") if isinstance(data, dict) else None
    name = robot.get("name") if isinstance(robot, dict) else None
    if isinstance(name, str) and name not in _ENTRIES:
        return f"robot.name: unknown robot {name!r}; expected one of {robot_names()}"
    return None


def _checked(load: Callable[[], ExperimentSpec], read: Callable[[], Any]) -> ExperimentSpec:
    try:
        spec = load()
    except SpecError as e:
        line = _unknown_robot(read)
        if line is None:
            raise
        raise SpecError(f"{e}\n{line}") from None
    return check_spec(spec)


def _yaml(text: str | bytes) -> Any:
    """The data of YAML or JSON ``text`` (:func:`schemas.specs.parse_spec`'s refusal when it is neither)."""
    try:
        return yaml.safe_load(text)
    except (yaml.YAMLError, RecursionError, ValueError) as e:  # nesting too deep, a number of > 4300 digits
        raise SpecError(f"spec is not valid YAML/JSON: {e}") from None


def _completed(data: Any, base: str | Path | None) -> Any:
    """``data`` with its robot section completed (:func:`~robots.user.loading.complete_robot`), a refusal worded
    like the spec checks'."""
    try:
        return complete_robot(data, base)
    except SpecError as e:
        raise SpecError(f"invalid experiment spec:\n{e}") from None


def spec_from_data(data: Any, base: str | Path | None = None) -> ExperimentSpec:
    """:func:`schemas.specs.spec_from_data`, then :func:`check_spec` (an unknown robot is named either way).

    The robot section is completed first (:func:`robots.user.loading.complete_robot`: an ``mjcf`` robot's model
    file is read into it, relative to ``base``, the current directory when ``None``).
    """
    return _checked(lambda: specs.spec_from_data(_completed(data, base)), lambda: data)


def parse_spec(text: str | bytes, base: str | Path | None = None) -> ExperimentSpec:
    """:func:`schemas.specs.parse_spec` (YAML or JSON text), then :func:`check_spec`; files the robot section names
    are relative to ``base`` (``None``: the current directory)."""
    return _checked(lambda: specs.spec_from_data(_completed(_yaml(text), base)), lambda: yaml.safe_load(text))


def load_spec(path: str | Path) -> ExperimentSpec:
    """:func:`schemas.specs.load_spec` (a YAML or JSON file), then :func:`check_spec`; files the robot section names
    (an MJCF model) are relative to the spec file's folder."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise SpecError(f"cannot read spec {p}: {e.strerror}") from None
    return parse_spec(text, p.parent)
