"""The robot interface every sim worker drives: physics (MuJoCo) plus a task, per control step.

A rollout (``workers.sim.rollout``) makes a :class:`Robot` from a job's robot and task configs,
calls :meth:`Robot.reset` with the trial's generator, then :meth:`Robot.step` once per control
period (which returns the reached observation, the step's cost and whether the trial is over), and
scores the whole trial with :meth:`Robot.success`. Following dm_control, the pieces stay apart:

* the *card* is the robot's facts as data (``robots/<name>/card.py``, :attr:`Robot.card`): names, bounds,
  tasks, costs; everything that does not simulate reads it instead of a robot;
* the *physics* is an MJCF model generated from the robot config (``robots/<name>/model.py``);
* the *task* (:class:`Task`) is pure NumPy over states: initial distribution, target, cost, success
  (``robots/<name>/task.py``);
* the *robot* (a :class:`Robot` subclass) maps states to and from MuJoCo's ``qpos``/``qvel`` and adds
  what is common here: action clipping, zero-order hold over ``substeps`` physics steps, measurement
  noise on the returned observation, and divergence detection.

Two optional task hooks serve tasks whose objective is progress rather than a target (the biped's
distance walked): :meth:`Task.step_cost` charges a control step from where it started to where it
ended (default: the state cost of the reached state), and :meth:`Task.terminal` ends a trial early
(default: never). Once a step reaches a terminal state, :attr:`Robot.terminated` is true and further
steps hold that state without simulating and cost nothing, so a rollout that keeps stepping and one
that stops at :attr:`Robot.terminated` report the same total cost. A robot whose card has a behaviour
descriptor logs what it needs after each simulated step (:meth:`Robot._after_step`) and computes it for the
trial at the end (:meth:`Robot.descriptor`), which the rollout puts into the trial's result.
"""

from __future__ import annotations

import abc
import math
from typing import Any, ClassVar

import mujoco
import numpy as np

from schemas.robots import RobotCard
from schemas.specs import TaskConfig

_BAD_WARNINGS = (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQPOS,
                 mujoco.mjtWarning.mjWARN_BADQVEL)


class SimulationDiverged(RuntimeError):
    """The physics became unstable (MuJoCo flagged a bad ``qacc``/``qpos``/``qvel``, or a non-finite
    state); the rollout turns this into a failed trial with the message as reason."""


class Task(abc.ABC):
    """What the robot should do: initial state distribution, target, cost and success.

    Args:
        config: The task config of the experiment.
        dt: Control period of the robot (s); the trial lasts ``round(duration_s / dt)`` steps.
    """

    def __init__(self, config: TaskConfig, dt: float) -> None:
        self.config = config
        self.name = config.name
        self.steps = config.steps(dt)

    @property
    @abc.abstractmethod
    def target(self) -> np.ndarray:
        """``(S,)`` target state of the task."""

    @abc.abstractmethod
    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        """Draw an ``(S,)`` initial state from the task's initial distribution."""

    @abc.abstractmethod
    def cost(self, state: np.ndarray) -> float:
        """Immediate cost of an ``(S,)`` state."""

    @abc.abstractmethod
    def success(self, history: np.ndarray) -> bool:
        """Success of a trial from its ``(T, S)`` reached states or its ``(T,)`` costs."""

    def step_cost(self, prev_state: np.ndarray, state: np.ndarray) -> float:
        """Cost of one control step that moved the robot from ``prev_state`` to ``state``.

        The default is the state cost :meth:`cost` of the reached state; tasks that reward progress
        override it. A trial's total cost is the sum of its step costs.
        """
        return self.cost(state)

    def terminal(self, state: np.ndarray) -> bool:
        """Whether reaching ``state`` ends the trial early (e.g. a fall). The default: never."""
        return False

    def violated(self, state: np.ndarray) -> bool:
        """Whether the true (physical, noise-free) ``state`` breaks a hard constraint of the task (the
        cart-pole's wall): the trial ends there as a violation. The default: the task has none."""
        return False

    @property
    def max_step_cost(self) -> float:
        """The largest cost one control step can have: what each step a violation cut off is charged, so
        that an aborted trial never costs less than one that ran to the end."""
        raise NotImplementedError(f"task {self.name!r} defines no maximum step cost")



class DistanceTask(Task):
    """A task scored by a distance ``d`` to a goal (pole tip, hand): PILCO's saturating cost
    ``1 - exp(-d^2 / (2 w^2))``, and success when ``d <= success_radius`` at each of the last
    ``success_steps`` control steps. Subclasses give :meth:`distances` and set ``width``,
    ``success_radius`` and ``success_steps``.
    """

    width: float
    success_radius: float
    success_steps: int

    @abc.abstractmethod
    def distances(self, states: np.ndarray) -> np.ndarray:
        """``(...)`` distance (m) to the goal for ``(..., S)`` states."""

    def costs(self, states: np.ndarray) -> np.ndarray:
        """Saturating cost of each of ``(..., S)`` states, in ``[0, 1)``."""
        d = self.distances(states)
        out: np.ndarray = 1.0 - np.exp(-(d**2) / (2.0 * self.width**2))
        return out

    def cost(self, state: np.ndarray) -> float:
        """Saturating cost of one ``(S,)`` state."""
        return float(self.costs(np.asarray(state, dtype=np.float64)))

    @property
    def max_step_cost(self) -> float:
        """The saturating cost is below 1 everywhere."""
        return 1.0

    @property
    def success_cost(self) -> float:
        """Cost at the success radius: a state is within it exactly when its cost is at most this."""
        return float(1.0 - math.exp(-(self.success_radius**2) / (2.0 * self.width**2)))

    def success(self, history: np.ndarray) -> bool:
        """Whether the distance stayed within ``success_radius`` over the last ``success_steps`` steps.

        Args:
            history: ``(T, S)`` reached states or ``(T,)`` per-step costs, in time order (the cost is
                monotone in the distance, so both forms agree).

        Returns:
            ``False`` when the history is shorter than the success window.
        """
        h = np.asarray(history, dtype=np.float64)
        n = self.success_steps
        if h.ndim == 2:
            return h.shape[0] >= n and bool(np.all(self.distances(h[-n:]) <= self.success_radius))
        if h.ndim == 1:
            # A tiny slack keeps the equivalence with the distance test despite rounding in exp().
            return h.shape[0] >= n and bool(np.all(h[-n:] <= self.success_cost + 1e-12))
        raise ValueError(f"history must be (T, S) states or (T,) costs, got shape {h.shape}")


class Robot(abc.ABC):
    """A simulated robot executing one task, stepped at its control period.

    Subclasses set :attr:`name` and :attr:`config_type` and implement :meth:`make_card`, :meth:`_build_model`,
    :meth:`_make_task`, :meth:`_read_state` and :meth:`_write_state`; everything else is shared (the names,
    tasks and angles come from the card).

    Args:
        config: The robot's config model (e.g. :class:`schemas.specs.CartPoleConfig`); it must
            provide ``dt``, ``substeps`` and ``noise_std``.
        task_config: The task to run; must be one of :attr:`tasks`.

    Attributes:
        config: The robot config.
        task: The :class:`Task` instance.
        model: The compiled ``mujoco.MjModel``.
        data: The ``mujoco.MjData`` (current physical state; for geometry streaming).
    """

    #: Registry name, equal to the config's ``name``.
    name: ClassVar[str]
    #: The pydantic config model of this robot.
    config_type: ClassVar[type[Any]]
    # The four below are set on the class from the card of the default config, and again on each instance from the
    # card of its own config (the same for a built-in robot; a lab's own robot's, robots.user, are its config's).
    #: Task names this robot supports (from the card).
    tasks: tuple[str, ...]
    #: One name per state dimension (from the card).
    state_names: tuple[str, ...]
    #: One name per action dimension (from the card).
    action_names: tuple[str, ...]
    #: State dimensions that are angles (errors on them wrap to ``(-pi, pi]``; from the card).
    angle_indices: tuple[int, ...]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if not getattr(cls.make_card, "__isabstractmethod__", False):
            facts = cls.make_card(cls.config_type())
            cls.tasks, cls.state_names, cls.action_names, cls.angle_indices = (
                facts.task_names, facts.state_names, facts.action_names, facts.angle_indices)

    def __init__(self, config: Any, task_config: TaskConfig) -> None:
        #: The card of this robot's config (its facts as data: layout, bounds, tasks, costs, walls).
        self.card: RobotCard = self.make_card(config)
        card = self.card
        self.tasks, self.state_names, self.action_names, self.angle_indices = (
            card.task_names, card.state_names, card.action_names, card.angle_indices)
        if task_config.name not in self.tasks:
            raise ValueError(f"task {task_config.name!r} is not available on {self.name}; "
                             f"expected one of {self.tasks}")
        self.config = config
        self.task_config = task_config
        self.model = self._build_model()
        self.data = mujoco.MjData(self.model)
        self.task = self._make_task(task_config)
        #: ``(U,)`` the ``data.ctrl`` slot of each action (the card's order; other actuators stay 0).
        self._ctrl = self._actuator_ids()
        # The card's bounds (the built-in robots': their models' ctrlrange; a user's may be tighter).
        self._low = np.array(card.action_low, dtype=np.float64)
        self._high = np.array(card.action_high, dtype=np.float64)
        if len(self._ctrl) != len(self.action_names):
            raise AssertionError(f"{self.name}: the model drives {len(self._ctrl)} actuators, its facts name "
                                 f"{len(self.action_names)} actions")
        self._rng: np.random.Generator | None = None
        self._last_obs: np.ndarray | None = None
        #: Whether the latest step reached a terminal state of the task (the trial is over).
        self.terminated = False
        #: Whether the latest step broke a hard constraint of the task (then also terminated).
        self.violated = False

    # ------------------------------------------------------------------------------ to implement

    @staticmethod
    @abc.abstractmethod
    def make_card(config: Any) -> RobotCard:
        """The card of ``config`` (the robot's ``card.py``): the one place its facts are written down."""

    @abc.abstractmethod
    def _build_model(self) -> mujoco.MjModel:
        """Compile the MuJoCo model from :attr:`config`."""

    @abc.abstractmethod
    def _make_task(self, task_config: TaskConfig) -> Task:
        """Build the task object for this robot's geometry."""

    @abc.abstractmethod
    def _read_state(self) -> np.ndarray:
        """The ``(S,)`` state from :attr:`data`."""

    @abc.abstractmethod
    def _write_state(self, state: np.ndarray) -> None:
        """Set :attr:`data` to the ``(S,)`` state (``qpos``/``qvel``), without forward kinematics."""

    def _actuator_ids(self) -> np.ndarray:
        """``(U,)`` the actuator of each action, in the card's order. The default: every actuator, in order."""
        return np.arange(self.model.nu)

    # ---------------------------------------------------------------------------------- geometry

    @property
    def state_dim(self) -> int:
        """Number of state dimensions ``S``."""
        return len(self.state_names)

    @property
    def action_dim(self) -> int:
        """Number of action dimensions ``U``."""
        return len(self._ctrl)

    @property
    def action_low(self) -> np.ndarray:
        """``(U,)`` lower action bounds (the card's; the built-in robots': the actuators' ``ctrlrange``)."""
        return self._low.copy()

    @property
    def action_high(self) -> np.ndarray:
        """``(U,)`` upper action bounds."""
        return self._high.copy()

    @property
    def dt(self) -> float:
        """Control period (s)."""
        return float(self.config.dt)

    @property
    def substeps(self) -> int:
        """Physics steps per control period."""
        return int(self.config.substeps)

    @property
    def noise_std(self) -> float:
        """Std of the Gaussian measurement noise added to every observed state dimension."""
        return float(self.config.noise_std)

    @property
    def steps(self) -> int:
        """Control steps of one trial: ``round(task.duration_s / dt)``."""
        return self.task.steps

    @property
    def target(self) -> np.ndarray:
        """``(S,)`` target state of the task."""
        return self.task.target

    @property
    def state(self) -> np.ndarray:
        """``(S,)`` true (noise-free) physical state."""
        return self._read_state()

    # -------------------------------------------------------------------------------- simulation

    def reset(self, rng: np.random.Generator) -> np.ndarray:
        """Start a trial: draw the initial state from the task and place the robot there.

        Args:
            rng: The trial's generator; it is kept for the measurement noise of later steps.

        Returns:
            ``(S,)`` observation of the initial state (with measurement noise when ``noise_std > 0``).
        """
        self._rng = rng
        mujoco.mj_resetData(self.model, self.data)
        self._write_state(self.task.initial_state(rng))
        mujoco.mj_forward(self.model, self.data)
        self.terminated = self.violated = False
        self._last_obs = self._observe()
        return self._last_obs

    def set_state(self, state: np.ndarray) -> None:
        """Place the robot at an exact ``(S,)`` state (tests, replays); time is left unchanged.

        The trial is no longer terminated, and the next step's cost is charged from this state.
        """
        self._write_state(np.asarray(state, dtype=np.float64))
        mujoco.mj_forward(self.model, self.data)
        self.terminated = self.violated = False
        self._last_obs = self._read_state()

    def clip_action(self, action: np.ndarray) -> np.ndarray:
        """``(U,)`` action clipped to ``[action_low, action_high]``."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (self.action_dim,):
            raise ValueError(f"action must have {self.action_dim} entries, got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a.tolist()}")
        return np.clip(a, self._low, self._high)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        """Apply an action for one control period (zero-order hold over :attr:`substeps` steps).

        After a step that reached a terminal state, steps simulate nothing: the robot holds that
        state, the observation is of it and the step costs nothing.

        Args:
            action: ``(U,)`` finite action; it is clipped to the bounds first.

        Returns:
            ``(observation, cost, terminated)``: the ``(S,)`` observation of the reached state, the
            step's cost (the task's :meth:`Task.step_cost` from the previous observation to this one)
            and whether this state ends the trial (also kept as :attr:`terminated`; a broken hard
            constraint also sets :attr:`violated`).

        Raises:
            RuntimeError: if :meth:`reset` was not called.
            ValueError: if the action has the wrong shape or is not finite.
            SimulationDiverged: if the physics became unstable.
        """
        if self._rng is None:
            raise RuntimeError("call reset(rng) before step()")
        ctrl = self.clip_action(action)
        if self.terminated:
            self._last_obs = self._observe()
            return self._last_obs, 0.0, True
        self.data.ctrl[self._ctrl] = ctrl
        before = [int(self.data.warning[w].number) for w in _BAD_WARNINGS]
        for _ in range(self.substeps):
            mujoco.mj_step(self.model, self.data)
        # mj_step leaves positions of bodies/sites from before its last update: refresh them so that
        # ``data`` (geometry streaming, cameras) agrees with the returned state.
        mujoco.mj_forward(self.model, self.data)
        after = [int(self.data.warning[w].number) for w in _BAD_WARNINGS]
        if after != before:
            raise SimulationDiverged(f"MuJoCo reported an unstable simulation at t = {self.data.time:.3f} s")
        self._after_step()
        state = self._read_state()
        if not np.all(np.isfinite(state)):
            raise SimulationDiverged(f"non-finite state {state.tolist()} at t = {self.data.time:.3f} s")
        obs = self._observe(state)
        prev = self._last_obs if self._last_obs is not None else obs
        cost = float(self.task.step_cost(prev, obs))
        self.violated = self.task.violated(state)
        self.terminated = self.violated or self.task.terminal(obs)
        self._last_obs = obs
        return obs, cost, self.terminated

    @property
    def end_reason(self) -> str | None:
        """What ended the trial early, as ``TrialResult.ended`` says it: ``"terminated"`` after a terminal state
        (a Gymnasium robot also says ``"truncated"``), ``None`` while it runs or after a violation."""
        return "terminated" if self.terminated and not self.violated else None

    def _after_step(self) -> None:
        """Called after each simulated control step, with :attr:`data` at the reached state: a robot that
        reports a behaviour descriptor logs what it needs here (the biped: its foot contacts). Default: nothing."""
        return None

    def descriptor(self) -> list[float] | None:
        """The behaviour descriptor of the trial since :meth:`reset` (names and box: the card's ``descriptor``),
        or ``None``: the robot has none (the default) or nothing was simulated yet."""
        return None

    def frame(self) -> np.ndarray | None:
        """A ``(H, W, 3)`` ``uint8`` picture of the robot now, for a robot whose model has no geometry to stream
        (a Gymnasium environment's ``rgb_array`` frame); ``None`` (the default): its geometry is streamed."""
        return None

    def _observe(self, state: np.ndarray | None = None) -> np.ndarray:
        s = self._read_state() if state is None else state
        if self.noise_std > 0.0:
            assert self._rng is not None
            s = s + self.noise_std * self._rng.standard_normal(s.shape)
        return s

    # ---------------------------------------------------------------------------------- the task

    def cost(self, state: np.ndarray) -> float:
        """The task's state cost :meth:`Task.cost` of an ``(S,)`` state (a step's cost, which for
        progress tasks depends on where the step started, is what :meth:`step` returns)."""
        return self.task.cost(state)

    def success(self, history: np.ndarray) -> bool:
        """Task success from ``(T, S)`` reached states or ``(T,)`` costs (see :meth:`Task.success`)."""
        return self.task.success(history)
