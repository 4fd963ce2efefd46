"""The MuJoCo scene's parts as dm_control entities: the xArm6 arm, the F/T sensor, the probe, the arena."""
