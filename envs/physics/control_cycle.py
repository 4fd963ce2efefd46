"""One control cycle of the simulator (the paper's Fig. 5 loop at the physics rate), compiled with numba.

Each 4 ms physics step runs one cycle: the tissue's force on the probe, the F/T sensor's reading, the
safety shield, the PI force loop and the operational-space torques. In Python that was some 50 small
numpy calls, 42-55 us a cycle, ten cycles a frame; compiled, it is one call, and a physics-only frame
went from 1.29 to 0.45 ms (``benchmarks/speed/env_speed.py`` measures it). The pieces are the same
compiled functions that the Python classes call (``control.pi_update``, ``control.ramp_toward``,
``control.operational_space_torques``, ``contact.patch_penetration``, ``contact.friction_force``,
``tissue.series_law_force``, ``ft_sensor.compensated_reading``), so there is one implementation of each
law, and a cycle run here gives what the classes give, bit for bit.

Against the numpy formulation it replaced (``tests/envs/test_control_cycle.py`` keeps it as an oracle)
the results agree to float rounding, not bit for bit: the small products are summed in index order
here, not by BLAS. Over 60-frame episodes under random set-points the contact force moved by 4e-13 N
at most, the measured force by 1.1e-11 N, the lens position by 1.6e-15 m; the images and the detector's
rewards stayed equal bit for bit.

The arguments come in tuples that ``UltrasoundSim`` builds once (``MujocoViews``: views into MuJoCo's
``mjData``, valid while the data lives), once per frame (``FrameTargets``) and once per episode
(``CycleParams``); ``CycleState`` holds the arrays that the cycle updates in place.

Examples:
    >>> from capo_rl.envs.simulator import UltrasoundSim
    >>> sim = UltrasoundSim(imaging=False)
    >>> frame = sim.reset(location="lumbar_2", force=4.0)
    >>> frame = sim.step(4.0)
    >>> bool(abs(frame.contact_force - 4.0) < 0.5)
    True
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from capo_rl.envs.entities.ft_sensor import compensated_reading
from capo_rl.envs.physics.contact import friction_force, patch_penetration
from capo_rl.envs.physics.control import (
    cross3,
    dot,
    exceeds,
    matvec,
    operational_space_torques,
    pi_update,
    ramp_toward,
    rotation_error,
)
from capo_rl.envs.physics.tissue import TISSUE_DAMPING_NS_PER_M, series_law_force


class MujocoViews(NamedTuple):
    """Views into ``mjData`` (no copies): what a cycle reads and writes of the MuJoCo state."""

    site_pos: np.ndarray
    """Lens site position (world, 3)."""
    site_mat: np.ndarray
    """Lens site rotation (3, 3)."""
    probe_com: np.ndarray
    """The probe body's centre of mass (world, 3)."""
    probe_mat: np.ndarray
    """The probe body's rotation (the F/T sensor frame, 3 x 3)."""
    jac: np.ndarray
    """(6, nv) lens site Jacobian, filled by ``mj_jacSite`` before each cycle."""
    qvel: np.ndarray
    qfrc_bias: np.ndarray
    sensor_force: np.ndarray
    sensor_torque: np.ndarray
    ctrl: np.ndarray
    probe_wrench: np.ndarray
    """The probe body's row of ``xfrc_applied`` (6): where the tissue's force goes."""


class FrameTargets(NamedTuple):
    """What changes once a frame: the skin patch under the lens, the tissue law there, the targets."""

    patch: tuple
    """``SkinPatch.arrays``: (skin0, u, v, centre0, gradient, normal)."""
    law: np.ndarray
    """``TissueMechanics.law_params``."""
    task_inertia: np.ndarray
    target_position: np.ndarray
    """Where the lens should be (phantom frame, 3)."""
    target_rotation: np.ndarray
    """The lens orientation it should have (3, 3)."""


class CycleParams(NamedTuple):
    """What stays fixed over an episode."""

    origin: np.ndarray
    """The phantom frame's origin in the world (3)."""
    force_offset: np.ndarray
    torque_offset: np.ndarray
    payload_com: np.ndarray
    reading: np.ndarray
    """``[payload_mass, noise_force, noise_torque]`` of the F/T reading model."""
    shield: np.ndarray
    """``[hard_limit, slew_rate]`` (N, N/s)."""
    pi: np.ndarray
    """``PIForceController.params``."""
    gains: np.ndarray
    """``MotionGains.vector``."""
    integral_limit: float
    """``MotionGains.position_integral_limit`` (m s)."""


class CycleState(NamedTuple):
    """What a cycle updates in place."""

    shield: np.ndarray
    """``ForceShield.state``."""
    pi: np.ndarray
    """``PIForceController.state``."""
    position_integral: np.ndarray
    """The integrated off-axis position error (m s, 3)."""
    force: np.ndarray
    """The last measured force (probe frame, 3)."""


@numba.njit(cache=True, nogil=True)
def tissue_wrench(mj, patch, law, origin):
    """Set the tissue's wrench on the probe (``mj.probe_wrench``) from the current state: the elastic law at the
    first-contact indentation, Kelvin-Voigt damping and friction."""
    skin0, u, v, centre0, gradient, normal = patch
    delta = patch_penetration(skin0, u, v, centre0, gradient, mj.site_pos - origin, mj.site_mat).max()
    velocity = matvec(mj.jac[:3], mj.qvel)
    elastic = series_law_force(delta, law[0], law[1], law[2], law[3], law[4]) if delta > 0 else 0.0
    wrench = mj.probe_wrench
    wrench[:] = 0.0
    if delta > 0:
        normal_speed = dot(velocity, normal)
        normal_force = max(elastic - TISSUE_DAMPING_NS_PER_M * normal_speed, 0.0)
        f = normal_force * normal + friction_force(normal_force, velocity - normal_speed * normal)
        wrench[:3] = f
        wrench[3:] = cross3(mj.site_pos - mj.probe_com, f)


@numba.njit(cache=True, nogil=True)
def control_cycle(mj, frame, params, state, noise, setpoint, dt, tripped):
    """One cycle at the current state (after ``mj_step1`` and ``mj_jacSite``): sets the tissue's wrench and
    ``ctrl``, updates ``state``. Returns ``(measured force magnitude, tripped)``; once tripped the cycle
    ramps the set-point to 0 N and stops pushing (the trip latches until the caller resets it)."""
    tissue_wrench(mj, frame.patch, frame.law, params.origin)
    force, torque = state.force, np.empty(3)
    reading = params.reading
    compensated_reading(mj.sensor_force, mj.sensor_torque, mj.probe_mat, params.force_offset, params.torque_offset,
                        reading[0], params.payload_com, noise, reading[1], reading[2], force, torque)
    measured = math.sqrt(dot(force, force))
    tripped = tripped or exceeds(measured, params.shield[0])
    ramped = ramp_toward(state.shield, 0.0 if tripped else setpoint, params.shield[1] * dt)
    axial = 0.0 if tripped else pi_update(state.pi, params.pi, ramped, force[2], dt)

    error = frame.target_position - (mj.site_pos - params.origin)
    beam = mj.site_mat[:, 2].copy()
    along = dot(error, beam)
    integral, limit = state.position_integral, params.integral_limit
    for i in range(3):
        integral[i] = min(max(integral[i] + (error[i] - along * beam[i]) * dt, -limit), limit)
    mj.ctrl[:] = operational_space_torques(mj.jac, frame.task_inertia, mj.qfrc_bias, matvec(mj.jac, mj.qvel), error,
                                           rotation_error(mj.site_mat, frame.target_rotation), beam, axial, params.gains,
                                           integral)
    return measured, tripped
