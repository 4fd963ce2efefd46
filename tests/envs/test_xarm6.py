"""The xArm6 entity against the vendor's kinematics: an independent URDF forward-kinematics oracle."""

from __future__ import annotations

import numpy as np
import pytest
from dm_control import mjcf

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
