"""MJCF model of the planar biped, generated from a :class:`schemas.specs.BipedConfig`.

This is the physics half of the biped robot (the task half is :mod:`robots.biped.task`, the gait
controller :mod:`robots.biped.gait`). The robot is held in its sagittal plane as a boom would hold it:
the torso carries three unactuated root joints and nothing else constrains it, so it can fall.

Bodies and joints (all hinges turn about axes parallel to ``y``; ``x`` forward, ``z`` up):

* ``torso``: root joints ``rootx`` (slide along ``x``), ``rootz`` (slide along ``z``) and ``pitch``
  (hinge about ``+y``), all placed at the hip point, so ``rootx``/``rootz`` are the hip's coordinates
  and ``pitch > 0`` leans the torso forward. A uniform rod of :data:`TORSO_LENGTH` above the hips.
* ``thigh_left`` / ``thigh_right``: hinge ``hip_<side>`` about ``-y`` at the hip point, so a positive
  hip angle swings the thigh forward (flexion). Uniform rods of ``thigh_length`` hanging down.
* ``shank_left`` / ``shank_right``: hinge ``knee_<side>`` about ``+y`` at the thigh's end, limited to
  ``[0, KNEE_MAX]``, so ``0`` is a straight leg and a positive angle folds the foot backwards.
  Uniform rods of ``shank_length`` ending in a spherical foot of radius :data:`FOOT_RADIUS`.

The legs sit at ``y = +-LEG_OFFSET`` for drawing only; robot geoms collide with the ground plane but
never with each other. Four torque motors (``hip_left``, ``knee_left``, ``hip_right``, ``knee_right``)
have ``ctrlrange = [-max_torque, max_torque]``. Joints have a little damping and armature (reflected
motor inertia), the integrator is ``implicitfast`` with timestep ``dt / substeps``.

Damage (:class:`~schemas.robots.BipedConfig`'s damage fields, docs/damage.md) changes only this model:

* ``strength_<joint>`` is the motor's ``gear``: the joint gets ``strength * command`` (0: a dead motor), while the
  command range stays ``[-max_torque, max_torque]``;
* ``thigh_length_<side>`` / ``shank_length_<side>`` replace that leg's lengths (its rods, masses unchanged);
* ``lock_<joint>`` adds a joint equality holding the joint at that angle (MuJoCo's soft constraint, made as
  stiff as it integrates stably: :data:`LOCK_STEPS`; within about a milliradian under the biped's loads);
* ``extra_torso_mass`` is a load at the torso's centre of mass: the torso's mass grows, its rotational
  inertia does not (a point mass at the centre).
"""

from __future__ import annotations

from schemas.robots import BIPED_JOINTS, HIP_LOCK_RANGE, KNEE_LOCK_RANGE, BipedConfig

#: Gravitational acceleration (m/s^2).
GRAVITY = 9.81
#: Length of the torso rod above the hip point (m); its centre of mass is half-way up.
TORSO_LENGTH = 0.5
#: Radius of the spherical feet (m); the foot centre is at the end of the shank.
FOOT_RADIUS = 0.04
#: Radius of the drawn (and colliding) limb capsules (m).
LIMB_RADIUS = 0.03
#: Lateral offset of each leg from the plane of motion, for drawing only (m).
LEG_OFFSET = 0.06
#: Hip range ``[low, high]`` (rad, positive = thigh forward); a hip may be locked anywhere in it.
HIP_RANGE = HIP_LOCK_RANGE
#: Upper knee limit (rad); the lower limit is 0 (straight leg); a knee may be locked anywhere in between.
KNEE_MAX = KNEE_LOCK_RANGE[1]
#: Damping of the actuated joints (N m s/rad).
JOINT_DAMPING = 0.5
#: Armature of the actuated joints (kg m^2).
JOINT_ARMATURE = 0.05
#: Time constant of a lock (its equality's ``solref``), in physics timesteps: 2, the stiffest MuJoCo integrates
#: stably. At MuJoCo's default (0.02 s) a knee held at 0.3 rad strayed 0.016 rad under the gait and 40 N m pulls;
#: at 2 steps (0.004 s) 0.0009 rad.
LOCK_STEPS = 2

_LEG = """\
      <body name="thigh_{side}" pos="0 {y!r} 0">
        <joint name="hip_{side}" type="hinge" axis="0 -1 0" range="{hip_lo!r} {hip_hi!r}"
               damping="{damping!r}" armature="{armature!r}"/>
        <inertial pos="0 0 {thigh_com!r}" mass="{thigh_mass!r}" diaginertia="{thigh_i!r} {thigh_i!r} {thin_i!r}"/>
        <geom name="thigh_{side}" type="capsule" fromto="0 0 0 0 0 {thigh_end!r}" size="{limb!r}" rgba="{rgba}"/>
        <body name="shank_{side}" pos="0 0 {thigh_end!r}">
          <joint name="knee_{side}" type="hinge" axis="0 1 0" range="0 {knee_max!r}"
                 damping="{damping!r}" armature="{armature!r}"/>
          <inertial pos="0 0 {shank_com!r}" mass="{shank_mass!r}" diaginertia="{shank_i!r} {shank_i!r} {thin_i!r}"/>
          <geom name="shank_{side}" type="capsule" fromto="0 0 0 0 0 {shank_end!r}" size="{limb!r}" rgba="{rgba}"/>
          <geom name="foot_{side}" type="sphere" pos="0 0 {shank_end!r}" size="{foot!r}" rgba="{rgba}"
                friction="{friction!r} 0.005 0.0001"/>
          <site name="foot_{side}" pos="0 0 {shank_end!r}" size="0.01"/>
        </body>
      </body>
"""

_MOTOR = """\
    <motor name="{joint}" joint="{joint}" gear="{gear}" ctrlrange="{neg_tau!r} {tau!r}"/>
"""

_LOCK = """\
    <joint name="lock_{joint}" joint1="{joint}" polycoef="{angle!r} 0 0 0 0" solref="{timeconst!r} 1"/>
"""

_TEMPLATE = """\
<mujoco model="biped">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <option timestep="{timestep!r}" integrator="implicitfast" gravity="0 0 {gravity!r}"/>
  <default>
    <geom contype="1" conaffinity="0" condim="3" density="0"/>
  </default>
  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>
  <worldbody>
    <light name="top" pos="0 -3 4" dir="0 1 -1"/>
    <geom name="floor" type="plane" size="50 2 0.1" contype="1" conaffinity="1"
          friction="{friction!r} 0.005 0.0001" rgba="0.8 0.8 0.8 1"/>
    <body name="torso" pos="0 0 0">
      <joint name="rootx" type="slide" axis="1 0 0" limited="false"/>
      <joint name="rootz" type="slide" axis="0 0 1" limited="false"/>
      <joint name="pitch" type="hinge" axis="0 1 0" limited="false"/>
      <inertial pos="0 0 {torso_com!r}" mass="{torso_mass!r}" diaginertia="{torso_i!r} {torso_i!r} {thin_i!r}"/>
      <geom name="torso" type="capsule" fromto="0 0 {limb!r} 0 0 {torso_len!r}" size="0.05" rgba="0.2 0.4 0.8 1"/>
      <site name="head" pos="0 0 {torso_len!r}" size="0.01"/>
{legs}    </body>
  </worldbody>
  <actuator>
{motors}  </actuator>
{equality}</mujoco>
"""


def rod_inertia(mass: float, length: float) -> float:
    """Moment of inertia of a uniform rod about an axis through its centre, across the rod."""
    return mass * length**2 / 12.0


def _gear(strength: float) -> str:
    """The motor's ``gear`` attribute: its strength scale (``"1"`` undamaged, as the model always had)."""
    return "1" if strength == 1.0 else repr(float(strength))


def biped_mjcf(config: BipedConfig) -> str:
    """Generate the MJCF XML of a biped.

    Args:
        config: Physical parameters (masses, limb lengths, torque bound, ground friction, control
            period and physics sub-steps) and damage (see the module docstring); an undamaged config gives the
            model the biped always had, byte for byte.

    Returns:
        The MJCF document as a string, ready for ``mujoco.MjModel.from_xml_string``.
    """
    friction = float(config.friction)
    legs = "".join(
        _LEG.format(
            side=side,
            y=y,
            hip_lo=HIP_RANGE[0],
            hip_hi=HIP_RANGE[1],
            knee_max=KNEE_MAX,
            damping=JOINT_DAMPING,
            armature=JOINT_ARMATURE,
            thigh_com=-thigh / 2.0,
            thigh_mass=float(config.thigh_mass),
            thigh_i=rod_inertia(float(config.thigh_mass), thigh),
            thigh_end=-thigh,
            shank_com=-shank / 2.0,
            shank_mass=float(config.shank_mass),
            shank_i=rod_inertia(float(config.shank_mass), shank),
            shank_end=-shank,
            thin_i=1e-4,
            limb=LIMB_RADIUS,
            foot=FOOT_RADIUS,
            friction=friction,
            rgba=rgba,
        )
        for side, y, rgba in (("left", LEG_OFFSET, "0.9 0.5 0.1 1"), ("right", -LEG_OFFSET, "0.1 0.7 0.3 1"))
        for thigh, shank in (config.leg(side),)
    )
    tau = float(config.max_torque)
    timestep = float(config.dt) / int(config.substeps)
    motors = "".join(_MOTOR.format(joint=j, gear=_gear(config.strength(j)), neg_tau=-tau, tau=tau)
                     for j in BIPED_JOINTS)
    locks = config.locks()
    lock_lines = "".join(_LOCK.format(joint=j, angle=a, timeconst=LOCK_STEPS * timestep) for j, a in locks.items())
    equality = f"  <equality>\n{lock_lines}  </equality>\n" if locks else ""
    return _TEMPLATE.format(
        timestep=timestep,
        gravity=-GRAVITY,
        friction=friction,
        torso_com=TORSO_LENGTH / 2.0,
        torso_mass=float(config.torso_mass) + float(config.extra_torso_mass),
        torso_i=rod_inertia(float(config.torso_mass), TORSO_LENGTH),
        thin_i=1e-4,
        limb=LIMB_RADIUS,
        torso_len=TORSO_LENGTH,
        legs=legs,
        motors=motors,
        equality=equality,
    )
