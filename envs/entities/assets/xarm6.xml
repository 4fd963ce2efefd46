<!-- UFACTORY xArm6 from the vendor's published kinematics (UFACTORY's xarm_description URDF,
     xarm6.urdf.xacro; tabulated in docs/facts.md, "Robot"): joint origins (m, rad), limits (rad) and efforts (N m). Each URDF joint
     origin becomes the pose of a child body; each joint turns about its body's z axis. Geometry
     is primitive capsules (visual and collision stand-ins); masses are rough link masses.
     Limits and efforts are duplicated as named constants in envs/entities/xarm6.py, which tests them. -->
<mujoco model="xarm6">
  <compiler angle="radian" eulerseq="XYZ" autolimits="true"/>
  <default>
    <joint type="hinge" axis="0 0 1" damping="2" armature="0.1"/>
    <geom type="capsule" size="0.045" rgba="0.85 0.85 0.88 1" contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <body name="link_base">
      <geom name="base" type="cylinder" size="0.06 0.06" pos="0 0 0.06" mass="2.7"/>
      <body name="link1" pos="0 0 0.267">
        <joint name="joint1" range="-6.283185307 6.283185307"/>
        <geom name="link1" fromto="0 0 -0.14 0 0 0" mass="2.3"/>
        <body name="link2" euler="-1.570796327 0 0">
          <joint name="joint2" range="-2.059 2.0944"/>
          <geom name="link2" fromto="0 0 0 0.0535 -0.2845 0" mass="2.0"/>
          <body name="link3" pos="0.0535 -0.2845 0">
            <joint name="joint3" range="-3.927 0.19198"/>
            <geom name="link3" fromto="0 0 0 0.0775 0.3425 0" mass="1.5"/>
            <body name="link4" pos="0.0775 0.3425 0" euler="-1.570796327 0 0">
              <joint name="joint4" range="-6.283185307 6.283185307"/>
              <geom name="link4" size="0.04" fromto="0 0 -0.1 0 0 0" mass="1.3"/>
              <body name="link5" euler="1.570796327 0 0">
                <joint name="joint5" range="-1.69297 3.141592654"/>
                <geom name="link5" size="0.04" fromto="0 0 0 0.076 0.097 0" mass="1.0"/>
                <body name="link6" pos="0.076 0.097 0" euler="-1.570796327 0 0">
                  <joint name="joint6" range="-6.283185307 6.283185307"/>
                  <geom name="link6" type="cylinder" size="0.04 0.01" mass="0.2"/>
                  <site name="flange" pos="0 0 0" size="0.01" rgba="1 0 0 1"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="joint1" joint="joint1" ctrlrange="-50 50"/>
    <motor name="joint2" joint="joint2" ctrlrange="-50 50"/>
    <motor name="joint3" joint="joint3" ctrlrange="-32 32"/>
    <motor name="joint4" joint="joint4" ctrlrange="-32 32"/>
    <motor name="joint5" joint="joint5" ctrlrange="-32 32"/>
    <motor name="joint6" joint="joint6" ctrlrange="-20 20"/>
  </actuator>
</mujoco>
