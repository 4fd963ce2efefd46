"""The Cobb angle measured on a coronal VPI reconstruction (``envs/analysis/reconstruction.py``).

``estimate_cobb`` reads a ``Projection``: the spine's lateral centre per row from the spinous-process
echo (``row_centres``), a smooth curve through those centres (``_fit_centreline``), coronal tilts
``atan(dx/dy)`` along it and their largest difference, the **spinous-process angle** (SPA). The
processes deviate less than the vertebral bodies (each vertebra is rotated axially towards the
convexity, ``envs/physics/phantom.py``), so the SPA underestimates the Cobb angle, which is measured on
the endplates; as in clinical practice (Morrison et al., Eur. Spine J. 24:306, 2015, regress Cobb on
SPA) the Cobb angle is the linear regression ``cobb_from_spa`` of the SPA, whose coefficients
``SPA_TO_COBB`` are fitted on the geometry of phantoms no evaluation uses
(``fit_spa_to_cobb(COBB_CALIBRATION_SEEDS)``). ``tests/envs/analysis/test_reconstruction.py`` holds the checks.

Examples:
    A synthetic scan of the nominal phantom's C-shaped centreline, whose Cobb angle is known:

    >>> from capo_rl.envs.analysis.reconstruction import compound, project, synthetic_record
    >>> from capo_rl.envs.physics.phantom import Phantom
    >>> ph = Phantom()
    >>> rec = synthetic_record(ph.centreline, 0.0, ph.length, image_shape=(96, 64))
    >>> est = estimate_cobb(project(compound(rec, spacing=(1e-3, 1e-3, 1e-3))))
    >>> round(est.angle_deg, 1), round(spinous_process_angle(ph.config), 1)  # the SPA, measured and true
    (15.6, 15.7)
    >>> round(est.cobb_deg, 1), round(ph.true_cobb_deg(), 1)  # the Cobb angle, from the SPA and from the endplates
    (20.1, 19.7)
    >>> bool(est.inlier.all()), len(est.y) == TILT_SAMPLES
    (True, True)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from capo_rl.envs.analysis.reconstruction import DROPOUT_SKIN_ECHO, TRACK_HALF_WIDTH_M, Projection
from capo_rl.envs.imaging.bmode import LATERAL_PSF_SIGMA_M
from capo_rl.envs.physics.phantom import (
    COBB_CALIBRATION_SEEDS,
    LUMBAR_SEGMENT_M,
    LUMBAR_SHAPE,
    PhantomConfig,
    _level_positions,
)

ROW_WINDOW_M = 3.0 * LATERAL_PSF_SIGMA_M + 4.0e-3
"""Half-width of the window around a row's brightest column whose centroid gives the row's centre: the
spinous-process crest (radius 3-4 mm) and the beam's lateral spread (3 sigmas)."""
ROW_BACKGROUND_M = 2.0 * LUMBAR_SHAPE.process_radius
"""The tissue level along a row is its Gaussian mean over this scale (8 mm): twice the widest
spinous-process crest's radius, so the echo stands out of it, and short enough to follow the fall of
coupling towards the aperture's edges under a light touch (0.5 N)."""
ROW_SMOOTHING_M = LATERAL_PSF_SIGMA_M
"""A row is smoothed laterally by a Gaussian of the beam's width before its peak is picked (speckle)."""
ROW_MIN_SNR = 4.0
"""A row counts when its smoothed peak stands this many robust standard deviations (1.4826 x the median
absolute deviation) of the smoothed row above its median: the largest of a 40 mm row's ~40 independent
beam-width samples of tissue passes 4 sigmas with a chance of ~1e-3."""
MAD_TO_STD = 1.4826
"""Standard deviation over median absolute deviation, for Gaussian data."""
SMOOTHING_LENGTH_M = LUMBAR_SEGMENT_M - LUMBAR_SHAPE.process_length
"""Bandwidth of the centreline's smoothing spline: the longest gap between two spinous processes
(lumbar: 36 mm segment - 22 mm process = 14 mm), so every smoothing window reaches a process's echo;
a curve's tilt changes over its half-width (60-100 mm), far slower."""
OUTLIER_SIGMAS = 4.0
"""Rows further than this many robust sigmas from the fitted centreline are dropped, and it is refitted."""
OUTLIER_FLOOR_M = LATERAL_PSF_SIGMA_M
"""... but never for lying within the beam's width of it (a clean fit's MAD can be tiny)."""
OUTLIER_PASSES = 3
"""Fits at most (each pass drops the outliers of the last)."""
MIN_ROWS = 8
"""Rows with an echo a centreline fit needs (the smoothing spline needs 5; a few more for the MAD)."""
TILT_SAMPLES = 2001
"""Samples of the fitted centreline over the rows used (0.25 mm apart on a full scan)."""
SPA_TO_COBB = (1.776, 1.171)
"""(intercept deg, slope) of Cobb = a + b SPA: ``fit_spa_to_cobb(COBB_CALIBRATION_SEEDS)`` (measured; a
test refits it), on phantoms disjoint from every evaluation phantom. Its residuals there: median 1.2 deg,
90th percentile 3.0 deg (the patient-to-patient spread of axial rotation; the floor of any SPA method)."""


def spinous_process_angle(config: PhantomConfig, samples: int = 4001) -> float:
    """The true SPA of a phantom: the largest difference of coronal tilts along its process line, S1 to T1 (deg)."""
    y = np.linspace(0.0, _level_positions()["T1"], samples)
    return float(np.ptp(np.degrees(np.arctan(config.process_slope(y)))))


def fit_spa_to_cobb(seeds=COBB_CALIBRATION_SEEDS) -> tuple[float, float]:
    """Least-squares (intercept, slope) of the endplate Cobb angle on the true SPA over phantoms ``seeds``."""
    configs = [PhantomConfig.sample(s) for s in seeds]
    spa = np.array([spinous_process_angle(c) for c in configs])
    cobb = np.array([c.endplate_cobb_deg() for c in configs])
    intercept, slope = np.linalg.lstsq(np.stack([np.ones_like(spa), spa], axis=1), cobb, rcond=None)[0]
    return float(intercept), float(slope)


def cobb_from_spa(spa_deg: float, coefficients: tuple[float, float] = SPA_TO_COBB) -> float:
    """The Cobb angle (deg) a spinous-process angle implies: ``a + b SPA`` (``SPA_TO_COBB``).

    >>> round(cobb_from_spa(30.0), 1)
    36.9
    """
    return float(coefficients[0] + coefficients[1] * spa_deg)


@dataclass(frozen=True, eq=False)
class CobbEstimate:
    """The Cobb angle measured on a reconstruction, and the centreline it was measured on."""

    angle_deg: float
    """The spinous-process angle: the largest difference of coronal tilts along the fitted centreline (deg)."""
    cobb_deg: float
    """The Cobb angle it implies (``cobb_from_spa``, deg)."""
    y: np.ndarray
    """(TILT_SAMPLES,) where the fitted centreline is sampled (m), over ``y_range``."""
    x: np.ndarray
    """(TILT_SAMPLES,) the fitted centreline's lateral position there (m)."""
    tilt_deg: np.ndarray
    """(TILT_SAMPLES,) its coronal tilt ``atan(dx/dy)`` (degrees)."""
    y_range: tuple[float, float]
    """The first and last row the fit kept (m): its extent."""
    rows_y: np.ndarray
    """(n,) the rows whose centre was found (m)."""
    rows_x: np.ndarray
    """(n,) those centres (m)."""
    inlier: np.ndarray
    """(n,) bool: the rows the fit kept (the others lay too far from it)."""
    end_y: tuple[float, float]
    """Where the tilt is largest and smallest (m): the end vertebrae of the curve."""


def row_centres(projection: Projection, statistic: str = "mean") -> tuple[np.ndarray, np.ndarray]:
    """The spine's lateral centre in each row with a spinous-process echo: ``(y, x)`` of those rows (m).

    Per row, over the columns scanned with contact (dropout columns count as unscanned: their darkness
    would otherwise widen the tissue's spread): the excess over the local tissue level (a Gaussian mean
    of ``ROW_BACKGROUND_M`` along the row, since coupling fades towards the aperture's edges), smoothed
    by the beam's width (``ROW_SMOOTHING_M``; unscanned columns ignored), peaks at the echo; rows whose peak
    does not stand ``ROW_MIN_SNR`` robust sigmas of the smoothed row above its median are skipped
    (interspinous gaps, dropouts, rows without bone in the band). The peak is looked for within
    ``TRACK_HALF_WIDTH_M`` of the scan's track only: a steered scan keeps the process near it, and at a rotated
    apex the convex side's facets beside the process can outshine it (searched over the whole row wherever nothing
    on the track passes, phantom 10046 gives 59.5 deg for 41.4). The centre is the centroid of the
    unsmoothed excess within ``ROW_WINDOW_M`` of the peak.
    """
    from scipy.ndimage import gaussian_filter1d

    image = projection.image(statistic).astype(float)
    finite = np.isfinite(image) & ~(projection.skin_echo < DROPOUT_SKIN_ECHO)  # dropouts: no data, not tissue

    def smooth_x(a: np.ndarray, sigma: float) -> np.ndarray:
        """Normalized Gaussian smoothing along x: unscanned columns weigh nothing (NaN where they dominate)."""
        def blur(b: np.ndarray) -> np.ndarray:
            return gaussian_filter1d(b, sigma / projection.spacing[0], axis=1, mode="constant")
        num, den = blur(np.where(finite, a, 0.0)), blur(finite.astype(float))
        return np.where(den > 0.5, num / np.maximum(den, 1e-12), np.nan)

    background = smooth_x(image, ROW_BACKGROUND_M)  # NaN beside wide unscanned gaps: no tissue level there
    excess = np.where(finite & np.isfinite(background), image - background, 0.0)
    smooth = smooth_x(excess, ROW_SMOOTHING_M)
    covered = np.isfinite(smooth)
    keep = covered.sum(axis=1) >= 3  # a median and a spread need a few columns
    level = np.full(image.shape[0], np.nan)
    spread = np.full(image.shape[0], np.nan)
    level[keep] = np.nanmedian(smooth[keep], axis=1)
    spread[keep] = MAD_TO_STD * np.nanmedian(np.abs(smooth[keep] - level[keep, None]), axis=1)
    on_track = np.abs(projection.x[None, :] - projection.track[:, None]) <= TRACK_HALF_WIDTH_M  # NaN track: False
    smooth = np.where(covered & on_track, smooth, -np.inf)
    keep &= on_track.any(axis=1)
    peak = smooth.argmax(axis=1)
    height = smooth[np.arange(image.shape[0]), peak]
    keep &= height - level > ROW_MIN_SNR * spread
    near = np.abs(projection.x[None, :] - projection.x[peak][:, None]) <= ROW_WINDOW_M
    mass = np.where(near, np.maximum(excess, 0.0), 0.0)
    total = mass.sum(axis=1)
    keep &= total > 0
    centre = (mass * projection.x[None, :]).sum(axis=1) / np.maximum(total, 1e-12)
    return projection.y[keep], centre[keep]


def _fit_centreline(y: np.ndarray, x: np.ndarray, smoothing: float):
    """A cubic smoothing spline ``x(y)`` of bandwidth ``smoothing`` through the row centres, refitted
    without the rows further than ``OUTLIER_SIGMAS`` robust sigmas from it (up to ``OUTLIER_PASSES``).

    The penalty ``lam * integral(x''^2)`` with ``lam = rho * smoothing^4`` (``rho`` rows per metre) makes
    the spline a kernel smoother of that bandwidth (Silverman, Ann. Stat. 1984), whatever the row pitch.
    Returns the spline and the rows it kept.
    """
    from scipy.interpolate import make_smoothing_spline

    def fit(y: np.ndarray, x: np.ndarray):
        return make_smoothing_spline(y, x, lam=y.size / (y[-1] - y[0]) * smoothing ** 4)

    spline = fit(y, x)
    for _ in range(OUTLIER_PASSES - 1):
        residual = np.abs(x - spline(y))
        keep = residual <= max(OUTLIER_SIGMAS * MAD_TO_STD * float(np.median(residual)), OUTLIER_FLOOR_M)
        if keep.all() or keep.sum() < MIN_ROWS:
            break
        y, x = y[keep], x[keep]
        spline = fit(y, x)
    return spline, y


def estimate_cobb(projection: Projection, statistic: str = "mean", smoothing: float = SMOOTHING_LENGTH_M) -> CobbEstimate:
    """The Cobb angle from a reconstruction: centres per row, a smooth centreline, the spread of its tilts.

    ``row_centres`` gives the spine's centre on each row with a spinous-process echo; a cubic smoothing
    spline of bandwidth ``smoothing`` runs through them (robust to odd rows: ``_fit_centreline``); its
    tilts ``atan(dx/dy)``, sampled over the rows' extent, give the spinous-process angle ``max tilt - min
    tilt`` (``angle_deg``) and from it the Cobb angle (``cobb_deg``, ``cobb_from_spa``). To measure a whole
    curve the scan must span both its end vertebrae (``end_y`` says where the extreme tilts were found).
    """
    if not (math.isfinite(smoothing) and smoothing > 0):
        raise ValueError(f"smoothing={smoothing!r} must be a positive length (m)")
    y, x = row_centres(projection, statistic)
    span = float(y[-1] - y[0]) if y.size else 0.0
    if y.size < MIN_ROWS or span < 2 * smoothing:
        raise ValueError(f"only {y.size} rows over {1e3 * span:.1f} mm show a spinous-process echo: a Cobb angle needs "
                         f"{MIN_ROWS} or more over at least 2 x smoothing = {2e3 * smoothing:.0f} mm")
    spline, kept = _fit_centreline(y, x, smoothing)
    ys = np.linspace(kept[0], kept[-1], TILT_SAMPLES)
    tilt = np.degrees(np.arctan(spline.derivative()(ys)))
    inlier = np.isin(y, kept)
    spa = float(tilt.max() - tilt.min())
    return CobbEstimate(angle_deg=spa, cobb_deg=cobb_from_spa(spa), y=ys, x=spline(ys), tilt_deg=tilt,
                        y_range=(float(kept[0]), float(kept[-1])), rows_y=y, rows_x=x, inlier=inlier,
                        end_y=(float(ys[tilt.argmax()]), float(ys[tilt.argmin()])))
