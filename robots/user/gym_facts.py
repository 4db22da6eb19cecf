"""A Gymnasium environment's facts, read from the environment itself: what a ``gym`` robot card leaves out.

Where it sits: before anything runs (step 1 of the loop). A spec names ``robot: {name: gym, env_id: ...}``
and may leave out the observation's names, the action bounds and the control period; the spec loader
(:mod:`robots.user.loading`) calls :func:`complete_config` to make the environment once and fill them in, so the
orchestrator only ever receives a complete config (:func:`robots.user.cards.gym_card` refuses an incomplete one);
:func:`complete_robot_data` is that step on the spec's raw ``robot`` section.
The worker's ``--robot gym:ENV`` option calls :func:`check_env` to refuse an environment it cannot make before it
joins the lab, and :class:`robots.user.gym.GymRobot` makes its environment with :func:`make_env`.

What is refused, one line each, naming the field: an environment that cannot be made (an unregistered id, a
module that is not installed, a keyword argument it does not take: the reason as Gymnasium or Python gave it); an
observation or action space that is not a one-dimensional ``Box`` (which space, what type it is); a card whose
``states`` or ``actions`` do not match the spaces' sizes; an action space with an infinite bound (the card must give
bounds); an environment whose control period cannot be read (``env.unwrapped.dt``, else ``1 / render_fps``): the
card must give ``dt``.

The facts filled in: ``states`` named ``obs_0``, ``obs_1``, ... (none an angle); ``actions`` named ``act_0``, ...
(``action`` for a one-dimensional action) with the action space's bounds; ``dt`` (the environment's step times
``repeat``); ``reset_start``, a Gaussian moment fit of :data:`RESETS` seeded resets (:func:`reset_fit`: where the
planners start a ``start: reset`` task); ``frames`` (Rerun shows the
environment's ``rgb_array`` frames: it draws them and is not a MuJoCo environment, whose geometry is streamed).
"""

from __future__ import annotations

import contextlib
import io
import math
import warnings
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from schemas.errors import SpecError
from schemas.user_robots import GymActionDim, GymRobotConfig, GymStateDim, UserStart


def make_env(env_id: str, kwargs: dict[str, Any] | None = None, render_mode: str | None = None) -> gymnasium.Env[
        Any, Any]:
    """``gymnasium.make(env_id, **kwargs)``, its failure turned into one readable line.

    Args:
        env_id: A registered id (``Pendulum-v1``) or ``module:Env-v0`` (the module is imported and registers it).
        kwargs: Keyword arguments of the environment.
        render_mode: Gymnasium's ``render_mode`` (``"rgb_array"`` for frames; ``None``: no rendering).

    Raises:
        SpecError: ``robot.env_id: cannot make <id>: <reason>``.
    """
    extra: dict[str, Any] = dict(kwargs or {})
    if render_mode is not None:
        extra["render_mode"] = render_mode
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            return gymnasium.make(env_id, **extra)
    except gymnasium.error.Error as e:  # NameNotFound, VersionNotFound, DependencyNotInstalled, ...
        raise SpecError(f"robot.env_id: cannot make {env_id}: {_line(e)}") from None
    except ImportError as e:  # the environment's module (or one it needs) is not installed
        raise SpecError(f"robot.env_id: cannot make {env_id}: {type(e).__name__}: {_line(e)}") from None
    except TypeError as e:  # most often a keyword argument the environment does not take
        raise SpecError(f"robot.kwargs: cannot make {env_id} with kwargs {sorted(extra)}: {_line(e)}") from None
    except Exception as e:  # whatever else the environment's constructor raised
        raise SpecError(f"robot.env_id: cannot make {env_id}: {type(e).__name__}: {_line(e)}") from None


def _line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return text[:400] if text else type(e).__name__


def box_spaces(env: gymnasium.Env[Any, Any], env_id: str) -> tuple[spaces.Box, spaces.Box]:
    """The environment's observation and action spaces, both one-dimensional ``Box`` es.

    Raises:
        SpecError: a space of another type or shape, one line per space.
    """
    out: list[spaces.Box] = []
    problems: list[str] = []
    for what, space in (("observation", env.observation_space), ("action", env.action_space)):
        if not isinstance(space, spaces.Box):
            problems.append(f"robot.env_id: {env_id}'s {what} space is {type(space).__name__} ({space}); a gym "
                            "robot takes Box observation and action spaces")
        elif len(space.shape) != 1 or space.shape[0] < 1:
            problems.append(f"robot.env_id: {env_id}'s {what} space is a Box of shape {space.shape}; a gym robot "
                            "takes one-dimensional Box spaces")
        else:
            out.append(space)
    if problems:
        raise SpecError("\n".join(problems))
    return out[0], out[1]


def env_dt(env: gymnasium.Env[Any, Any]) -> float | None:
    """The environment's control period: ``env.unwrapped.dt`` (MuJoCo and classic-control environments), else
    ``1 / metadata["render_fps"]``; ``None`` when it has neither."""
    dt = getattr(env.unwrapped, "dt", None)
    if isinstance(dt, int | float) and math.isfinite(dt) and dt > 0:
        return float(dt)
    fps = env.metadata.get("render_fps")
    if isinstance(fps, int | float) and math.isfinite(fps) and fps > 0:
        return 1.0 / float(fps)
    return None


def is_mujoco(env: gymnasium.Env[Any, Any]) -> bool:
    """Whether ``env`` is a MuJoCo environment (its unwrapped env holds an ``MjModel`` and an ``MjData``), checked
    by type name so that this module imports no MuJoCo."""
    model, data = getattr(env.unwrapped, "model", None), getattr(env.unwrapped, "data", None)
    return type(model).__name__ == "MjModel" and type(data).__name__ == "MjData"


def draws_frames(env: gymnasium.Env[Any, Any]) -> bool:
    """Whether Rerun should show ``env`` as its ``rgb_array`` frames: it renders them and is not MuJoCo's (whose
    geometry the worker streams instead)."""
    return not is_mujoco(env) and "rgb_array" in (env.metadata.get("render_modes") or ())


def facts_problems(config: GymRobotConfig, env: gymnasium.Env[Any, Any]) -> list[str]:
    """What in ``config``'s card does not fit ``env`` (sizes of the given ``states`` and ``actions``), one line
    each; the spaces must be Boxes (:func:`box_spaces`)."""
    obs, act = box_spaces(env, config.env_id)
    out: list[str] = []
    if config.states is not None and len(config.states) != obs.shape[0]:
        out.append(f"robot.states: {len(config.states)} names given; {config.env_id}'s observation has "
                   f"{obs.shape[0]} dimensions")
    if config.actions is not None and len(config.actions) != act.shape[0]:
        out.append(f"robot.actions: {len(config.actions)} actions given; {config.env_id}'s action space has "
                   f"{act.shape[0]} dimensions")
    return out


def complete_config(config: GymRobotConfig) -> GymRobotConfig:
    """``config`` with the facts it leaves out read from its environment (see the module docstring); the
    given ones are checked against the environment's spaces.

    Raises:
        SpecError: one line per problem (an environment that cannot be made, a space that is not a 1-D Box, a
            card that does not match, infinite action bounds the card does not replace, no control period).
    """
    env = make_env(config.env_id, config.kwargs)
    try:
        problems = facts_problems(config, env)
        obs, act = box_spaces(env, config.env_id)
        states = config.states
        if states is None:
            states = [GymStateDim(name=f"obs_{i}") for i in range(obs.shape[0])]
        actions = config.actions
        if actions is None:
            low, high = np.asarray(act.low, dtype=np.float64), np.asarray(act.high, dtype=np.float64)
            if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
                problems.append(f"robot.actions: {config.env_id}'s action space has infinite bounds "
                                f"({act}); give each action's low and high in the card")
            else:
                names = ["action"] if act.shape[0] == 1 else [f"act_{i}" for i in range(act.shape[0])]
                actions = [GymActionDim(name=n, low=float(lo), high=float(hi))
                           for n, lo, hi in zip(names, low, high, strict=True)]
        step_dt = env_dt(env)
        dt = config.dt if config.dt is not None else None if step_dt is None else step_dt * config.repeat
        frames = config.frames if config.frames is not None else draws_frames(env)
        reset = config.reset_start
        if reset is None and not problems:
            reset = reset_fit(env, [s.name for s in states])
        if dt is None:
            problems.append(f"robot.dt: {config.env_id} tells no control period (no env.unwrapped.dt, no "
                            "render_fps); give dt (seconds per step) in the card")
    finally:
        env.close()
    if problems:
        raise SpecError("\n".join(problems))
    return config.model_copy(update={"states": states, "actions": actions, "dt": dt, "frames": frames,
                                     "reset_start": reset})


#: Seeded resets :func:`reset_fit` draws.
RESETS = 256


def reset_fit(env: gymnasium.Env[Any, Any], names: list[str], resets: int = RESETS) -> UserStart:
    """The Gaussian moment fit of ``env``'s reset (first observations of seeds ``0 .. resets - 1``) by state name:
    where the planning methods start a ``start: reset`` task. Means and stds are rounded to 6 digits (the same env
    gives the same card on every host); a dimension the reset does not vary has std 0."""
    first = np.array([np.asarray(env.reset(seed=k)[0], dtype=np.float64).reshape(-1) for k in range(resets)])
    if not np.all(np.isfinite(first)):
        raise SpecError("robot.env_id: the environment's reset gave a non-finite observation")
    mean, std = first.mean(axis=0), first.std(axis=0)
    return UserStart(mean={n: round(float(m), 6) for n, m in zip(names, mean, strict=True) if round(float(m), 6)},
                     std={n: round(float(v), 6) for n, v in zip(names, std, strict=True)})


#: The facts :func:`complete_robot_data` fills in when a spec leaves them out.
FACTS = ("states", "actions", "dt", "frames", "reset_start")


def complete_robot_data(robot: dict[str, Any], base: Path | None = None) -> dict[str, Any]:
    """A spec's raw ``robot`` section (``name: gym``) with the facts it leaves out (:data:`FACTS`) read from its
    environment (:func:`complete_config`): the spec loader's step for a gym robot (``base``, the spec's folder, is
    not used: an environment is named, not a file). A section with every fact, or without ``env_id`` (Pendulum-v1,
    whose facts the schema holds), is returned as it is, and so is one the schema refuses (it then says why).

    Raises:
        SpecError: the environment cannot give the facts (see :func:`complete_config`).
    """
    if "env_id" not in robot or all(robot.get(f) is not None for f in FACTS):
        return robot
    try:
        config = GymRobotConfig.model_validate(robot)
    except ValueError:  # pydantic's ValidationError: the schema names the field when the spec is validated
        return robot
    full = complete_config(config).model_dump(mode="json", include=set(FACTS))
    return {**robot, **{f: full[f] for f in FACTS if robot.get(f) is None}}


def check_env(env_id: str, kwargs: dict[str, Any] | None = None) -> str | None:
    """Why a worker could not serve ``env_id`` (the line to print), or ``None`` when the environment can be made
    and has one-dimensional ``Box`` spaces. For ``gplab worker --robot gym:ENV`` before it joins the lab (the
    facts a card may give, bounds and ``dt``, are the job's: they are not asked for here)."""
    try:
        env = make_env(env_id, kwargs)
    except SpecError as e:
        return str(e)
    try:
        box_spaces(env, env_id)
    except SpecError as e:
        return str(e)
    finally:
        env.close()
    return None
