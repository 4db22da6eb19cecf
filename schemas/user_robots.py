"""A lab's own robot as the contract knows it: an MJCF file or a Gymnasium environment, with its card as data.

Where it sits: a spec's ``robot`` (step 1 of the loop) may be one of the built-in robots (:mod:`schemas.robots`),
a plug-in's robot (a :class:`~schemas.robots.CustomRobotConfig`), or one of the two configs here, which carry
everything a worker on any host needs and everything the lab must know without simulating:

* :class:`MjcfRobotConfig` (``name: mjcf``): the model file's text (``xml``, at most :data:`MAX_MJCF_CHARS`
  characters, hash-checked against ``sha256`` at every parse, so a job that arrives altered is refused), which
  joints make the state (positions, then velocities named ``<joint>_dot``), which of them are angles, the
  actuators (bounds from the card or the model's ``ctrlrange``), the control period and physics substeps, and the
  tasks. The spec names the file (``model: path``); the loader (:mod:`robots.user.loading`) reads it into ``xml``
  before the spec is sent, so the spec on the wire is self-contained.
* :class:`GymRobotConfig` (``name: gym``): a registered Gymnasium environment with ``Box`` spaces (``env_id``,
  ``kwargs``), the names of its observation dimensions and which are angles, its action bounds and control period
  (the loader reads them from the environment when the card leaves them out) and the tasks.

A :class:`UserTask` is a task as a lab writes it: a start distribution by state name (``reset`` for a Gymnasium
environment: its own reset), PILCO's saturating cost (pilco-matlab's ``lossSat``) on a target state with per-state
weights, or on an explicit linear map to a task space (a fingertip) with its target, or the environment's reward
(``cost: reward``, for BO and random search, which need only a trial's return); success as a distance held for a
time (or a return reached); and linear state constraints (a trial that breaks one ends there as a violation;
GP-MPC plans under them). :mod:`robots.user.cards` turns either config into the lab's
:class:`~schemas.robots.RobotCard`.
"""

from __future__ import annotations

import hashlib
from typing import Annotated, Any, Literal

from pydantic import Field, model_validator

from schemas.base import MAX_DIM, MAX_NAME, Matrix, Model, PathText, Text, Vector, finite_json

#: Longest MJCF text a spec or a job carries (characters): a model of a few hundred bodies, not a mesh library.
MAX_MJCF_CHARS = 512 * 1024
#: Most tasks a user robot's card declares.
MAX_USER_TASKS = 16
#: Most linear state constraints one task declares.
MAX_USER_CONSTRAINTS = 32

#: A state, joint, actuator or task name of a user robot.
UserName = Annotated[str, Field(min_length=1, max_length=MAX_NAME, pattern=r"^[A-Za-z][A-Za-z0-9_]*$")]
#: A Gymnasium environment id (``Pendulum-v1``, ``gplab/CartPole-v0``, ``module:Env``).
EnvId = Annotated[str, Field(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9_][A-Za-z0-9_./:-]*$")]


class UserSuccess(Model):
    """When a trial succeeds: the task-space distance within ``radius`` over the last ``hold_s`` seconds (the
    saturating cost's space, weights applied), or for a ``cost: reward`` task a return of at least
    ``return_above``."""

    radius: float = Field(0.1, gt=0, le=1e6)
    hold_s: float = Field(0.5, gt=0, le=600)
    return_above: float | None = Field(None, ge=-1e12, le=1e12, description="cost: reward tasks only")


class NamedConstraint(Model):
    """A linear state constraint ``sum_i coeffs[name_i] * x[name_i] <= upper``, by state name (a name left out:
    0). A trial that breaks it ends there as a violation; GP-MPC plans under it, PILCO pays for its probability."""

    coeffs: dict[UserName, float] = Field(min_length=1, max_length=MAX_DIM)
    upper: float = Field(ge=-1e6, le=1e6)


class UserStart(Model):
    """A diagonal Gaussian start by state name (a name left out: mean 0, std 0)."""

    mean: dict[UserName, float] = Field(default_factory=dict, max_length=MAX_DIM)
    std: dict[UserName, Annotated[float, Field(ge=0, le=1e6)]] = Field(default_factory=dict, max_length=MAX_DIM)


class UserTask(Model):
    """One task of a user robot; see the module docstring.

    The saturating cost is ``1 - exp(-|y - y*|^2 / (2 width^2))`` (``width``: the spec's ``task.cost_width``) with
    ``y`` either the weighted state (``target`` and ``weights`` by state name; an angle enters as its sine and
    cosine, so the cost wraps) or ``task_map`` times ``[r, sin r_a, cos r_a]`` against ``task_target``, where
    ``r = state_map s`` (``r = s`` without one), ``a`` are the angles of ``r`` in order (``map_angles``; without
    it the state's angles), each angle's sine and cosine interleaved, so rows have ``R + 2 A`` numbers.
    """

    name: UserName = "task"
    description: Text = ""
    start: UserStart | Literal["reset"] = Field(
        default_factory=UserStart,
        description="the start distribution; reset: a Gymnasium environment's own reset (the planning methods fit "
                    "a Gaussian to the trials' first states)")
    cost: Literal["saturating", "reward"] = "saturating"
    target: dict[UserName, float] = Field(default_factory=dict, max_length=MAX_DIM,
                                          description="target state by name (a name left out: 0)")
    weights: dict[UserName, Annotated[float, Field(ge=0, le=1e6)]] | None = Field(
        None, max_length=MAX_DIM, description="weight of each state in the cost (None: 1 on every state)")
    task_map: Matrix | None = Field(None, description="instead of target and weights: y = task_map [r, sin, cos]")
    task_target: Vector | None = None
    state_map: Matrix | None = Field(None, description="with task_map: r = state_map s first (None: r = s), e.g. "
                                                       "a child joint's absolute angle q1 + q2")
    map_angles: Annotated[list[int], Field(max_length=MAX_DIM)] | None = Field(
        None, description="with state_map: the entries of r that are angles (None: the state's angles)")
    success: UserSuccess = Field(default_factory=UserSuccess)
    constraints: list[NamedConstraint] = Field(default_factory=list, max_length=MAX_USER_CONSTRAINTS)

    @model_validator(mode="after")
    def _one_cost(self) -> UserTask:
        if (self.task_map is None) != (self.task_target is None):
            raise ValueError(f"task {self.name}: task_map and task_target go together")
        if (self.state_map is not None or self.map_angles is not None) and self.task_map is None:
            raise ValueError(f"task {self.name}: state_map and map_angles come with a task_map")
        if self.task_map is not None and (self.target or self.weights is not None):
            raise ValueError(f"task {self.name}: give either target and weights or task_map and task_target")
        if self.cost == "reward" and (self.target or self.task_map is not None):
            raise ValueError(f"task {self.name}: cost: reward takes no target or task_map")
        if self.success.return_above is not None and self.cost != "reward":
            raise ValueError(f"task {self.name}: success.return_above is for cost: reward tasks")
        for m in (self.task_map or []) + (self.state_map or []) + [self.task_target or []]:
            finite_json(m, f"task {self.name}: task_map")
        return self


class UserActuator(Model):
    """One actuator of an MJCF robot by its name in the model; its bounds (``None``: the model's ``ctrlrange``)."""

    name: UserName
    low: float | None = Field(None, ge=-1e6, le=1e6)
    high: float | None = Field(None, ge=-1e6, le=1e6)


#: The model of ``{name: mjcf}`` with nothing else given: a pendulum on a hinge (0 hanging, pi upright), a motor.
DEFAULT_MJCF = """<mujoco model="pendulum">
  <option timestep="0.005" gravity="0 0 -9.81"/>
  <worldbody>
    <body name="pole" pos="0 0 1">
      <joint name="hinge" type="hinge" axis="0 1 0" damping="0.05"/>
      <geom name="rod" type="capsule" fromto="0 0 0 0 0 -0.5" size="0.02" mass="1"/>
      <site name="tip" pos="0 0 -0.5"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="motor" joint="hinge" ctrlrange="-2.5 2.5" ctrllimited="true"/>
  </actuator>
</mujoco>
"""


def _default_mjcf_tasks() -> list[UserTask]:
    return [UserTask(name="swingup", description="swing the pendulum up from hanging and hold it upright",
                     start=UserStart(std={"hinge": 0.1, "hinge_dot": 0.1}), target={"hinge": 3.141592653589793},
                     weights={"hinge": 1.0}, success=UserSuccess(radius=0.2, hold_s=0.5))]


def sha256_text(text: str) -> str:
    """The hex SHA-256 of ``text`` encoded as UTF-8 (what ``MjcfRobotConfig.sha256`` holds)."""
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


class MjcfRobotConfig(Model):
    """A robot given as an MJCF model file; see the module docstring. With nothing but ``name: mjcf`` it is the
    embedded pendulum (:data:`DEFAULT_MJCF`)."""

    name: Literal["mjcf"] = "mjcf"
    label: UserName | None = Field(None, description="what the lab calls this robot (default: the file's stem)")
    model: PathText | None = Field(None, description="the MJCF file as the spec names it (relative to the spec)")
    xml: str | None = Field(DEFAULT_MJCF, max_length=MAX_MJCF_CHARS,
                            description="the model's text: the loader reads robot.model into it")
    sha256: str | None = Field(None, max_length=64, pattern=r"^[0-9a-f]{64}$", description="SHA-256 of xml (UTF-8)")
    joints: list[UserName] = Field(default_factory=lambda: ["hinge"], min_length=1, max_length=MAX_DIM // 2)
    angles: list[UserName] = Field(default_factory=lambda: ["hinge"], max_length=MAX_DIM // 2,
                                   description="the joints whose positions are angles (errors wrap)")
    actuators: list[UserActuator] = Field(default_factory=lambda: [UserActuator(name="motor")], min_length=1,
                                          max_length=MAX_DIM)
    dt: float = Field(0.05, gt=0.001, le=1.0, description="control period, s")
    substeps: int = Field(10, ge=1, le=1000, description="physics steps per control period")
    noise_std: float = Field(0.0, ge=0, le=1.0, description="measurement noise std per state dim")
    tasks: list[UserTask] = Field(default_factory=_default_mjcf_tasks, min_length=1, max_length=MAX_USER_TASKS)

    @model_validator(mode="before")
    @classmethod
    def _hash(cls, data: Any) -> Any:
        if isinstance(data, dict) and data.get("model") is not None and "xml" not in data:
            data = {**data, "xml": None}  # a file not read yet (the loader reads it), never the default pendulum
        if isinstance(data, dict) and isinstance(data.get("xml"), str) and data.get("sha256") is None:
            data = {**data, "sha256": sha256_text(data["xml"])}
        return data

    @model_validator(mode="after")
    def _consistent(self) -> MjcfRobotConfig:
        if self.xml is None and self.model is None:
            raise ValueError("an mjcf robot needs its model: model (a file) or xml (its text)")
        if self.xml is not None:
            if self.sha256 is None:
                object.__setattr__(self, "sha256", sha256_text(self.xml))
            elif sha256_text(self.xml) != self.sha256:
                raise ValueError("xml does not match its sha256: the model was altered on the way")
        if len(set(self.joints)) != len(self.joints):
            raise ValueError(f"joints must be unique, got {self.joints}")
        if not set(self.angles) <= set(self.joints):
            raise ValueError(f"angles must be joints of the state; {sorted(set(self.angles) - set(self.joints))} "
                             f"are not in joints {self.joints}")
        return self

    @property
    def state_names(self) -> tuple[str, ...]:
        """The state: each joint's position, then each joint's velocity (``<joint>_dot``)."""
        return (*self.joints, *(f"{j}_dot" for j in self.joints))


def _default_gym_tasks() -> list[UserTask]:
    return [UserTask(name="swingup", description="swing the pendulum up and hold it upright (theta = 0)",
                     start="reset", target={"cos_theta": 1.0, "sin_theta": 0.0},
                     weights={"cos_theta": 1.0, "sin_theta": 1.0}, success=UserSuccess(radius=0.25, hold_s=1.0))]


class GymStateDim(Model):
    """One observation dimension of a Gymnasium environment: its name and whether it is an angle."""

    name: UserName
    angle: bool = False


class GymActionDim(Model):
    """One action dimension of a Gymnasium environment: its name and bounds."""

    name: UserName
    low: float = Field(ge=-1e6, le=1e6)
    high: float = Field(ge=-1e6, le=1e6)


#: What ``{name: gym}`` with no ``env_id`` is: Pendulum-v1's facts and swing-up task.
_PENDULUM: dict[str, Any] = {
    "states": [{"name": "cos_theta"}, {"name": "sin_theta"}, {"name": "theta_dot"}],
    "actions": [{"name": "torque", "low": -2.0, "high": 2.0}], "dt": 0.05, "frames": True,
    # Its reset: theta ~ U[-pi, pi] (cos and sin: mean 0, std 1/sqrt 2), theta_dot ~ U[-1, 1] (std 1/sqrt 3).
    "reset_start": {"std": {"cos_theta": 0.5**0.5, "sin_theta": 0.5**0.5, "theta_dot": (1 / 3) ** 0.5}},
}


class GymRobotConfig(Model):
    """A robot given as a registered Gymnasium environment with ``Box`` spaces; see the module docstring. With
    nothing but ``name: gym`` it is ``Pendulum-v1`` with its facts and a swing-up task; with another ``env_id``
    and no ``tasks`` its one task, ``task``, scores the environment's own reward from its own reset."""

    name: Literal["gym"] = "gym"
    env_id: EnvId = "Pendulum-v1"
    kwargs: dict[UserName, Any] = Field(default_factory=dict, max_length=64,
                                        description="keyword arguments of gymnasium.make (JSON values)")
    states: list[GymStateDim] | None = Field(
        None, max_length=MAX_DIM,
        description="one name per observation dimension (None: the loader reads obs_0 ... from the environment)")
    actions: list[GymActionDim] | None = Field(
        None, max_length=MAX_DIM,
        description="one name and bounds per action dimension (None: read from the environment's action space)")
    dt: float | None = Field(None, gt=0.0001, le=10.0,
                             description="seconds per control step (None: the env's step times repeat)")
    repeat: int = Field(1, ge=1, le=100, description="environment steps per control step: the action is held and "
                                                     "the rewards summed (frame skip, like MuJoCo's substeps)")
    reset_start: UserStart | None = Field(
        None, description="a Gaussian moment fit of the environment's reset by state name (None: the loader draws "
                          "256 seeded resets): where PILCO and GP-MPC start planning a start: reset task; the worker "
                          "always starts from the reset itself")
    noise_std: float = Field(0.0, ge=0, le=1.0, description="measurement noise std added to each observation")
    frames: bool | None = Field(
        None, description="Rerun shows the environment's rgb_array frames instead of MuJoCo geometry (None: the "
                          "loader sets it, true for an environment that is not MuJoCo's and draws frames)")
    tasks: list[UserTask] = Field(
        default_factory=lambda: [UserTask(name="task", start="reset", cost="reward")], min_length=1,
        max_length=MAX_USER_TASKS)

    @model_validator(mode="before")
    @classmethod
    def _pendulum(cls, data: Any) -> Any:
        if isinstance(data, dict) and "env_id" not in data:
            data = {**_PENDULUM, "tasks": _default_gym_tasks(), **{k: v for k, v in data.items() if v is not None}}
        return data

    @model_validator(mode="after")
    def _kwargs(self) -> GymRobotConfig:
        finite_json(self.kwargs, "kwargs", max_depth=4)
        if self.states is not None and len({s.name for s in self.states}) != len(self.states):
            raise ValueError("states: names must be unique")
        for a in self.actions or []:
            if not a.low < a.high:
                raise ValueError(f"action {a.name}: low {a.low} must be below high {a.high}")
        return self

    @property
    def complete(self) -> bool:
        """Whether the card's facts are all given (states, actions, dt), as the lab needs them."""
        return self.states is not None and self.actions is not None and self.dt is not None
