"""The robot interface every sim worker drives: physics (MuJoCo) plus a task, per control step.

A rollout (``workers.sim.rollout``) makes a :class:`Robot` from a job's robot and task configs,
calls :meth:`Robot.reset` with the trial's generator, then :meth:`Robot.step` once per control
period, scoring each reached state with :meth:`Robot.cost` and the whole trial with
:meth:`Robot.success`. Following dm_control, the pieces stay apart:

* the *physics* is an MJCF model generated from the robot config (``robots/<name>/model.py``);
* the *task* (:class:`Task`) is pure NumPy over states: initial distribution, target, cost, success
  (``robots/<name>/task.py``);
* the *robot* (a :class:`Robot` subclass) maps states to and from MuJoCo's ``qpos``/``qvel`` and adds
  what is common here: action clipping, zero-order hold over ``substeps`` physics steps, measurement
  noise on the returned observation, and divergence detection.
"""

from __future__ import annotations

import abc
from typing import Any, ClassVar

import mujoco
import numpy as np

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
        self.steps = round(config.duration_s / dt)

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


class Robot(abc.ABC):
    """A simulated robot executing one task, stepped at its control period.

    Subclasses set the class attributes and implement :meth:`_build_model`, :meth:`_make_task`,
    :meth:`_read_state` and :meth:`_write_state`; everything else is shared.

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
    #: The pydantic config model of this robot (its defaults give a valid robot).
    config_type: ClassVar[type[Any]]
    #: Task names this robot supports.
    tasks: ClassVar[tuple[str, ...]]
    #: One name per state dimension.
    state_names: ClassVar[tuple[str, ...]]
    #: One name per action dimension.
    action_names: ClassVar[tuple[str, ...]]
    #: State dimensions that are angles (errors on them wrap to ``(-pi, pi]``).
    angle_indices: ClassVar[tuple[int, ...]]

    def __init__(self, config: Any, task_config: TaskConfig) -> None:
        if task_config.name not in self.tasks:
            raise ValueError(f"task {task_config.name!r} is not available on {self.name}; "
                             f"expected one of {self.tasks}")
        self.config = config
        self.task_config = task_config
        self.model = self._build_model()
        self.data = mujoco.MjData(self.model)
        self.task = self._make_task(task_config)
        low, high = self.model.actuator_ctrlrange[:, 0], self.model.actuator_ctrlrange[:, 1]
        self._low = np.array(low, dtype=np.float64)
        self._high = np.array(high, dtype=np.float64)
        self._rng: np.random.Generator | None = None

    # ------------------------------------------------------------------------------ to implement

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

    # ---------------------------------------------------------------------------------- geometry

    @property
    def state_dim(self) -> int:
        """Number of state dimensions ``S``."""
        return len(self.state_names)

    @property
    def action_dim(self) -> int:
        """Number of action dimensions ``U``."""
        return int(self.model.nu)

    @property
    def action_low(self) -> np.ndarray:
        """``(U,)`` lower action bounds (the actuators' ``ctrlrange``)."""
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
        return self._observe()

    def set_state(self, state: np.ndarray) -> None:
        """Place the robot at an exact ``(S,)`` state (tests, replays); time is left unchanged."""
        self._write_state(np.asarray(state, dtype=np.float64))
        mujoco.mj_forward(self.model, self.data)

    def clip_action(self, action: np.ndarray) -> np.ndarray:
        """``(U,)`` action clipped to ``[action_low, action_high]``."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (self.action_dim,):
            raise ValueError(f"action must have {self.action_dim} entries, got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a.tolist()}")
        return np.clip(a, self._low, self._high)

    def step(self, action: np.ndarray) -> np.ndarray:
        """Apply an action for one control period (zero-order hold over :attr:`substeps` steps).

        Args:
            action: ``(U,)`` finite action; it is clipped to the bounds first.

        Returns:
            ``(S,)`` observation of the reached state.

        Raises:
            RuntimeError: if :meth:`reset` was not called.
            ValueError: if the action has the wrong shape or is not finite.
            SimulationDiverged: if the physics became unstable.
        """
        if self._rng is None:
            raise RuntimeError("call reset(rng) before step()")
        self.data.ctrl[:] = self.clip_action(action)
        before = [int(self.data.warning[w].number) for w in _BAD_WARNINGS]
        for _ in range(self.substeps):
            mujoco.mj_step(self.model, self.data)
        # mj_step leaves positions of bodies/sites from before its last update: refresh them so that
        # ``data`` (geometry streaming, cameras) agrees with the returned state.
        mujoco.mj_forward(self.model, self.data)
        after = [int(self.data.warning[w].number) for w in _BAD_WARNINGS]
        if after != before:
            raise SimulationDiverged(f"MuJoCo reported an unstable simulation at t = {self.data.time:.3f} s")
        state = self._read_state()
        if not np.all(np.isfinite(state)):
            raise SimulationDiverged(f"non-finite state {state.tolist()} at t = {self.data.time:.3f} s")
        return self._observe(state)

    def _observe(self, state: np.ndarray | None = None) -> np.ndarray:
        s = self._read_state() if state is None else state
        if self.noise_std > 0.0:
            assert self._rng is not None
            s = s + self.noise_std * self._rng.standard_normal(s.shape)
        return s

    # ---------------------------------------------------------------------------------- the task

    def cost(self, state: np.ndarray) -> float:
        """Immediate task cost of an ``(S,)`` state."""
        return self.task.cost(state)

    def success(self, history: np.ndarray) -> bool:
        """Task success from ``(T, S)`` reached states or ``(T,)`` costs (see :meth:`Task.success`)."""
        return self.task.success(history)
