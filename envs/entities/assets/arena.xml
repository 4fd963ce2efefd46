<!-- The room: floor, lights, the phantom's table and a camera on the scene. The arm's base is the
     world origin; the table top is at z = 0 (the arm stands on the same table). Physics timestep:
     4 ms (250 Hz), set so that the stiffest tissue state stays far inside the explicit integrator's limit
     (envs/simulator.py derives and tests this). No MuJoCo contacts are used: the tissue is analytic. -->
<mujoco model="arena">
  <option timestep="0.004" gravity="0 0 -9.81" integrator="implicitfast">
    <flag contact="disable"/>
  </option>
  <visual>
    <global offwidth="800" offheight="600"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.82 0.84 0.86" rgb2="0.72 0.74 0.76" width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light name="key" pos="0.6 -0.8 1.6" dir="-0.3 0.5 -1" diffuse="0.6 0.6 0.6"/>
    <geom name="floor" type="plane" size="2 2 0.05" pos="0 0 -0.75" material="grid" contype="0" conaffinity="0"/>
    <geom name="table" type="box" size="0.45 0.45 0.375" pos="0.25 0 -0.375" rgba="0.55 0.45 0.35 1" contype="0" conaffinity="0"/>
    <camera name="scene" pos="1.25 -0.95 0.85" xyaxes="0.6 0.8 0 -0.35 0.26 0.9" fovy="45"/>
  </worldbody>
</mujoco>
