"""3-D reconstruction of a tracked ultrasound scan by volume projection imaging (VPI), and what it shows.

A scan (``TaskRunner(TaskConfig(task="scan", record_scan=True))``, then ``task.scan_record()``) is a
stack of tracked B-mode frames: images ``(N, H, W)`` and the lens pose of each (centre and
orientation in the phantom frame). This module turns it into a coronal picture of the spine and
measures that picture, the way a freehand 3-D ultrasound system for scoliosis does (VPI: Cheung et
al., Ultrasound Med. Biol. 2015; Zheng et al., Scoliosis 2016):

1. ``compound``: every pixel of every frame goes to its place in the phantom frame,
   ``centre + u * lateral + d * beam`` (column ``j``: ``u = -A/2 + j A/(W-1)`` across the aperture
   ``A``; row ``i``: ``d = i D/(H-1)`` along the beam to the imaging depth ``D``), and is splatted
   (nearest voxel, or trilinear) into a regular ``(x, y, z)`` grid; each voxel keeps the mean of its
   pixels, their mean depth below the lens, and how many fell in it. Unvisited voxels are NaN.
2. ``project``: the coronal VPI image, ``(y, x)``: the mean (and the maximum) of the voxels whose
   depth lies in a narrow band. Depth is measured below the tracked lens (the skin contact, which a
   tracked system knows), so the band follows the skin. By default the band is also offset, row by
   row, by the depth of the spinous-process tips found in the data (``bone_reference_depth``): the
   bone's depth under the lens changes two- to three-fold with the contact force (the tissue
   compresses: 28 mm at 0.5 N to 11 mm at 10 N over a lumbar tip) and from the lumbar to the
   thoracic spine (30 mm of tissue to 14 mm), so no one band below the skin would hold the bone
   along a whole scan at every force.
3. ``clarity``: the contrast-to-noise ratio of the projection between pixels over bone in the band
   and over soft tissue (ground truth from the phantom's rigid bone height field), each relative to
   the tissue of nearby rows, and the share of the scanned area lost to contact dropouts (columns
   without a skin echo).

The projection's other readers live beside this module: the Cobb angle in ``envs/analysis/cobb.py``
(``estimate_cobb``), the PNG figures in ``benchmarks/paper/figures.py`` (matplotlib is the bench extra).

Measured on whole S1-T1 scans (4042 frames of 128 x 128; compounding ~4 s on one core): at a constant
8 N, detector-steered with tracking noise, on the 20 held-out phantoms (13.7-43.8 degrees), Cobb errors
of median 1.3 and 90th percentile 3.1 degrees (``benchmarks/paper/heldout.py``, ``docs/results/perception.md``);
the tips' depth within ~1 mm; on the nominal phantom the CNR is 0.5 at 0.5 N (the lumbar midline loses
contact), 1.6 at 5 N, 1.3 at 8 N and 1.2 at 10 N (the display clips the bone at white while the
compressed tissue brightens). ``tests/envs/analysis/test_reconstruction.py`` holds the checks.

Examples:
    A synthetic scan of a C-shaped spine whose centreline is known in closed form:

    >>> ph = Phantom()
    >>> rec = synthetic_record(ph.centreline, 0.0, ph.length, image_shape=(96, 64))
    >>> vol = compound(rec, spacing=(1e-3, 1e-3, 1e-3))
    >>> vol.values.shape, bool(np.isnan(vol.values).any())  # voxels beside the frames stay unvisited (NaN)
    ((58, 488, 63), True)
    >>> proj = project(vol)
    >>> bool(np.all(np.isfinite(proj.mean[proj.visited])))
    True
    >>> proj.reference, round(float(np.nanmedian(proj.reference_depth)), 4)  # the synthetic tips lie 12 mm deep
    ('bone', 0.012)
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from capo_rl.envs.entities.probe import APERTURE_M, IMAGING_DEPTH_M
from capo_rl.envs.imaging.bmode import AXIAL_PSF_SIGMA_M, DYNAMIC_RANGE_DB, SKIN_THICKNESS_M
from capo_rl.envs.physics.phantom import LUMBAR_SHAPE, NO_BONE, THORACIC_SEGMENT_M, THORACIC_SHAPE, Phantom

# ----- compounding --------------------------------------------------------------------------------
DEFAULT_SPACING_M = (0.5e-3, 0.5e-3, 0.5e-3)
"""Voxel size (x, y, z): the lateral beam width (``LATERAL_PSF_SIGMA_M`` = 0.5 mm) and about the pixel
pitch (0.30 mm across, 0.47 mm along the beam at 128 x 128); a 3 mm/s scan at 25 frames/s lays frames
0.12 mm apart, so every voxel a frame crosses gets several pixels and no hole-filling is needed."""
CHUNK_FRAMES = 64
"""Frames splatted at once: bounds the temporary pixel arrays (~25 MB at 128 x 128)."""
METHODS = ("nearest", "trilinear")

# ----- depths below the lens ----------------------------------------------------------------------
SKIN_LINE_DEPTH_M = SKIN_THICKNESS_M + 2.0 * AXIAL_PSF_SIGMA_M
"""The skin echo: the skin's thickness (1.5 mm) plus two axial PSF sigmas of blur (2.1 mm below the lens)."""
DROPOUT_SKIN_ECHO = 0.3
"""A column whose skin echo (mean display value within ``SKIN_LINE_DEPTH_M`` of the lens) is below this
lost its contact: a coupled skin line shows 0.55-0.8 on the display, a decoupled one only receiver noise
(< 0.05) (measured on the nominal phantom at 0.5-5 N); 0.3 lies between, with margin each side."""
SPECKLE_LOG_STD = 10.0 * math.log10(math.e) * math.pi / math.sqrt(6.0) / DYNAMIC_RANGE_DB
"""Standard deviation of fully developed (Rayleigh) speckle on the log display: 5.57 dB of the
60 dB dynamic range (Burckhardt, IEEE Trans. Sonics Ultrason. 1978), 0.093 display units."""
BONE_ECHO_CONTRAST = 5.0 * SPECKLE_LOG_STD
"""An echo counts as bone when it stands this far (0.46, five speckle sigmas) above the mean of the
``SHADOW_GAP_M`` .. ``SHADOW_GAP_M + SHADOW_LENGTH_M`` below it: bone echoes over their acoustic shadow
reach 0.6-0.9, while speckle over speckle stays under ~4 sigmas in a column."""
SHADOW_GAP_M = 5.0 * AXIAL_PSF_SIGMA_M
"""The shadow is read from this far (1.5 mm) below an echo: past its axial envelope's tail."""
SHADOW_LENGTH_M = 4.5e-3
"""Length of the shadow window: about six axial speckle cells (0.7 mm FWHM), so the mean is stable."""
REFERENCE_WINDOW_M = THORACIC_SEGMENT_M
"""The tip-depth profile is smoothed over one (thoracic) vertebral segment: every window then holds a
spinous process, so the rows over an interspinous gap take the tips' depth, not the laminae's."""
TRACK_HALF_WIDTH_M = THORACIC_SHAPE.facet_half_width[0] - LUMBAR_SHAPE.process_radius
"""The tips are looked for within this (9 mm) of the scan's track (:func:`scan_track`), both for the band's depth
(``bone_reference_depth``) and for each row's centre (``envs/analysis/cobb.py``): 4 mm (the widest process's crown)
short of where the thoracic facets begin, 13 mm off the process. At the apex of a rotated curve far off the back's
midline, the convex side's facets rise (axial rotation lifts the convex side's elements, ``envs/physics/phantom.py``)
and the lens, tilted with the back's slope, reads them shallower still: on phantom 5150 (Cobb 42 deg, 0.36 deg of
rotation per Cobb degree, a 118 mm back radius, the spine 50 mm off the back's midline at the apex) they lie 18.5 mm
off the process and 3.3 mm shallower than its tip. Searched over the whole row, the band and the centreline follow
them (Cobb 68 deg for 42; within the window, 41.2 deg).

The track is the beam axis at mid-depth, not at the tips' depth: on a tilted lens it lies off the process towards
the back's midline, away from the convex facets (5150: 4.6 mm median, 9.4 mm at the 90th percentile, measured
against the phantom's process line), so at the steepest rows the process falls outside the window and the row is
dropped."""
REFERENCE_QUANTILE = 25.0
"""Percentile of the per-row shallowest bone echo taken over a window: low, because the tips are the
shallowest bone, and not the minimum, so an odd speckle false alarm does not lift the band."""
DEFAULT_BAND_M = (-1.5e-3, 1.5e-3)
"""Default band, relative to the spinous-process tips found in the data: +-1.5 mm holds the tip echo
(its axial envelope spans +-0.9 mm) despite the tip-depth estimate's error (within ~1 mm, see the tests)
and little of the shadow beneath, so even the mean image shows the tips bright; a wider band averages the
echo with its shadow (the mean image's CNR on a lumbar scan at 5 N: 1.7 at +-1.5 mm, 0.9 at -2..+3 mm).
The processes show; the laminae, 11-16 mm deeper, do not (``LAMINA_BAND_M`` shows those)."""
LAMINA_BAND_M = (THORACIC_SHAPE.lamina_depth - 2.0e-3, 24.0e-3)
"""A band that shows the laminae, articular and transverse processes (thoracic laminae lie 11 mm below
the tip, lumbar transverse processes 22 mm; ``envs/physics/phantom.py`` vertebra shapes): best seen with
``statistic="max"``, since each lies at its own depth within it."""
REFERENCES = ("bone", "skin")

# ----- clarity ------------------------------------------------------------------------------------
ECHO_TAIL_M = 3.0 * AXIAL_PSF_SIGMA_M
"""Bone within this (0.9 mm) below the band leaks its echo's axial tail into it: such columns count as
neither bone nor soft tissue."""


# ===== compounding ===================================================================================
def quaternion_matrix(quaternion) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of unit quaternions ``(..., 4)`` given as ``w, x, y, z``.

    MuJoCo's ``mju_quat2Mat`` per quaternion, after a check that each is a unit one: the inverse of the
    ``mju_mat2Quat`` that made ``frame.probe_quaternion``, so ``quaternion_matrix(frame.probe_quaternion)`` is
    the lens matrix: column 0 the aperture (image columns), column 2 the beam (image rows). (dm_control's
    ``transformations.quat_to_mat`` rescales by ``sqrt(2 / |q|^2)`` and so misses even an exact unit
    quaternion by ~4e-16, which moves frames that lie on voxel boundaries, as a synthetic scan's do.)

    >>> quaternion_matrix([0.0, 1.0, 0.0, 0.0]).tolist()  # the probe pointing down: beam = -z
    [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]
    """
    q = np.asarray(quaternion, dtype=float)
    if q.shape[-1:] != (4,):
        raise ValueError(f"quaternion shape {q.shape} must end in 4 (w, x, y, z)")
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(norm) & (norm > 0.5)):
        raise ValueError(f"quaternion norms in [{norm.min()}, {norm.max()}] must be ~1 (unit quaternions)")
    unit = (q / norm).reshape(-1, 4)
    R = np.empty((unit.shape[0], 9))
    for matrix, one in zip(R, unit, strict=True):
        mujoco.mju_quat2Mat(matrix, one)
    return R.reshape(q.shape[:-1] + (3, 3))


@dataclass(frozen=True, eq=False)
class Volume:
    """A compounded scan on a regular grid (phantom frame, metres); arrays are indexed ``[ix, iy, iz]``."""

    values: np.ndarray
    """(nx, ny, nz) float32 mean display intensity of the pixels in each voxel; NaN where unvisited."""
    depth: np.ndarray
    """(nx, ny, nz) float32 mean depth of those pixels below the lens along the beam (m); NaN where unvisited."""
    hits: np.ndarray
    """(nx, ny, nz) float32 pixels splatted into each voxel (their summed weights with trilinear splatting)."""
    origin: np.ndarray
    """(3,) centre of voxel ``[0, 0, 0]`` (a multiple of ``spacing``: grids of any two scans align)."""
    spacing: np.ndarray
    """(3,) voxel size along x, y, z."""

    def axis(self, k: int) -> np.ndarray:
        """Voxel-centre coordinates along axis ``k`` (0: x lateral, 1: y caudo-cranial, 2: z up)."""
        return self.origin[k] + self.spacing[k] * np.arange(self.values.shape[k])

    @property
    def visited(self) -> np.ndarray:
        """(nx, ny, nz) bool: voxels that received a pixel."""
        return self.hits > 0


def _record_arrays(record: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The images, lens centres and lens matrices of a record, validated."""
    for key in ("image", "probe_position", "probe_quaternion"):
        if key not in record:
            raise ValueError(f"record lacks {key!r}: it must come from TaskRunner.scan_record() (record_scan=True)")
    images = np.asarray(record["image"], dtype=np.float32)
    centres = np.asarray(record["probe_position"], dtype=float)
    quats = np.asarray(record["probe_quaternion"], dtype=float)
    if images.ndim != 3 or images.shape[0] == 0 or min(images.shape[1:]) < 2:
        raise ValueError(f"record image shape {images.shape} must be (N >= 1, H >= 2, W >= 2)")
    n = images.shape[0]
    if centres.shape != (n, 3) or quats.shape != (n, 4):
        raise ValueError(f"record probe_position {centres.shape} and probe_quaternion {quats.shape} must be "
                         f"({n}, 3) and ({n}, 4), one pose per image")
    if not (np.all(np.isfinite(images)) and np.all(np.isfinite(centres))):
        raise ValueError("record image and probe_position must be finite")
    return images, centres, quaternion_matrix(quats)


def _pixel_offsets(H: int, W: int, aperture: float, depth: float) -> tuple[np.ndarray, np.ndarray]:
    """Lateral offsets ``u`` (W,) of the columns and depths ``d`` (H,) of the rows (``envs/imaging/bmode.py``)."""
    return np.linspace(-aperture / 2, aperture / 2, W), np.linspace(0.0, depth, H)


def frame_points(centres: np.ndarray, R: np.ndarray, u: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Phantom-frame points ``(N, len(d), len(u), 3)`` of image samples: ``centre + u R[:, 0] + d R[:, 2]``.

    ``centres`` (N, 3) lens centres, ``R`` (N, 3, 3) lens matrices, ``u`` lateral offsets along the
    aperture axis, ``d`` depths along the beam (m).
    """
    return (centres[:, None, None] + u[None, None, :, None] * R[:, None, None, :, 0]
            + d[None, :, None, None] * R[:, None, None, :, 2])


def pixel_to_phantom(probe_position, probe_quaternion, row: float, col: float, image_shape: tuple[int, int],
                     aperture: float = APERTURE_M, depth: float = IMAGING_DEPTH_M) -> np.ndarray:
    """The phantom-frame point (3,) of (fractional) pixel ``(row, col)`` of a frame taken at that lens pose.

    >>> pixel_to_phantom([0.0, 0.1, 0.15], [0.0, 1.0, 0.0, 0.0], 127, 0, (128, 128)).round(3).tolist()
    [-0.019, 0.1, 0.09]
    """
    H, W = image_shape
    if H < 2 or W < 2:
        raise ValueError(f"image_shape={image_shape!r} must be (H >= 2, W >= 2)")
    u = np.array([-aperture / 2 + float(col) * aperture / (W - 1)])
    d = np.array([float(row) * depth / (H - 1)])
    centre = np.asarray(probe_position, dtype=float).reshape(1, 3)
    return frame_points(centre, quaternion_matrix(probe_quaternion).reshape(1, 3, 3), u, d)[0, 0, 0]


def compound(record: Mapping[str, np.ndarray], spacing: Sequence[float] = DEFAULT_SPACING_M, method: str = "nearest",
             max_depth: float = IMAGING_DEPTH_M, aperture: float = APERTURE_M, depth: float = IMAGING_DEPTH_M,
             chunk_frames: int = CHUNK_FRAMES) -> Volume:
    """Freehand 3-D compounding of a tracked scan into a voxel grid (mean per voxel).

    Args:
        record: ``TaskRunner.scan_record()``: ``image`` (N, H, W), ``probe_position`` (N, 3) lens centres,
            ``probe_quaternion`` (N, 4) lens orientations (w, x, y, z).
        spacing: voxel size (x, y, z), m.
        method: ``"nearest"`` (each pixel into its nearest voxel) or ``"trilinear"`` (into the eight
            around it with trilinear weights; smoother, 8x the work).
        max_depth: pixels deeper than this below the lens (m) are left out (e.g. the shadowed depths).
        aperture, depth: the image's lateral and axial extent (m), the probe's by default.
        chunk_frames: frames splatted at once (memory bound).

    Returns:
        The ``Volume``; its grid spans the splatted pixels (origin snapped to a multiple of ``spacing``).
    """
    images, centres, R = _record_arrays(record)
    sp = np.asarray(spacing, dtype=float)
    if sp.shape != (3,) or not np.all(np.isfinite(sp) & (sp > 0)):
        raise ValueError(f"spacing={spacing!r} must be three positive lengths (x, y, z)")
    if method not in METHODS:
        raise ValueError(f"method={method!r} is not one of {METHODS}")
    for name, value in (("max_depth", max_depth), ("aperture", aperture), ("depth", depth)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name}={value!r} must be a positive finite length")
    if not (isinstance(chunk_frames, int) and chunk_frames >= 1):
        raise ValueError(f"chunk_frames={chunk_frames!r} must be a positive integer")
    N, H, W = images.shape
    u, d = _pixel_offsets(H, W, aperture, depth)
    rows = np.flatnonzero(d <= max_depth + 1e-12)
    d = d[rows]
    corners = frame_points(centres, R, u[[0, -1]], d[[0, -1]])  # (N, 2, 2, 3): the points are affine in u, d
    origin = np.floor(corners.reshape(-1, 3).min(axis=0) / sp) * sp
    reach = 0 if method == "nearest" else 1  # trilinear splats one voxel beyond the floor
    # one voxel of margin each side: a pixel's rounding can never fall outside the grid
    shape = np.floor((corners.reshape(-1, 3).max(axis=0) - origin) / sp + 0.5).astype(int) + 3 + reach
    origin = origin - sp
    sums = [np.zeros(tuple(shape), np.float32) for _ in range(3)]  # weighted intensity, weighted depth, weight
    pixel_depth = np.repeat(d, W)
    for start in range(0, N, chunk_frames):
        stop = min(N, start + chunk_frames)
        grid = ((frame_points(centres[start:stop], R[start:stop], u, d) - origin) / sp).reshape(-1, 3)
        # the chunk's box, from its frames' corners, with the same one-voxel margin
        ends = (corners[start:stop].reshape(-1, 3) - origin) / sp
        lo = np.maximum(np.floor(ends.min(axis=0)).astype(int) - 1, 0)
        hi = np.minimum(np.floor(ends.max(axis=0) + 0.5).astype(int) + 1 + reach, shape - 1)
        value = images[start:stop][:, rows].reshape(-1)
        dep = np.tile(pixel_depth, stop - start)
        if method == "nearest":
            _splat(sums, lo, hi, np.floor(grid + 0.5).astype(np.intp), None, value, dep)
        else:
            base = np.floor(grid).astype(np.intp)
            frac = grid - base
            for corner in np.ndindex(2, 2, 2):
                c = np.array(corner)
                weight = np.prod(np.where(c, frac, 1.0 - frac), axis=1)
                _splat(sums, lo, hi, base + c, weight, value, dep)
    values, depths, weights = sums  # sums to means, in place (the grid may hold ~10^8 voxels)
    unvisited = weights <= 0
    for mean in (values, depths):
        np.divide(mean, weights, out=mean, where=~unvisited)
        mean[unvisited] = np.nan
    return Volume(values=values, depth=depths, hits=weights, origin=origin, spacing=sp)


def _splat(sums: list[np.ndarray], lo: np.ndarray, hi: np.ndarray, index: np.ndarray, weight: np.ndarray | None,
           value: np.ndarray, depth: np.ndarray) -> None:
    """Add (weighted) values, depths and weights at voxel ``index`` (P, 3), all within the box ``lo..hi``
    (inclusive): one bincount per sum over the box, not over the whole grid."""
    size = hi - lo + 1
    local = index - lo
    flat = (local[:, 0] * size[1] + local[:, 1]) * size[2] + local[:, 2]
    n = int(np.prod(size))
    box = tuple(slice(int(a), int(b) + 1) for a, b in zip(lo, hi, strict=True))
    data = (value, depth, None) if weight is None else (weight * value, weight * depth, weight)
    for target, w in zip(sums, data, strict=True):
        target[box] += np.bincount(flat, weights=w, minlength=n).reshape(size).astype(np.float32)


# ===== bone echoes and the reference depth ===========================================================
Y_SLAB = 64
"""Rows of y processed at once by the column filters (bounds their temporaries)."""


def _y_slabs(volume: Volume):
    ny = volume.values.shape[1]
    for start in range(0, ny, Y_SLAB):
        yield slice(start, min(ny, start + Y_SLAB))


def column_echoes(volume: Volume) -> tuple[np.ndarray, np.ndarray]:
    """Each voxel column's strongest bone-like echo: its contrast over the shadow below it, and its depth.

    A bone surface reflects strongly and shadows what lies beneath; soft tissue is speckle over
    speckle. Along each vertical column (deeper = lower z; the beam is within ~25 degrees of vertical
    on a back, so a column stays within a few mm of one scanline over the shadow window), the contrast
    of voxel ``k`` is its value minus the mean of the voxels ``SHADOW_GAP_M`` to ``SHADOW_GAP_M +
    SHADOW_LENGTH_M`` below it; voxels within the skin line are skipped.

    Returns:
        ``(contrast, depth)``, each (nx, ny): the largest contrast in the column and the depth below
        the lens (m) where it lies; NaN where a column has no voxel with a full shadow window below it.
    """
    nx, ny, nz = volume.values.shape
    sz = float(volume.spacing[2])
    gap = int(math.ceil(SHADOW_GAP_M / sz))
    length = max(int(round(SHADOW_LENGTH_M / sz)), 1)
    k = np.arange(nz)
    hi = np.clip(k - gap + 1, 0, nz)  # window [k - gap - length + 1, k - gap] as cumulative-sum bounds
    lo = np.clip(k - gap - length + 1, 0, nz)
    contrast = np.full((nx, ny), np.nan, np.float32)
    where = np.full((nx, ny), np.nan, np.float32)
    for s in _y_slabs(volume):
        v = volume.values[:, s]
        dep = volume.depth[:, s]
        ok = np.isfinite(v)
        csum = np.zeros(v.shape[:2] + (nz + 1,), np.float32)
        np.cumsum(np.where(ok, v, 0.0), axis=2, out=csum[..., 1:])
        ccount = np.zeros(v.shape[:2] + (nz + 1,), np.float32)
        np.cumsum(ok, axis=2, out=ccount[..., 1:])
        count = ccount[..., hi] - ccount[..., lo]
        shadow = (csum[..., hi] - csum[..., lo]) / np.maximum(count, 1.0)
        c = v - shadow
        valid = ok & (count >= 0.5 * length) & (dep >= SKIN_LINE_DEPTH_M)  # at least half a shadow window
        c = np.where(valid, c, -np.inf)
        best = c.argmax(axis=2)
        peak = np.take_along_axis(c, best[..., None], axis=2)[..., 0]
        found = np.isfinite(peak)
        contrast[:, s] = np.where(found, peak, np.nan)
        where[:, s] = np.where(found, np.take_along_axis(dep, best[..., None], axis=2)[..., 0], np.nan)
    return contrast, where


def scan_track(volume: Volume) -> np.ndarray:
    """The scan's track: per row of y, the lateral centre of the columns scanned (m; NaN for an unscanned row).

    A frame covers the aperture either side of its beam axis down the whole imaging depth, so the middle of a row's
    scanned extent is where the beam axis passed it at about mid-depth: over the lens for an upright probe, off it
    towards the lower side for one tilted with the back (``TRACK_HALF_WIDTH_M`` says by how much).

    >>> hits = np.zeros((10, 2, 1), np.float32); hits[2:7, 0] = 1  # row 0: columns 2-6 scanned, row 1 none
    >>> volume = Volume(values=hits, depth=hits, hits=hits, origin=np.zeros(3), spacing=np.full(3, 1e-3))
    >>> [None if np.isnan(v) else round(float(1e3 * v), 3) for v in scan_track(volume)]
    [4.0, None]
    """
    scanned = volume.visited.any(axis=2)  # (nx, ny)
    x = volume.axis(0)[:, None]
    rows = scanned.any(axis=0)
    lo = np.where(scanned, x, np.inf).min(axis=0)
    hi = np.where(scanned, x, -np.inf).max(axis=0)
    return np.where(rows, 0.5 * (np.where(rows, lo, 0.0) + np.where(rows, hi, 0.0)), np.nan)


def bone_reference_depth(volume: Volume) -> tuple[np.ndarray, float]:
    """Depth of the spinous-process tips below the lens along y, from the data: ``(depth (ny,), found)``.

    Per row of y, the shallowest column echo within ``TRACK_HALF_WIDTH_M`` of the scan's track
    (:func:`scan_track`) that passes ``BONE_ECHO_CONTRAST`` (the tips are the shallowest bone there); then,
    over a sliding window of ``REFERENCE_WINDOW_M``, the ``REFERENCE_QUANTILE`` percentile of those,
    interpolated across rows whose window holds none. Where no echo near the track passes anywhere in the
    volume (nothing bone-like was imaged, e.g. the probe barely touching), each row's strongest echo, on the
    track or not, stands in: the band then shows no bone, and ``clarity`` says so.

    Returns:
        The depth per row (m; NaN only for rows with no visited voxel) and ``found``, the share of the
        visited rows whose own echoes passed the threshold.
    """
    contrast, depth = column_echoes(volume)
    has_echo = np.isfinite(contrast)
    rows = has_echo.any(axis=0)
    if not rows.any():
        raise ValueError("the volume has no column with a full shadow window below the skin line: too shallow a scan")
    on_track = np.abs(volume.axis(0)[:, None] - scan_track(volume)[None, :]) <= TRACK_HALF_WIDTH_M  # NaN: False
    bone = has_echo & (contrast >= BONE_ECHO_CONTRAST) & on_track  # a row without: a gap, filled from the window
    shallowest = np.where(bone, depth, np.inf).min(axis=0)
    per_row = np.where(np.isfinite(shallowest), shallowest, np.nan)
    found = float(np.isfinite(per_row)[rows].mean())
    if found == 0.0:  # no bone anywhere: each row's strongest echo
        best = np.where(has_echo, contrast, -np.inf).argmax(axis=0)
        per_row = np.where(rows, depth[best, np.arange(depth.shape[1])], np.nan)
    half = max(int(round(REFERENCE_WINDOW_M / volume.spacing[1] / 2)), 0)
    padded = np.pad(per_row, half, constant_values=np.nan)
    windows = np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1)
    filled = np.isfinite(windows).any(axis=1)
    smooth = np.full(per_row.shape, np.nan)
    smooth[filled] = np.nanpercentile(windows[filled], REFERENCE_QUANTILE, axis=1)
    known = np.flatnonzero(np.isfinite(smooth))
    reference = np.interp(np.arange(per_row.size), known, smooth[known])
    visited_rows = volume.visited.any(axis=(0, 2))
    return np.where(visited_rows, reference, np.nan), found


# ===== projection ==================================================================================
STATISTICS = ("mean", "max")


@dataclass(frozen=True, eq=False)
class Projection:
    """A coronal VPI image; arrays are indexed ``[iy, ix]`` (rows along the back, columns lateral)."""

    mean: np.ndarray
    """(ny, nx) float32 mean of the voxels in the band; NaN where the band holds no visited voxel."""
    max: np.ndarray
    """(ny, nx) float32 maximum of those voxels; NaN where the band holds none."""
    count: np.ndarray
    """(ny, nx) int32 voxels in the band per column."""
    skin_echo: np.ndarray
    """(ny, nx) float32 mean of the skin-line voxels (depth <= ``SKIN_LINE_DEPTH_M``): coupling; NaN unvisited."""
    x: np.ndarray
    """(nx,) lateral coordinates of the columns (m, phantom frame)."""
    y: np.ndarray
    """(ny,) caudo-cranial coordinates of the rows (m from S1)."""
    band: tuple[float, float]
    """(d0, d1): the band's depths (m) relative to the reference."""
    reference: str
    """``"bone"``: depths relative to the spinous-process tips found in the data; ``"skin"``: below the lens."""
    reference_depth: np.ndarray
    """(ny,) depth below the lens (m) that the band is relative to (0 for ``"skin"``); NaN for unvisited rows."""
    bone_found: float
    """Share of the visited rows with a bone echo of their own (1.0 for a ``"skin"`` reference)."""
    spacing: tuple[float, float]
    """(dx, dy): the column and row pitch (m), the volume's voxel size."""
    track: np.ndarray
    """(ny,) the scan's track (:func:`scan_track`): where the probe passed over each row (m; NaN unscanned)."""

    @property
    def visited(self) -> np.ndarray:
        """(ny, nx) bool: columns with at least one visited voxel in the band."""
        return self.count > 0

    def image(self, statistic: str = "mean") -> np.ndarray:
        """The ``"mean"`` or ``"max"`` image."""
        if statistic not in STATISTICS:
            raise ValueError(f"statistic={statistic!r} is not one of {STATISTICS}")
        return self.mean if statistic == "mean" else self.max


def project(volume: Volume, band: tuple[float, float] = DEFAULT_BAND_M, reference: str = "bone") -> Projection:
    """The coronal VPI image of ``volume``: mean and maximum over a depth band, column by column.

    Args:
        volume: from ``compound``.
        band: ``(d0, d1)``, m: voxels whose depth below the lens minus the reference depth lies in
            ``[d0, d1]`` are projected.
        reference: ``"bone"`` (default): the band is relative to the spinous-process tips found in the
            data (``bone_reference_depth``), so it holds the bone at any force and level; ``"skin"``:
            the band is a plain depth range below the lens (the skin contact).
    """
    if len(band) != 2:
        raise ValueError(f"band={band!r} must be two depths (d0, d1) in m")
    d0, d1 = (float(b) for b in band)
    if not (math.isfinite(d0) and math.isfinite(d1) and d0 < d1):
        raise ValueError(f"band={band!r} must be two finite depths (m) with d0 < d1")
    if reference not in REFERENCES:
        raise ValueError(f"reference={reference!r} is not one of {REFERENCES}")
    nx, ny, _ = volume.values.shape
    if reference == "bone":
        ref, found = bone_reference_depth(volume)
    else:
        ref, found = np.where(volume.visited.any(axis=(0, 2)), 0.0, np.nan), 1.0
    out = {name: np.full((nx, ny), np.nan, np.float32) for name in ("mean", "max", "skin_echo")}
    count = np.zeros((nx, ny), np.int32)
    for s in _y_slabs(volume):
        v, dep = volume.values[:, s], volume.depth[:, s]
        rel = dep - ref[s][None, :, None].astype(np.float32)
        inband = (rel >= d0) & (rel <= d1)  # NaN depths compare False: unvisited voxels stay out
        n = inband.sum(axis=2)
        count[:, s] = n
        has = n > 0
        total = np.where(inband, v, 0.0).sum(axis=2)
        out["mean"][:, s] = np.where(has, total / np.maximum(n, 1), np.nan)
        out["max"][:, s] = np.where(has, np.where(inband, v, -np.inf).max(axis=2), np.nan)
        skin = dep <= SKIN_LINE_DEPTH_M
        m = skin.sum(axis=2)
        out["skin_echo"][:, s] = np.where(m > 0, np.where(skin, v, 0.0).sum(axis=2) / np.maximum(m, 1), np.nan)
    return Projection(mean=out["mean"].T.copy(), max=out["max"].T.copy(), count=count.T.copy(),
                      skin_echo=out["skin_echo"].T.copy(), x=volume.axis(0), y=volume.axis(1), band=(d0, d1),
                      reference=reference, reference_depth=ref, bone_found=found,
                      spacing=(float(volume.spacing[0]), float(volume.spacing[1])), track=scan_track(volume))


# ===== clarity =====================================================================================
def band_truth(projection: Projection, phantom: Phantom) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth masks ``(bone, tissue)``, each (ny, nx), of a bone-referenced projection's columns.

    Bone is rigid, so a bone point's depth below the spinous-process tip at its row,
    ``tip_z(y) - bone_height(x, y)``, is the same however the tissue above it is compressed. A column
    is *bone* when that depth lies in the band, *tissue* when there is no bone under it or the bone
    lies deeper than the band (plus ``ECHO_TAIL_M``), and neither otherwise; only visited columns count.
    """
    if projection.reference != "bone":
        raise ValueError(f"projection reference={projection.reference!r}: clarity needs reference='bone' (the band "
                         "relative to the tips), since the bone's depth below the compressed skin is unknown")
    X, Y = np.meshgrid(projection.x, projection.y)
    bone_z = np.asarray(phantom.bone_height(X, Y), dtype=float)
    tip_z = np.asarray(phantom.spinous_process_tip(projection.y)[1], dtype=float)[:, None]
    below_tip = tip_z - bone_z
    has_bone = bone_z > NO_BONE
    d0, d1 = projection.band
    bone = has_bone & (below_tip >= d0) & (below_tip <= d1) & projection.visited
    tissue = (~has_bone | (below_tip > d1 + ECHO_TAIL_M)) & projection.visited
    return bone, tissue


def _cnr(image: np.ndarray, bone: np.ndarray, tissue: np.ndarray, window_rows: int) -> dict[str, float] | None:
    """Contrast-to-noise ratio of ``image`` between the ``bone`` and ``tissue`` pixels, each pixel taken
    relative to the mean tissue of the rows within ``window_rows`` of its own (the tissue's brightness
    drifts along a scan with depth and compression: a pooled mean would count that drift as noise).
    None when there are fewer than two of either."""
    n = image.shape[0]
    per_row = np.where(tissue, image, 0.0).sum(axis=1), tissue.sum(axis=1).astype(float)
    csum = [np.concatenate([[0.0], np.cumsum(a)]) for a in per_row]
    lo, hi = np.clip(np.arange(n) - window_rows, 0, n), np.clip(np.arange(n) + window_rows + 1, 0, n)
    total, count = (c[hi] - c[lo] for c in csum)
    level = np.where(count > 0, total / np.maximum(count, 1.0), np.nan)[:, None]
    bone = bone & np.isfinite(level)
    if bone.sum() < 2 or tissue.sum() < 2:
        return None
    b, t = (image - level)[bone].astype(float), (image - level)[tissue].astype(float)
    return {"cnr": float(b.mean() / math.sqrt(b.var() + t.var() + 1e-12)), "contrast": float(b.mean()),
            "bone_mean": float(image[bone].mean()), "tissue_mean": float(image[tissue].mean()),
            "bone_std": float(b.std()), "tissue_std": float(t.std()), "bone_pixels": int(b.size),
            "tissue_pixels": int(t.size)}


def clarity(projection: Projection, phantom: Phantom, statistic: str = "mean") -> dict:
    """How clearly the projection shows the bone in its band: a contrast-to-noise ratio, and dropouts.

    ``cnr = mean(b) / sqrt(var(b) + var(t))`` over the projection's pixels on the ground-truth bone
    (``b``) and soft-tissue (``t``) columns (``band_truth``), each taken relative to the mean tissue of
    the rows within ``REFERENCE_WINDOW_M / 2`` of its own (local: the tissue's level drifts along a scan):
    0 when bone looks like tissue, ~1.5-2 when it stands well out of the speckle, negative when it is
    darker (lost to a dropout); dropout columns count as they look (dark). ``dropout`` is the share of
    the scanned columns whose skin echo is below ``DROPOUT_SKIN_ECHO`` (no contact). ``cnr_by_region``
    repeats the CNR over the rows of the lumbar (and sacral) and of the thoracic levels
    (``Phantom.nearest_level``), where each has pixels.

    ``statistic`` picks the ``"mean"`` (VPI) or ``"max"`` image. In a wide band the mean of a bone echo
    (~1 mm) and the shadow beneath it comes close to the tissue's, and only the maximum shows the bone;
    the default band (3 mm) is narrow enough for the mean. The display clips bone echoes at white
    (``envs/imaging/bmode.py``, ``DISPLAY_REFERENCE``), so where the tissue brightens under compression (the
    shallow thoracic spine at high force) the CNR falls even though the echo over its shadow still grows.

    Returns:
        ``cnr``, ``contrast`` (the bone's mean excess over the local tissue, display units), ``bone_mean``
        and ``tissue_mean`` (plain means), ``bone_std`` and ``tissue_std`` (about the local tissue level),
        ``bone_pixels``, ``tissue_pixels``, ``dropout``, ``bone_found``
        (``Projection.bone_found``) and ``cnr_by_region`` (``{"lumbar": ..., "thoracic": ...}``).
    """
    image = projection.image(statistic)
    bone, tissue = band_truth(projection, phantom)
    window = max(int(round(REFERENCE_WINDOW_M / 2 / projection.spacing[1])), 0)
    out = _cnr(image, bone, tissue, window)
    if out is None:
        raise ValueError(f"the projection has {int(bone.sum())} bone and {int(tissue.sum())} soft-tissue pixels in its band "
                         f"{projection.band}: it needs 2 of each (scan more of the spine, or move the band)")
    lumbar_rows = np.array([phantom.nearest_level(y)[0] in "LS" for y in projection.y])[:, None]
    regions = {name: _cnr(image, bone & rows, tissue & rows, window)
               for name, rows in (("lumbar", lumbar_rows), ("thoracic", ~lumbar_rows))}
    out["cnr_by_region"] = {name: r["cnr"] for name, r in regions.items() if r is not None}
    scanned = np.isfinite(projection.skin_echo)
    out["dropout"] = float(np.mean(projection.skin_echo[scanned] < DROPOUT_SKIN_ECHO))
    out["bone_found"] = float(projection.bone_found)
    return out


# ===== a synthetic scan (doctests, tests) =========================================================
SYNTHETIC_LENS_Z_M = 0.15
"""Lens height of a synthetic scan (about the phantom's back, ``PhantomConfig.back_height_m``)."""
SYNTHETIC_ECHO_M = 1.0e-3
"""Thickness of a synthetic bone echo (about the axial PSF's extent, 3 sigmas)."""
SYNTHETIC_LEVELS = {"skin": 0.8, "tissue": 0.4, "echo": 0.95, "shadow": 0.02}
"""Display levels of a synthetic frame: a bright skin line, mid-grey tissue, a white bone echo, a dark
shadow (the orders of a coupled B-mode frame at 5 N, ``envs/imaging/bmode.py``)."""


def synthetic_record(centreline: Callable, y0: float, y1: float, step: float = 1e-3, tip_depth: float = 0.012,
                     half_width: float = 3e-3, probe_x: Callable | None = None, image_shape: tuple[int, int] = (64, 48),
                     noise: float = 0.0, seed: int = 0) -> dict[str, np.ndarray]:
    """A scan record of an idealized spine: a straight-down probe stepping cranially over one bone ridge.

    Each frame (at ``y``, ``step`` apart from ``y0`` to ``y1``) has a skin line, tissue, and under the
    columns within ``half_width`` of ``centreline(y)`` a bone echo from ``tip_depth`` down
    ``SYNTHETIC_ECHO_M`` (or one row) with shadow below; ``noise`` adds Gaussian noise of that standard
    deviation (seeded). The lens sits at ``probe_x(y)`` (default: on the centreline, as the path planner
    holds it), ``SYNTHETIC_LENS_Z_M`` high, its beam straight down.
    """
    if not (math.isfinite(y0) and math.isfinite(y1) and math.isfinite(step) and step > 0 and y1 > y0):
        raise ValueError(f"y0={y0!r}, y1={y1!r}, step={step!r} must be finite with y0 < y1 and step > 0")
    H, W = image_shape
    y = np.arange(y0, y1 + step / 2, step)
    centre_x = np.asarray(centreline(y), dtype=float)
    lens_x = centre_x if probe_x is None else np.asarray(probe_x(y), dtype=float)
    u, d = _pixel_offsets(H, W, APERTURE_M, IMAGING_DEPTH_M)
    lev = SYNTHETIC_LEVELS
    on_bone = np.abs(lens_x[:, None] + u[None, :] - centre_x[:, None]) <= half_width  # (N, W)
    image = np.where(d[:, None] <= SKIN_LINE_DEPTH_M, lev["skin"], lev["tissue"])[None].repeat(y.size, axis=0)
    thickness = max(SYNTHETIC_ECHO_M, float(d[1] - d[0]))  # at least one row, whatever the pitch
    echo = (d >= tip_depth) & (d < tip_depth + thickness)
    shadow = d >= tip_depth + thickness
    image = np.where(on_bone[:, None, :] & echo[None, :, None], lev["echo"], image)
    image = np.where(on_bone[:, None, :] & shadow[None, :, None], lev["shadow"], image)
    if noise > 0:
        image = image + np.random.default_rng(seed).normal(0.0, noise, image.shape)
    return {"image": np.clip(image, 0.0, 1.0).astype(np.float32),
            "probe_position": np.stack([lens_x, y, np.full(y.size, SYNTHETIC_LENS_Z_M)], axis=1),
            "probe_quaternion": np.tile([0.0, 1.0, 0.0, 0.0], (y.size, 1))}  # beam straight down
