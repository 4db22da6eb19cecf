"""The planar biped's card: its facts as data, from its config (read by everything that is not its simulation).

Where it sits: :mod:`robots.cards` lists it; the spec validator, the learner's strategies (the gait's search
box and parameter names), the blueprint and the launcher read it. Importing it needs only :mod:`schemas`.

State: MuJoCo's ``qpos`` then ``qvel`` over ``rootx, rootz, pitch, hip_left, knee_left, hip_right,
knee_right`` (named ``x, z, pitch, ...`` and ``..._dot``; the pitch and the four joints are angles);
four torques. The ``walk`` task scores trials itself (distance walked, survival, falls: see
:mod:`robots.biped.task`), so it carries no Gaussian start and no saturating cost: the model-based methods do
not plan it. Success: no fall and at least :data:`SUCCESS_DISTANCE` walked. Policies: the linear one and the
8-parameter gait controller (:mod:`robots.biped.gait`) with its search box :data:`GAIT_BOUNDS`. Behaviour
descriptor (quality diversity, damage recovery): :data:`DESCRIPTOR_NAMES` in the box
:data:`DESCRIPTOR_LOW`/:data:`DESCRIPTOR_HIGH`, also on the card as ``card.descriptor``. A damaged config
(docs/damage.md) has the same card: damage changes the physics, not the layout.
"""

from __future__ import annotations

from schemas.robots import (
    ActionDim,
    BipedConfig,
    DescriptorCard,
    DisplayHints,
    PolicyCard,
    ProgressSuccess,
    RobotCard,
    StateDim,
    TaskCard,
)

#: Joint names in state order (positions first, then the same order for velocities).
JOINTS = ("rootx", "rootz", "pitch", "hip_left", "knee_left", "hip_right", "knee_right")
#: Names of the state dimensions: 7 positions then 7 velocities.
POSITIONS = ("x", "z", "pitch", "hip_left", "knee_left", "hip_right", "knee_right")
STATE_NAMES = (*POSITIONS, *(f"{n}_dot" for n in POSITIONS))
#: The angle dimensions (the torso pitch and the four joints).
ANGLES = ("pitch", "hip_left", "knee_left", "hip_right", "knee_right")
#: The actuators, in action order.
ACTIONS = ("hip_left", "knee_left", "hip_right", "knee_right")
#: Distance (m) a successful trial must walk without falling.
SUCCESS_DISTANCE = 1.0
#: The gait controller's parameter names, in vector order (see :mod:`robots.biped.gait`).
GAIT_PARAM_NAMES = ("swing_time", "swing_hip", "swing_knee", "stance_knee", "torso_lean", "c_d", "c_v", "gain")
#: Search box of the gait parameters, one ``(low, high)`` per entry of :data:`GAIT_PARAM_NAMES`.
GAIT_BOUNDS: tuple[tuple[float, float], ...] = (
    (0.10, 0.50),
    (-0.20, 0.80),
    (0.00, 1.50),
    (0.00, 0.60),
    (-0.30, 0.30),
    (-1.0, 2.0),
    (-0.5, 1.0),
    (0.2, 2.0),
)
#: The behaviour descriptor every biped trial reports (``TrialResult.descriptor``, computed by the sim worker in
#: :mod:`robots.biped.descriptor`): the duty factor of each foot, the fraction of the trial's control steps in
#: which it touched the ground, in this order.
DESCRIPTOR_NAMES = ("duty_left", "duty_right")
#: The descriptor's box (known a priori: fractions): lower bounds, one per :data:`DESCRIPTOR_NAMES` entry.
DESCRIPTOR_LOW = (0.0, 0.0)
#: Upper bounds of the descriptor's box.
DESCRIPTOR_HIGH = (1.0, 1.0)


def card(config: BipedConfig) -> RobotCard:
    """The card of the biped ``config`` (the torque bounds follow ``max_torque``)."""
    tau = float(config.max_torque)
    walk = TaskCard(name="walk", description="walk forward as far as possible in the trial without falling",
                    success=ProgressSuccess(state="x", distance=SUCCESS_DISTANCE))
    gait = PolicyCard(kind="gait", params=list(GAIT_PARAM_NAMES), bounds=list(GAIT_BOUNDS))
    display = DisplayHints(plotted=["x", "z", "pitch", "x_dot"],
                           ranges={"z": (0.0, 1.5), "pitch": (-1.6, 1.6), "x_dot": (-1.0, 2.5)},
                           track="torso", eye=(0.5, -3.0, 1.0), target=(0.0, 0.0, 0.6))
    return RobotCard(
        name="biped",
        states=[StateDim(name=n, angle=n in ANGLES) for n in STATE_NAMES],
        actions=[ActionDim(name=n, low=-tau, high=tau) for n in ACTIONS],
        dt=config.dt, noise_std=config.noise_std, tasks=[walk],
        policies=[PolicyCard(kind="linear"), gait], display=display,
        descriptor=DescriptorCard(names=list(DESCRIPTOR_NAMES), low=list(DESCRIPTOR_LOW), high=list(DESCRIPTOR_HIGH)))
