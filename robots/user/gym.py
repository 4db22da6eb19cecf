"""A Gymnasium environment as a lab robot: the sim worker drives ``gymnasium.make(env_id, **kwargs)`` (step 4).

Where it sits: the ``gym`` entry of :mod:`robots.cards` names :class:`GymRobot`, so a rollout job whose robot is
``{name: gym, env_id: ...}`` (a complete config: :mod:`robots.user.gym_facts` filled in what the card left out)
runs like any other robot's: :func:`workers.sim.rollout.run_rollout` calls :meth:`GymRobot.reset` with the trial's
generator, then :meth:`GymRobot.step` once per control step.

* **Start.** The environment's own reset, seeded with a number drawn from the trial's generator
  (``env.reset(seed=...)``), so the same trial seed gives the same episode. A card's task must start from
  ``reset`` (:func:`robots.user.cards.gym_card` refuses a Gaussian start: a Gymnasium environment cannot in
  general be put in a given state).
* **Step.** The action is clipped to the card's bounds and cast to the action space's dtype; the reached
  observation (float64) is the true state. The step's cost is the card's saturating cost of the observation
  (:class:`~robots.user.task.CardTask`), or minus the environment's reward for a ``cost: reward`` task (whose
  success is the trial's return: :meth:`GymRobot.success` sums the step costs itself). Measurement noise
  ``noise_std`` from the trial's generator is added to the returned observation, never to the environment.
  The card's linear constraints are judged on the true observation (a break ends the trial as a violation).
  ``terminated`` or ``truncated`` end the trial (:attr:`GymRobot.ended` says which); further steps hold the
  last state at no cost, like every robot's. A non-finite observation or reward raises
  :class:`~robots.base.SimulationDiverged`, which the rollout turns into a failed trial.
* **What Rerun shows.** A ``gymnasium[mujoco]`` environment's ``MjModel``/``MjData`` are :attr:`model` and
  :attr:`data`, so the worker streams its geometry like a built-in robot's. Any other environment gets an empty
  MuJoCo world (no geoms, its timestep the card's ``dt``) and, where its card says ``frames`` (the loader sets
  it for an environment that draws ``rgb_array`` frames), :meth:`GymRobot.frame` gives the current picture,
  which the trial stream logs as an image (:class:`orchestrator.telemetry.trial.TrialStream`).
"""

from __future__ import annotations

import os
from typing import Any

import mujoco
import numpy as np
from gymnasium import spaces

from robots.base import Robot, SimulationDiverged, Task
from robots.user.cards import gym_card
from robots.user.gym_facts import box_spaces, make_env
from robots.user.task import CardTask
from schemas.robots import ReturnSuccess, RobotCard
from schemas.specs import TaskConfig
from schemas.user_robots import GymRobotConfig

#: Largest seed handed to ``env.reset`` (Gymnasium seeds NumPy's generators with it).
MAX_SEED = 2**31 - 1


class GymRobot(Robot):
    """One Gymnasium environment and one task of its card; see the module docstring.

    Args:
        config: A complete :class:`~schemas.user_robots.GymRobotConfig` (states, actions and dt given).
        task_config: The task to run; must be one of its card's tasks.

    Raises:
        SpecError: the card cannot be built (facts missing, a task that does not fit), the environment cannot be
            made, or its spaces do not match the card.
        ValueError: the task is not on the card.
    """

    name = "gym"
    config_type = GymRobotConfig

    def __init__(self, config: GymRobotConfig, task_config: TaskConfig) -> None:
        # Not Robot.__init__: that compiles a model from the config; here the environment owns the physics.
        card = gym_card(config)
        if task_config.name not in card.task_names:
            raise ValueError(f"task {task_config.name!r} is not available on {card.name}; expected one of "
                             f"{card.task_names}")
        self.config, self.task_config, self.card = config, task_config, card
        self.tasks, self.state_names, self.action_names = card.task_names, card.state_names, card.action_names
        self.angle_indices = card.angle_indices
        self.env = make_env(config.env_id, config.kwargs)
        unwrapped = self.env.unwrapped
        native, native_data = getattr(unwrapped, "model", None), getattr(unwrapped, "data", None)
        #: Whether the environment is a MuJoCo one (its model and data are this robot's).
        self.mujoco_env = isinstance(native, mujoco.MjModel) and isinstance(native_data, mujoco.MjData)
        if card.display.frames and not self.mujoco_env:
            self.env.close()  # again, able to draw its frames (drawn only when frame() is called)
            self.env = make_env(config.env_id, config.kwargs, render_mode="rgb_array")
        obs_space, act_space = box_spaces(self.env, config.env_id)
        if obs_space.shape != (card.state_dim,) or act_space.shape != (card.action_dim,):
            raise ValueError(f"{config.env_id}'s spaces are {obs_space.shape} and {act_space.shape}; the card has "
                             f"{card.state_dim} states and {card.action_dim} actions")
        self._act_space: spaces.Box = act_space
        if self.mujoco_env:
            self.model, self.data = native, native_data
        else:  # an empty world: nothing to draw, its clock the card's
            self.model = mujoco.MjModel.from_xml_string("<mujoco/>")
            self.model.opt.timestep = card.dt
            self.data = mujoco.MjData(self.model)
        goal = next(t.target for t in config.tasks if t.name == task_config.name)
        self.task: Task = CardTask(task_config, card, goal, card.dt)
        self._card_task: CardTask = self.task
        self._low = np.array(card.action_low, dtype=np.float64)
        self._high = np.array(card.action_high, dtype=np.float64)
        self._rng: np.random.Generator | None = None
        self._last_obs: np.ndarray | None = None
        self._state = np.zeros(card.state_dim)
        self._costs: list[float] = []
        #: The clipped action last sent to the environment.
        self.last_action = np.zeros(card.action_dim)
        self.terminated = False
        self.violated = False
        #: What ended the trial: ``"terminated"`` or ``"truncated"`` (the environment's), ``"violated"`` (a
        #: constraint of the card), ``None`` while it runs.
        self.ended: str | None = None

    # -------------------------------------------------------------- Robot's hooks (the environment owns them)

    @staticmethod
    def make_card(config: Any) -> RobotCard:
        """The card of a gym config (:func:`robots.user.cards.gym_card`)."""
        return gym_card(config)

    def _build_model(self) -> mujoco.MjModel:
        return self.model

    def _make_task(self, task_config: TaskConfig) -> Task:
        return self.task

    def _read_state(self) -> np.ndarray:
        return self._state.copy()

    def _write_state(self, state: np.ndarray) -> None:
        self._state = np.array(state, dtype=np.float64)

    # --------------------------------------------------------------------------------------------- facts

    @property
    def action_dim(self) -> int:
        """Number of action dimensions ``U`` (the card's)."""
        return len(self.action_names)

    @property
    def substeps(self) -> int:
        """Physics steps per control step: a MuJoCo environment's ``frame_skip`` (else 1) times ``repeat``."""
        skip = getattr(self.env.unwrapped, "frame_skip", 1) if self.mujoco_env else 1
        return int(skip) * int(self.config.repeat)

    # -------------------------------------------------------------------------------------- simulation

    def reset(self, rng: np.random.Generator) -> np.ndarray:
        """Start a trial from the environment's reset, seeded from ``rng`` (kept for the measurement noise).

        Returns:
            ``(S,)`` observation of the first state (with measurement noise when ``noise_std > 0``).

        Raises:
            SimulationDiverged: the environment's first observation is not finite.
        """
        self._rng = rng
        obs, _ = self.env.reset(seed=int(rng.integers(0, MAX_SEED)))
        self._state = self._checked(obs, "reset")
        self.terminated = self.violated = False
        self.ended = None
        self._costs = []
        self._last_obs = self._observe(self._state)
        return self._last_obs

    def set_state(self, state: np.ndarray) -> None:
        """Take ``state`` as the robot's state (a replay's recorded observation). The environment is not moved: a
        Gymnasium environment cannot in general be put in a given state; a MuJoCo environment's geometry stays
        where its last step left it.

        Raises:
            ValueError: ``state`` is not ``(S,)``.
        """
        s = np.asarray(state, dtype=np.float64).reshape(-1)
        if s.shape != (self.state_dim,):
            raise ValueError(f"state must have {self.state_dim} entries, got shape {np.shape(state)}")
        self._state = s
        self.terminated = self.violated = False
        self._last_obs = s.copy()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
        """One environment step with the clipped action; see the module docstring.

        Returns:
            ``(observation, cost, terminated)``, as :meth:`robots.base.Robot.step`.

        Raises:
            RuntimeError: :meth:`reset` was not called.
            ValueError: the action has the wrong shape or is not finite.
            SimulationDiverged: the observation or the reward is not finite.
        """
        if self._rng is None:
            raise RuntimeError("call reset(rng) before step()")
        ctrl = self.clip_action(action)
        if self.terminated:
            self._last_obs = self._observe(self._state)
            return self._last_obs, 0.0, True
        self.last_action = ctrl
        reward, terminated, truncated = 0.0, False, False
        for _ in range(self.config.repeat):  # frame skip: the action held, the rewards summed
            obs, r, terminated, truncated, _ = self.env.step(ctrl.astype(self._act_space.dtype))
            state = self._checked(obs, "step")
            if not np.isfinite(float(r)):
                raise SimulationDiverged(f"{self.config.env_id} returned a non-finite reward {r}")
            reward += float(r)
            if terminated or truncated:
                break
        self._state = state
        seen = self._observe(state)
        prev = self._last_obs if self._last_obs is not None else seen
        cost = -float(reward) if self._card_task.reward_only else float(self.task.step_cost(prev, seen))
        self._costs.append(cost)
        self.violated = self.task.violated(state)
        self.ended = ("violated" if self.violated else "terminated" if terminated else
                      "truncated" if truncated else None)
        self.terminated = self.ended is not None
        self._last_obs = seen
        return seen, cost, self.terminated

    @property
    def end_reason(self) -> str | None:
        """``"terminated"`` or ``"truncated"`` (the environment's), ``None`` while it runs or after a violation."""
        return self.ended if self.ended in ("terminated", "truncated") else None

    def _checked(self, obs: Any, where: str) -> np.ndarray:
        s = np.asarray(obs, dtype=np.float64).reshape(-1)
        if s.shape != (self.state_dim,):
            raise SimulationDiverged(f"{self.config.env_id}'s {where} returned {s.shape[0]} numbers; the card has "
                                     f"{self.state_dim} states")
        if not np.all(np.isfinite(s)):
            raise SimulationDiverged(f"{self.config.env_id}'s {where} returned a non-finite observation {s.tolist()}")
        return s

    def success(self, history: np.ndarray) -> bool:
        """The card's success test; a ``return`` test (``cost: reward`` tasks) is judged on the step costs since
        :meth:`reset` when the rollout hands it the ``(T, S)`` states."""
        h = np.asarray(history, dtype=np.float64)
        if isinstance(self.card.task(self.task_config.name).success, ReturnSuccess) and h.ndim == 2:
            h = np.asarray(self._costs[: h.shape[0]], dtype=np.float64)
        return self.task.success(h)

    def frame(self) -> np.ndarray | None:
        """The environment's current ``(H, W, 3)`` ``uint8`` picture, or ``None``: a MuJoCo environment (its
        geometry is streamed instead) or one that draws no ``rgb_array`` frames."""
        if self.mujoco_env or self.env.render_mode != "rgb_array":
            return None
        # An rgb_array frame needs no window: keep SDL (pygame, classic-control's renderer) off any display.
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
        picture = self.env.render()
        if not isinstance(picture, np.ndarray) or picture.ndim != 3 or picture.shape[2] != 3:
            return None
        out: np.ndarray = np.ascontiguousarray(picture, dtype=np.uint8)
        return out

    def close(self) -> None:
        """Close the environment (its window or renderer, if any)."""
        self.env.close()
