"""The scene renders offscreen (EGL or OSMesa from Debian's Mesa packages; see scripts/install_render_deps.sh)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from capo_rl.benchmarks.ultrasound_figures import render_scene
from capo_rl.envs.entities.arena import PHANTOM_ORIGIN, build_scene
from capo_rl.envs.physics.phantom import Phantom


def test_scene_png_shows_arm_and_phantom(tmp_path):
    path = render_scene(tmp_path / "scene.png")
    image = cv2.imread(str(path))
    assert image.shape == (600, 800, 3)
    assert image.std() > 20  # not blank: floor, table, arm, phantom
    # the skin's flesh tone is present (the phantom is in view)
    b, g, r = (image[..., i].astype(int) for i in range(3))
    assert np.mean((r > 150) & (r > g + 20) & (g > b)) > 0.02


def test_the_drawn_skin_is_the_phantom_skin():
    ph = Phantom()
    arena, _ = build_scene(ph)
    (hfield,) = arena.mjcf_model.find_all("hfield")
    elevation = np.asarray(hfield.elevation).reshape(hfield.nrow, hfield.ncol) * hfield.size[2]
    ys = np.linspace(-0.05, ph.length + 0.05, hfield.nrow)
    xs = np.linspace(-hfield.size[0], hfield.size[0], hfield.ncol)
    X, Y = np.meshgrid(xs, ys)
    np.testing.assert_allclose(elevation, np.maximum(ph.skin_height(X, Y), 0.0), atol=1e-9)
    assert PHANTOM_ORIGIN[2] == 0.0  # the phantom lies on the table top


def test_entity_observables_read_the_compiled_scene():
    from dm_control import mjcf

    arena, scene = build_scene(Phantom())
    physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    physics.forward()
    q = scene.arm.observables.joint_positions(physics)
    assert q.shape == (6,)
    face = scene.probe.observables.face_position(physics)
    flange = scene.arm.observables.flange_position(physics)
    # sensor (37.5 mm) plus probe (120 mm) between flange and lens, along the tool axis
    assert np.linalg.norm(face - flange) == pytest.approx(0.0375 + 0.12, abs=1e-9)
    assert scene.sensor.observables.raw_force(physics).shape == (3,)
