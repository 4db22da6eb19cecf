<!-- A double pendulum for gplab's "Bring your own robot" example (examples/double-pendulum-pilco.yaml): two
     uniform 0.5 m, 0.5 kg links on hinges about y, a torque motor on each joint. Angles: 0 hangs down, the
     shoulder at pi with the elbow at 0 is upright; the elbow's angle is relative to the upper link. -->
<mujoco model="double_pendulum">
  <compiler angle="radian"/>
  <option timestep="0.005" gravity="0 0 -9.81" integrator="RK4"/>
  <default>
    <joint type="hinge" axis="0 1 0" damping="0.01"/>
    <geom type="capsule" size="0.025" contype="0" conaffinity="0" rgba="0.2 0.5 0.8 1"/>
  </default>
  <worldbody>
    <geom name="base" type="box" pos="0 0.06 1.2" size="0.05 0.02 0.05" rgba="0.4 0.4 0.4 1"/>
    <body name="upper" pos="0 0 1.2">
      <joint name="shoulder"/>
      <geom name="upper_link" fromto="0 0 0 0 0 -0.5" mass="0.5"/>
      <body name="lower" pos="0 0 -0.5">
        <joint name="elbow"/>
        <geom name="lower_link" fromto="0 0 0 0 0 -0.5" mass="0.5" rgba="0.8 0.4 0.2 1"/>
        <site name="tip" pos="0 0 -0.5"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder_torque" joint="shoulder" ctrlrange="-3 3"/>
    <motor name="elbow_torque" joint="elbow" ctrlrange="-3 3"/>
  </actuator>
</mujoco>
