"""The biped's ``walk`` task: kinematics, fall test, start distribution, distance cost and success.

This is the task half of the biped robot (the physics half is :mod:`robots.biped.model`); it is
pure NumPy over the 14-dimensional state (7 ``qpos`` then 7 ``qvel``, see :data:`robots.biped.card.STATE_NAMES`)::

    s = [x, z, pitch, hip_l, knee_l, hip_r, knee_r,  x_dot, z_dot, pitch_dot, hip_l_dot, ...]

``x``/``z`` are the hip point's coordinates (m), ``pitch > 0`` leans the torso forward, a positive
hip angle swings the thigh forward and a positive knee angle folds the shank backwards. In the world
frame the thigh points ``hip - pitch`` and the shank ``hip - pitch - knee`` forward of straight down.

Objective. The robot should walk as far as it can in the trial (``task.duration_s``) without falling.
It *fell* when the hip is lower than :data:`FALL_HEIGHT` leg lengths or the torso pitches beyond
:data:`FALL_PITCH`; a fall is terminal: the trial ends there. The cost is charged per control step as
a transition cost::

    step_cost(s_k, s_k+1) = -(x_k+1 - x_k) - SURVIVAL_REWARD * dt * (1 - fell(s_k+1))
                            + FALL_PENALTY * fell(s_k+1)

so the total cost of a trial telescopes to
``-(x_final - x_start) - SURVIVAL_REWARD * t_survived + FALL_PENALTY * fell``: the negated distance
walked, minus a reward for every second the robot stayed up, plus a penalty when the trial ended in
a fall. The survival term grades falls: without it every early fall costs about the same
``FALL_PENALTY`` and a Bayesian optimiser sees a flat plateau over most of the gait box; with it a
gait that falls late beats one that falls early, which gives the optimiser a slope towards gaits that
stay up. A walk that never falls still beats every fall (it earns the whole survival reward and pays
no penalty). The state cost ``cost(s)`` (of a state on its own, which has moved nowhere and survived
no time) is the fall penalty for a fallen state and 0 otherwise. Success: the trial did not
fall and the hip ended at least :data:`SUCCESS_DISTANCE` ahead of the start (``x_start = 0``).

Start state: standing on both feet, legs split by :data:`STANCE_SPLIT`, knees slightly bent, with
every angle, angular velocity and the forward velocity perturbed by ``N(0, start_perturbation^2)``;
``x = 0``, and ``z`` puts the lower foot exactly on the ground (``z_dot = 0``). A damaged robot (docs/damage.md)
starts the same way on its own legs (their lengths per side), a locked joint at its angle and at rest (the same
random numbers are drawn, so its starts pair with the undamaged robot's); its fall test scales with the mean leg.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from robots.base import Task
from robots.biped.card import STATE_NAMES, SUCCESS_DISTANCE
from robots.biped.model import FOOT_RADIUS, HIP_RANGE, KNEE_MAX
from schemas.specs import TaskConfig

#: Index of each state dimension by name.
IDX = {name: i for i, name in enumerate(STATE_NAMES)}
#: Fall threshold on the hip height, as a fraction of the leg length ``thigh + shank``.
FALL_HEIGHT = 0.6
#: Fall threshold on ``|pitch|`` (rad).
FALL_PITCH = 0.8
#: Penalty added to the total cost of a trial that ends in a fall (m of walking).
FALL_PENALTY = 10.0
#: Reward per second the robot stays up (m of walking per s): grades falls by the time survived.
SURVIVAL_REWARD = 1.0
#: Hip angles of the nominal start: the left leg this far forward, the right leg as far back (rad).
STANCE_SPLIT = 0.15
#: Knee bend of the nominal start (rad).
STANCE_KNEE = 0.1
#: The legs.
SIDES = ("left", "right")


def leg_points(states: np.ndarray, thigh: float, shank: float, side: str) -> tuple[np.ndarray, np.ndarray]:
    """Knee and foot-centre positions of one leg, in the plane.

    Args:
        states: ``(..., 14)`` states.
        thigh: Thigh length (m).
        shank: Shank length (m).
        side: ``"left"`` or ``"right"``.

    Returns:
        ``(knee, foot)``, each ``(..., 2)`` coordinates ``(x, z)``; the foot is the centre of the
        foot sphere (its lowest point is :data:`~robots.biped.model.FOOT_RADIUS` below).
    """
    s = np.asarray(states, dtype=np.float64)
    pitch, hip, knee = s[..., IDX["pitch"]], s[..., IDX[f"hip_{side}"]], s[..., IDX[f"knee_{side}"]]
    a_thigh = hip - pitch
    a_shank = a_thigh - knee
    knee_xz = np.stack([s[..., 0] + thigh * np.sin(a_thigh), s[..., 1] - thigh * np.cos(a_thigh)], axis=-1)
    foot_xz = knee_xz + shank * np.stack([np.sin(a_shank), -np.cos(a_shank)], axis=-1)
    return knee_xz, foot_xz


def fallen(states: np.ndarray, leg_length: float) -> np.ndarray:
    """Whether each state is a fall: hip below ``FALL_HEIGHT * leg_length`` or ``|pitch| > FALL_PITCH``.

    Args:
        states: ``(..., 14)`` states.
        leg_length: ``thigh + shank`` (m).

    Returns:
        ``(...)`` booleans.
    """
    s = np.asarray(states, dtype=np.float64)
    out: np.ndarray = (s[..., IDX["z"]] < FALL_HEIGHT * leg_length) | (np.abs(s[..., IDX["pitch"]]) > FALL_PITCH)
    return out


class WalkTask(Task):
    """Walk forward as far as possible in the trial without falling.

    Args:
        config: Task config (``name == "walk"``; ``duration_s`` fixes the trial length; ``cost_width``
            is not used).
        thigh: Thigh length (m).
        shank: Shank length (m).
        dt: Control period (s).
        perturbation: Std of the start perturbation (rad, rad/s, m/s).
        legs: ``(thigh, shank)`` per side of a robot whose legs differ (damage); ``None``: both are
            ``(thigh, shank)``.
        locks: Locked joints and their angles (rad): the start holds them there, at rest.

    Attributes:
        leg_length: The mean of the two legs' ``thigh + shank`` (m): the fall test's scale.
    """

    def __init__(self, config: TaskConfig, thigh: float, shank: float, dt: float, perturbation: float, *,
                 legs: Mapping[str, tuple[float, float]] | None = None, locks: Mapping[str, float] | None = None
                 ) -> None:
        if config.name != "walk":
            raise ValueError(f"unknown biped task {config.name!r}; expected 'walk'")
        super().__init__(config, dt)
        self.thigh, self.shank = float(thigh), float(shank)
        given = dict(legs or {})
        if not set(given) <= set(SIDES):
            raise ValueError(f"legs: unknown sides {sorted(set(given) - set(SIDES))}; expected {SIDES}")
        self.legs: dict[str, tuple[float, float]] = {}
        for side in SIDES:
            thigh_side, shank_side = given.get(side, (self.thigh, self.shank))
            self.legs[side] = (float(thigh_side), float(shank_side))
        self.leg_length = sum(sum(self.legs[side]) for side in SIDES) / 2.0
        self.locks = {IDX[j]: float(a) for j, a in (locks or {}).items()}
        self.perturbation = float(perturbation)
        self.dt = float(dt)

    def standing_height(self, state: np.ndarray) -> float:
        """Hip height at which the lower foot of ``state``'s pose touches the ground (m)."""
        s = np.array(state, dtype=np.float64)
        s[IDX["z"]] = 0.0
        lowest = min(leg_points(s, *self.legs[side], side)[1][1] for side in SIDES)
        return float(FOOT_RADIUS - lowest)

    def nominal_state(self, x: float = 0.0) -> np.ndarray:
        """``(14,)`` nominal standing pose at rest with the hip at ``x`` (a locked joint at its angle)."""
        s = np.zeros(len(STATE_NAMES))
        s[IDX["x"]] = x
        s[IDX["hip_left"]], s[IDX["hip_right"]] = STANCE_SPLIT, -STANCE_SPLIT
        s[IDX["knee_left"]] = s[IDX["knee_right"]] = STANCE_KNEE
        for i, angle in self.locks.items():
            s[i] = angle
        s[IDX["z"]] = self.standing_height(s)
        return s

    @property
    def target(self) -> np.ndarray:
        """``(14,)`` the nominal standing pose :data:`SUCCESS_DISTANCE` ahead of the start, at rest."""
        return self.nominal_state(SUCCESS_DISTANCE)

    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        """Draw a perturbed standing start (see the module docstring).

        Args:
            rng: The trial's generator.

        Returns:
            ``(14,)`` initial state with both joint angles within their limits.
        """
        s = self.nominal_state()
        angles = [IDX[n] for n in ("pitch", "hip_left", "knee_left", "hip_right", "knee_right")]
        rates = [IDX[n] for n in ("x_dot", "pitch_dot", "hip_left_dot", "knee_left_dot", "hip_right_dot",
                                  "knee_right_dot")]
        s[angles] += self.perturbation * rng.standard_normal(len(angles))
        s[rates] += self.perturbation * rng.standard_normal(len(rates))
        for side in ("left", "right"):
            s[IDX[f"hip_{side}"]] = np.clip(s[IDX[f"hip_{side}"]], *HIP_RANGE)
            s[IDX[f"knee_{side}"]] = np.clip(s[IDX[f"knee_{side}"]], 0.0, KNEE_MAX)
        for i, angle in self.locks.items():  # a locked joint starts where it is held, at rest
            s[i], s[i + len(STATE_NAMES) // 2] = angle, 0.0
        s[IDX["z"]] = self.standing_height(s)
        return s

    def fallen(self, states: np.ndarray) -> np.ndarray:
        """``(...)`` fall test of ``(..., 14)`` states (see :func:`fallen`)."""
        return fallen(states, self.leg_length)

    def terminal(self, state: np.ndarray) -> bool:
        """A fall ends the trial."""
        return bool(self.fallen(state))

    def step_cost(self, prev_state: np.ndarray, state: np.ndarray) -> float:
        """Cost of a control step from ``prev_state`` to ``state`` (see the module docstring).

        ``-(x' - x) + FALL_PENALTY`` when ``state`` is a fall, ``-(x' - x) - SURVIVAL_REWARD * dt``
        otherwise.
        """
        s, p = np.asarray(state, dtype=np.float64), np.asarray(prev_state, dtype=np.float64)
        progress = -(s[IDX["x"]] - p[IDX["x"]])
        if bool(self.fallen(s)):
            return float(progress + FALL_PENALTY)
        return float(progress - SURVIVAL_REWARD * self.dt)

    def cost(self, state: np.ndarray) -> float:
        """State cost: :data:`FALL_PENALTY` for a fallen state, else 0 (the target costs nothing).

        Walking and surviving are rewards of a *step* (:meth:`step_cost`), not of a state: a state
        on its own has moved nowhere and survived no time.
        """
        return FALL_PENALTY if bool(self.fallen(state)) else 0.0

    def success(self, history: np.ndarray) -> bool:
        """Whether the trial walked :data:`SUCCESS_DISTANCE` without falling.

        Args:
            history: Either ``(T, 14)`` reached states (the hip must end at ``x >= SUCCESS_DISTANCE``;
                the start is at ``x = 0``) or ``(T,)`` per-step costs (no step charged the fall
                penalty and the distance walked, the negated sum less the survival reward of the
                ``T`` steps, is at least ``SUCCESS_DISTANCE``).

        Returns:
            ``False`` for an empty history.
        """
        h = np.asarray(history, dtype=np.float64)
        if h.ndim == 2 and h.shape[1] == len(STATE_NAMES):
            if h.shape[0] == 0:
                return False
            return bool(not np.any(self.fallen(h)) and h[-1, IDX["x"]] >= SUCCESS_DISTANCE)
        if h.ndim == 1:
            if h.shape[0] == 0:
                return False
            walked = -float(np.sum(h)) - SURVIVAL_REWARD * self.dt * h.shape[0]
            return bool(np.all(h < FALL_PENALTY / 2.0) and walked >= SUCCESS_DISTANCE - 1e-9)
        raise ValueError(f"history must be (T, 14) states or (T,) costs, got shape {h.shape}")
