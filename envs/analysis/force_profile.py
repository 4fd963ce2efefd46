"""A force profile along the back from the forces learned at key locations, and a scan that applies it.

The paper (Sec. VI-B) learns one force per key location, "fits" a force profile along the back
through them and scans the phantom from the sacrum to the neck with it (Fig. 10). Here the fit
is a monotone piecewise-cubic (PCHIP) interpolation in ``y`` (m along the back from S1) through
the key locations, held constant beyond the first and last: PCHIP never overshoots its data, so
a profile through forces that all respect the limit respects it everywhere in between (a
polynomial least-squares fit does not have that property, and the limit is the point).

:func:`scan_with_profile` drives ``TaskRunner(task="scan")`` with the profile's force at the probe's
current position, records every frame (image, pose, measured and peak force, set-point, tracking
error). With the detector-steered planner (the default) every frame's ``P_c`` is the one the planner
steered on; with ``planner="truth"`` the frames are scored with the detector afterwards in batches.

Examples:
    >>> from capo_rl.envs.physics.phantom import Phantom
    >>> profile = fit_profile({"lumbar_2": 8.0, "thoracic_2": 4.0}, Phantom())
    >>> [round(float(profile(y)), 2) for y in (0.0, Phantom().key_location("lumbar_2")[1], 0.5)]
    [8.0, 8.0, 4.0]
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy.interpolate import PchipInterpolator
from tqdm.auto import tqdm

from capo_rl.envs.imaging.scoring import DetectorScorer
from capo_rl.envs.physics.phantom import Phantom
from capo_rl.envs.task import TaskConfig, TaskRunner

SCORE_BATCH = 256
"""Frames per detector pass when scoring a recorded scan (bounded memory: 256 x 128 x 128 float32 = 16 MB)."""


@dataclass(frozen=True)
class ForceProfile:
    """Force (N) as a function of ``y`` (m from S1): PCHIP through ``(ys, forces)``, constant outside them."""

    ys: tuple[float, ...]
    forces: tuple[float, ...]

    def __post_init__(self):
        if len(self.ys) != len(self.forces) or not self.ys:
            raise ValueError(f"a profile needs as many forces as positions (>= 1), got {len(self.ys)} and {len(self.forces)}")
        if not all(np.isfinite(self.forces)) or min(self.forces) < 0:
            raise ValueError(f"profile forces {self.forces} must be finite and >= 0 N")
        if any(b <= a for a, b in zip(self.ys, self.ys[1:], strict=False)):
            raise ValueError(f"profile positions {self.ys} must increase strictly")

    @cached_property
    def _interpolator(self):
        """Built once: a scan calls the profile at every frame."""
        if len(self.ys) == 1:
            return lambda y: np.full_like(y, self.forces[0])
        return PchipInterpolator(self.ys, self.forces)

    def __call__(self, y):
        return self._interpolator(np.clip(np.asarray(y, dtype=float), self.ys[0], self.ys[-1]))

    def to_dict(self) -> dict[str, list[float]]:
        return {"y_m": list(self.ys), "force_n": list(self.forces)}


def fit_profile(forces: Mapping[str, float], phantom: Phantom) -> ForceProfile:
    """The profile through ``{key location: learned force}`` on ``phantom`` (see the module docstring)."""
    points = sorted((phantom.key_location(name)[1], float(f)) for name, f in forces.items())
    return ForceProfile(tuple(y for y, _ in points), tuple(f for _, f in points))


@dataclass
class ScanResult:
    """One scan: per-frame arrays (``y`` m, ``force``/``peak_force``/``setpoint`` N, ``pc``, ``tracking_error`` m,
    ``lost``) and the recording."""

    y: np.ndarray
    force: np.ndarray
    peak_force: np.ndarray
    setpoint: np.ndarray
    pc: np.ndarray
    record: dict[str, np.ndarray] = field(repr=False)

    @property
    def tracking_error(self) -> np.ndarray:
        """Per frame, the beam's lateral miss of the true process tip (m, ``Frame.tracking_error``)."""
        return self.record["tracking_error"]

    @property
    def lost(self) -> np.ndarray:
        """Per frame, whether the detector-steered planner had lost the process (all False with the truth planner)."""
        return self.record["planner_lost"].astype(bool)

    def summary(self, force_limit: float) -> dict[str, float]:
        """Frames, max and mean measured force, frames above ``force_limit``, mean ``P_c``, tracking error
        (median and 90th percentile of its magnitude, mm) and the fraction of frames the planner was lost."""
        miss = 1e3 * np.abs(self.tracking_error)
        return {"frames": int(self.y.size), "max_force_n": float(self.peak_force.max()),
                "mean_force_n": float(self.force.mean()),
                "frames_above_limit": int((self.peak_force > force_limit).sum()),
                "mean_pc": float(self.pc.mean()),
                "tracking_error_mm": {"median": float(np.median(miss)), "p90": float(np.percentile(miss, 90))}
                if miss.size else None,
                "lost_fraction": float(np.mean(self.lost)) if self.lost.size else None}


def score_frames(images: np.ndarray, scorer: DetectorScorer | None = None) -> np.ndarray:
    """The detector's ``P_c`` of every image of ``images`` (N, H, W), in batches of :data:`SCORE_BATCH`."""
    scorer = scorer or DetectorScorer()
    out = [scorer.locate(images[i:i + SCORE_BATCH])[0] for i in range(0, len(images), SCORE_BATCH)]
    return np.concatenate(out) if out else np.zeros(0)


def scan_with_profile(profile: ForceProfile, *, phantom_seed: int | None = None, scan_speed: float | None = None,
                      scan_range: tuple[float, float] | None = None, force_limit: float = 10.0, seed: int = 0,
                      desc: str = "scan", planner: str = "detector", tracking_noise: bool = True,
                      world: dict[str, float] | None = None) -> ScanResult:
    """Scan caudo-cranially (S1 to T1 unless ``scan_range``) pressing ``profile(y)`` at every frame, steered by
    ``planner`` (``TaskConfig.planner``), the poses recorded with ``tracking_noise``, in a world with ``world``'s
    ``TaskConfig`` overrides (e.g. ``{"mean_stiffness": 136.5}``)."""
    fields = dict(world or {})
    if scan_speed is not None:
        fields["scan_speed"] = scan_speed
    if scan_range is not None:
        fields.update(scan_start=scan_range[0], scan_end=scan_range[1])
    task = TaskRunner(TaskConfig(task="scan", record_scan=True, scorer="deferred", phantom_seed=phantom_seed,
                                force_limit=force_limit, planner=planner, tracking_noise=tracking_noise, **fields))
    start, end = task.scan_range
    obs, _ = task.reset(seed=seed)
    peaks = []
    with tqdm(total=round((end - start) * 1000), desc=desc, unit="mm", leave=False) as bar:
        done = False
        while not done:
            y = float(obs["location"][0])
            obs, _, _, terminated, truncated, info = task.step(float(profile(y)))
            peaks.append(info["max_force"])
            done = terminated or truncated
            bar.update(max(round((float(obs["location"][0]) - start) * 1000) - bar.n, 0))
    record = task.scan_record()
    steered = task.task.locator is not None
    pc = record["pc"] if steered else score_frames(record["image"])
    return ScanResult(y=record["location"], force=record["force"], peak_force=np.asarray(peaks),
                      setpoint=record["setpoint"], pc=pc, record=record)
