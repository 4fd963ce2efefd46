"""From a lens pose and its contact force to a B-mode image, and the quasi-static poses that go with it.

The simulator (``sim.py``) forms every frame's image with ``form_image`` at the pose the arm
actually reached; the detector's data set (``dataset.py``) uses the same function at poses from
``equilibrium_lens_pose`` (the pose a settled force controller holds), skipping the arm dynamics.
One code path, so the detector trains on exactly the images the environment shows.

Examples:
    >>> from capo_rl.envs.physics.phantom import Phantom
    >>> from capo_rl.envs.imaging.bmode import BModeSimulator
    >>> from capo_rl.envs.physics.tissue import TissueMechanics
    >>> ph = Phantom()
    >>> x, y = ph.key_location("thoracic_2")
    >>> mech = TissueMechanics(float(ph.tissue_thickness(y)), deep_stiffness=300.0)
    >>> centre, R = equilibrium_lens_pose(ph, x, y, float(mech.indentation(5.0)))
    >>> b = form_image(BModeSimulator(ph, image_shape=(64, 64)), centre, R, 5.0, 300.0, np.random.default_rng(0))
    >>> b.image.shape, b.coupled_fraction
    ((64, 64), 1.0)
"""

from __future__ import annotations

import functools

import numpy as np

from capo_rl.envs.entities.probe import APERTURE_M
from capo_rl.envs.imaging.bmode import BModeImage, BModeSimulator, ProbeFrame
from capo_rl.envs.physics import contact
from capo_rl.envs.physics.control import orientation_target


def footprint_normal(phantom, x: float, y: float) -> np.ndarray:
    """Normal of the skin plane fitted under a lens centred on the skin at ``(x, y)``."""
    R = orientation_target(phantom.skin_normal(x, y))
    centre = np.array([x, y, float(phantom.skin_height(x, y))])
    return contact.footprint_plane(phantom, centre, R)[1]


def equilibrium_lens_pose(phantom, x: float, y: float, depth: float, through: np.ndarray | None = None,
                          R: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Lens pose (phantom frame) with its first contact ``depth`` below the skin.

    The lens is normal to the skin plane under it unless ``R`` (columns: lateral, elevation,
    beam) is given. With ``through``, the lens slides in its plane until its beam axis passes
    through that point (the controllers' target), so a reset starts where they would hold it.
    """
    if R is None:
        R = orientation_target(footprint_normal(phantom, x, y))
    beam = R[:, 2]
    centre = np.array([x, y, float(phantom.skin_height(x, y))])
    for _ in range(4):
        if through is not None:
            e = through - centre
            centre = centre + e - float(e @ beam) * beam
        pen = contact.lens_penetration(phantom, centre, R, contact.FOOTPRINT_LATERAL, contact.FOOTPRINT_ELEVATION)
        # along the beam by the missing depth (penetration is measured vertically)
        centre = centre + (depth - float(pen.max())) / -beam[2] * beam
    return centre, R


@functools.lru_cache(maxsize=8)
def _scanline_offsets(columns: int) -> np.ndarray:
    """Where each of ``columns`` scanlines leaves the lens, m from its centre along the aperture (read-only)."""
    offsets = np.linspace(-APERTURE_M / 2, APERTURE_M / 2, columns)
    offsets.flags.writeable = False
    return offsets


def form_image(bmode: BModeSimulator, centre: np.ndarray, R: np.ndarray, force: float, deep_stiffness: float,
               rng: np.random.Generator, half_coupling_pressure: float = contact.HALF_COUPLING_PRESSURE_PA) -> BModeImage:
    """The B-mode image at lens pose ``(centre, R)`` pressing with elastic ``force`` (N).

    The torso sinks by ``force / deep_stiffness``; each scanline's coupling follows its share of
    the contact pressure (``contact.scanline_transmission`` with ``half_coupling_pressure``, Pa).
    """
    pen = contact.lens_penetration(bmode.phantom, centre, R, _scanline_offsets(bmode.image_shape[1]))[0]
    deep_shift = max(float(force), 0.0) / deep_stiffness
    transmission = contact.scanline_transmission(float(force), pen, deep_shift, half_coupling_pressure)
    return bmode.render(ProbeFrame(centre, R[:, 0].copy(), R[:, 2].copy()), transmission, deep_shift, rng)
