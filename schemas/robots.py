"""The robots of the lab as the contract knows them: their configs and the type of a robot card.

A robot's *config* (:class:`CartPoleConfig`, :class:`ArmConfig`, :class:`BipedConfig`, or for a lab's own
robot :class:`CustomRobotConfig`) is what a spec sets and a rollout job carries. A robot's *card*
(:class:`RobotCard`) is its facts as data, built from a config by the robot's own ``robots/<name>/card.py``
and looked up through :mod:`robots.cards`: the named state and action layout (which dimensions are
angles, the action bounds), the control period, per task the start distribution, the success test and
the cost as data (PILCO's ``lossSat``: target, weights and the linear maps before and after the trig
features), the linear state constraints a task may set (the cart-pole's wall), the policy layouts the
robot supports and display hints. Everything here is plain data, so a card can be written in YAML and
shipped on the wire; the spec validator, the strategies, the cost builders, the wall guard, the
blueprint and the launcher all read it instead of building a simulator.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import ConfigDict, Discriminator, Field, Tag, model_validator

from schemas.base import MAX_DIM, MAX_NAME, MAX_TEXT, Indices, Matrix, Model, Vector, finite_json
from schemas.biped import BIPED_JOINTS as BIPED_JOINTS  # the biped's config lives in its own module
from schemas.biped import BIPED_SIDES as BIPED_SIDES
from schemas.biped import HIP_LOCK_RANGE as HIP_LOCK_RANGE
from schemas.biped import KNEE_LOCK_RANGE as KNEE_LOCK_RANGE
from schemas.biped import MAX_STRENGTH as MAX_STRENGTH
from schemas.biped import BipedConfig as BipedConfig
from schemas.gpmpc import StateConstraint
from schemas.user_robots import GymRobotConfig as GymRobotConfig
from schemas.user_robots import MjcfRobotConfig as MjcfRobotConfig


class CartPoleConfig(Model):
    """PILCO benchmark cart-pole (Deisenroth & Rasmussen 2011). State ``[x, x_dot, theta, theta_dot]``
    with ``theta = 0`` hanging down and ``theta = pi`` upright; action: horizontal force on the cart."""

    name: Literal["cartpole"] = "cartpole"
    cart_mass: float = Field(0.5, gt=0, le=100, description="kg")
    pole_mass: float = Field(0.5, gt=0, le=100, description="kg, uniform rod")
    pole_length: float = Field(0.6, gt=0.05, le=10, description="m, full rod length")
    friction: float = Field(0.1, ge=0, le=100, description="cart friction, N/(m/s)")
    max_force: float = Field(10.0, gt=0, le=1000, description="N, |u| bound")
    dt: float = Field(0.1, gt=0.001, le=1.0, description="control period, s")
    substeps: int = Field(10, ge=1, le=1000, description="physics steps per control step")
    noise_std: float = Field(0.0, ge=0, le=1.0, description="measurement noise std per state dim")


class ArmConfig(Model):
    """Planar two-link arm, torque-controlled shoulder and elbow, in the horizontal plane (no gravity).
    State ``[q1, q2, q1_dot, q2_dot]``; the reach target is given in the shoulder frame."""

    name: Literal["arm"] = "arm"
    link_lengths: tuple[float, float] = (0.5, 0.5)
    link_masses: tuple[float, float] = (1.0, 1.0)
    damping: float = Field(0.05, ge=0, le=100, description="joint damping, N m s/rad")
    max_torque: float = Field(2.0, gt=0, le=1000, description="N m, |tau| bound per joint")
    joint_limit: float = Field(2.8, gt=0, le=3.14, description="elbow limit |q2|, rad")
    target: tuple[float, float] = Field((0.6, 0.4), description="end-effector target (x, y), m")
    dt: float = Field(0.05, gt=0.001, le=1.0, description="control period, s")
    substeps: int = Field(10, ge=1, le=1000)
    noise_std: float = Field(0.0, ge=0, le=1.0)

    @model_validator(mode="after")
    def _reachable(self) -> ArmConfig:
        reach = sum(self.link_lengths)
        if any(v <= 0 for v in (*self.link_lengths, *self.link_masses)):
            raise ValueError("link_lengths and link_masses must be > 0")
        r = math.hypot(*self.target)
        if r > reach:
            raise ValueError(f"target {self.target} is out of reach (links sum to {reach:g} m)")
        l1, l2 = self.link_lengths
        if r < abs(l1 - l2):
            raise ValueError(f"target {self.target} is too close to the shoulder: the hand cannot come nearer "
                             f"than |l1 - l2| = {abs(l1 - l2):g} m")
        elbow = math.acos(min(1.0, max(-1.0, (r * r - l1 * l1 - l2 * l2) / (2.0 * l1 * l2))))
        if elbow > self.joint_limit:
            raise ValueError(f"target {self.target} needs an elbow angle of {elbow:.3f} rad, beyond joint_limit "
                             f"{self.joint_limit:g} rad")
        return self


#: The robots whose configs the contract knows by name (the three built in, a lab's MJCF file, a Gymnasium
#: environment: :mod:`schemas.user_robots`); any other name is a :class:`CustomRobotConfig` (a plug-in's robot).
BUILTIN_ROBOTS = ("cartpole", "arm", "biped", "mjcf", "gym")


class CustomRobotConfig(Model):
    """A robot the contract does not know by name (a lab's own robot, a test's toy): its name and its parameters
    as extra fields (finite numbers or lists of them; at most ``MAX_DIM`` parameters of at most ``MAX_DIM``
    numbers each, names of at most ``MAX_NAME`` characters), none filled in here. The robot's card
    (:mod:`robots.cards`) validates them with the robot's own config model, which has the defaults (and the
    control period)."""

    model_config = ConfigDict(extra="allow", validate_assignment=True, protected_namespaces=(), allow_inf_nan=False)

    name: str = Field(min_length=1, max_length=64, pattern=r"^[a-z][a-z0-9_]*$")

    @model_validator(mode="after")
    def _numbers(self) -> CustomRobotConfig:
        if self.name in BUILTIN_ROBOTS:
            raise ValueError(f"{self.name} is a built-in robot; its config has fixed fields")
        extra = self.model_extra or {}
        if len(extra) > MAX_DIM:
            raise ValueError(f"a custom robot has at most {MAX_DIM} parameters, got {len(extra)}")
        for key, value in extra.items():
            if len(key) > MAX_NAME:
                raise ValueError(f"parameter names have at most {MAX_NAME} characters, got {len(key)}")
            items = value if isinstance(value, list) else [value]
            if len(items) > MAX_DIM:
                raise ValueError(f"parameter {key!r} holds at most {MAX_DIM} numbers, got {len(items)}")
            if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in items):
                raise ValueError(f"parameter {key!r} must be a number or a list of numbers, got {value!r}")
            finite_json(value, key)
        return self


def _robot_tag(value: Any) -> str:
    name = value.get("name") if isinstance(value, dict) else getattr(value, "name", None)
    return name if name in BUILTIN_ROBOTS else "custom"


#: A robot config in a spec or a job: one of the built-in robots by ``name``, else a custom robot.
RobotConfig = Annotated[
    Annotated[CartPoleConfig, Tag("cartpole")] | Annotated[ArmConfig, Tag("arm")]
    | Annotated[BipedConfig, Tag("biped")] | Annotated[MjcfRobotConfig, Tag("mjcf")]
    | Annotated[GymRobotConfig, Tag("gym")] | Annotated[CustomRobotConfig, Tag("custom")],
    Discriminator(_robot_tag),
]


# ----------------------------------------------------------------------------------------- the card

Name = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z][A-Za-z0-9_]*$")]


class StateDim(Model):
    """One state dimension: its name and whether it is an angle (errors wrap to ``(-pi, pi]``, trig features)."""

    name: Name
    angle: bool = False


class ActionDim(Model):
    """One action (actuator): its name and bounds."""

    name: Name
    low: float
    high: float

    @model_validator(mode="after")
    def _ordered(self) -> ActionDim:
        if not self.low < self.high:
            raise ValueError(f"action {self.name}: low {self.low} must be below high {self.high}")
        return self


class StartDistribution(Model):
    """A diagonal Gaussian start ``N(mean, diag(std^2))``, by state name (a name left out: 0)."""

    mean: dict[Name, float] = Field(default_factory=dict, max_length=MAX_DIM)
    std: dict[Name, float] = Field(default_factory=dict, max_length=MAX_DIM)


class SaturatingCostCard(Model):
    """PILCO's saturating cost as data (pilco-matlab's ``lossSat`` after its maps)::

        r = T x                       # state_map (R x S), the identity when None
        z = [r, sin r_a, cos r_a]     # for each a in angles (indices into r), sin then cos, appended
        y = A z                       # task_map (K x (R + 2 len(angles)))
        c = 1 - exp(-(y - target)^T W (y - target) / (2 width^2))

    ``W`` is ``weights`` (the identity when None); ``width`` is the spec's ``task.cost_width``.
    """

    state_map: Matrix | None = None
    angles: Indices = Field(default_factory=list)
    task_map: Matrix
    target: Vector
    weights: Matrix | None = None


class DistanceSuccess(Model):
    """Success when the task-space distance ``|y - target|`` stays within ``radius`` at each of the last
    ``steps`` control steps."""

    kind: Literal["distance"] = "distance"
    radius: float = Field(gt=0)
    steps: int = Field(ge=1)


class ProgressSuccess(Model):
    """Success when the trial did not end early (a fall) and ``state`` grew by at least ``distance``."""

    kind: Literal["progress"] = "progress"
    state: Name
    distance: float = Field(gt=0)


class ReturnSuccess(Model):
    """Success when the trial's return (its negated total cost: a Gymnasium environment's summed reward) is at
    least ``above``."""

    kind: Literal["return"] = "return"
    above: float = Field(ge=-1e12, le=1e12)


SuccessTest = Annotated[DistanceSuccess | ProgressSuccess | ReturnSuccess, Field(discriminator="kind")]


class TaskCard(Model):
    """One task of a robot: its start, its success test and its cost (``None``: the model-based methods
    cannot plan it, the task scores trials itself)."""

    name: Name
    description: str = Field("", max_length=MAX_TEXT)
    start: StartDistribution | None = None
    success: SuccessTest
    cost: SaturatingCostCard | None = None
    constraints: list[StateConstraint] = Field(
        default_factory=list, max_length=64,
        description="linear state constraints of the task (coeffs in state order): a trial that breaks one ends "
                    "there as a violation; GP-MPC plans under them")


class WallCard(Model):
    """A wall a task may set on the track (the cart-pole's ``task.wall_x``): the position state it bounds, the
    rate towards it, and what a backup controller may assume to keep off it (``decel`` m/s^2, ``force``)."""

    task_field: Literal["wall_x"] = "wall_x"
    state: Name
    rate: Name
    decel: float = Field(gt=0)
    force: float = Field(gt=0)


class PolicyCard(Model):
    """A parameter-vector policy the robot supports: ``linear`` (an ``U x S`` gain matrix, row-major) or a named
    controller (``gait``) with its parameter names and search box."""

    kind: Literal["linear", "gait"]
    params: list[Name] = Field(default_factory=list, max_length=MAX_DIM,
                               description="named controller: one name per parameter")
    bounds: list[tuple[float, float]] = Field(default_factory=list, max_length=MAX_DIM,
                                              description="named controller: search box")


class DisplayHints(Model):
    """How the robot is shown: the state dimensions plotted (all when empty), their y ranges, the body the 3-D
    camera follows (``None``: a fixed camera), the eye position relative to the look target and that target;
    ``frames``: the robot is drawn as pictures of it (a Gymnasium environment's ``rgb_array`` frames) instead of
    its MuJoCo geometry."""

    plotted: list[Name] = Field(default_factory=list, max_length=MAX_DIM)
    ranges: dict[Name, tuple[float, float]] = Field(default_factory=dict, max_length=MAX_DIM)
    track: str | None = Field(None, max_length=MAX_NAME)
    eye: tuple[float, float, float] = (0.0, -3.0, 1.0)
    target: tuple[float, float, float] = (0.0, 0.0, 0.3)
    frames: bool = False


#: Most dimensions of a behaviour descriptor (:class:`DescriptorCard`, ``TrialResult.descriptor``).
MAX_DESCRIPTOR_DIMS = 16


class DescriptorCard(Model):
    """A robot's behaviour descriptor (quality diversity, damage recovery): what the sim worker computes from each
    trial (``TrialResult.descriptor``), one value per name in this order, each within ``[low, high]``: the box the
    behaviour map tiles."""

    names: list[Name] = Field(min_length=1, max_length=MAX_DESCRIPTOR_DIMS)
    low: list[float] = Field(min_length=1, max_length=MAX_DESCRIPTOR_DIMS)
    high: list[float] = Field(min_length=1, max_length=MAX_DESCRIPTOR_DIMS)

    @model_validator(mode="after")
    def _box(self) -> DescriptorCard:
        if not len(self.names) == len(self.low) == len(self.high):
            raise ValueError(f"descriptor: one low and one high bound per name, got {len(self.names)} names, "
                             f"{len(self.low)} lows and {len(self.high)} highs")
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"descriptor names must be unique, got {self.names}")
        if not all(lo < hi for lo, hi in zip(self.low, self.high, strict=True)):
            raise ValueError(f"descriptor: each low must be below its high, got {self.low} and {self.high}")
        return self


class RobotCard(Model):
    """What the lab knows about a robot (of one config) without simulating it; see the module docstring."""

    name: Name
    states: list[StateDim] = Field(min_length=1, max_length=MAX_DIM)
    actions: list[ActionDim] = Field(min_length=1, max_length=MAX_DIM)
    dt: float = Field(gt=0, description="control period, s")
    noise_std: float = Field(0.0, ge=0, description="measurement noise std per state dim")
    tasks: list[TaskCard] = Field(min_length=1, max_length=MAX_DIM)
    walls: list[WallCard] = Field(default_factory=list, max_length=MAX_DIM)
    policies: list[PolicyCard] = Field(default_factory=lambda: [PolicyCard(kind="linear")], max_length=MAX_DIM)
    display: DisplayHints = Field(default_factory=DisplayHints)
    descriptor: DescriptorCard | None = Field(None, description="the behaviour descriptor its trials report, if any")

    @model_validator(mode="after")
    def _consistent(self) -> RobotCard:
        names = self.state_names
        for what, seen in (("state", names), ("action", self.action_names),
                           ("task", tuple(t.name for t in self.tasks))):
            if len(set(seen)) != len(seen):
                raise ValueError(f"{what} names must be unique, got {list(seen)}")
        known = set(names)
        for t in self.tasks:
            if t.start is not None and not set(t.start.mean) | set(t.start.std) <= known:
                raise ValueError(f"task {t.name}: the start names unknown states "
                                 f"{sorted(set(t.start.mean) | set(t.start.std) - known)}")
            if t.cost is not None:
                _check_cost(t.name, t.cost, len(names))
            if isinstance(t.success, ProgressSuccess) and t.success.state not in known:
                raise ValueError(f"task {t.name}: success names unknown state {t.success.state!r}")
            for i, c in enumerate(t.constraints):
                if len(c.coeffs) != len(names):
                    raise ValueError(f"task {t.name}: constraints[{i}] has {len(c.coeffs)} coefficients; the state "
                                     f"has {len(names)}")
        for w in self.walls:
            if not {w.state, w.rate} <= known:
                raise ValueError(f"wall {w.task_field}: unknown states {sorted({w.state, w.rate} - known)}")
        for p in self.policies:
            if len(p.params) != len(p.bounds) or (p.kind == "gait") != bool(p.params):
                raise ValueError(f"policy {p.kind}: a named controller needs one bound per parameter name, "
                                 "a linear one neither")
        if not set(self.display.plotted) | set(self.display.ranges) <= known:
            raise ValueError("display: plotted and ranges must name states")
        return self

    @property
    def state_names(self) -> tuple[str, ...]:
        """One name per state dimension, in state order."""
        return tuple(s.name for s in self.states)

    @property
    def action_names(self) -> tuple[str, ...]:
        """One name per action, in action order."""
        return tuple(a.name for a in self.actions)

    @property
    def angle_indices(self) -> tuple[int, ...]:
        """State dimensions that are angles."""
        return tuple(i for i, s in enumerate(self.states) if s.angle)

    @property
    def state_dim(self) -> int:
        """Number of state dimensions ``S``."""
        return len(self.states)

    @property
    def action_dim(self) -> int:
        """Number of actions ``U``."""
        return len(self.actions)

    @property
    def action_low(self) -> tuple[float, ...]:
        """``(U,)`` lower action bounds."""
        return tuple(a.low for a in self.actions)

    @property
    def action_high(self) -> tuple[float, ...]:
        """``(U,)`` upper action bounds."""
        return tuple(a.high for a in self.actions)

    @property
    def task_names(self) -> tuple[str, ...]:
        """The tasks the robot supports, in card order."""
        return tuple(t.name for t in self.tasks)

    def index(self, state: str) -> int:
        """Position of the state dimension named ``state`` (dm_control's named indexing).

        Raises:
            KeyError: naming the robot's states.
        """
        try:
            return self.state_names.index(state)
        except ValueError:
            raise KeyError(f"{self.name} has no state {state!r}; its states are {self.state_names}") from None

    def task(self, name: str) -> TaskCard:
        """The card of task ``name``.

        Raises:
            KeyError: naming the robot's tasks.
        """
        for t in self.tasks:
            if t.name == name:
                return t
        raise KeyError(f"task {name!r} is not available on {self.name}; expected one of {self.task_names}")

    def policy(self, kind: str) -> PolicyCard | None:
        """The robot's policy layout of ``kind``, or ``None`` when it supports none."""
        return next((p for p in self.policies if p.kind == kind), None)

    def wall(self, field: str = "wall_x") -> WallCard | None:
        """The wall the task field ``field`` sets, or ``None`` when the robot has no such wall."""
        return next((w for w in self.walls if w.task_field == field), None)

    def start_vectors(self, task: str) -> tuple[list[float], list[float]] | None:
        """``(mean, std)`` of task ``task``'s start as state-ordered lists, or ``None`` when it has no Gaussian one."""
        start = self.task(task).start
        if start is None:
            return None
        return ([start.mean.get(n, 0.0) for n in self.state_names], [start.std.get(n, 0.0) for n in self.state_names])


def _check_cost(task: str, cost: SaturatingCostCard, state_dim: int) -> None:
    """Refuse a cost whose maps, target and weights do not fit together and the state."""
    rows = state_dim
    if cost.state_map is not None:
        if not cost.state_map or any(len(r) != state_dim for r in cost.state_map):
            raise ValueError(f"task {task}: cost.state_map must be R x {state_dim}")
        rows = len(cost.state_map)
    if any(not 0 <= a < rows for a in cost.angles) or len(set(cost.angles)) != len(cost.angles):
        raise ValueError(f"task {task}: cost.angles must be distinct indices below {rows}")
    width = rows + 2 * len(cost.angles)
    k = len(cost.target)
    if len(cost.task_map) != k or any(len(r) != width for r in cost.task_map):
        raise ValueError(f"task {task}: cost.task_map must be {k} x {width} (one row per target entry)")
    if cost.weights is not None and (len(cost.weights) != k or any(len(r) != k for r in cost.weights)):
        raise ValueError(f"task {task}: cost.weights must be {k} x {k}")
    if not all(math.isfinite(v) for r in cost.task_map for v in r):
        raise ValueError(f"task {task}: cost.task_map must be finite")
