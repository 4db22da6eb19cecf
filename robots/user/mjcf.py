"""A lab's own MuJoCo robot: the MJCF text a spec carries, compiled and driven by the names its card gives.

Where it sits: :func:`robots.registry.make_robot` builds an :class:`MjcfRobot` for a rollout job whose robot is
``{name: mjcf, ...}`` (:class:`~schemas.user_robots.MjcfRobotConfig`); the job carries the model's text
(``robot.xml``, hash-checked when the job is parsed), so the worker needs no copy of the file. The card
(:func:`robots.user.cards.mjcf_card`) already checked at submit, with the standard library's XML parser, that the
model names the card's joints and actuators; here MuJoCo compiles the model and is the authority on it
(:func:`mujoco_problems`): each card joint exists and is a hinge or a slide joint (a joint's type may come from a
``<default>`` class the early check cannot see), each card actuator exists, and the card's bounds lie within an
actuator's ``ctrlrange`` where MuJoCo clamps to it. A model MuJoCo refuses, or one that does not fit its card,
raises :class:`~schemas.errors.SpecError` with the reason: the sim worker fails such a trial without a retry.

The mapping, all by name:

* the state is the card's joints' positions in card order, then their velocities (``<joint>_dot``): each read from
  and written to ``qpos[jnt_qposadr]`` and ``qvel[jnt_dofadr]`` of its joint; every other coordinate of the model
  (a joint the card leaves out) starts at the model's reference and evolves unobserved;
* action ``i`` goes to ``data.ctrl`` of the actuator the card names ``i``-th (the card's order may differ from the
  model's), clipped to the card's bounds (which may be tighter than ``ctrlrange``); the model's other actuators
  stay at 0;
* one control period is ``substeps`` physics steps of ``dt / substeps`` seconds: the card's period overrides the
  model's ``<option timestep>``;
* the task is the card's (:class:`~robots.user.task.CardTask`): start, saturating cost, success, constraints.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from robots.base import Robot, Task
from robots.user.cards import mjcf_card
from robots.user.task import CardTask
from schemas.errors import SpecError
from schemas.robots import RobotCard
from schemas.specs import TaskConfig
from schemas.user_robots import MjcfRobotConfig

#: MuJoCo's joint types a state coordinate can be (a free or ball joint's position is not one number).
_SCALAR = {int(mujoco.mjtJoint.mjJNT_HINGE): "hinge", int(mujoco.mjtJoint.mjJNT_SLIDE): "slide"}
_TYPES = {int(mujoco.mjtJoint.mjJNT_FREE): "free", int(mujoco.mjtJoint.mjJNT_BALL): "ball", **_SCALAR}


def compile_mjcf(config: MjcfRobotConfig) -> mujoco.MjModel:
    """The MuJoCo model of ``config``'s text, with the card's physics step ``dt / substeps``.

    Raises:
        SpecError: the config carries no text, or MuJoCo cannot compile it (MuJoCo's message, which names the
            element and line), or the model does not fit the card (:func:`mujoco_problems`, one line each).
    """
    if config.xml is None:
        raise SpecError(f"robot.xml: the model's text is missing; load the spec with gplab, which reads robot.model "
                        f"({config.model!r}) into it")
    where = f" {config.model}" if config.model else ""
    try:
        model = mujoco.MjModel.from_xml_string(config.xml)
    except ValueError as e:
        reason = " ".join(str(e).split())
        raise SpecError(f"robot.xml: MuJoCo cannot compile the model{where}: {reason}") from None
    problems = mujoco_problems(model, config)
    if problems:
        raise SpecError("\n".join(problems))
    model.opt.timestep = config.dt / config.substeps
    return model


def mujoco_problems(model: mujoco.MjModel, config: MjcfRobotConfig) -> list[str]:
    """What of ``config``'s card the compiled ``model`` lacks, one ``robot.<field>: message`` line each."""
    out: list[str] = []
    for j in config.joints:
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j)
        if jid < 0:
            out.append(f"robot.joints: the model has no joint {j!r}")
            continue
        kind = int(model.jnt_type[jid])
        if kind not in _SCALAR:
            out.append(f"robot.joints: joint {j!r} is a {_TYPES.get(kind, str(kind))} joint; the state takes hinge "
                       "and slide joints")
        elif j in config.angles and _SCALAR[kind] == "slide":
            out.append(f"robot.angles: joint {j!r} is a slide joint, not an angle")
    for a in config.actuators:
        aid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a.name)
        if aid < 0:
            out.append(f"robot.actuators: the model has no actuator {a.name!r}")
            continue
        lo, hi = (float(v) for v in model.actuator_ctrlrange[aid])
        limited = bool(model.actuator_ctrllimited[aid])
        if (a.low is None or a.high is None) and not limited:
            out.append(f"robot.actuators: actuator {a.name!r} has no ctrlrange in the model; give low and high")
        elif limited and ((a.low is not None and a.low < lo) or (a.high is not None and a.high > hi)):
            out.append(f"robot.actuators: actuator {a.name!r}: the card's bounds [{a.low}, {a.high}] leave its "
                       f"ctrlrange [{lo}, {hi}], to which MuJoCo clamps the control; keep them within it")
    return out


class MjcfRobot(Robot):
    """A robot given as an MJCF model and its card; see the module docstring.

    Args:
        config: The model's text and the card (joints, angles, actuators, control period, tasks).
        task_config: One of the card's tasks.

    Raises:
        SpecError: the card does not fit the model, or MuJoCo cannot compile it.
        ValueError: the task is not one of the card's.
    """

    name = "mjcf"
    config_type = MjcfRobotConfig

    @staticmethod
    def make_card(config: Any) -> RobotCard:
        """The robot's card (:func:`robots.user.cards.mjcf_card`)."""
        return mjcf_card(config)

    config: MjcfRobotConfig
    task: CardTask

    def __init__(self, config: MjcfRobotConfig, task_config: TaskConfig) -> None:
        super().__init__(config, task_config)
        ids = [self.model.joint(j).id for j in config.joints]
        self._q = np.array([int(self.model.jnt_qposadr[i]) for i in ids], dtype=np.intp)
        self._v = np.array([int(self.model.jnt_dofadr[i]) for i in ids], dtype=np.intp)
        self._n = len(ids)

    def _build_model(self) -> mujoco.MjModel:
        return compile_mjcf(self.config)

    def _actuator_ids(self) -> np.ndarray:
        return np.array([self.model.actuator(a.name).id for a in self.config.actuators], dtype=np.intp)

    def _make_task(self, task_config: TaskConfig) -> Task:
        task = next(t for t in self.config.tasks if t.name == task_config.name)
        return CardTask(task_config, self.card, task.target, self.config.dt)

    def _read_state(self) -> np.ndarray:
        return np.concatenate([self.data.qpos[self._q], self.data.qvel[self._v]]).astype(np.float64)

    def _write_state(self, state: np.ndarray) -> None:
        s = np.asarray(state, dtype=np.float64).reshape(-1)
        if s.shape != (2 * self._n,):
            raise ValueError(f"a state of this {self.card.name} robot has {2 * self._n} entries "
                             f"({', '.join(self.state_names)}), got shape {s.shape}")
        self.data.qpos[self._q] = s[: self._n]
        self.data.qvel[self._v] = s[self._n:]
