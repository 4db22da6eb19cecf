"""The biped's gait controller: a finite-state machine with 8 parameters (what BO tunes).

Place in the loop: the learner's BO strategy proposes a parameter vector, the sim worker builds a
:class:`GaitController` from it (``workers.sim.gait`` registers it as policy kind ``gait``) and the
rollout calls :meth:`GaitController.act` once per control step. It is pure NumPy: it reads the
state (see :mod:`robots.biped.task` for the layout and sign conventions) and the robot's geometry,
and returns the four joint torques.

The controller follows SIMBICON (Yin, Loken & van de Panne, 2007), reduced to point feet. One leg
swings while the other stands; the first swing leg is the front one (the robot then tips forward
over the rear foot), and each step has two phases:

1. *early swing* for ``swing_time`` seconds: the swing knee folds to ``swing_knee`` to clear the
   ground;
2. *late swing* until the swing foot touches the ground ahead of the stance foot (or
   :data:`LATE_SWING_TIMEOUT` passes): the swing knee extends to the stance knee's bend, so that the
   legs are equally long at touch-down; then the legs swap roles.

Throughout, the stance knee holds ``stance_knee``; the swing thigh tracks the world-frame angle
``swing_hip + c_d d + c_v v`` (``d``: centre of mass ahead of the stance foot, ``v``: its velocity;
the foot-placement feedback that balances the gait), clipped to :data:`SWING_TARGET_RANGE`, and the
stance hip holds the torso at pitch ``torso_lean``: its torque is the torso's PD torque minus the
swing hip's. The torso comes first: its torque is clipped to ``max_torque`` and the swing hip gets
only what keeps the stance hip within the bound. All loops are PD with stiffness ``gain * KP_*`` and
damping ``sqrt(gain) * KD_*``; the stance knee is stiffer than the swing knee (it carries the robot).

Parameters, in order, with their search bounds :data:`GAIT_BOUNDS`:

====  ===============  ================  ==============================================================
 #    name             bounds            meaning
====  ===============  ================  ==============================================================
 0    ``swing_time``   [0.10, 0.50] s    duration of the early-swing phase (the phase-switch threshold)
 1    ``swing_hip``    [-0.20, 0.80] rad swing-thigh target, world frame, positive forward
 2    ``swing_knee``   [0.00, 1.50] rad  swing-knee bend in early swing
 3    ``stance_knee``  [0.00, 0.60] rad  stance-knee bend (and the swing knee's in late swing)
 4    ``torso_lean``   [-0.30, 0.30] rad torso pitch target, positive forward
 5    ``c_d``          [-1.0, 2.0]       foot-placement gain on the centre of mass ahead of the stance
                                         foot (rad/m)
 6    ``c_v``          [-0.5, 1.0]       foot-placement gain on the centre-of-mass velocity (rad s/m)
 7    ``gain``         [0.2, 2.0]        stiffness scale of every PD loop
====  ===============  ================  ==============================================================
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from robots.biped.card import GAIT_BOUNDS, GAIT_PARAM_NAMES
from robots.biped.model import FOOT_RADIUS, TORSO_LENGTH
from robots.biped.task import IDX, leg_points
from schemas.specs import GAIT_PARAMS

#: A gait inside :data:`GAIT_BOUNDS` that walks: found by a (1+12) evolution strategy on the mean
#: total cost over 6 perturbed starts of 10 s (default :class:`~schemas.specs.BipedConfig`); it walks
#: about 2.6 m/s and did not fall on 18 of 20 new perturbed starts. Tests and docs use it as the
#: existence proof of a good gait in the box; BO and random search never see it.
REFERENCE_GAIT: tuple[float, ...] = (0.175, 0.177, 1.29, 0.408, -0.132, -0.05, 0.126, 0.621)
#: Hip PD gains at ``gain = 1`` (N m/rad, N m s/rad).
KP_HIP, KD_HIP = 120.0, 8.0
#: Swing-knee PD gains at ``gain = 1``.
KP_KNEE, KD_KNEE = 80.0, 3.0
#: Stance-knee PD gains at ``gain = 1`` (stiffer: the stance knee carries the robot).
KP_STANCE_KNEE, KD_STANCE_KNEE = 300.0, 10.0
#: Torso PD gains (through the stance hip) at ``gain = 1``.
KP_TORSO, KD_TORSO = 200.0, 12.0
#: Range (rad, world frame) the swing-thigh target is clipped to after the foot-placement feedback.
#: Without it, large ``c_d``/``c_v`` gains command the swing foot far ahead or behind and the legs
#: split until the hip drops below the fall height: that was the most common fall over the gait box
#: (about 55 % of 400 Sobol gaits). With the clip, the share of the box that walks 10 s rose from 13 to
#: 21 of the same 400 gaits. It equals the search range of ``swing_hip`` (the nominal target): the
#: feedback may move the target anywhere a nominal target could be, never beyond.
SWING_TARGET_RANGE = (-0.2, 0.8)
#: Longest late-swing phase before the legs swap anyway (s).
LATE_SWING_TIMEOUT = 0.4
#: A foot is in contact when its lowest point is within this height of the ground (m).
CONTACT_HEIGHT = 0.005

_SIDES = ("left", "right")


def center_of_mass_x(state: np.ndarray, masses: tuple[float, float, float], thigh: float,
                     shank: float) -> tuple[float, float]:
    """Horizontal position and velocity of the whole robot's centre of mass.

    Args:
        state: ``(14,)`` biped state.
        masses: ``(torso, thigh, shank)`` masses (kg); each limb is a uniform rod.
        thigh: Thigh length (m).
        shank: Shank length (m).

    Returns:
        ``(x_com, x_com_dot)`` (m, m/s).
    """
    s = np.asarray(state, dtype=np.float64)
    m_torso, m_thigh, m_shank = masses
    x, xd, p, pd = s[IDX["x"]], s[IDX["x_dot"]], s[IDX["pitch"]], s[IDX["pitch_dot"]]
    half = TORSO_LENGTH / 2.0
    mx = m_torso * (x + half * math.sin(p))
    mv = m_torso * (xd + half * pd * math.cos(p))
    for side in _SIDES:
        a1 = s[IDX[f"hip_{side}"]] - p
        a1d = s[IDX[f"hip_{side}_dot"]] - pd
        a2, a2d = a1 - s[IDX[f"knee_{side}"]], a1d - s[IDX[f"knee_{side}_dot"]]
        mx += m_thigh * (x + thigh / 2.0 * math.sin(a1))
        mv += m_thigh * (xd + thigh / 2.0 * a1d * math.cos(a1))
        mx += m_shank * (x + thigh * math.sin(a1) + shank / 2.0 * math.sin(a2))
        mv += m_shank * (xd + thigh * a1d * math.cos(a1) + shank / 2.0 * a2d * math.cos(a2))
    total = m_torso + 2.0 * (m_thigh + m_shank)
    return float(mx / total), float(mv / total)


assert len(GAIT_PARAM_NAMES) == len(GAIT_BOUNDS) == GAIT_PARAMS


class GaitController:
    """SIMBICON-style finite-state gait controller for :class:`robots.biped.Biped`.

    Args:
        params: The 8 gait parameters (see the module docstring); values outside
            :data:`GAIT_BOUNDS` are allowed (the bounds are a search box, not a validity range) except
            that ``swing_time`` and ``gain`` must be positive.
        robot: The biped (its ``config`` gives masses, limb lengths and the torque bound, its ``dt``
            the control period).

    Raises:
        ValueError: if there are not 8 finite parameters, or ``swing_time``/``gain`` is not positive.

    Attributes:
        swing: Index (0 left, 1 right) of the swing leg, or ``None`` before the first call.
        phase: 0 in early swing, 1 in late swing.
        steps_taken: Number of leg swaps so far.
    """

    def __init__(self, params: Any, robot: Any) -> None:
        p = np.asarray(params, dtype=np.float64).reshape(-1)
        if p.shape != (GAIT_PARAMS,) or not np.all(np.isfinite(p)):
            raise ValueError(f"a gait needs {GAIT_PARAMS} finite parameters, got {np.asarray(params).tolist()}")
        self.params = p
        (self.swing_time, self.swing_hip, self.swing_knee, self.stance_knee, self.torso_lean,
         self.c_d, self.c_v, self.gain) = (float(v) for v in p)
        if self.swing_time <= 0 or self.gain <= 0:
            raise ValueError(f"swing_time and gain must be positive, got {self.swing_time} and {self.gain}")
        c = robot.config
        self.dt = float(robot.dt)
        self.thigh, self.shank = float(c.thigh_length), float(c.shank_length)
        self.masses = (float(c.torso_mass), float(c.thigh_mass), float(c.shank_mass))
        self.max_torque = float(c.max_torque)
        self.swing: int | None = None
        self.phase = 0
        self.phase_start = 0.0
        self.steps_taken = 0

    def reset(self) -> None:
        """Forget the phase: the next call starts a new trial."""
        self.swing, self.phase, self.phase_start, self.steps_taken = None, 0, 0.0, 0

    def _feet(self, s: np.ndarray) -> list[np.ndarray]:
        return [leg_points(s, self.thigh, self.shank, side)[1] for side in _SIDES]

    def _update_phase(self, feet: list[np.ndarray], time: float) -> None:
        if self.swing is None or time <= 0.0:
            self.swing = 0 if feet[0][0] > feet[1][0] else 1
            self.phase, self.phase_start, self.steps_taken = 0, time, 0
        elapsed = time - self.phase_start
        if self.phase == 0 and elapsed >= self.swing_time - 1e-9:
            self.phase = 1
        elif self.phase == 1:
            touched = (feet[self.swing][1] - FOOT_RADIUS <= CONTACT_HEIGHT
                       and feet[self.swing][0] >= feet[1 - self.swing][0])
            if touched or elapsed >= self.swing_time + LATE_SWING_TIMEOUT - 1e-9:
                self.swing = 1 - self.swing
                self.phase, self.phase_start = 0, time
                self.steps_taken += 1

    def act(self, state: np.ndarray, t: int) -> np.ndarray:
        """Torques ``[hip_left, knee_left, hip_right, knee_right]`` for the state at control step ``t``.

        Args:
            state: ``(14,)`` observed biped state.
            t: Control step index (``t * dt`` is the time since the start; ``t = 0`` restarts the FSM).

        Returns:
            ``(4,)`` torques (N m) within ``[-max_torque, max_torque]``.
        """
        s = np.asarray(state, dtype=np.float64)
        feet = self._feet(s)
        self._update_phase(feet, t * self.dt)
        assert self.swing is not None
        sw, st = _SIDES[self.swing], _SIDES[1 - self.swing]
        kp, kd = self.gain, math.sqrt(self.gain)
        pitch, pitch_dot = s[IDX["pitch"]], s[IDX["pitch_dot"]]

        com, v = center_of_mass_x(s, self.masses, self.thigh, self.shank)
        thigh_target = self.swing_hip + self.c_d * (com - feet[1 - self.swing][0]) + self.c_v * v
        thigh_target = min(max(thigh_target, SWING_TARGET_RANGE[0]), SWING_TARGET_RANGE[1])
        thigh_angle = s[IDX[f"hip_{sw}"]] - pitch
        thigh_rate = s[IDX[f"hip_{sw}_dot"]] - pitch_dot
        tau_swing_hip = kp * KP_HIP * (thigh_target - thigh_angle) - kd * KD_HIP * thigh_rate
        tau_torso = kp * KP_TORSO * (self.torso_lean - pitch) - kd * KD_TORSO * pitch_dot
        # The torso comes first: clip its torque, then give the swing hip only what keeps the stance
        # hip (which supplies the difference) within the torque bound.
        top = self.max_torque
        tau_torso = min(max(tau_torso, -top), top)
        tau_swing_hip = min(max(tau_swing_hip, tau_torso - top, -top), tau_torso + top, top)

        def knee(side: str, target: float, gains: tuple[float, float]) -> float:
            q, qd = s[IDX[f"knee_{side}"]], s[IDX[f"knee_{side}_dot"]]
            return float(kp * gains[0] * (target - q) - kd * gains[1] * qd)

        swing_knee = self.swing_knee if self.phase == 0 else self.stance_knee
        tau = {f"hip_{sw}": tau_swing_hip, f"hip_{st}": tau_torso - tau_swing_hip,
               f"knee_{sw}": knee(sw, swing_knee, (KP_KNEE, KD_KNEE)),
               f"knee_{st}": knee(st, self.stance_knee, (KP_STANCE_KNEE, KD_STANCE_KNEE))}
        out = np.array([tau["hip_left"], tau["knee_left"], tau["hip_right"], tau["knee_right"]], dtype=np.float64)
        clipped: np.ndarray = np.clip(out, -top, top)
        return clipped
