"""The xArm6 entity against the vendor's kinematics: an independent URDF forward-kinematics oracle."""

from __future__ import annotations

import numpy as np
import pytest
from dm_control import mjcf
from dm_control.entities.manipulators.base import RobotArm

from capo_rl.envs.entities.xarm6 import JOINT_EFFORTS, JOINT_LIMITS, XArm6, urdf_forward_kinematics


@pytest.fixture(scope="module")
def physics():
    return mjcf.Physics.from_mjcf_model(XArm6().mjcf_model)


def test_zero_pose_flange_matches_the_vendor_home_position(physics):
    physics.data.qpos[:] = 0.0
    physics.forward()
    # UFACTORY documents the xArm6 flange at (207, 0, 112) mm in the zero pose
    np.testing.assert_allclose(physics.named.data.site_xpos["flange"], [0.207, 0.0, 0.112], atol=1e-9)


def test_mujoco_kinematics_equal_the_urdf_chain_at_random_poses(physics):
    rng = np.random.default_rng(0)
    lo, hi = np.array(JOINT_LIMITS).T
    for _ in range(50):
        q = rng.uniform(lo, hi)
        physics.data.qpos[:] = q
        physics.forward()
        T = urdf_forward_kinematics(q)
        np.testing.assert_allclose(physics.named.data.site_xpos["flange"], T[:3, 3], atol=1e-9)
        np.testing.assert_allclose(physics.named.data.site_xmat["flange"].reshape(3, 3), T[:3, :3], atol=1e-9)


def test_limits_and_efforts_are_the_vendor_values(physics):
    np.testing.assert_allclose(physics.model.jnt_range, np.array(JOINT_LIMITS), atol=1e-8)
    np.testing.assert_allclose(physics.model.actuator_ctrlrange[:, 1], JOINT_EFFORTS)
    assert physics.model.nu == 6 and physics.model.njnt == 6


def test_the_arm_is_a_dm_control_robot_arm_whose_attachment_site_is_the_flange():
    arm = XArm6()
    assert isinstance(arm, RobotArm) and arm.attachment_site is arm.wrist_site is arm.flange
    assert [a.name for a in arm.actuators] == [j.name for j in arm.joints]
    physics = mjcf.Physics.from_mjcf_model(arm.mjcf_model)
    arm.randomize_arm_joints(physics, np.random.RandomState(0))  # RobotArm's own helpers work on it
    lo, hi = np.array(JOINT_LIMITS).T
    q = physics.bind(arm.joints).qpos
    assert np.all((lo <= q) & (q <= hi))


def test_a_missing_element_is_named():
    from capo_rl.envs.entities.base import Element

    class Broken(XArm6):
        flange = Element("site", "no_such_site", "A site the xArm6 file lacks.")

    with pytest.raises(ValueError, match="has no site named no_such_site"):
        Broken()
