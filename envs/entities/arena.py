"""The scene: an arena with a table, the phantom lying on it, and the xArm6 holding F/T sensor and probe.

``build_scene(phantom)`` returns the composer arena with every entity attached and a ``Scene``
with the handles the simulator needs. The phantom's body is visual only (skin as a height field,
vertebrae as primitives): its contact force is the analytic tissue model (``envs/physics/tissue.py``).

Frames: the phantom frame (``envs/physics/phantom.py``) is the world frame shifted by ``PHANTOM_ORIGIN``:
the spine runs along world y, lateral is world x, and the arm's base is the world origin.

Examples:
    >>> from capo_rl.envs.physics.phantom import Phantom
    >>> arena, scene = build_scene(Phantom())
    >>> scene.arm.flange.name, scene.probe.face.name
    ('flange', 'face')
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from dm_control import composer, mjcf

from capo_rl.envs.entities.base import FileEntity
from capo_rl.envs.entities.ft_sensor import FTSensor
from capo_rl.envs.entities.probe import Probe
from capo_rl.envs.entities.xarm6 import XArm6
from capo_rl.envs.physics.phantom import LEVELS, LUMBAR_SHAPE, THORACIC_SHAPE, Phantom

ARENA_ASSET = Path(__file__).parent / "assets" / "arena.xml"
PHANTOM_ORIGIN = np.array([0.40, -0.24, 0.0])
"""World position of the phantom frame's origin: the sacrum 0.40 m in front of the arm's base,
0.24 m to its side, so the scan (0.49 m of spine) passes within the xArm6's 0.7 m reach."""
SKIN_GRID = (120, 64)
"""Height-field resolution (along y, along x) of the skin as drawn (display only)."""
SKIN_HALF_WIDTH_M = 0.16
"""Half width of the drawn back."""


class Arena(FileEntity):
    """Floor, light, table and a camera on the scene (``assets/arena.xml``): the root entity."""

    ASSET = ARENA_ASSET

    def _build(self, name: str = "arena"):
        super()._build(name)


class PhantomBody(composer.Entity):
    """The phantom as drawn: the skin as a height field (semi-transparent) and the vertebrae inside."""

    def _build(self, phantom: Phantom, name: str = "phantom"):
        self._mjcf_root = mjcf.RootElement(model=name)
        ny, nx = SKIN_GRID
        ys = np.linspace(-0.05, phantom.length + 0.05, ny)
        xs = np.linspace(-SKIN_HALF_WIDTH_M, SKIN_HALF_WIDTH_M, nx)
        X, Y = np.meshgrid(xs, ys)
        Z = np.maximum(phantom.skin_height(X, Y), 0.0)
        top = float(Z.max())
        self._mjcf_root.asset.add("hfield", name="skin", nrow=ny, ncol=nx,
                                  size=[SKIN_HALF_WIDTH_M, (ys[-1] - ys[0]) / 2, top, 0.01],
                                  elevation=(Z / top).ravel())
        body = self._mjcf_root.worldbody.add("body", name="torso")
        body.add("geom", name="skin", type="hfield", hfield="skin", pos=[0, (ys[0] + ys[-1]) / 2, 0],
                 rgba=[0.93, 0.76, 0.65, 0.45], contype=0, conaffinity=0)
        for level in LEVELS:
            y = phantom.level_y[level]
            x, z = (float(v) for v in phantom.spinous_process_tip(y))
            shape = LUMBAR_SHAPE if level[0] in "LS" else THORACIC_SHAPE
            bone = dict(rgba=[0.95, 0.93, 0.85, 1], contype=0, conaffinity=0)
            body.add("geom", name=f"{level}_spinous", type="box", pos=[x, y, z - 0.008],
                     size=[shape.process_radius, shape.process_length / 2, 0.008], **bone)
            depth = shape.transverse_depth
            half = shape.transverse_half_width
            body.add("geom", name=f"{level}_transverse", type="box", pos=[x, y, z - depth - 0.003],
                     size=[half[1], shape.transverse_length / 2, 0.003], **bone)
            body.add("geom", name=f"{level}_body", type="cylinder", pos=[x, y, z - depth - 0.03],
                     size=[0.018, shape.lamina_length / 2 * 0.7], euler=[np.pi / 2, 0, 0], **bone)

    @property
    def mjcf_model(self):
        """The entity's MJCF root."""
        return self._mjcf_root


@dataclass
class Scene:
    """Handles of the assembled scene's entities."""

    arm: XArm6
    sensor: FTSensor
    probe: Probe
    phantom_body: PhantomBody
    phantom: Phantom


def build_scene(phantom: Phantom) -> tuple[Arena, Scene]:
    """Arena with phantom, arm, F/T sensor at the flange and probe under the sensor."""
    arena = Arena()
    body = PhantomBody(phantom)
    arena.attach(body).pos = PHANTOM_ORIGIN
    arm, sensor, probe = XArm6(), FTSensor(), Probe()
    sensor.attach_tool(probe, probe.mount)
    arm.attach(sensor, attach_site=arm.attachment_site)
    arena.attach(arm)
    return arena, Scene(arm=arm, sensor=sensor, probe=probe, phantom_body=body, phantom=phantom)
