"""The compiled control cycle (``envs/physics/control_cycle.py``) against the numpy formulation it replaced.

The oracle below is the simulator's control cycle as it was written in numpy before it was compiled
(BLAS products, ``np.clip``, ``np.linalg.norm``, the tissue law in Python floats). The compiled cycle sums
its small products in a fixed order, so the two agree to float rounding, not bit for bit; whole episodes
are checked the same way (forces to 1e-9 N, images and detector rewards equal).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from capo_rl.envs.entities.arena import PHANTOM_ORIGIN
from capo_rl.envs.physics.control import ForceShield, PIForceController
from capo_rl.envs.physics.tissue import TISSUE_DAMPING_NS_PER_M
from capo_rl.envs.simulator import UltrasoundSim

MU, SMOOTHING, G = 0.1, 1e-3, 9.81  # contact.FRICTION_*, ft_sensor.GRAVITY_M_PER_S2, as the oracle's own numbers


def _tissue_force(mechanics, d: float) -> float:
    k, h, fh = mechanics.deep_stiffness, mechanics.thickness, mechanics.half_force
    d_cap, cap_k = mechanics.law_params[3], mechanics.law_params[4]
    d = max(d, 0.0)
    dd, beyond = min(d, d_cap), max(d - d_cap, 0.0)
    b = fh + k * h - k * dd
    return 0.5 * (-b + (b * b + 4.0 * k * dd * fh) ** 0.5) + beyond * cap_k


def _cross(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def oracle_cycle(sim: UltrasoundSim, noise: np.ndarray, pi: np.ndarray, shield: float, integral: np.ndarray,
                 tripped: bool) -> dict:
    """One control cycle in numpy (the pre-compilation formulation), from the simulator's current state."""
    m, d = sim.model, sim.data
    face, body = sim._face, sim._probe_body
    centre = d.site_xpos[face] - PHANTOM_ORIGIN
    R = d.site_xmat[face].reshape(3, 3)
    patch = sim._patch
    shift = float(patch.gradient[0] * (centre[0] - patch.centre0[0]) + patch.gradient[1] * (centre[1] - patch.centre0[1]))
    delta = float((patch.skin0 + shift - (centre[2] + patch._u * R[2, 0] + patch._v * R[2, 1])).max())
    normal = patch.normal
    J = np.zeros((6, m.nv))
    mujoco.mj_jacSite(m, d, J[:3], J[3:], face)
    velocity = J[:3] @ d.qvel
    elastic = _tissue_force(sim._mechanics, delta) if delta > 0 else 0.0
    wrench = np.zeros(6)
    if delta > 0:
        normal_force = max(elastic + TISSUE_DAMPING_NS_PER_M * -float(velocity @ normal), 0.0)
        tangential = velocity - (velocity @ normal) * normal
        speed = float(np.linalg.norm(tangential))
        friction = np.zeros(3)
        if speed > 0 and normal_force > 0:
            friction = -MU * normal_force * min(speed / SMOOTHING, 1.0) * tangential / speed
        f = normal_force * normal + friction
        wrench[:3], wrench[3:] = f, _cross(d.site_xpos[face] - d.xipos[body], f)
    # F/T reading: tare offsets, payload gravity, noise
    reading = sim.reading
    R_probe = d.xmat[body].reshape(3, 3)
    weight = R_probe.T @ np.array([0.0, 0.0, -G * reading.payload_mass])
    gravity_force = -weight
    force_offset, _ = reading.offsets
    raw = d.sensordata[sim._force_adr:sim._force_adr + 3]
    force = raw - force_offset - gravity_force + reading.noise_force * noise[:3]
    measured = math.sqrt(float(force @ force))
    tripped = tripped or not (measured <= sim.shield.hard_limit)
    step = sim.shield.slew_rate * sim.dt
    shield += min(max((0.0 if tripped else sim._setpoint) - shield, -step), step)
    integral_term, filtered = pi
    if tripped:
        axial = 0.0
    else:
        p = sim.pi
        filtered += (1.0 - math.exp(-2.0 * math.pi * p.filter_hz * sim.dt)) * (float(force[2]) - filtered)
        error_f = shield - filtered
        if abs(error_f) < p.integrate_within:
            integral_term = min(max(integral_term + p.ki * error_f * sim.dt, -p.integral_limit), p.integral_limit)
        axial = max(shield + p.kp * error_f + integral_term, 0.0)
    error = sim._target_position - centre
    beam = R[:, 2]
    gains = sim.gains
    limit = gains.position_integral_limit
    integral = np.clip(integral + (error - float(error @ beam) * beam) * sim.dt, -limit, limit)
    twist = J @ d.qvel
    A = sim._target_R @ R.T
    rot_err = 0.5 * np.array([A[2, 1] - A[1, 2], A[0, 2] - A[2, 0], A[1, 0] - A[0, 1]])
    linear = (gains.position * (error - float(error @ beam) * beam) - gains.position_damping * twist[:3]
              + gains.position_integral * integral)
    accel = np.concatenate([linear, gains.rotation * rot_err - gains.rotation_damping * twist[3:]])
    w = sim._task_inertia @ accel
    w[:3] += axial * beam
    ctrl = J.T @ w + d.qfrc_bias
    return {"ctrl": ctrl, "wrench": wrench, "force": force, "measured": measured, "tripped": tripped,
            "shield": shield, "pi": np.array([integral_term, filtered]), "integral": integral}


def _compiled_cycle(sim: UltrasoundSim) -> dict:
    measured_before = sim._max_force
    sim._max_force = 0.0
    sim.control()
    out = {"ctrl": sim.data.ctrl.copy(), "wrench": sim.data.xfrc_applied[sim._probe_body].copy(),
           "force": sim._last_force.copy(), "measured": sim._max_force, "tripped": sim._tripped,
           "shield": sim.shield.current, "pi": sim.pi.state.copy(), "integral": sim._position_integral.copy()}
    sim._max_force = max(measured_before, out["measured"])
    return out


def _check(compiled: dict, oracle: dict) -> None:
    assert compiled["tripped"] == oracle["tripped"]
    for key in ("ctrl", "wrench", "force", "pi", "integral"):
        np.testing.assert_allclose(compiled[key], oracle[key], rtol=1e-12, atol=1e-12, err_msg=key)
    assert compiled["measured"] == pytest.approx(oracle["measured"], rel=1e-12)
    assert compiled["shield"] == pytest.approx(oracle["shield"], rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("location", ["lumbar_2", "thoracic_1"])
def test_compiled_cycle_matches_the_numpy_formulation(location):
    """Random states: probe velocities (damping, friction), set-points (the ramp and both PI branches), a
    lens lifted off the skin (no tissue force), and a tripped shield."""
    rng = np.random.default_rng(11)
    sim = UltrasoundSim(imaging=False, seed=2)
    sim.reset(location=location, force=3.0)
    checked = {"contact": 0, "air": 0, "tripped": 0, "integrating": 0}
    for trial in range(40):
        sim.step(float(rng.uniform(0.0, 15.0)))  # a realistic state
        sim.begin_frame(float(rng.uniform(0.0, 20.0)))
        sim.data.qvel[:] += rng.normal(0.0, 0.05, sim.model.nv)
        mujoco.mj_forward(sim.model, sim.data)
        if trial % 10 == 9:  # the skin patch sunk 5 cm: the lens in air
            skin0 = sim._patch.skin0.copy()
            sim._patch.skin0 -= 0.05
            sim._refresh_frame_targets()
        tripped = trial % 7 == 6
        sim._tripped = tripped
        noise = sim._noise[sim._noise_row].copy()
        before = (sim.pi.state.copy(), sim.shield.current, sim._position_integral.copy())
        oracle = oracle_cycle(sim, noise, before[0].copy(), before[1], before[2], tripped)
        compiled = _compiled_cycle(sim)
        _check(compiled, oracle)
        checked["contact" if np.any(oracle["wrench"]) else "air"] += 1
        checked["tripped"] += oracle["tripped"]
        checked["integrating"] += oracle["pi"][0] != before[0][0]
        if trial % 10 == 9:
            sim._patch.skin0[:] = skin0
            sim._refresh_frame_targets()
        sim._tripped = False
        if tripped:
            sim.reset(location=location, force=3.0)
    assert checked["contact"] >= 20 and checked["air"] >= 3 and checked["tripped"] >= 5 and checked["integrating"] >= 3, checked


def test_python_classes_and_compiled_cycle_agree_bit_for_bit():
    """The F/T model, the shield and the PI loop, run from Python, give the compiled cycle's numbers exactly."""
    sim = UltrasoundSim(imaging=False, seed=5)
    sim.reset(location="thoracic_2", force=4.0)
    for _ in range(3):
        sim.step(6.0)
    noise_state = sim.rng.bit_generator.state  # before the frame draws its noise
    sim.begin_frame(6.0)
    shield, pi = ForceShield(), PIForceController()
    shield.state[:], pi.state[:] = sim.shield.state, sim.pi.state
    R = sim.data.xmat[sim._probe_body].reshape(3, 3).copy()
    raw_force = sim.data.sensordata[sim._force_adr:sim._force_adr + 3].copy()
    raw_torque = sim.data.sensordata[sim._torque_adr:sim._torque_adr + 3].copy()
    sim.control()
    sim.reading.rng = np.random.default_rng()
    sim.reading.rng.bit_generator.state = noise_state  # the same first noise row
    force, _ = sim.reading.read(raw_force, raw_torque, R)
    assert np.array_equal(force, sim._last_force)
    setpoint = shield.ramp(6.0, sim.dt)
    assert setpoint == sim.shield.current
    pi.update(setpoint, float(force[2]), sim.dt)
    assert np.array_equal(pi.state, sim.pi.state)


def test_frame_noise_is_the_per_cycle_stream():
    """Drawing a frame's F/T noise at once gives the rows that one draw per cycle gives."""
    sim = UltrasoundSim(imaging=False, seed=9)
    block = sim.reading.draw_noise(sim.substeps)
    rng = np.random.default_rng(9)
    assert np.array_equal(block, np.stack([rng.standard_normal(6) for _ in range(sim.substeps)]))


def test_episode_forces_stay_physical_and_deterministic():
    """Two runs of one seeded episode give identical frames; the force tracks the set-point."""
    def run():
        sim = UltrasoundSim(imaging=False, seed=4)
        sim.reset(location="lumbar_1", force=2.0)
        return np.array([sim.step(5.0).contact_force for _ in range(60)])

    first, second = run(), run()
    assert np.array_equal(first, second)
    assert abs(first[-10:].mean() - 5.0) < 0.2
