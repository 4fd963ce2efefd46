"""Image-quality scorers: the paper's detector confidence P_c (Sec. VI-B), and an analytic ground-truth stand-in.

``DetectorScorer`` (``scorer="detector"``, the default) is the paper's: the confidence ``P_c`` of the
trained spinous-process detector (``envs/imaging/detector.py``, shipped weights in
``envs/imaging/assets/``); ``DeferredScorer`` defers it to one batched pass per collected batch.
``AnalyticScorer`` (``scorer="analytic"``) is **not** a learned detector: it computes what that
confidence mostly responds to, from the simulator's ground truth (fast, and an oracle for tests):

- the **echo contrast at the true spinous-process tip**: the mean echo power in a small window
  centred on ``BModeImage.sp_pixel`` over the mean power in the acoustic-shadow window just below
  it, in dB (display values are converted to dB through the display's dynamic range; averaging
  power, not display values, makes the echo's level independent of where the surface falls between
  two rows);
- mapped through a **logistic** in dB (``midpoint_db``, ``width_db``): detection confidence saturates
  once the echo stands clearly above the shadow and noise, and is ~0 when it does not.

It reads the truth (where the tip is), so it cannot be fooled by a bright echo elsewhere; a
learned detector could. A frame without the tip in view (``sp_pixel`` None) scores 0.

Examples:
    >>> import numpy as np
    >>> from capo_rl.envs.imaging.bmode import BModeImage
    >>> img = np.zeros((128, 128), np.float32)
    >>> img[40:43, 60:68] = 0.8  # a 3-row echo at -12 dB over a black (-60 dB) shadow
    >>> b = BModeImage(img, (41.0, 63.5), np.ones(128), 1.0, 0.02)
    >>> s = AnalyticScorer()
    >>> round(s.contrast_db(b), 1), round(s.score(b), 3)
    (45.8, 0.057)
    >>> s.score(BModeImage(img, None, np.ones(128), 1.0, None))
    0.0
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from capo_rl.envs.entities.probe import APERTURE_M, IMAGING_DEPTH_M
from capo_rl.envs.imaging.bmode import DYNAMIC_RANGE_DB, BModeImage

MIDPOINT_DB = 50.0
"""Echo-over-shadow contrast at which the confidence is 0.5 (model choice, calibrated on this phantom,
``force_response.md``): a fully coupled lumbar tip echo, 11-16 mm deep under 8-15 N, reads ~47-53 dB
and still gains over 1 dB per mm of compression (an echo-to-noise ratio); a thoracic one, 4-8 mm deep
under 5-15 N, saturates the display at ~54-55 dB. The midpoint sits between, like a detector that finds
shallow processes easily and deep ones only once the tissue over them is compressed."""
WIDTH_DB = 1.5
"""Logistic width: confidence goes from 0.27 to 0.73 over +-1.5 dB around the midpoint (model choice)."""
ECHO_HALF_AXIAL_M = 1.0e-3
"""Half height of the echo window: holds the whole axial envelope of the echo (+-3 sigma of 0.3 mm)."""
ECHO_HALF_LATERAL_M = 1.0e-3
"""Half width of the echo and shadow windows: the specular cap of a spinous-process tip (~2 mm)."""
SHADOW_OFFSET_M = 2.0e-3
"""The shadow window starts this far below the tip (clear of the echo's axial tail)."""
SHADOW_LENGTH_M = 4.0e-3
"""Axial length of the shadow window."""


class AnalyticScorer:
    """ANALYTIC stand-in for the detector confidence P_c: logistic of the tip-echo contrast in dB.

    ``depth`` and ``aperture`` must be those of the simulator (they set the window sizes in pixels);
    ``dynamic_range_db`` its display range.
    """

    def __init__(self, midpoint_db: float = MIDPOINT_DB, width_db: float = WIDTH_DB, *,
                 dynamic_range_db: float = DYNAMIC_RANGE_DB, depth: float = IMAGING_DEPTH_M, aperture: float = APERTURE_M):
        for name, value, positive in (("midpoint_db", midpoint_db, False), ("width_db", width_db, True),
                                      ("dynamic_range_db", dynamic_range_db, True), ("depth", depth, True),
                                      ("aperture", aperture, True)):
            v = float(value)
            if not math.isfinite(v) or (positive and v <= 0):
                raise ValueError(f"{name}={value!r} must be a {'positive ' if positive else ''}finite number")
        self.midpoint_db = float(midpoint_db)
        self.width_db = float(width_db)
        self.dynamic_range_db = float(dynamic_range_db)
        self.depth = float(depth)
        self.aperture = float(aperture)

    def contrast_db(self, b: BModeImage) -> float:
        """Mean echo power at the true tip over that of the shadow window below it, dB (0 without a tip).

        A tip whose shadow window falls wholly below the image has no shadow to compare with: 0 dB.
        """
        if b.sp_pixel is None:
            return 0.0
        img = np.asarray(b.image)
        if img.ndim != 2:
            raise ValueError(f"image has shape {img.shape}; it must be (H, W)")
        H, W = img.shape
        row_m, col_m = self.depth / (H - 1), self.aperture / (W - 1)
        r, c = b.sp_pixel
        if not (math.isfinite(r) and math.isfinite(c)):
            raise ValueError(f"sp_pixel={b.sp_pixel!r} must be finite (row, col)")
        rc, cc = int(round(r)), int(round(c))
        n_ax = max(int(round(ECHO_HALF_AXIAL_M / row_m)), 1)
        n_lat = max(int(round(ECHO_HALF_LATERAL_M / col_m)), 1)
        c0, c1 = max(cc - n_lat, 0), min(cc + n_lat + 1, W)
        e0, e1 = max(rc - n_ax, 0), min(rc + n_ax + 1, H)
        s0 = rc + max(int(round(SHADOW_OFFSET_M / row_m)), n_ax + 1)
        s1 = min(s0 + max(int(round(SHADOW_LENGTH_M / row_m)), 1), H)
        if c1 <= c0 or e1 <= e0 or s1 <= s0:
            return 0.0
        return self._power_db(img[e0:e1, c0:c1]) - self._power_db(img[s0:s1, c0:c1])

    def _power_db(self, window: np.ndarray) -> float:
        """Mean echo power of a window of display values, dB re white (the display is linear in dB)."""
        db = (window.astype(float) - 1.0) * self.dynamic_range_db
        peak = float(db.max())
        return peak + 10.0 * math.log10(float(np.mean(10.0 ** ((db - peak) / 10.0))))

    def score(self, b: BModeImage) -> float:
        """Confidence in [0, 1] that the spinous process is detected: logistic of ``contrast_db``; 0 without a tip."""
        if b.sp_pixel is None:
            return 0.0
        z = (self.contrast_db(b) - self.midpoint_db) / self.width_db
        return float(1.0 / (1.0 + math.exp(-min(max(z, -500.0), 500.0))))


SHIPPED_DETECTOR = Path(__file__).parent / "assets" / "detector_small.pt"
"""The trained small detector shipped with the package (``capo-rl train-detector --size small --seed 0``)."""


class DetectorScorer:
    """The paper's reward: ``P_c``, the trained detector's confidence that it located the spinous process.

    Loads ``checkpoint`` (default: the shipped small detector) with ``torch.load(weights_only=True)``.
    ``score`` reads the image only, never the ground truth. Inference runs on ``fast``, the model's
    folded network on ONNX Runtime (``detector_onnx.OnnxRuntimeDetector``: the same ``P_c`` to ~1e-6).
    """

    def __init__(self, checkpoint: str | Path | None = None):
        from capo_rl.envs.imaging.detector import load_detector
        from capo_rl.envs.imaging.detector_onnx import OnnxRuntimeDetector

        # loaded anew for each scorer, never shared through a per-process cache: building the SpineDetector draws
        # from torch's global random stream (its layers' initialization, then overwritten by the checkpoint), and a
        # trainer builds its scorer between seeding and building the policy, so a run's numbers depend on that draw
        self.checkpoint = Path(checkpoint) if checkpoint is not None else SHIPPED_DETECTOR
        self.model, self.meta = load_detector(self.checkpoint)
        self.model.eval()
        self.fast = OnnxRuntimeDetector(self.model)

    def locate(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Confidences (N,) and located points (N, 2; image row, col) for images (N, H, W) in [0, 1]."""
        from capo_rl.envs.imaging.detector import predict

        return predict(self.fast, np.asarray(images, dtype=np.float32))

    def score(self, b: BModeImage) -> float:
        """``P_c`` of one frame (``detector.peak``, as ``locate`` gives it), without ``predict``'s batching and
        the sub-cell location that a reward does not need."""
        import torch  # the analytic scorer's users need no torch

        from capo_rl.envs.imaging.detector import peak

        image = torch.from_numpy(np.asarray(b.image, dtype=np.float32))[None, None]
        return float(peak(self.fast(image))[0][0])


class DeferredScorer:
    """No score per frame: NaN, for a batch transform to fill in later.

    Scoring a whole batch in one network pass is about 4x cheaper per image than one pass per
    frame (measured: 2.3 vs 8.8 ms per 128 x 128 image, small detector, 2 threads), so a trainer
    collects with this scorer and writes ``P_c`` afterwards (``torchrl_env.BatchDetectorReward``).
    NaN, not 0, so that forgetting the transform stops training instead of learning from nothing.
    """

    def score(self, b: BModeImage) -> float:
        """Always NaN."""
        return float("nan")


SCORERS = ("detector", "analytic", "deferred")


def make_scorer(name: str):
    """A scorer by name: ``"detector"`` (the paper's ``P_c``), ``"analytic"`` (the ground-truth stand-in)
    or ``"deferred"`` (NaN now, ``P_c`` from a batch transform later)."""
    if name == "detector":
        return DetectorScorer()
    if name == "analytic":
        return AnalyticScorer()
    if name == "deferred":
        return DeferredScorer()
    raise ValueError(f"scorer={name!r} is not one of {SCORERS}")
