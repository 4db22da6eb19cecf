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

Pictures. A robot without geometry to stream (a Gymnasium environment that is not MuJoCo's) gives ``frame()``, an
RGB picture of it: every ``frame_every_s`` seconds of sim time the stream takes one, shrunk to at most
:data:`MAX_FRAME_PX` pixels a side (the simulation thread only copies it), and the monitor's thread encodes it as a
JPEG logged at ``frame`` (:data:`~orchestrator.telemetry.blueprint.FRAME`) on the trial's timelines.
"""

from __future__ import annotations

import io
import logging
import math
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol

import numpy as np
import rerun as rr
from PIL import Image
from rerun.chunk import Chunk

from orchestrator.telemetry.blueprint import (
    ACTUAL,
    FRAME,
    LABEL,
    PERIOD_PATH,
    SIM_TIME,
    STEP_MS,
    TRIAL,
    WIDTHS,
    action_path,
    display_for,
    state_path,
    state_units,
    step_cost_path,
    step_ms_path,
    trial_color,
)
from orchestrator.telemetry.monitor import Monitor
from orchestrator.telemetry.plans import Frame, PlanStep, frame_for, plan_chunks, plan_style_op
from orchestrator.telemetry.shapes import Pose, ShapeScene

log = logging.getLogger("gplab.monitor.sim")
_warned: list[bool] = []
#: Longest side (pixels) of a logged picture of the robot; larger frames are shrunk by an integer stride.
MAX_FRAME_PX = 256
#: JPEG quality of the logged pictures.
JPEG_QUALITY = 80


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
        frame_every_s: Sim time between two pictures of a robot that gives them (0: none).
    """

    def __init__(self, monitor: Monitor, experiment_id: str, trial_index: int, *, pose_every: int = 1,
                 flush_s: float = 0.25, frame_every_s: float = 0.2) -> None:
        self.monitor = monitor
        self.experiment_id = experiment_id
        self.trial = trial_index
        self.pose_every = max(1, pose_every)
        self.flush_s = flush_s
        self.frame_every_s = frame_every_s
        self._next_frame = 0.0
        self.scene: ShapeScene | None = None
        self._read_poses: PoseReader | None = None
        self.state_names: tuple[str, ...] = ()
        self.action_names: tuple[str, ...] = ()
        self.failed = False
        self.dt: float | None = None
        self.limits: dict[str, float] = {}
        #: The trial's length (s), from the robot (``steps * dt``): the plan plots' time axis.
        self.duration: float | None = None
        self.robot_name = ""
        self._bound = False
        self._measured: dict[int, np.ndarray] = {}  # every state of the trial by step (the plots' measured line)
        self._frames: list[Frame] | None = None
        self._period_logged = False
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
        self._info_steps: list[int] = []
        self._step_ms: dict[str, list[float]] = {name: [] for name in STEP_MS}
        self._plans: list[PlanStep] = []
        self._picture_t: list[float] = []
        self._pictures: list[np.ndarray] = []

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
        self.robot_name = robot_name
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
        self._measured[k] = self._states[-1]
        if (data is not None and self.scene is not None and self.scene.dynamic and self._read_poses is not None
                and k % self.pose_every == 0):
            pos, rot = self._read_poses(data)
            self._pose_t.append(t)
            self._pos.append(pos)
            self._rot.append(rot)
        self._maybe_flush()

    def picture(self, t: float, rgb: np.ndarray) -> None:
        """A ``(H, W, 3)`` ``uint8`` picture of the robot at time ``t`` (shrunk here, encoded when handed over)."""
        a = np.asarray(rgb)
        if a.ndim != 3 or a.shape[2] != 3:
            raise ValueError(f"a picture must be (H, W, 3) RGB, got shape {a.shape}")
        stride = max(1, math.ceil(max(a.shape[:2]) / MAX_FRAME_PX))
        self._picture_t.append(t)
        self._pictures.append(np.ascontiguousarray(a[::stride, ::stride], dtype=np.uint8))

    def _maybe_picture(self, robot: Any, t: float) -> None:
        frame = getattr(robot, "frame", None)
        if self.frame_every_s <= 0 or frame is None or t + 1e-9 < self._next_frame:
            return
        self._next_frame = t + self.frame_every_s
        rgb = frame()
        if rgb is not None:
            self.picture(t, rgb)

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

        Keeps the step's :data:`~orchestrator.telemetry.blueprint.STEP_MS` scalars (those it has; the others
        are left out of the series) and a picture per state dimension (:mod:`orchestrator.telemetry.plans`):
        the planned mean ±2σ from the step on against trial time, the states measured up to the step, the
        constraint line of the constrained dimensions. Without a plan (a replayed trial: the trial file keeps
        only the scalars) the picture has the measured states and the wall. Never raises, like :meth:`on_step`.
        """
        if self.failed:
            return
        try:
            self._info_steps.append(k)
            for name in STEP_MS:
                value = info.scalars.get(name)
                self._step_ms[name].append(float(value) if value is not None else np.nan)
            means, stds = info.plan_means, info.plan_stds
            if means is not None:
                means = np.array(means, dtype=np.float64)
                if means.ndim != 2 or (stds is not None and np.shape(stds) != means.shape):
                    raise ValueError(f"a plan must be (H + 1, S) means with stds of the same shape, got "
                                     f"{means.shape} and {None if stds is None else np.shape(stds)}")
                self._measured.setdefault(k, means[0])  # the plan starts at the state measured at step k
            done = sorted(j for j in self._measured if j <= k)
            states = np.stack([self._measured[j] for j in done]) if done else np.empty((0, len(self.state_names)))
            self._plans.append(PlanStep(k, np.asarray(done, dtype=np.float64), states, means,
                                        None if stds is None else np.array(stds, dtype=np.float64)))
        except Exception as e:
            self.failed = True
            _warn_once("rerun trial stream of %s trial %d disabled: %s", self.experiment_id, self.trial, e)

    def set_limits(self, limits: dict[str, float]) -> None:
        """Constraint lines to draw beside the planned tubes: ``{state name: bound}`` (e.g. the wall on ``x``)."""
        self.limits = dict(limits)

    def set_duration(self, robot: Any) -> None:
        """Take the trial's length (``robot.steps * robot.dt``, s) for the plan plots' time axis."""
        steps, dt = getattr(robot, "steps", None), getattr(robot, "dt", None)
        if isinstance(steps, int) and dt is not None and steps > 0:
            self.dt = float(dt)
            self.duration = steps * self.dt

    def on_step(self, robot: Any, k: int, state: np.ndarray, action: np.ndarray, cost: float) -> None:
        """The rollout's ``on_step`` hook: ``action`` from ``t_k``, ``state`` and ``cost`` at ``t_{k+1}``.

        Never raises: a failure disables this stream (the first one in the process is logged).
        """
        if self.failed:
            return
        try:
            if not self._bound:
                self.bind(robot)
                self.set_duration(robot)
            dt = self.dt = float(robot.dt)
            self.action(k * dt, action)
            self.cost((k + 1) * dt, cost)
            self.state(k + 1, (k + 1) * dt, state, robot.data)
            self._maybe_picture(robot, (k + 1) * dt)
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
        if not (self._state_t or self._action_t or self._cost_t or self._picture_t):
            return
        trial, scene = self.trial, self.scene
        names, action_names = self.state_names, self.action_names
        pose_t, pos, rot = np.asarray(self._pose_t), self._stack(self._pos, 3), self._stack(self._rot, 3, 3)
        state_t, states = np.asarray(self._state_t), self._stack(self._states, len(names))
        action_t, actions = np.asarray(self._action_t), self._stack(self._actions, len(action_names))
        cost_t, costs = np.asarray(self._cost_t), np.asarray(self._costs, dtype=np.float64)
        dt = self.dt or 0.0
        info_t = np.asarray(self._info_steps, dtype=np.float64) * dt
        step_ms = {name: np.asarray(v, dtype=np.float64) for name, v in self._step_ms.items()}
        plans, limits = self._plans, dict(self.limits)
        picture_t, pictures = np.asarray(self._picture_t), self._pictures
        period = None
        if len(info_t) and not self._period_logged and dt > 0:
            self._period_logged = True
            period = np.array([0.0, self.duration or float(info_t[-1])])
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
            for name, values in step_ms.items():
                have = np.isfinite(values)
                if have.any():
                    out.append(series(step_ms_path(name, trial), index(info_t[have]), values[have]))
            if period is not None:
                out.append(series(PERIOD_PATH, index(period), np.full(2, 1000.0 * dt)))
            if pictures:
                out.append(Chunk.from_columns(FRAME, indexes=index(picture_t), columns=rr.EncodedImage.columns(
                    blob=[_jpeg(p) for p in pictures], media_type=["image/jpeg"] * len(pictures))))
            return out

        if plans and dt > 0:
            self.monitor.log_once(self.experiment_id, "plan-style", plan_style_op(names, set(limits)))
            units, frames = self._units(), self._frames_for(plans[0], limits)

            def build_all() -> list[Chunk]:
                return build() + plan_chunks(trial, names, units, plans, frames, limits, dt)

            self.monitor.send(self.experiment_id, build_all)
        else:
            self.monitor.send(self.experiment_id, build)

    def _units(self) -> list[str]:
        units = state_units(self.robot_name)
        return [units.get(n, "") for n in self.state_names]

    def _frames_for(self, first: PlanStep, limits: dict[str, float]) -> list[Frame]:
        """The plots' frames, fixed at the trial's first drawn step (display ranges where the robot has them)."""
        if self._frames is None:
            shown = display_for(self.robot_name).ranges
            planned = len(first.means) if first.means is not None else 1
            duration = self.duration or (first.k + planned) * (self.dt or 1.0)
            frames = []
            for i, n in enumerate(self.state_names):
                means = first.means[:, i] if first.means is not None else np.empty(0)
                stds = first.stds[:, i] if first.stds is not None else None
                measured = first.states[:, i] if first.states.shape[1] > i else np.empty(0)
                frames.append(frame_for(duration, shown.get(n), means, stds, measured, limits.get(n)))
            self._frames = frames
        return self._frames

    @staticmethod
    def _stack(rows: list[np.ndarray], *shape: int) -> np.ndarray:
        return np.stack(rows) if rows else np.empty((0, *shape))


def _jpeg(rgb: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb, mode="RGB").save(buf, format="JPEG", quality=JPEG_QUALITY)
    return buf.getvalue()


#: The colours of the step scalars' series (one colour per scalar, every trial alike).
STEP_MS_COLORS = {"latency_ms": (214, 39, 40), "compute_ms": (255, 127, 14), "plan_ms": (31, 119, 180)}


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
        for metric in STEP_MS:
            rec.log(step_ms_path(metric, trial), rr.SeriesLines(colors=[STEP_MS_COLORS[metric]], widths=[1.5],
                                                                names=[f"{metric} ({label})"]), static=True)
        rec.log(PERIOD_PATH, rr.SeriesLines(colors=[(150, 150, 150)], widths=[1.0], names=["control period"]),
                static=True)
        rec.log(LABEL, rr.Points3D([[x, y, z + 0.9]], colors=[color], radii=[0.03], labels=[label],
                                   show_labels=True), static=True)

    return op

