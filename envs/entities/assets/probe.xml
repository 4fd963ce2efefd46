<!-- Linear ultrasound probe (7.5 MHz): a handle and a flat face. Lengths and mass are the named
     constants in envs/entities/probe.py (APERTURE_M, ELEVATION_M, PROBE_LENGTH_M, PROBE_MASS_KG), which a test
     checks against this file. The probe frame: z is the beam axis (into the tissue), x the aperture
     (lateral, the image's width), y the elevation. No MuJoCo contact: the tissue force is analytic. -->
<mujoco model="probe">
  <worldbody>
    <body name="probe">
      <site name="mount" pos="0 0 0" size="0.005" rgba="0 0 1 1"/>
      <geom name="handle" type="box" size="0.014 0.011 0.045" pos="0 0 0.045" mass="0.09"
            rgba="0.2 0.2 0.25 1" contype="0" conaffinity="0"/>
      <geom name="head" type="box" size="0.021 0.007 0.0125" pos="0 0 0.1075" mass="0.03"
            rgba="0.3 0.3 0.35 1" contype="0" conaffinity="0"/>
      <geom name="lens" type="box" size="0.019 0.005 0.0005" pos="0 0 0.1195" mass="0.0001"
            rgba="0.9 0.75 0.2 1" contype="0" conaffinity="0"/>
      <site name="face" pos="0 0 0.12" size="0.003" rgba="1 1 0 1"/>
    </body>
  </worldbody>
</mujoco>
