"""The card of a lab's own robot: a :class:`~schemas.robots.RobotCard` from an MJCF or a Gymnasium config.

Where it sits: :mod:`robots.cards` lists the ``mjcf`` and ``gym`` robots with these builders, so everything that
reads cards (the spec check at submit, the learner's strategies, the cost and start builders, the blueprint) sees a
user robot exactly as it sees the built-in ones. Like the other card modules it imports no MuJoCo, NumPy or
Gymnasium: the MJCF text is read with the standard library's XML parser, for the names (every joint and actuator
the card names must be in the model, one line per missing name) and the actuators' ``ctrlrange`` where the card
gives no bounds. The MuJoCo compile itself happens on the worker.

The cost (pilco-matlab's ``lossSat`` as data, :class:`~schemas.robots.SaturatingCostCard`): with ``target`` and
``weights`` each weighted state ``i`` is a row ``sqrt(w_i) e_i`` of the task map against ``sqrt(w_i) x*_i``, and
each weighted angle two rows, its sine and cosine against those of its target, so the cost wraps with the angle;
``W`` is the identity, so the success distance is the weighted one. With ``task_map`` the rows are the user's.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from functools import lru_cache

from pydantic import ValidationError

from schemas.errors import SpecError
from schemas.gpmpc import StateConstraint
from schemas.robots import (
    ActionDim,
    DisplayHints,
    DistanceSuccess,
    ReturnSuccess,
    RobotCard,
    SaturatingCostCard,
    StartDistribution,
    StateDim,
    TaskCard,
)
from schemas.user_robots import GymRobotConfig, MjcfRobotConfig, UserStart, UserTask

#: The MJCF elements under ``<actuator>`` that are actuators.
_ACTUATORS = ("general", "motor", "position", "velocity", "intvelocity", "damper", "cylinder", "muscle", "adhesion",
              "plugin")
#: The success threshold of a ``cost: reward`` task that sets no ``success.return_above``: no return reaches it.
NO_RETURN_SUCCESS = 1e12
#: Joint types whose position is a number (a free or ball joint has a quaternion: not a state of this card).
_SCALAR_JOINTS = ("hinge", "slide")


@lru_cache(maxsize=64)
def mjcf_facts(xml: str) -> tuple[dict[str, str], dict[str, tuple[float, float] | None]]:
    """The joints (name -> type) and actuators (name -> ``ctrlrange`` or ``None``) an MJCF text declares.

    Raises:
        SpecError: the text is not XML, not an MJCF model, or names other files (meshes, includes): a model
            travels as one file.
    """
    try:
        root = ET.fromstring(xml)
    except ET.ParseError as e:
        raise SpecError(f"robot.xml: the model is not valid XML: {e}") from None
    if root.tag != "mujoco":
        raise SpecError(f"robot.xml: an MJCF model's root element is <mujoco>, got <{root.tag}>")
    files = sorted({el.tag for el in root.iter() if el.tag == "include" or "file" in el.attrib})
    if files:
        raise SpecError(f"robot.xml: the model refers to other files ({', '.join(f'<{t}>' for t in files)}); a "
                        "model travels as one file: inline its assets or use primitive geoms")
    joints: dict[str, str] = {}
    for el in root.iter("joint"):
        if "name" in el.attrib:
            joints[el.attrib["name"]] = el.attrib.get("type", "hinge")
    for el in root.iter("freejoint"):
        if "name" in el.attrib:
            joints[el.attrib["name"]] = "free"
    actuators: dict[str, tuple[float, float] | None] = {}
    for block in root.iter("actuator"):
        for el in block:
            if el.tag in _ACTUATORS and "name" in el.attrib:
                actuators[el.attrib["name"]] = _range(el.attrib.get("ctrlrange"))
    return joints, actuators


def _range(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    try:
        lo, hi = (float(v) for v in text.split())
    except ValueError:
        return None
    return (lo, hi) if math.isfinite(lo) and math.isfinite(hi) and lo < hi else None


def mjcf_problems(config: MjcfRobotConfig) -> list[str]:
    """What in ``config``'s card does not match its model, one ``robot.<field>: message`` line each."""
    if config.xml is None:
        return [f"robot.xml: the model's text is missing; load the spec with gplab, which reads robot.model "
                f"({config.model!r}) into it"]
    try:
        joints, actuators = mjcf_facts(config.xml)
    except SpecError as e:
        return [str(e)]
    out: list[str] = []
    for j in config.joints:
        if j not in joints:
            out.append(f"robot.joints: the model has no joint {j!r}; its joints: {sorted(joints) or 'none'}")
        elif joints[j] not in _SCALAR_JOINTS:
            out.append(f"robot.joints: joint {j!r} is a {joints[j]} joint; the state takes hinge and slide joints")
    for j in config.angles:
        if joints.get(j) == "slide":
            out.append(f"robot.angles: joint {j!r} is a slide joint, not an angle")
    for a in config.actuators:
        if a.name not in actuators:
            out.append(f"robot.actuators: the model has no actuator {a.name!r}; its actuators: "
                       f"{sorted(actuators) or 'none'}")
        elif (a.low is None or a.high is None) and actuators[a.name] is None:
            out.append(f"robot.actuators: actuator {a.name!r} has no ctrlrange in the model; give low and high")
        elif a.low is not None and a.high is not None and not a.low < a.high:
            out.append(f"robot.actuators: actuator {a.name!r}: low {a.low} must be below high {a.high}")
    for t in config.tasks:  # a model has no reward and no reset of its own: the card gives both
        if t.cost == "reward":
            out.append(f"robot.tasks.{t.name}.cost: an MJCF model has no reward of its own; give a target and "
                       "weights (the saturating cost) or a task_map")
        if t.start == "reset":
            out.append(f"robot.tasks.{t.name}.start: start: reset is a Gymnasium environment's own reset; an MJCF "
                       "robot's task gives its start as mean and std by state name")
    return out


def mjcf_card(config: MjcfRobotConfig) -> RobotCard:
    """The card of an MJCF robot.

    Raises:
        SpecError: one line per name of the card the model lacks (:func:`mjcf_problems`) or per bad task.
    """
    problems = mjcf_problems(config)
    if problems:
        raise SpecError("\n".join(problems))
    assert config.xml is not None
    _, ranges = mjcf_facts(config.xml)
    states = [StateDim(name=j, angle=j in config.angles) for j in config.joints]
    states += [StateDim(name=f"{j}_dot") for j in config.joints]
    actions = []
    for a in config.actuators:
        model = ranges[a.name] or (0.0, 0.0)
        actions.append(ActionDim(name=a.name, low=model[0] if a.low is None else a.low,
                                 high=model[1] if a.high is None else a.high))
    return _card(config.label or "mjcf", states, actions, config.dt, config.noise_std, config.tasks)


def gym_card(config: GymRobotConfig) -> RobotCard:
    """The card of a Gymnasium robot.

    Raises:
        SpecError: the config leaves out facts only the environment knows (states, actions, dt) and was not loaded
            through gplab's loader, which reads them from the environment; or a task does not fit the states.
    """
    if config.states is None or config.actions is None or config.dt is None:
        missing = [f for f in ("states", "actions", "dt") if getattr(config, f) is None]
        raise SpecError(f"robot.{missing[0]}: the card of {config.env_id} leaves out {', '.join(missing)}; load the "
                        "spec with gplab (which reads them from the environment) or give them")
    # A Gymnasium environment starts where its reset puts it: a task that leaves start out starts there, one that
    # gives a Gaussian is refused (an environment cannot in general be put in a given state).
    gaussian = [t.name for t in config.tasks if isinstance(t.start, UserStart) and (t.start.mean or t.start.std)]
    if gaussian:
        raise SpecError("\n".join(f"robot.tasks.{n}.start: a gym robot starts from its environment's reset; write "
                                   "start: reset (or leave start out)" for n in gaussian))
    tasks = [t if t.start == "reset" else t.model_copy(update={"start": "reset"}) for t in config.tasks]
    states = [StateDim(name=s.name, angle=s.angle) for s in config.states]
    actions = [ActionDim(name=a.name, low=a.low, high=a.high) for a in config.actions]
    label = "gym_" + "".join(c if c.isalnum() else "_" for c in config.env_id)[:59]
    return _card(label, states, actions, config.dt, config.noise_std, tasks, frames=bool(config.frames),
                 reset_start=config.reset_start)


def _card(name: str, states: list[StateDim], actions: list[ActionDim], dt: float, noise: float,
          tasks: list[UserTask], frames: bool = False, reset_start: UserStart | None = None) -> RobotCard:
    names = [s.name for s in states]
    problems = [p for t in tasks for p in _task_problems(t, names)]
    unknown = sorted((set(reset_start.mean) | set(reset_start.std)) - set(names)) if reset_start else []
    if unknown:
        problems.append(f"robot.reset_start: unknown states {unknown}; the states are {names}")
    if problems:
        raise SpecError("\n".join(problems))
    cards = [_task_card(t, states, dt, reset_start) for t in tasks]
    try:
        return RobotCard(name=name, states=states, actions=actions, dt=dt, noise_std=noise, tasks=cards,
                         display=DisplayHints(track=None, eye=(0.0, -3.0, 1.0), target=(0.0, 0.0, 0.5), frames=frames))
    except ValidationError as e:  # the card's own checks: a task map of the wrong width, a constraint's length
        raise SpecError("\n".join(f"robot.{err['msg'].removeprefix('Value error, ')}" for err in e.errors())) from None


def _task_problems(task: UserTask, names: list[str]) -> list[str]:
    known = set(names)
    where = f"robot.tasks.{task.name}"
    out = []
    start = task.start if not isinstance(task.start, str) else None
    for field, given in (("target", task.target), ("weights", task.weights or {}),
                         ("start.mean", start.mean if start else {}), ("start.std", start.std if start else {}),
                         *((f"constraints[{i}]", c.coeffs) for i, c in enumerate(task.constraints))):
        unknown = sorted(set(given) - known)
        if unknown:
            out.append(f"{where}.{field}: unknown states {unknown}; the states are {names}")
    return out


def _task_card(task: UserTask, states: list[StateDim], dt: float, reset_start: UserStart | None) -> TaskCard:
    names = [s.name for s in states]
    # A reset start plans from the environment's reset as a Gaussian moment fit, when the config carries one.
    given = reset_start if task.start == "reset" else task.start
    start = None if given is None else StartDistribution(mean=given.mean, std=given.std)
    constraints = [StateConstraint(coeffs=[c.coeffs.get(n, 0.0) for n in names], upper=c.upper)
                   for c in task.constraints]
    if task.cost == "reward":
        # Without success.return_above no trial counts as a success (a return above the contract's largest cost).
        above = NO_RETURN_SUCCESS if task.success.return_above is None else task.success.return_above
        return TaskCard(name=task.name, description=task.description, start=start, constraints=constraints,
                        success=ReturnSuccess(above=above))
    steps = max(1, round(task.success.hold_s / dt))
    success = DistanceSuccess(radius=task.success.radius, steps=steps)
    return TaskCard(name=task.name, description=task.description, start=start, constraints=constraints,
                    success=success, cost=_cost(task, states))


def _cost(task: UserTask, states: list[StateDim]) -> SaturatingCostCard:
    angles = [i for i, s in enumerate(states) if s.angle]
    if task.task_map is not None and task.task_target is not None:
        mapped = angles if task.map_angles is None else task.map_angles
        try:
            return SaturatingCostCard(state_map=task.state_map, angles=mapped, task_map=task.task_map,
                                      target=task.task_target)
        except ValueError as e:
            raise SpecError(f"robot.tasks.{task.name}.task_map: {e}") from None
    n = len(states)
    width = n + 2 * len(angles)
    rows: list[list[float]] = []
    target: list[float] = []
    for i, s in enumerate(states):
        w = 1.0 if task.weights is None else task.weights.get(s.name, 0.0)
        if w == 0.0:
            continue
        r = math.sqrt(w)
        goal = task.target.get(s.name, 0.0)
        if s.angle:
            k = angles.index(i)
            for col, value in ((n + 2 * k, math.sin(goal)), (n + 2 * k + 1, math.cos(goal))):
                row = [0.0] * width
                row[col] = r
                rows.append(row)
                target.append(r * value)
        else:
            row = [0.0] * width
            row[i] = r
            rows.append(row)
            target.append(r * goal)
    if not rows:
        raise SpecError(f"robot.tasks.{task.name}.weights: every weight is 0; the cost sees no state")
    return SaturatingCostCard(angles=angles, task_map=rows, target=target)
