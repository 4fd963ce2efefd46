"""Labelled B-mode frames for the spinous-process detector, rendered by the simulator itself.

Each frame: a phantom variant (``phantom_seed``), a caudo-cranial position anywhere from L5 to
T1 (key and intermediate positions, over processes and over the gaps between them), a lateral
offset of the lens from the process (sometimes far enough that the process leaves the image), a
force over the full range (0.2-15 N, log-uniform), and a probe tilt (roll in the image plane,
pitch out of it). The lens pose is the one a settled force controller holds
(``imaging.equilibrium_lens_pose``) and the image comes from the simulator's own
``imaging.form_image``, so the detector trains on exactly the environment's images.

Labels come from the phantom's geometry projected into the image (``BModeImage.sp_pixel``):

- ``in_view``: a spinous process lies in the image plane and inside the image;
- ``coupling``: the round-trip transmission of the scanline through the process (0 when not in
  view): how much of its echo reaches the probe;
- ``present``: in view *and* coupled (``coupling`` at least ``COUPLED_THRESHOLD``): a process behind
  an air gap is not in the image, whatever the geometry says. ``pixel`` is (row, col) of every
  in-view process, NaN when none is in view;
- ``visibility``: how clearly the in-view process shows, from the physics of the frame (0 when not in
  view): the echo-over-shadow contrast at the true tip (``AnalyticScorer.contrast_db``, which coupling,
  depth and attenuation set) as a fraction of the display's dynamic range, clipped to [0, 1]
  (``visibility``). The detector learns it as its confidence ``P_c``;
- ``visible``: in view, in contact and ``visibility`` at least ``VISIBLE_THRESHOLD``: the process is
  identifiable in the image (what "in view" means to a detector: a process under an uncoupled lens or
  too deep to echo above its shadow is not in the image, whatever the geometry says).

Negatives come from three kinds of frame: the lens far to the side (the process out of the
aperture, laminae and transverse processes in view), over an interspinous gap, and lifted off the
skin (no contact).

Examples:
    >>> data = generate([3], DatasetConfig(frames_per_phantom=8, image_shape=(64, 64)), seed=0)
    >>> data["images"].shape, data["images"].dtype, data["pixel"].shape
    ((8, 64, 64), dtype('uint8'), (8, 2))
    >>> bool(np.isnan(data["pixel"][~data["in_view"]]).all()), bool((data["coupling"][data["present"]] >= 0.5).all())
    (True, True)
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from capo_rl.envs.imaging.bmode import BModeImage, BModeSimulator
from capo_rl.envs.imaging.formation import equilibrium_lens_pose, footprint_normal, form_image
from capo_rl.envs.imaging.scoring import AnalyticScorer
from capo_rl.envs.physics.contact import COUPLED_THRESHOLD
from capo_rl.envs.physics.control import axis_angle_matrix, orientation_target
from capo_rl.envs.physics.phantom import Phantom, vertebra_shape
from capo_rl.envs.physics.tissue import TissueMechanics, calibrate_for_phantom

VISIBLE_THRESHOLD = 0.5
"""``visibility`` from which a process counts as identifiable: its echo stands half the display's dynamic
range (30 dB) above its shadow (model choice: the middle of the scale; the tip echoes of Fig. 8 rise through it
between 2 and 5 N in the lumbar spine)."""


@dataclass(frozen=True)
class DatasetConfig:
    """How frames are drawn (lengths in metres, angles in degrees, forces in newtons)."""

    frames_per_phantom: int = 1000
    force_range: tuple[float, float] = (0.2, 15.0)
    """Contact forces, drawn log-uniformly (more frames where images change fastest)."""
    max_roll_deg: float = 10.0
    """Probe tilt about its elevation axis (in the image plane), uniform in +-."""
    max_pitch_deg: float = 5.0
    """Probe tilt about its lateral axis (out of the image plane), uniform in +-."""
    lateral_sigma_m: float = 0.005
    """Lens offset from the process, Gaussian: the path planner's tracking error and more."""
    out_of_view_fraction: float = 0.35
    """Frames with the lens ``out_of_view_m`` to the side: the process is out of the 38 mm aperture."""
    out_of_view_m: tuple[float, float] = (0.02, 0.045)
    """Lateral offsets of those frames, uniform (19 mm puts the process at the aperture's edge)."""
    no_contact_fraction: float = 0.05
    """Frames with the lens lifted 0.5-5 mm off the skin (no coupling: an image of the gel and the air)."""
    on_process_fraction: float = 0.5
    """Frames placed on a spinous process (a random level L5-T1); the rest uniform along the back,
    gaps included. Uniform alone puts only ~half the frames on a process."""
    image_shape: tuple[int, int] = (128, 128)

    def __post_init__(self):
        lo, hi = self.force_range
        if not (isinstance(self.frames_per_phantom, int) and self.frames_per_phantom >= 1):
            raise ValueError(f"frames_per_phantom={self.frames_per_phantom!r} must be a positive integer")
        if not (0 < lo < hi and math.isfinite(hi)):
            raise ValueError(f"force_range={self.force_range!r} must be (low, high) with 0 < low < high")
        for name in ("out_of_view_fraction", "on_process_fraction", "no_contact_fraction"):
            if not (0.0 <= getattr(self, name) <= 1.0):
                raise ValueError(f"{name}={getattr(self, name)!r} must lie in [0, 1]")


def visibility(b: BModeImage, scorer: AnalyticScorer) -> float:
    """How clearly the true spinous-process tip shows in ``b``: its echo-over-shadow contrast
    (``scorer.contrast_db``) over the display's dynamic range, clipped to [0, 1]; 0 without a tip in view.

    A physical quantity of the frame, not a fitted one: it grows with the coupling (the force) and falls
    with the depth and the attenuation of the tissue over the tip, and it reaches 1 when the echo spans
    the whole display range above its shadow.
    """
    if b.sp_pixel is None:
        return 0.0
    return float(min(max(scorer.contrast_db(b) / scorer.dynamic_range_db, 0.0), 1.0))


def render_frame(phantom: Phantom, bmode: BModeSimulator, deep_stiffness: float, x: float, y: float, force: float,
                 rng: np.random.Generator, R: np.ndarray | None = None,
                 lift: float = 0.0) -> tuple[BModeImage, np.ndarray]:
    """The settled frame with the lens centred on the skin at ``(x, y)`` pressing ``force`` (N), normal to the
    skin unless ``R``; ``lift`` > 0 holds it that far (m) off the skin instead (no contact, force 0).
    Returns the frame and the lens centre (phantom frame)."""
    if R is None:
        R = orientation_target(footprint_normal(phantom, x, y))
    mech = TissueMechanics(float(phantom.tissue_thickness(y)), deep_stiffness)
    depth = -lift if lift > 0 else float(mech.indentation(force))
    centre, R = equilibrium_lens_pose(phantom, x, y, depth, R=R)
    return form_image(bmode, centre, R, 0.0 if lift > 0 else force, deep_stiffness, rng), centre


def _frames_for(phantom: Phantom, bmode: BModeSimulator, deep_stiffness: float, n: int, cfg: DatasetConfig,
                rng: np.random.Generator) -> dict[str, np.ndarray]:
    H, W = cfg.image_shape
    out = {"images": np.zeros((n, H, W), np.uint8), "pixel": np.full((n, 2), np.nan, np.float32),
           "present": np.zeros(n, bool), "in_view": np.zeros(n, bool), "coupling": np.zeros(n, np.float32),
           "visibility": np.zeros(n, np.float32), "visible": np.zeros(n, bool),
           "force": np.zeros(n, np.float32),
           "y": np.zeros(n, np.float32), "roll_deg": np.zeros(n, np.float32)}
    y_lo, y_hi = phantom.level_y["L5"] - 0.015, phantom.level_y["T1"]
    log_lo, log_hi = np.log(cfg.force_range[0]), np.log(cfg.force_range[1])
    levels = [name for name in phantom.levels if name != "S1"]
    scorer = AnalyticScorer()
    for i in range(n):
        if rng.random() < cfg.on_process_fraction:
            level = levels[int(rng.integers(len(levels)))]
            length = vertebra_shape(level).process_length
            y = phantom.level_y[level] + float(rng.uniform(-0.45, 0.45)) * length
        else:
            y = float(rng.uniform(y_lo, y_hi))
        offset = float(rng.normal(0.0, cfg.lateral_sigma_m))
        if rng.random() < cfg.out_of_view_fraction:
            offset = float(rng.choice([-1.0, 1.0]) * rng.uniform(*cfg.out_of_view_m))
        x = float(phantom.centreline(y)) + offset
        force = float(np.exp(rng.uniform(log_lo, log_hi)))
        lifted = rng.random() < cfg.no_contact_fraction
        roll = float(rng.uniform(-cfg.max_roll_deg, cfg.max_roll_deg))
        pitch = float(rng.uniform(-cfg.max_pitch_deg, cfg.max_pitch_deg))
        R = orientation_target(footprint_normal(phantom, x, y))
        R = axis_angle_matrix(R[:, 0], math.radians(pitch)) @ axis_angle_matrix(R[:, 1], math.radians(roll)) @ R
        lift = float(rng.uniform(0.0005, 0.005)) if lifted else 0.0
        force = 0.0 if lifted else force
        b, centre = render_frame(phantom, bmode, deep_stiffness, x, y, force, rng, R=R, lift=lift)
        centre_y = float(centre[1])
        in_view = b.sp_pixel is not None and phantom.process_level(centre_y) is not None
        coupling = 0.0
        if in_view:
            coupling = b.tip_coupling  # already round-trip (BModeImage.transmission)
            out["pixel"][i] = b.sp_pixel
            out["visibility"][i] = visibility(b, scorer)
        present = coupling >= COUPLED_THRESHOLD
        out["images"][i] = np.round(np.clip(b.image, 0.0, 1.0) * 255).astype(np.uint8)
        out["coupling"][i] = coupling
        out["present"][i], out["in_view"][i] = present, in_view
        out["visible"][i] = in_view and force > 0 and out["visibility"][i] >= VISIBLE_THRESHOLD
        out["force"][i], out["y"][i], out["roll_deg"][i] = force, centre_y, roll
    return out


def generate(phantom_seeds: Sequence[int], config: DatasetConfig | None = None, seed: int = 0,
             progress: bool = False) -> dict[str, np.ndarray]:
    """Frames from each phantom variant in ``phantom_seeds`` (``config.frames_per_phantom`` each).

    Deterministic in ``(phantom_seeds, config, seed)``. Returns arrays: ``images`` (N, H, W) uint8
    (the display, 8-bit as a scanner outputs it), ``pixel`` (N, 2) float32 (row, col; NaN when none
    is in view), ``present``, ``in_view``, ``visible`` (bool), ``coupling``, ``visibility``, ``force`` (N),
    ``y`` (m), ``roll_deg``, ``phantom_seed``.
    """
    cfg = config or DatasetConfig()
    seeds = [int(s) for s in phantom_seeds]
    if not seeds:
        raise ValueError("phantom_seeds is empty: give at least one phantom variant")
    parts = []
    iterator = seeds
    if progress:
        from tqdm import tqdm

        iterator = tqdm(seeds, desc="rendering frames", unit="phantom")
    for ps in iterator:
        phantom = Phantom(phantom_seed=ps)
        bmode = BModeSimulator(phantom, image_shape=cfg.image_shape)
        rng = np.random.default_rng([seed, ps, 0xDA7A])
        part = _frames_for(phantom, bmode, calibrate_for_phantom(phantom), cfg.frames_per_phantom, cfg, rng)
        part["phantom_seed"] = np.full(cfg.frames_per_phantom, ps, np.int32)
        parts.append(part)
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def parse_seeds(text: str) -> list[int]:
    """``"0-5,9"`` -> ``[0, 1, 2, 3, 4, 5, 9]``.

    >>> parse_seeds("0-2,7")
    [0, 1, 2, 7]
    """
    seeds = []
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        try:
            seeds += list(range(int(lo), int(hi) + 1)) if sep else [int(lo)]
        except ValueError:
            raise ValueError(f"phantom seeds {text!r}: expected integers and ranges like '0-5,9'") from None
    return seeds


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Render a labelled detector data set (npz).")
    parser.add_argument("--out", type=Path, required=True, help="output .npz (not overwritten)")
    parser.add_argument("--phantoms", default="0-7", help="phantom seeds, e.g. 0-5,9")
    parser.add_argument("--frames-per-phantom", type=int, default=DatasetConfig.frames_per_phantom)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.out.exists():
        parser.error(f"--out {args.out} exists; choose a new file (nothing is overwritten)")
    cfg = DatasetConfig(frames_per_phantom=args.frames_per_phantom)
    data = generate(parse_seeds(args.phantoms), cfg, seed=args.seed, progress=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, **data, config=np.array(str(asdict(cfg))))
    print(f"wrote {args.out}: {len(data['images'])} frames, {data['present'].mean():.0%} with a visible process")


if __name__ == "__main__":
    main()
