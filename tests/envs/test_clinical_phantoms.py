"""The held-out phantom generator: curves, rotation and the endplate truth, against independent computations."""

import math

import numpy as np
import pytest
import scipy.stats

from capo_rl.envs.analysis.cobb import SPA_TO_COBB, cobb_from_spa, spinous_process_angle
from capo_rl.envs.physics.phantom import (
    COBB_CALIBRATION_SEEDS,
    COBB_RANGE_DEG,
    DETECTOR_TRAIN_SEEDS,
    DETECTOR_VAL_SEEDS,
    EXTREME_DEVELOPMENT_SEEDS,
    EXTREME_SEARCH_SEEDS,
    HELD_OUT_SEEDS,
    LEVELS,
    ROTATION_RADIUS_M,
    Phantom,
    PhantomConfig,
    _level_positions,
)


def test_seed_roles_are_disjoint():
    roles = [set(DETECTOR_TRAIN_SEEDS), set(DETECTOR_VAL_SEEDS), set(HELD_OUT_SEEDS), set(COBB_CALIBRATION_SEEDS),
             set(EXTREME_DEVELOPMENT_SEEDS), set(EXTREME_SEARCH_SEEDS)]
    for i, a in enumerate(roles):
        for b in roles[i + 1:]:
            assert not a & b
    assert 0 not in set().union(*roles)  # the nominal phantom's scatterer seed is 0: in no role


def test_held_out_phantoms_span_the_clinic():
    configs = [PhantomConfig.sample(s) for s in HELD_OUT_SEEDS]
    cobbs = np.array([c.endplate_cobb_deg() for c in configs])
    assert COBB_RANGE_DEG[0] <= cobbs.min() < 16.0 and 40.0 < cobbs.max() <= COBB_RANGE_DEG[1]
    assert sum(c.minor_cobb_deg > 0 for c in configs) >= 4  # double curves
    apices = {c.apex_level for c in configs}
    assert apices & {"T6", "T7", "T8", "T9", "T10"} and apices & {"L1", "L2", "L3"}  # thoracic and lumbar apices
    assert all(0.2 <= c.rotation_per_cobb <= 0.4 for c in configs)


def test_endplate_tilts_are_the_body_curve_slopes_by_finite_differences():
    cfg = PhantomConfig.sample(HELD_OUT_SEEDS[5])
    y = _level_positions()
    tilts = cfg.endplate_tilts_deg()
    h = 1e-6
    for name in ("L3", "T12", "T8"):
        half = (0.026 if name[0] == "L" else 0.020) / 2
        for k, d in enumerate((-half, half)):
            slope = (cfg.body_x(y[name] + d + h) - cfg.body_x(y[name] + d - h)) / (2 * h)
            assert tilts[name][k] == pytest.approx(math.degrees(math.atan(float(slope))), abs=1e-5)
    every = [t for pair in tilts.values() for t in pair]
    assert cfg.endplate_cobb_deg() == pytest.approx(max(every) - min(every))


def test_a_lone_curve_has_its_nominal_cobb_angle_at_the_endplates():
    """A Gaussian curve's tilt peaks at u = +-1 at atan(D e^-1/2 / w) = Cobb / 2; endplates sample it near there."""
    cfg = PhantomConfig(cobb_deg=30.0, apex_level="T8", curve_half_width_m=0.075)
    assert cfg.endplate_cobb_deg() <= 30.0 + 1e-9
    assert cfg.endplate_cobb_deg() > 29.0


def test_axial_rotation_moves_the_processes_towards_the_concavity():
    cfg = PhantomConfig(cobb_deg=40.0, rotation_per_cobb=0.3)
    apex = _level_positions()[cfg.apex_level]
    theta = math.radians(0.3 * 40.0)
    assert float(cfg.axial_rotation(apex)) == pytest.approx(theta)
    assert float(cfg.body_x(apex) - cfg.process_x(apex)) == pytest.approx(ROTATION_RADIUS_M * math.sin(theta))
    flat = PhantomConfig(cobb_deg=40.0, rotation_per_cobb=0.0)
    y = np.linspace(0.0, 0.6, 50)
    np.testing.assert_allclose(flat.process_x(y), flat.body_x(y))
    h = 1e-6
    numeric = (cfg.process_x(y + h) - cfg.process_x(y - h)) / (2 * h)
    np.testing.assert_allclose(cfg.process_slope(y), numeric, atol=1e-6)


def test_the_bone_field_puts_each_process_tip_on_the_process_line_and_lifts_the_convex_side():
    ph = Phantom(phantom_seed=HELD_OUT_SEEDS[2])
    y = ph.level_y[ph.config.apex_level]
    xs = np.linspace(-0.06, 0.06, 2401)
    height = ph.bone_height(xs, np.full_like(xs, y))
    assert abs(xs[np.argmax(height)] - float(ph.centreline(y))) < 1e-3
    # the laminae: 9 mm to each side of the tip, the convex side (sign of the rotation) higher
    x0, roll = float(ph.centreline(y)), float(ph.config.axial_rotation(y))
    side = np.sign(roll)
    left, right = (float(ph.bone_height(x0 + s * 0.009, y)) for s in (side, -side))
    assert left - right == pytest.approx(2 * 0.009 * math.sin(abs(roll)), rel=0.05)


BODY_HEIGHT_M = {"L": 0.026, "T": 0.020}
"""Vertebral body heights (adult lumbar ~26 mm, thoracic ~20 mm): a body's endplates lie half of it from its level."""
MORRISON_2015 = (4.1, 0.88, 0.44)
"""Morrison et al., Eur. Spine J. 24:306 (2015), the clinical regression ``cobb.py`` cites:
Cobb = 4.1 + 0.88 SPA + 0.44 AVR (degrees; AVR the apical vertebral rotation)."""


def measured_spa_deg(cfg: PhantomConfig, samples: int = 20001) -> float:
    """The SPA measured here, not by ``cobb.py``: tilts of the process line by finite differences (``np.gradient``
    of ``process_x``), S1 to T1, and their range."""
    y = np.linspace(0.0, _level_positions()["T1"], samples)
    tilt = np.degrees(np.arctan(np.gradient(cfg.process_x(y), y)))
    return float(tilt.max() - tilt.min())


def measured_cobb_deg(cfg: PhantomConfig, h: float = 1e-6) -> float:
    """The Cobb angle measured here (Cobb 1948): each endplate's tilt by central differences of the body line,
    L5 to T1, and the largest difference between two of them."""
    tilts = []
    for name, y in _level_positions().items():
        if name == "S1":
            continue
        for d in (-BODY_HEIGHT_M[name[0]] / 2, BODY_HEIGHT_M[name[0]] / 2):
            slope = (float(cfg.body_x(y + d + h)) - float(cfg.body_x(y + d - h))) / (2 * h)
            tilts.append(math.degrees(math.atan(slope)))
    return max(tilts) - min(tilts)


def test_without_rotation_a_lone_curve_s_spa_is_its_nominal_cobb_angle():
    """Closed form: with no axial rotation the processes follow the bodies, a Gaussian curve ``D exp(-u^2/2)`` with
    ``D = w e^1/2 tan(Cobb / 2)``, whose tilt range is ``2 atan(D e^-1/2 / w)``: the nominal Cobb angle."""
    for cobb, apex, w in ((30.0, "T8", 0.075), (12.0, "L2", 0.05), (44.0, "T10", 0.10)):
        cfg = PhantomConfig(cobb_deg=cobb, apex_level=apex, curve_half_width_m=w, rotation_per_cobb=0.0)
        assert spinous_process_angle(cfg) == pytest.approx(cobb, abs=1e-3)
        assert measured_spa_deg(cfg) == pytest.approx(cobb, abs=1e-3)


def test_spa_to_cobb_is_the_least_squares_line_of_independently_measured_angles():
    """``SPA_TO_COBB`` against a fit made here: SPA and Cobb measured by finite differences on the calibration
    phantoms' geometry, the line by ``scipy.stats.linregress``; the residuals its docstring states."""
    configs = [PhantomConfig.sample(s) for s in COBB_CALIBRATION_SEEDS]
    spa = np.array([measured_spa_deg(c) for c in configs])
    cobb = np.array([measured_cobb_deg(c) for c in configs])
    line = scipy.stats.linregress(spa, cobb)
    assert (line.intercept, line.slope) == pytest.approx(SPA_TO_COBB, abs=1e-3)  # stored to 3 decimals
    assert SPA_TO_COBB[1] > 1.0  # the processes deviate less than the bodies: the SPA underestimates the Cobb angle
    residuals = np.abs(cobb - np.array([cobb_from_spa(a) for a in spa]))
    assert np.median(residuals) == pytest.approx(1.2, abs=0.05)
    assert np.percentile(residuals, 90) == pytest.approx(3.0, abs=0.05)


def test_spa_to_cobb_generalizes_to_held_out_phantoms_and_agrees_with_the_published_regression():
    """On the held-out phantoms (none calibrates it): the Cobb angle ``cobb_from_spa`` gives from the measured SPA
    against the measured endplate Cobb angle, and against Morrison et al.'s clinical regression with the
    phantom's own apical rotation, a relation fitted on patients, not on this code's phantoms."""
    configs = [PhantomConfig.sample(s) for s in HELD_OUT_SEEDS]
    spa = np.array([measured_spa_deg(c) for c in configs])
    cobb = np.array([measured_cobb_deg(c) for c in configs])
    ours = np.array([cobb_from_spa(a) for a in spa])
    errors = np.abs(ours - cobb)
    assert np.median(errors) < 1.5 and np.percentile(errors, 90) < 3.5  # the geometric floor of an SPA method
    level_y = _level_positions()
    avr = np.array([math.degrees(abs(float(c.axial_rotation(level_y[c.apex_level])))) for c in configs])
    a, b, c = MORRISON_2015
    published = a + b * spa + c * avr
    assert np.median(np.abs(ours - published)) < 1.5 and np.max(np.abs(ours - published)) < 4.0
    # and as the paper found, the SPA's underestimate grows with the rotation
    assert np.corrcoef(cobb - spa, avr)[0, 1] > 0.7


def test_bad_phantom_configs_say_what_is_allowed():
    with pytest.raises(ValueError, match="minor_cobb_deg=95"):
        PhantomConfig(minor_cobb_deg=95.0)
    with pytest.raises(ValueError, match="minor_apex_level='X1'"):
        PhantomConfig(minor_apex_level="X1")
    with pytest.raises(ValueError, match="rotation_per_cobb=2"):
        PhantomConfig(rotation_per_cobb=2.0)
    assert set(LEVELS[1:-1]) >= {"L2", "T8"}


def test_the_curve_cache_is_invisible():
    """The curve terms are cached on the frozen configuration: equality, hashing and asdict do not see it, a
    replaced configuration gets its own, and the level positions handed out are copies."""
    import dataclasses

    cfg = PhantomConfig.sample(HELD_OUT_SEEDS[5])
    y = np.linspace(0.0, 0.4, 7)
    first = cfg.process_x(y)
    assert "_curves_cache" in cfg.__dict__ and np.array_equal(cfg.process_x(y), first)
    twin = dataclasses.replace(cfg)
    assert twin == cfg and hash(twin) == hash(cfg) and "_curves_cache" not in dataclasses.asdict(cfg)
    steeper = dataclasses.replace(cfg, cobb_deg=cfg.cobb_deg + 10.0)
    assert not np.allclose(steeper.process_x(y), first)  # its own curves, not the cached ones
    positions = _level_positions()
    positions["S1"] = 1.0
    assert _level_positions()["S1"] == 0.0
