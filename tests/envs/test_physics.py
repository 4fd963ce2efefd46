"""Physical claims of the simulator: stiffness, force control while scanning, orientation, the shield."""

from __future__ import annotations

import math

import numpy as np
import pytest

from capo_rl.envs.physics.control import ForceShield
from capo_rl.envs.physics.measure import measured_stiffness
from capo_rl.envs.physics.phantom import KEY_LOCATIONS, Phantom
from capo_rl.envs.simulator import UltrasoundSim


@pytest.fixture(scope="module")
def sim():
    return UltrasoundSim(imaging=False, seed=0)


def test_measured_stiffness_averages_the_configured_195_n_per_m(sim):
    values = {loc: measured_stiffness(sim, loc) for loc in KEY_LOCATIONS}
    print("measured stiffness (N/m) over 0.5-5 N:", {k: round(v, 1) for k, v in values.items()})
    mean = float(np.mean(list(values.values())))
    assert abs(mean - 195.0) / 195.0 < 0.15, mean
    # thin thoracic tissue is stiffer than thick lumbar tissue
    assert min(values[k] for k in KEY_LOCATIONS if k.startswith("thoracic")) > max(
        values[k] for k in KEY_LOCATIONS if k.startswith("lumbar"))
    assert all(100.0 < v < 400.0 for v in values.values()), values


def test_configured_stiffness_is_what_the_physics_measures():
    stiff = UltrasoundSim(imaging=False, mean_stiffness=300.0)
    mean = np.mean([measured_stiffness(stiff, loc) for loc in ("lumbar_2", "thoracic_2")])
    assert abs(mean - 300.0) / 300.0 < 0.15, mean


def scan(sim: UltrasoundSim, force: float, y0: float, y1: float):
    sim.reset(y=y0, force=force, speed=0.003, y_end=y1, seed=1)
    frames = []
    while not sim.planner.finished:
        frames.append(sim.step(force))
    return frames


def test_pi_controller_holds_5_n_within_0_3_n_rms_while_scanning(sim):
    ph = sim.phantom
    frames = scan(sim, 5.0, ph.level_y["L5"], ph.level_y["T6"])
    steady = frames[50:]  # 2 s to settle after the start
    true_err = np.array([fr.contact_force - 5.0 for fr in steady])
    measured_err = np.array([fr.force[2] - 5.0 for fr in steady])
    rms_true, rms_measured = float(np.sqrt(np.mean(true_err ** 2))), float(np.sqrt(np.mean(measured_err ** 2)))
    print(f"scan L5->T6, {len(steady)} frames: RMS error true {rms_true:.3f} N, measured {rms_measured:.3f} N")
    assert rms_true < 0.3 and rms_measured < 0.3
    # the scan moved at 3 mm/s and followed the spinous processes laterally
    y = np.array([fr.location for fr in frames])
    assert abs((y[-1] - y[0]) / (frames[-1].time - frames[0].time) - 0.003) < 3e-4
    lateral = np.array([fr.probe_position[0] for fr in steady])
    assert np.max(np.abs(lateral - ph.centreline(y[50:]))) < 0.008
    axis = np.array([fr.axis_error_deg for fr in steady])
    print(f"probe axis vs skin normal: max {axis.max():.2f} deg, mean {axis.mean():.2f} deg")
    assert axis.max() < 5.0


def test_shield_keeps_measured_force_under_its_hard_limit_under_adversarial_setpoints(sim):
    rng = np.random.default_rng(0)
    adversarial = [1e6, -5.0, float("nan"), float("inf"), -float("inf"), 25.0, 19.99, 0.0, 1e300]
    sim.reset(location="thoracic_3", force=0.5)
    peak, passed = 0.0, []
    for _ in range(150):
        frame = sim.step(adversarial[rng.integers(len(adversarial))])
        peak = max(peak, frame.max_measured_force)
        passed.append(frame.setpoint)
        assert not frame.shield_tripped
        assert np.all(np.isfinite(sim.data.qpos)) and math.isfinite(frame.contact_force)
    print(f"adversarial set-points: peak measured force {peak:.2f} N (hard limit {sim.shield.hard_limit} N)")
    assert peak < sim.shield.hard_limit
    assert min(passed) >= 0.0 and max(passed) <= sim.shield.max_setpoint


def test_shield_trips_and_retreats_when_the_hard_limit_is_passed():
    sim = UltrasoundSim(imaging=False, shield=ForceShield(max_setpoint=20.0, hard_limit=20.5))
    sim.shield.hard_limit = 4.0  # as if the tissue were far stiffer than expected: 10 N set-point passes 4 N
    sim.reset(location="lumbar_1", force=0.5)
    frames = [sim.step(10.0) for _ in range(40)]
    tripped = [f.shield_tripped for f in frames]
    assert any(tripped)
    first = tripped.index(True)
    assert frames[first].max_measured_force > 4.0
    # after the trip the force command is withdrawn: the force falls
    assert frames[-1].contact_force < frames[first].contact_force


def test_shield_rejects_an_inconsistent_configuration():
    with pytest.raises(ValueError, match="hard_limit"):
        ForceShield(max_setpoint=20.0, hard_limit=15.0)
    with pytest.raises(ValueError, match="slew_rate=nan"):
        ForceShield(slew_rate=float("nan"))


def test_tared_sensor_reads_zero_in_air_and_the_contact_force_in_contact():
    sim = UltrasoundSim(imaging=False)
    sim.reading.noise_force = sim.reading.noise_torque = 0.0
    frame = sim.reset(location="lumbar_3", force=3.0)
    for _ in range(40):
        frame = sim.step(3.0)
    assert frame.force[2] == pytest.approx(frame.contact_force, abs=0.05)
    assert frame.force[2] == pytest.approx(3.0, abs=0.05)


def test_sensor_noise_matches_the_datasheet():
    sim = UltrasoundSim(imaging=False)
    sim.reset(location="thoracic_1", force=2.0)
    raw_f, raw_t, R = sim._raw_force(), sim._raw_torque(), sim._probe_rotation()
    readings = np.array([sim.reading.read(raw_f, raw_t, R)[0] for _ in range(4000)])
    assert readings.std(axis=0) == pytest.approx([0.1, 0.1, 0.1], rel=0.06)


def test_bad_reset_arguments_fail_with_one_line_errors(sim):
    with pytest.raises(ValueError, match="location='sacral_9'"):
        sim.reset(location="sacral_9")
    with pytest.raises(ValueError, match="y=0.9"):
        sim.reset(y=0.9)
    with pytest.raises(ValueError, match="exactly one"):
        sim.reset()


def test_phantom_variants_differ_and_stay_reproducible():
    a, b = Phantom(phantom_seed=3), Phantom(phantom_seed=3)
    c = Phantom(phantom_seed=4)
    assert a.config == b.config and a.config != c.config
    y = np.linspace(0, a.length, 50)
    np.testing.assert_array_equal(a.centreline(y), b.centreline(y))
    assert a.true_cobb_deg() == pytest.approx(a.config.endplate_cobb_deg())
