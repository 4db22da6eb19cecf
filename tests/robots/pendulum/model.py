"""The toy pendulum's MJCF: a uniform rod hanging from a hinge about ``-y``, a torque motor, no contacts."""

from __future__ import annotations

from tests.robots.pendulum.card import PendulumConfig

_TEMPLATE = """\
<mujoco model="pendulum">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="{timestep!r}" integrator="RK4" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>
  <worldbody>
    <body name="rod" pos="0 0 0">
      <joint name="hinge" type="hinge" axis="0 -1 0" damping="0.01"/>
      <inertial pos="0 0 {com!r}" mass="{mass!r}" diaginertia="{inertia!r} {inertia!r} 1e-6"/>
      <geom name="rod" type="capsule" fromto="0 0 0 0 0 {tip!r}" size="0.01"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="torque" joint="hinge" gear="1" ctrlrange="{low!r} {high!r}" ctrllimited="true"/>
  </actuator>
</mujoco>
"""


def pendulum_mjcf(config: PendulumConfig) -> str:
    """The MJCF document of ``config``."""
    length, mass = float(config.length), float(config.mass)
    return _TEMPLATE.format(timestep=float(config.dt) / int(config.substeps), com=-length / 2.0, mass=mass,
                            inertia=mass * length**2 / 12.0, tip=-length, low=-float(config.max_torque),
                            high=float(config.max_torque))
