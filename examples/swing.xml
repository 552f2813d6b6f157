<!-- A pendulum on a weak motor (examples/swing_task.py): too weak to lift it straight up,
     so the planner has to pump energy in by swinging. -->
<mujoco model="swing">
  <option timestep="0.01"/>
  <worldbody>
    <light pos="0 -2 3" dir="0 1 -1"/>
    <geom type="plane" pos="0 0 -1.3" size="2 2 0.1" rgba="0.8 0.8 0.8 1"/>
    <body name="pole">
      <joint name="hinge" type="hinge" axis="0 1 0" damping="0.05"/>
      <geom type="capsule" fromto="0 0 0 0 0 -1" size="0.05" rgba="0.2 0.4 0.8 1"/>
    </body>
  </worldbody>
  <actuator>
    <motor joint="hinge" gear="20" ctrlrange="-1 1" ctrllimited="true"/>
  </actuator>
</mujoco>
