"""The linear ultrasound probe: its acoustic and geometric constants and its composer entity.

The paper's probe is a Sonoptek USB linear probe at 7.5 MHz (Sec. VI-A); its aperture and depth
are not published, so those below are a common linear-array geometry (128 elements at 0.3 mm
pitch), labelled as assumptions.

Examples:
    >>> probe = Probe()
    >>> probe.face.name, probe.mount.name
    ('face', 'mount')
    >>> round(FOOTPRINT_AREA_M2 * 1e4, 2)  # cm^2 of lens in contact at full coupling
    3.8
"""

from __future__ import annotations

from pathlib import Path

from dm_control import composer

from capo_rl.envs.entities.base import Element, FileEntity, MJCFObservable

ASSET = Path(__file__).parent / "assets" / "probe.xml"

CENTER_FREQUENCY_HZ = 7.5e6
"""Centre frequency of the paper's probe (Sec. VI-A: 'capturing ultrasound images at 7.5 MHz')."""
SPEED_OF_SOUND_M_PER_S = 1540.0
"""Speed of sound that scanners assume in soft tissue (the IEC/AIUM convention)."""
WAVELENGTH_M = SPEED_OF_SOUND_M_PER_S / CENTER_FREQUENCY_HZ
"""0.205 mm at 7.5 MHz."""
APERTURE_M = 0.038
"""Lateral aperture (assumed): 128 elements at 0.3 mm pitch, a common 7.5 MHz linear array."""
ELEVATION_M = 0.010
"""Elevation (slice-direction) width of the lens (assumed, typical of linear arrays)."""
IMAGING_DEPTH_M = 0.060
"""Displayed depth (assumed): a 7.5 MHz musculoskeletal preset shows 4-6 cm."""
FOOTPRINT_AREA_M2 = APERTURE_M * ELEVATION_M
"""Lens area, the contact footprint when fully coupled."""
PROBE_LENGTH_M = 0.12
"""Mount to lens, along the beam axis (envs/entities/assets/probe.xml)."""
PROBE_MASS_KG = 0.1201
"""Handle, head and lens masses in envs/entities/assets/probe.xml (a linear probe weighs ~100-150 g)."""


class ProbeObservables(composer.Observables):
    """The lens pose (world frame): its centre and its orientation matrix (columns: aperture, elevation, beam)."""

    face_position = MJCFObservable("xpos", "face")
    face_orientation = MJCFObservable("xmat", "face")


class Probe(FileEntity):
    """The probe: ``mount`` site (sensor side) and ``face`` site (lens centre; z = beam, x = aperture)."""

    ASSET = ASSET
    OBSERVABLES = ProbeObservables
    body = Element("body", "probe", "The probe's rigid body (where the tissue force is applied).")
    mount = Element("site", "mount", "Where the probe meets the F/T sensor; the force/torque sensors sit here.")
    face = Element("site", "face", "Lens centre: z is the beam axis into the tissue, x the aperture's lateral axis.")
