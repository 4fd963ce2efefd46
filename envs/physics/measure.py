"""Measurements on the simulator the way an experimenter makes them: hold a force, average, sweep.

``hold_force`` settles the force controller at a set-point on a key location, then averages what
the sensor, the tissue and the image say over a few frames; ``force_sweep`` repeats it over
forces; ``measured_stiffness`` fits N/m from such a sweep. Tests, figures and benchmarks share
these, so the numbers quoted in notes are the numbers the tests assert.

Examples:
    >>> from capo_rl.envs.simulator import UltrasoundSim
    >>> sim = UltrasoundSim(imaging=False)
    >>> row = hold_force(sim, "thoracic_2", 3.0, settle_frames=20, average_frames=5)
    >>> abs(row["force"] - 3.0) < 0.2, 0.01 < row["indentation"] < 0.03
    (True, True)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from capo_rl.envs.physics.tissue import STIFFNESS_FIT_RANGE_N, fit_stiffness

SETTLE_FRAMES = 30
"""Frames (1.2 s) for the force loop to settle after a set-point change."""
AVERAGE_FRAMES = 10
"""Frames averaged once settled."""
STIFFNESS_FORCES = (0.5, 1.0, 2.0, 3.0, 4.0, 5.0)
"""Set-points of a stiffness measurement (the 0.5-5 N range of the paper's Fig. 6-8)."""


def hold_force(sim, location: str, force: float, settle_frames: int = SETTLE_FRAMES,
               average_frames: int = AVERAGE_FRAMES, scorer=None, seed: int | None = 0) -> dict:
    """Hold ``force`` (N) at ``location``; means over ``average_frames`` after ``settle_frames``.

    Returns ``force`` (sensor, along the beam, N), ``contact_force`` (true, N), ``indentation`` (m),
    and with imaging on: ``coupled_fraction``, ``sp_depth`` (m), and with a scorer ``score`` and
    ``contrast_db`` (when the scorer has ``contrast_db``), each averaged; plus their frame-to-frame
    standard deviations as ``*_std``.
    """
    sim.reset(location=location, force=min(force, 0.5), seed=seed)
    for _ in range(settle_frames):
        sim.step(force)
    rows = []
    for _ in range(average_frames):
        fr = sim.step(force)
        row = {"force": float(fr.force[2]), "contact_force": fr.contact_force, "indentation": fr.indentation}
        if fr.bmode is not None:
            row["coupled_fraction"] = fr.bmode.coupled_fraction
            row["sp_depth"] = np.nan if fr.bmode.sp_depth is None else fr.bmode.sp_depth
            if scorer is not None:
                row["score"] = float(scorer.score(fr.bmode))
                if hasattr(scorer, "contrast_db"):
                    row["contrast_db"] = float(scorer.contrast_db(fr.bmode))
        rows.append(row)
    out = {"location": location, "setpoint": float(force)}
    for key in rows[0]:
        values = np.array([r[key] for r in rows], dtype=float)
        out[key] = float(np.mean(values))
        out[f"{key}_std"] = float(np.std(values))
    return out


def force_sweep(sim, location: str, forces: Sequence[float], scorer=None, **kwargs) -> list[dict]:
    """``hold_force`` at each of ``forces``."""
    return [hold_force(sim, location, f, scorer=scorer, **kwargs) for f in forces]


def measured_stiffness(sim, location: str, forces: Sequence[float] = STIFFNESS_FORCES) -> float:
    """N/m: the least-squares slope of measured force vs indentation over ``forces``."""
    lo, hi = STIFFNESS_FIT_RANGE_N
    if min(forces) < lo or max(forces) > hi:
        raise ValueError(f"forces={list(forces)} must lie in the stiffness range [{lo}, {hi}] N")
    rows = force_sweep(sim, location, forces)
    return fit_stiffness([r["indentation"] for r in rows], [r["force"] for r in rows])
