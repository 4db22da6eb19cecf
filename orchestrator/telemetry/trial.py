"""One trial's per-step stream to Rerun: robot geometry, states, actions, costs, plans (step 4 of the loop).

Where it sits: the sim worker (:mod:`workers.sim.service`) makes a trial stream per rollout job and
passes :meth:`TrialStream.on_step` to :func:`workers.sim.rollout.run_rollout`; ``gplab replay``
(:mod:`workers.monitoring.replay`) feeds the same class from a recorded MCAP file, so the live and the
replayed trial are logged by the same code. This module holds everything but the simulator: the
stream the workers use, :class:`workers.monitoring.sim.TrialStream`, adds :meth:`TrialStream.bind`,
which reads a MuJoCo robot into a :class:`~orchestrator.telemetry.shapes.ShapeScene`, its names and a
function from the simulator's state to the moving geoms' pose arrays (:meth:`TrialStream.bind_scene`).

Speed: the simulation thread only copies a few arrays per step (the moving geoms' poses, the state,
the action and the cost) into lists. Every ``flush_s`` seconds of wall time, and at the end of the
trial, the buffered steps go to the process's :class:`~orchestrator.telemetry.monitor.Monitor` as one batch:
one column chunk per entity, built once on the monitor's file thread and sent to every sink.
``pose_every`` decimates the geometry (every n-th step).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol

import numpy as np
import rerun as rr
from rerun.chunk import Chunk

from orchestrator.telemetry.blueprint import (
    ACTUAL,
    LABEL,
    LOWER,
    MEAN,
    SIM_TIME,
    TRIAL,
    UPPER,
    WIDTHS,
    action_path,
    display_for,
    plan_path,
    plan_time_path,
    state_path,
    step_cost_path,
    trial_color,
)
from orchestrator.telemetry.monitor import Monitor
from orchestrator.telemetry.shapes import Pose, ShapeScene

log = logging.getLogger("gplab.monitor.sim")
_warned: list[bool] = []


#: ``poses(data) -> ((G, 3) positions, (G, 3, 3) rotations)`` of the moving geoms in a simulator state (copies).
PoseReader = Callable[[Any], tuple[np.ndarray, np.ndarray]]


class PlanInfo(Protocol):
    """What a planner reports about one control step (:class:`workers.sim.policies.StepInfo` is one)."""

    @property
    def scalars(self) -> dict[str, float]: ...

    @property
    def plan_means(self) -> np.ndarray | None: ...

    @property
    def plan_stds(self) -> np.ndarray | None: ...


def _warn_once(msg: str, *args: object) -> None:
    if not _warned:
        _warned.append(True)
        log.warning(msg + "; further failures are not logged", *args)
    else:
        log.debug(msg, *args)


class TrialStream:
    """Buffers the steps of one trial and hands them to the monitor in batches.

    :meth:`bind` reads a robot on the first :meth:`on_step` (here its names only; the simulator's side
    adds its geometry); a caller that has the arrays already calls :meth:`bind_scene` itself.

    Args:
        monitor: The process's sinks.
        experiment_id: The recording.
        trial_index: The ``trial`` timeline value of every row.
        pose_every: Log the geometry every this many steps.
        flush_s: Longest wall time a step waits before it is handed over.
    """

    def __init__(self, monitor: Monitor, experiment_id: str, trial_index: int, *, pose_every: int = 1,
                 flush_s: float = 0.25) -> None:
        self.monitor = monitor
        self.experiment_id = experiment_id
        self.trial = trial_index
        self.pose_every = max(1, pose_every)
        self.flush_s = flush_s
        self.scene: ShapeScene | None = None
        self._read_poses: PoseReader | None = None
        self.state_names: tuple[str, ...] = ()
        self.action_names: tuple[str, ...] = ()
        self.failed = False
        self.dt: float | None = None
        self.limits: dict[str, float] = {}
        self._bound = False
        self._clear()
        self._last_flush = time.monotonic()

    def _clear(self) -> None:
        self._pose_t: list[float] = []
        self._pos: list[np.ndarray] = []
        self._rot: list[np.ndarray] = []
        self._state_t: list[float] = []
        self._states: list[np.ndarray] = []
        self._action_t: list[float] = []
        self._actions: list[np.ndarray] = []
        self._cost_t: list[float] = []
        self._costs: list[float] = []
        self._plan_steps: list[int] = []
        self._plan_ms: list[float] = []
        self._plans: list[tuple[int, np.ndarray, np.ndarray]] = []

    # ------------------------------------------------------------------ feeding
    def bind(self, robot: Any) -> None:
        """Take a robot's names (``state_names``, ``action_names``, ``name``) and draw no geometry; the
        simulator's side (:class:`workers.monitoring.sim.TrialStream`) also reads its MuJoCo geoms."""
        self.bind_scene(None, {}, robot.state_names, robot.action_names, str(getattr(robot, "name", "")))

    def bind_scene(self, scene: ShapeScene | None, static_poses: Mapping[str, Pose], state_names: Sequence[str],
                   action_names: Sequence[str], robot_name: str, read_poses: PoseReader | None = None) -> None:
        """Take the robot's geometry and names, and log the statics.

        Args:
            scene: The drawn geoms (``None``: no 3-D view).
            static_poses: ``{entity path: pose}`` of the geoms welded to the world.
            state_names: The state's dimensions, in order.
            action_names: The action's dimensions, in order.
            robot_name: The robot (its display hints place the trial label).
            read_poses: The moving geoms' poses from the ``data`` handed to :meth:`state`.
        """
        self.scene, self._read_poses = scene, read_poses
        self.state_names = tuple(state_names)
        self.action_names = tuple(action_names)
        self._bound = True
        if scene is not None:
            statics = dict(static_poses)

            def op(rec: rr.RecordingStream) -> None:
                scene.log_static(rec, statics)

            # the shapes are static: once per recording part (all trials of an experiment share the robot)
            self.monitor.log_once(self.experiment_id, "geometry", op)
        self.monitor.log(self.experiment_id, _style_op(self.trial, robot_name, self.state_names, self.action_names))

    def state(self, k: int, t: float, state: np.ndarray, data: Any | None = None) -> None:
        """Step ``k`` at time ``t``: the observed state and, with ``data`` (the simulator's state), the geometry."""
        self._state_t.append(t)
        self._states.append(np.array(state, dtype=np.float64))
        if (data is not None and self.scene is not None and self.scene.dynamic and self._read_poses is not None
                and k % self.pose_every == 0):
            pos, rot = self._read_poses(data)
            self._pose_t.append(t)
            self._pos.append(pos)
            self._rot.append(rot)
        self._maybe_flush()

    def action(self, t: float, action: np.ndarray) -> None:
        """The action applied from time ``t``."""
        self._action_t.append(t)
        self._actions.append(np.array(action, dtype=np.float64).reshape(-1))

    def cost(self, t: float, cost: float) -> None:
        """The cost of the state reached at time ``t``."""
        self._cost_t.append(t)
        self._costs.append(float(cost))

    def on_info(self, k: int, info: PlanInfo) -> None:
        """The rollout's ``on_info`` hook: what a planner (GP-MPC) reported at control step ``k``.

        Logs the planned mean ±2σ of each state dimension over the horizon as 2-D strips (time scaled to
        ``[0, 2]``, value up: drawn as ``-value``, as 2-D views point down), the constraint line of the
        constrained dimensions, and the planning time. Never raises, like :meth:`on_step`.
        """
        if self.failed:
            return
        try:
            self._plan_steps.append(k)
            self._plan_ms.append(float(info.scalars.get("plan_ms", np.nan)))
            if info.plan_means is not None and info.plan_stds is not None:
                self._plans.append((k, info.plan_means.copy(), info.plan_stds.copy()))
        except Exception as e:
            self.failed = True
            _warn_once("rerun trial stream of %s trial %d disabled: %s", self.experiment_id, self.trial, e)

    def set_limits(self, limits: dict[str, float]) -> None:
        """Constraint lines to draw beside the planned tubes: ``{state name: bound}`` (e.g. the wall on ``x``)."""
        self.limits = dict(limits)

    def on_step(self, robot: Any, k: int, state: np.ndarray, action: np.ndarray, cost: float) -> None:
        """The rollout's ``on_step`` hook: ``action`` from ``t_k``, ``state`` and ``cost`` at ``t_{k+1}``.

        Never raises: a failure disables this stream (the first one in the process is logged).
        """
        if self.failed:
            return
        try:
            if not self._bound:
                self.bind(robot)
            dt = self.dt = float(robot.dt)
            self.action(k * dt, action)
            self.cost((k + 1) * dt, cost)
            self.state(k + 1, (k + 1) * dt, state, robot.data)
        except Exception as e:
            self.failed = True
            _warn_once("rerun trial stream of %s trial %d disabled: %s", self.experiment_id, self.trial, e)

    def finish(self, initial_state: np.ndarray | None = None) -> None:
        """Hand over what is left (the live path adds the initial state, which ``on_step`` never sees).

        Never raises, like :meth:`on_step`.
        """
        if self.failed:
            return
        try:
            if initial_state is not None:
                self.state(0, 0.0, initial_state)
            self.flush()
        except Exception as e:
            self.failed = True
            _warn_once("rerun trial stream of %s trial %d failed: %s", self.experiment_id, self.trial, e)

    # ------------------------------------------------------------------ handing over
    def _maybe_flush(self) -> None:
        if time.monotonic() - self._last_flush >= self.flush_s:
            self.flush()

    def flush(self) -> None:
        """Hand the buffered steps to the monitor as one batch of column chunks."""
        self._last_flush = time.monotonic()
        if not (self._state_t or self._action_t or self._cost_t):
            return
        trial, scene = self.trial, self.scene
        names, action_names = self.state_names, self.action_names
        pose_t, pos, rot = np.asarray(self._pose_t), self._stack(self._pos, 3), self._stack(self._rot, 3, 3)
        state_t, states = np.asarray(self._state_t), self._stack(self._states, len(names))
        action_t, actions = np.asarray(self._action_t), self._stack(self._actions, len(action_names))
        cost_t, costs = np.asarray(self._cost_t), np.asarray(self._costs, dtype=np.float64)
        plan_t = np.asarray(self._plan_steps, dtype=np.float64) * (self.dt or 0.0)
        plan_ms, plans, limits, dt = np.asarray(self._plan_ms), self._plans, dict(self.limits), self.dt or 0.0
        self._clear()

        def index(times: np.ndarray) -> list[rr.TimeColumn]:
            return [rr.TimeColumn(TRIAL, sequence=np.full(len(times), trial, dtype=np.int64)),
                    rr.TimeColumn(SIM_TIME, duration=times)]

        def series(path: str, at: list[rr.TimeColumn], values: np.ndarray) -> Chunk:
            return Chunk.from_columns(path, indexes=at, columns=rr.Scalars.columns(scalars=values))

        def build() -> list[Chunk]:
            out: list[Chunk] = []
            if scene is not None and len(pose_t):
                out += scene.pose_chunks(index(pose_t), pos, rot)
            if len(state_t):
                at = index(state_t)  # one index for all dimensions: building it costs as much as a chunk
                out += [series(state_path(n, trial, ACTUAL), at, states[:, i])
                        for i, n in enumerate(names[: states.shape[1]])]
            if len(action_t):
                at = index(action_t)
                out += [series(action_path(n, trial), at, actions[:, i])
                        for i, n in enumerate(action_names[: actions.shape[1]])]
            if len(cost_t):
                out.append(series(step_cost_path(trial), index(cost_t), costs))
            if len(plan_t):
                out.append(series(plan_time_path(trial), index(plan_t), plan_ms))
            return out

        self.monitor.send(self.experiment_id, build)
        if plans:
            self.monitor.log(self.experiment_id, _plan_op(trial, names, plans, limits, dt))

    @staticmethod
    def _stack(rows: list[np.ndarray], *shape: int) -> np.ndarray:
        return np.stack(rows) if rows else np.empty((0, *shape))


def _style_op(trial: int, robot: str, names: tuple[str, ...], action_names: tuple[str, ...]
              ) -> Callable[[rr.RecordingStream], None]:
    """The trial's colour and name on its real series (states, actions, cost per step), and the 3-D view's
    label: the newest trial's number above the robot (static, so it is replaced by the next trial)."""
    color, width, label = trial_color(trial, ACTUAL), WIDTHS[ACTUAL], f"trial {trial}"
    x, y, z = display_for(robot).target

    def op(rec: rr.RecordingStream) -> None:
        style = rr.SeriesLines(colors=[color], widths=[width], names=[f"{label} (real)"])
        for n in names:
            rec.log(state_path(n, trial, ACTUAL), style, static=True)
        for n in action_names:
            rec.log(action_path(n, trial), rr.SeriesLines(colors=[color], widths=[1.5], names=[label]), static=True)
        rec.log(step_cost_path(trial), rr.SeriesLines(colors=[color], widths=[2.0], names=[label]), static=True)
        rec.log(plan_time_path(trial), rr.SeriesLines(colors=[color], widths=[1.5], names=[label]), static=True)
        rec.log(LABEL, rr.Points3D([[x, y, z + 0.9]], colors=[color], radii=[0.03], labels=[label],
                                   show_labels=True), static=True)

    return op


_PLAN_COLORS = {MEAN: (31, 119, 180), UPPER: (140, 180, 220), LOWER: (140, 180, 220), "limit": (214, 39, 40)}


def _plan_op(trial: int, names: tuple[str, ...], plans: list[tuple[int, np.ndarray, np.ndarray]],
             limits: dict[str, float], dt: float) -> Callable[[rr.RecordingStream], None]:
    """The operation that logs the planned tubes of a batch of steps (each replaces the previous one)."""
    def op(rec: rr.RecordingStream) -> None:
        for k, means, stds in plans:
            rec.set_time(TRIAL, sequence=trial)
            rec.set_time(SIM_TIME, duration=k * dt)
            h = means.shape[0] - 1
            xs = 2.0 * np.arange(h + 1) / max(h, 1)
            for i, name in enumerate(names[: means.shape[1]]):
                for series, values in ((MEAN, means[:, i]), (UPPER, means[:, i] + 2 * stds[:, i]),
                                       (LOWER, means[:, i] - 2 * stds[:, i])):
                    rec.log(plan_path(name, series), rr.LineStrips2D(
                        [np.column_stack([xs, -values])], colors=[_PLAN_COLORS[series]], labels=[series]))
                if name in limits:
                    rec.log(plan_path(name, "limit"), rr.LineStrips2D(
                        [[[0.0, -limits[name]], [2.0, -limits[name]]]], colors=[_PLAN_COLORS["limit"]],
                        labels=[f"limit {limits[name]:g}"]))

    return op
