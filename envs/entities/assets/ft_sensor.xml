<!-- Six-axis force/torque sensor between flange and probe (Robotiq FT 300: 75 mm diameter, 37.5 mm
     thick, 300 g; datasheet). MuJoCo's force/torque sensors on the tool site measure what the
     sensor body transmits to the probe subtree attached there, probe weight and inertia included:
     envs/entities/ft_sensor.py tares that and adds the datasheet noise (MuJoCo's noise attribute adds none). -->
<mujoco model="ft_sensor">
  <worldbody>
    <body name="ft_body">
      <geom name="ft_housing" type="cylinder" size="0.0375 0.01875" pos="0 0 0.01875" mass="0.3"
            rgba="0.15 0.15 0.15 1" contype="0" conaffinity="0"/>
      <site name="tool" pos="0 0 0.0375" size="0.005" rgba="0 1 0 1"/>
    </body>
  </worldbody>
</mujoco>
