"""The control stack of the paper's Fig. 5, and the safety shield in front of it.

- ``ForceShield``: independent of any learner. Clamps set-points to ``[0, max_setpoint]``, maps
  NaN/inf to a safe retreat (0 N), limits their slew rate, and trips (ends the episode) if the
  measured force ever passes ``hard_limit``.
- ``PIForceController``: a PI loop on the (low-pass filtered) measured force along the beam axis,
  with the set-point fed forward and an anti-windup clamp; outputs the axial force to exert.
- ``orientation_target``: the probe perpendicular to the skin under the lens (the paper's
  orientation regulator: 'perpendicularly points towards the closest point on the surface'),
  using the mean normal over the lens footprint (a plane fit, as a depth camera would give).
- ``PathPlanner``: where the probe goes along the back, caudo-cranially at 0.003 m/s (Sec. VI-A) while
  scanning; the lateral target is the spinous process as the detector-steered tracker estimates it
  (``steering.ProcessTracker``), or the true tip in the ``planner="truth"`` ablation (``UltrasoundSim``).
- ``operational_space_torques``: hybrid force/motion operational-space control with gravity and
  Coriolis compensation: motion control in the 5 directions other than the beam axis, the force
  controller's output along it.

The math a physics step runs (the shield's ramp, the PI update, the torques, rotation errors and cross
products) is compiled with numba (``cache=True``) so that ``envs/physics/control_cycle.py`` can run a whole
control cycle in one compiled call; the classes keep their state in small float64 arrays that the
compiled cycle updates in place. The small products are written out as loops in a fixed order, so a
Python caller and the compiled cycle get the same numbers bit for bit.

Examples:
    >>> shield = ForceShield()
    >>> [shield.sanitize(v)[0] for v in (5.0, 1e6, -5.0, float("nan"))]
    [5.0, 20.0, 0.0, 0.0]
    >>> shield.reset(0.0)
    >>> [round(shield.ramp(20.0, dt=0.1), 6) for _ in range(3)]  # 40 N/s: 4 N per 0.1 s
    [4.0, 8.0, 12.0]
    >>> pi = PIForceController()
    >>> out = pi.update(setpoint=5.0, measured=4.0, dt=0.002)
    >>> out > 5.0  # pushes harder than the set-point while below it
    True
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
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
        self.state = np.zeros(1)
        """``[current]``: the active set-point (N), updated in place by the compiled control cycle."""

    @property
    def current(self) -> float:
        """The active set-point (N): where the ramp has got to."""
        return float(self.state[0])

    @current.setter
    def current(self, value: float) -> None:
        self.state[0] = value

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
        return ramp_toward(self.state, float(target), self.slew_rate * dt)

    def tripped(self, measured_force: float) -> bool:
        """Whether a measured force magnitude passes the hard limit (NaN counts as passing)."""
        return exceeds(float(measured_force), self.hard_limit)


@numba.njit(cache=True, nogil=True)
def ramp_toward(state, target, max_step):
    """Move ``state[0]`` (the active set-point) towards ``target`` by at most ``max_step``; returns it."""
    state[0] += min(max(target - state[0], -max_step), max_step)
    return state[0]


@numba.njit(cache=True, nogil=True)
def exceeds(measured, limit):
    """Whether ``measured`` passes ``limit``; NaN does."""
    return not (measured <= limit)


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
        self.state = np.zeros(2)
        """``[integral, filtered]`` (N, N), updated in place by the compiled control cycle."""
        self.reset()

    @property
    def integral(self) -> float:
        """The integral term (N)."""
        return float(self.state[0])

    @property
    def filtered(self) -> float:
        """The low-pass filtered measured force (N)."""
        return float(self.state[1])

    @property
    def params(self) -> np.ndarray:
        """``[kp, ki, integral_limit, integrate_within, filter_hz]``: what ``pi_update`` takes."""
        return np.array([self.kp, self.ki, self.integral_limit, self.integrate_within, self.filter_hz])

    def reset(self, measured: float = 0.0) -> None:
        """Clear the integrator; start the filter at ``measured``."""
        self.state[:] = (0.0, float(measured))

    def update(self, setpoint: float, measured: float, dt: float) -> float:
        """Axial force to exert now (N, >= 0)."""
        return pi_update(self.state, self.params, float(setpoint), float(measured), float(dt))


@numba.njit(cache=True, nogil=True)
def pi_update(state, params, setpoint, measured, dt):
    """One PI step on ``state = [integral, filtered]`` (in place) with ``params`` (``PIForceController.params``);
    returns the axial force to exert (N, >= 0)."""
    kp, ki, integral_limit, integrate_within, filter_hz = params[0], params[1], params[2], params[3], params[4]
    alpha = 1.0 - math.exp(-2.0 * math.pi * filter_hz * dt)
    state[1] += alpha * (measured - state[1])
    error = setpoint - state[1]
    if abs(error) < integrate_within:  # conditional integration: no wind-up during transients
        state[0] = min(max(state[0] + ki * error * dt, -integral_limit), integral_limit)
    return max(setpoint + kp * error + state[0], 0.0)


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

    @property
    def vector(self) -> np.ndarray:
        """``[position, position_damping, position_integral, rotation, rotation_damping]``: what
        ``operational_space_torques`` takes."""
        return np.array([self.position, self.position_damping, self.position_integral, self.rotation,
                         self.rotation_damping])


_SINGULARITY_DAMPING = 1e-6 * np.eye(6)
"""Regularizes the task-space inertia near kinematic singularities."""


@numba.njit(cache=True, nogil=True)
def cross3(a, b):
    """Cross product of two float 3-vectors (``np.cross`` costs ~40 us per call; this well under 1 us).

    >>> cross3(np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])).tolist()
    [0.0, 0.0, 1.0]
    """
    out = np.empty(3)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


@numba.njit(cache=True, nogil=True)
def dot(a, b):
    """``sum_i a[i] b[i]``, summed in index order (a fixed order: the same number from every caller).

    >>> dot(np.array([1.0, 2.0, 3.0]), np.array([4.0, 5.0, 6.0]))
    32.0
    """
    total = 0.0
    for i in range(a.shape[0]):
        total += a[i] * b[i]
    return total


@numba.njit(cache=True, nogil=True)
def matvec(A, x):
    """``A @ x``, each row by ``dot`` (so ``matvec(A.T, x)`` is ``A.T @ x`` in the same fixed order).

    >>> A, x = np.array([[1.0, 2.0], [3.0, 4.0]]), np.array([1.0, -1.0])
    >>> matvec(A, x).tolist(), matvec(A.T, x).tolist()
    ([-1.0, -1.0], [-2.0, -2.0])
    """
    out = np.empty(A.shape[0])
    for i in range(A.shape[0]):
        out[i] = dot(A[i], x)
    return out


def axis_angle_matrix(axis, angle: float) -> np.ndarray:
    """Rotation matrix about unit ``axis`` by ``angle`` rad (Rodrigues).

    >>> axis_angle_matrix([0.0, 0.0, 1.0], math.pi / 2).round(6).tolist()[0]
    [0.0, -1.0, 0.0]
    """
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


@numba.njit(cache=True, nogil=True)
def rotation_error(R, R_target):
    """Small-angle rotation vector taking ``R`` to ``R_target`` (world frame): 0.5 sum_i r_i x t_i.

    >>> rotation_error(np.eye(3), np.eye(3)).tolist()
    [0.0, 0.0, 0.0]
    >>> [round(float(v), 6) for v in rotation_error(np.eye(3), axis_angle_matrix([0.0, 0.0, 1.0], 0.01))]
    [0.0, 0.0, 0.01]
    """
    # sum_i r_i x t_i with r_i, t_i the columns: the axial vector of A - A^T, A = T R^T
    out = np.empty(3)
    for k, (i, j) in enumerate(((2, 1), (0, 2), (1, 0))):
        a_ij = 0.0
        a_ji = 0.0
        for c in range(3):
            a_ij += R_target[i, c] * R[j, c]
            a_ji += R_target[j, c] * R[i, c]
        out[k] = 0.5 * (a_ij - a_ji)
    return out


def task_space_inertia(J: np.ndarray, M_inv_JT: np.ndarray) -> np.ndarray:
    """The operational-space inertia ``(J M^-1 J^T)^-1`` (6 x 6), regularized near singularities."""
    return np.linalg.inv(J @ M_inv_JT + _SINGULARITY_DAMPING)


@numba.njit(cache=True, nogil=True)
def operational_space_torques(J, task_inertia, bias, velocity, position_error, rotation_err, beam, axial_force,
                              gains, position_integral):
    """Joint torques: motion control off the beam axis, ``axial_force`` along it, bias compensated.

    Args:
        J: (6, nv) site Jacobian (translation rows, then rotation rows), world frame.
        task_inertia: ``task_space_inertia(J, M^-1 J^T)``; it changes slowly, so a caller may
            refresh it once per control frame rather than every physics step.
        bias: ``qfrc_bias`` (gravity, Coriolis), compensated.
        velocity: (6,) site twist ``J qdot``.
        beam: unit beam axis (world); position errors along it are ignored (force controlled).
        gains: ``MotionGains.vector``.
        position_integral: integrated off-axis position error (m s); zeros for a pure PD law.

    Examples:
        >>> J, zero = np.eye(6), np.zeros(3)
        >>> beam = np.array([0.0, 0.0, 1.0])
        >>> tau = operational_space_torques(J, np.eye(6), np.zeros(6), np.zeros(6), np.array([0.01, 0.0, 0.5]),
        ...                                 zero, beam, 3.0, MotionGains().vector, zero)
        >>> tau.round(6).tolist()  # 400/s^2 x 1 cm laterally; the 0.5 m along the beam is the force loop's: 3 N
        [4.0, 0.0, 3.0, 0.0, 0.0, 0.0]
    """
    along = dot(position_error, beam)
    accel = np.empty(6)
    for i in range(3):
        accel[i] = (gains[0] * (position_error[i] - along * beam[i]) - gains[1] * velocity[i]
                    + gains[2] * position_integral[i])
        accel[3 + i] = gains[3] * rotation_err[i] - gains[4] * velocity[3 + i]
    wrench = matvec(task_inertia, accel)
    for i in range(3):
        wrench[i] += axial_force * beam[i]
    torques = matvec(J.T, wrench)
    for i in range(torques.shape[0]):
        torques[i] += bias[i]
    return torques
