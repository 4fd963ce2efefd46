"""The UFACTORY xArm6 as a dm_control composer entity (MJCF in ``assets/xarm6.xml``).

Kinematics from the vendor's published model (UFACTORY's xarm_description URDF, ``xarm6.urdf.xacro``;
the values are listed in docs/facts.md, "Robot"):
six revolute joints, each turning about its own z axis, with the joint origins below.

Examples:
    >>> from capo_rl.envs.entities.xarm6 import XArm6
    >>> arm = XArm6()
    >>> [j.name for j in arm.joints], arm.flange.name
    (['joint1', 'joint2', 'joint3', 'joint4', 'joint5', 'joint6'], 'flange')
    >>> from dm_control.entities.manipulators.base import RobotArm
    >>> isinstance(arm, RobotArm), arm.attachment_site is arm.flange, len(arm.actuators)
    (True, True, 6)
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from dm_control import composer
from dm_control.entities.manipulators.base import RobotArm

from capo_rl.envs.entities.base import Element, FileEntity, MJCFObservable

ASSET = Path(__file__).parent / "assets" / "xarm6.xml"

JOINT_NAMES = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6")
JOINT_ORIGINS: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = (
    ((0.0, 0.0, 0.267), (0.0, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (-math.pi / 2, 0.0, 0.0)),
    ((0.0535, -0.2845, 0.0), (0.0, 0.0, 0.0)),
    ((0.0775, 0.3425, 0.0), (-math.pi / 2, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (math.pi / 2, 0.0, 0.0)),
    ((0.076, 0.097, 0.0), (-math.pi / 2, 0.0, 0.0)),
)
"""URDF joint origins ``(xyz [m], rpy [rad])`` of joints 1-6 (xarm_description, xarm6.urdf.xacro)."""
JOINT_LIMITS = (
    (-2 * math.pi, 2 * math.pi), (-2.059, 2.0944), (-3.927, 0.19198),
    (-2 * math.pi, 2 * math.pi), (-1.69297, math.pi), (-2 * math.pi, 2 * math.pi),
)
"""Joint position limits [rad] (xarm6.urdf.xacro)."""
JOINT_EFFORTS = (50.0, 50.0, 32.0, 32.0, 32.0, 20.0)
"""Joint effort limits [N m] (xarm6.urdf.xacro), the motors' ctrlrange."""


def urdf_forward_kinematics(q: np.ndarray) -> np.ndarray:
    """Flange pose (4 x 4) from the URDF chain ``T = prod_i Origin_i Rz(q_i)``, independent of MuJoCo.

    >>> np.round(urdf_forward_kinematics(np.zeros(6))[:3, 3], 4).tolist()
    [0.207, 0.0, 0.112]
    """
    T = np.eye(4)
    for (xyz, rpy), qi in zip(JOINT_ORIGINS, q, strict=True):
        T = T @ _origin(xyz, rpy) @ _rot_z(qi)
    return T


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    R = np.eye(4)
    R[:2, :2] = [[c, -s], [s, c]]
    return R


def _origin(xyz, rpy) -> np.ndarray:
    """URDF origin: translation, then fixed-axis roll-pitch-yaw (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    r, p, y = rpy
    cx, sx, cy, sy, cz, sz = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = Rz @ Ry @ Rx
    T[:3, 3] = xyz
    return T


class XArm6Observables(composer.Observables):
    """Joint positions and velocities, and the flange position."""

    joint_positions = MJCFObservable("qpos", "joints")
    joint_velocities = MJCFObservable("qvel", "joints")
    flange_position = MJCFObservable("xpos", "flange")


class XArm6(FileEntity, RobotArm):
    """The arm, a dm_control ``RobotArm``: six hinge joints, six torque motors (efforts as ctrlrange), and the
    ``flange`` site, its wrist and attachment site (the F/T sensor and probe mount there)."""

    ASSET = ASSET
    OBSERVABLES = XArm6Observables
    joints = Element("joint", JOINT_NAMES, "The six joints, base to flange.")
    actuators = Element("actuator", JOINT_NAMES, "The six torque motors.")
    flange = Element("site", "flange", "The tool flange site (the F/T sensor and probe mount here).")

    @property
    def wrist_site(self):
        """``RobotArm``'s wrist site, and so its ``attachment_site``: the flange."""
        return self.flange
