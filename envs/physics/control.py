"""The control stack of the paper's Fig. 5, and the safety shield in front of it.

- ``ForceShield``: independent of any learner. Clamps set-points to ``[0, max_setpoint]``, maps
  NaN/inf to a safe retreat (0 N), limits their slew rate, and trips (ends the episode) if the
  measured force ever passes ``hard_limit``.
- ``PIForceController``: a PI loop on the (low-pass filtered) measured force along the beam axis,
  with the set-point fed forward and an anti-windup clamp; outputs the axial force to exert.
- ``orientation_target``: the probe perpendicular to the skin under the lens (the paper's
  orientation regulator: 'perpendicularly points towards the closest point on the surface'),
  using the mean normal over the lens footprint (a plane fit, as a depth camera would give).
- ``PathPlanner``: lateral target = the spinous process (ground truth until a detector exists),
  caudo-cranial speed 0.003 m/s (Sec. VI-A) while scanning.
- ``operational_space_torques``: hybrid force/motion operational-space control with gravity and
  Coriolis compensation: motion control in the 5 directions other than the beam axis, the force
  controller's output along it.

Examples:
    >>> shield = ForceShield()
    >>> [shield.sanitize(v)[0] for v in (5.0, 1e6, -5.0, float("nan"))]
    [5.0, 20.0, 0.0, 0.0]
    >>> pi = PIForceController()
    >>> out = pi.update(setpoint=5.0, measured=4.0, dt=0.002)
    >>> out > 5.0  # pushes harder than the set-point while below it
    True
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SCAN_SPEED_M_PER_S = 0.003
"""Caudo-cranial probe speed while scanning (paper Sec. VI-A)."""
DEFAULT_MAX_SETPOINT_N = 20.0
"""Largest force set-point the shield passes: twice the default 10 N learning constraint, so that
staying under the constraint is the learner's doing, not the action bounds'."""
DEFAULT_HARD_LIMIT_N = 25.0
"""Measured force at which the shield stops the episode."""
DEFAULT_SLEW_RATE_N_PER_S = 40.0
"""Fastest change of the set-point the shield passes (a step to 20 N takes 0.5 s)."""
FORCE_FILTER_HZ = 15.0
"""Cut-off of the first-order low-pass on the measured force (sensor noise 0.1 N; loop ~2-3 Hz)."""


@dataclass
class ForceShield:
    """Hard limits between any policy and the physics (independent of the learner)."""

    max_setpoint: float = DEFAULT_MAX_SETPOINT_N
    hard_limit: float = DEFAULT_HARD_LIMIT_N
    slew_rate: float = DEFAULT_SLEW_RATE_N_PER_S

    def __post_init__(self):
        for name in ("max_setpoint", "hard_limit", "slew_rate"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}={value} must be a positive finite number")
        if self.hard_limit <= self.max_setpoint:
            raise ValueError(f"hard_limit={self.hard_limit} N must exceed max_setpoint={self.max_setpoint} N")
        self.current = 0.0

    def reset(self, setpoint: float) -> None:
        """Start from ``setpoint`` (already safe)."""
        self.current = self.sanitize(setpoint)[0]

    def sanitize(self, setpoint: float) -> tuple[float, bool]:
        """A safe set-point and whether the shield changed it (non-finite -> 0 N, clamp to range)."""
        value = float(setpoint)
        if not math.isfinite(value):
            return 0.0, True
        safe = min(max(value, 0.0), self.max_setpoint)
        return safe, safe != value

    def ramp(self, target: float, dt: float) -> float:
        """Move the active set-point towards ``target`` at no more than the slew rate."""
        step = self.slew_rate * dt
        self.current += min(max(target - self.current, -step), step)
        return self.current

    def tripped(self, measured_force: float) -> bool:
        """Whether a measured force magnitude passes the hard limit."""
        return not (measured_force <= self.hard_limit)


@dataclass
class PIForceController:
    """PI force control along the beam axis, set-point fed forward, on a filtered measurement."""

    kp: float = 2.0
    """Proportional gain (N of extra push per N of error)."""
    ki: float = 3.0
    """Integral gain (1/s)."""
    integral_limit: float = 5.0
    """Anti-windup: bound on the integral term (N)."""
    integrate_within: float = 0.5
    """Anti-windup: integrate only while the error is below this (N); the feed-forward and the
    proportional term carry the transients, the integral removes the steady offset."""
    filter_hz: float = FORCE_FILTER_HZ

    def __post_init__(self):
        self.reset()

    def reset(self, measured: float = 0.0) -> None:
        """Clear the integrator; start the filter at ``measured``."""
        self.integral = 0.0
        self.filtered = float(measured)

    def update(self, setpoint: float, measured: float, dt: float) -> float:
        """Axial force to exert now (N, >= 0)."""
        alpha = 1.0 - math.exp(-2.0 * math.pi * self.filter_hz * dt)
        self.filtered += alpha * (measured - self.filtered)
        error = setpoint - self.filtered
        if abs(error) < self.integrate_within:  # conditional integration: no wind-up during transients
            self.integral = min(max(self.integral + self.ki * error * dt, -self.integral_limit), self.integral_limit)
        return max(setpoint + self.kp * error + self.integral, 0.0)


def orientation_target(normal: np.ndarray) -> np.ndarray:
    """Rotation (columns: lateral, elevation, beam) with the beam along ``-normal``, lateral ~ world x."""
    beam = -normal / np.linalg.norm(normal)
    lateral = np.array([1.0, 0.0, 0.0]) - beam[0] * beam
    lateral /= np.linalg.norm(lateral)
    return np.stack([lateral, cross3(beam, lateral), beam], axis=1)


@dataclass
class PathPlanner:
    """Where the probe should be along the back: the spinous process laterally, moving cranially."""

    y: float
    speed: float = 0.0
    """Caudo-cranial speed (m/s): 0 holds a key location, SCAN_SPEED_M_PER_S scans."""
    y_end: float = math.inf

    def advance(self, dt: float) -> float:
        """Move the target along the back; returns the new caudo-cranial position."""
        self.y = min(self.y + self.speed * dt, self.y_end)
        return self.y

    @property
    def finished(self) -> bool:
        """Whether a scan reached its end."""
        return self.y >= self.y_end


@dataclass(frozen=True)
class MotionGains:
    """Operational-space gains (1/s^2, 1/s, 1/s^3): critically damped at 20 rad/s by default.

    The integral term removes the steady offset that the tissue's lateral push (a sloped back)
    and sliding friction would leave in a pure PD law.
    """

    position: float = 400.0
    position_damping: float = 40.0
    position_integral: float = 2000.0
    position_integral_limit: float = 0.01
    """Bound on the integrated position error (m s)."""
    rotation: float = 400.0
    rotation_damping: float = 40.0


_SINGULARITY_DAMPING = 1e-6 * np.eye(6)
"""Regularizes the task-space inertia near kinematic singularities."""


def cross3(a, b) -> np.ndarray:
    """Cross product of two 3-vectors (``np.cross`` costs ~40 us per call; this ~2 us).

    >>> cross3([1.0, 0.0, 0.0], [0.0, 1.0, 0.0]).tolist()
    [0.0, 0.0, 1.0]
    """
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def axis_angle_matrix(axis, angle: float) -> np.ndarray:
    """Rotation matrix about unit ``axis`` by ``angle`` rad (Rodrigues).

    >>> axis_angle_matrix([0.0, 0.0, 1.0], math.pi / 2).round(6).tolist()[0]
    [0.0, -1.0, 0.0]
    """
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


def rotation_error(R: np.ndarray, R_target: np.ndarray) -> np.ndarray:
    """Small-angle rotation vector taking ``R`` to ``R_target`` (world frame): 0.5 sum_i r_i x t_i.

    >>> rotation_error(np.eye(3), np.eye(3)).tolist()
    [0.0, 0.0, 0.0]
    """
    # sum_i r_i x t_i with r_i, t_i the columns: the axial vector of T R^T - R T^T
    A = R_target @ R.T
    return 0.5 * np.array([A[2, 1] - A[1, 2], A[0, 2] - A[2, 0], A[1, 0] - A[0, 1]])


def task_space_inertia(J: np.ndarray, M_inv_JT: np.ndarray) -> np.ndarray:
    """The operational-space inertia ``(J M^-1 J^T)^-1`` (6 x 6), regularized near singularities."""
    return np.linalg.inv(J @ M_inv_JT + _SINGULARITY_DAMPING)


def operational_space_torques(J: np.ndarray, task_inertia: np.ndarray, bias: np.ndarray, velocity: np.ndarray,
                              position_error: np.ndarray, rotation_err: np.ndarray, beam: np.ndarray,
                              axial_force: float, gains: MotionGains, position_integral=None) -> np.ndarray:
    """Joint torques: motion control off the beam axis, ``axial_force`` along it, bias compensated.

    Args:
        J: (6, nv) site Jacobian (translation rows, then rotation rows), world frame.
        task_inertia: ``task_space_inertia(J, M^-1 J^T)``; it changes slowly, so a caller may
            refresh it once per control frame rather than every physics step.
        bias: ``qfrc_bias`` (gravity, Coriolis), compensated.
        velocity: (6,) site twist ``J qdot``.
        beam: unit beam axis (world); position errors along it are ignored (force controlled).
        position_integral: integrated off-axis position error (m s), or None.
    """
    off_axis_error = position_error - float(position_error @ beam) * beam
    linear = gains.position * off_axis_error - gains.position_damping * velocity[:3]
    if position_integral is not None:
        linear = linear + gains.position_integral * position_integral
    accel = np.concatenate([linear, gains.rotation * rotation_err - gains.rotation_damping * velocity[3:]])
    wrench = task_inertia @ accel
    wrench[:3] += axial_force * beam
    return J.T @ wrench + bias
