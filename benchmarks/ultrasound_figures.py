"""Pictures and curves of the ultrasound world: the scene, B-mode images, force vs image quality.

Writes into ``--out``:

- ``scene.png``: MuJoCo offscreen rendering (EGL, or OSMesa with ``MUJOCO_GL=osmesa``) of the
  xArm6 with F/T sensor and probe on the phantom's back, the spine visible through the skin;
- ``bmode_<location>_<force>N.png`` and ``bmode_gallery.png``: B-mode images at 0.5, 2 and 5 N at
  a lumbar and a thoracic key location (the paper's Fig. 6 experiment);
- ``force_response.csv``/``.md``/``.png``: at all six key locations and forces 0.5-15 N, the
  analytic image score, the echo contrast (dB), the coupled aperture fraction and the depth of the
  spinous process, each averaged over settled frames (the paper's Fig. 8 experiment, with the
  analytic scorer standing in for the detector).

Examples:
    >>> rows = response_rows(locations=("thoracic_2",), forces=(2.0,), image_shape=(32, 32), settle=5, average=2)
    >>> sorted(k for k in rows[0] if not k.endswith("_std"))[:4]
    ['contact_force', 'contrast_db', 'coupled_fraction', 'force']
"""

from __future__ import annotations

import argparse
import csv
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from capo_rl.benchmarks.plotting import pyplot, save_png
from capo_rl.envs.entities.probe import APERTURE_M, IMAGING_DEPTH_M
from capo_rl.envs.imaging.scoring import AnalyticScorer
from capo_rl.envs.physics.measure import force_sweep, hold_force
from capo_rl.envs.physics.phantom import KEY_LOCATIONS
from capo_rl.envs.simulator import UltrasoundSim

GALLERY_FORCES = (0.5, 2.0, 5.0)
GALLERY_LOCATIONS = ("lumbar_2", "thoracic_2")
RESPONSE_FORCES = (0.5, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 12.0, 15.0)
SCENE_SIZE = (600, 800)


def render_scene(path: Path, location: str = "lumbar_2", force: float = 3.0) -> Path:
    """The scene from its ``scene`` camera, the probe pressing ``force`` at ``location``."""
    import cv2
    import mujoco

    sim = UltrasoundSim(imaging=False)
    sim.reset(location=location, force=force)
    for _ in range(10):
        sim.step(force)
    try:
        renderer = mujoco.Renderer(sim.model, *SCENE_SIZE)
    except mujoco.FatalError as err:
        raise RuntimeError(f"offscreen OpenGL failed ({err}; MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): set "
                           "MUJOCO_GL=egl or osmesa before anything imports mujoco (torchrl does), and install "
                           "Mesa with scripts/install_render_deps.sh") from err
    try:
        renderer.update_scene(sim.data, camera="scene")
        rgb = renderer.render()
    finally:
        renderer.close()
    if rgb.std() < 1.0:
        raise RuntimeError(f"offscreen rendering gave a blank image (MUJOCO_GL={os.environ.get('MUJOCO_GL')})")
    cv2.imwrite(str(path), rgb[..., ::-1])
    return path


def bmode_gallery(out: Path, image_shape: tuple[int, int] = (128, 128)) -> Path:
    """B-mode images at ``GALLERY_FORCES`` at ``GALLERY_LOCATIONS``: single PNGs and one labelled grid."""
    import cv2

    plt = pyplot()
    sim = UltrasoundSim(image_shape=image_shape)
    scorer = AnalyticScorer()
    fig, axes = plt.subplots(len(GALLERY_LOCATIONS), len(GALLERY_FORCES), figsize=(3.2 * len(GALLERY_FORCES), 3.6 * 2))
    extent = [-APERTURE_M * 500, APERTURE_M * 500, IMAGING_DEPTH_M * 1000, 0]
    for i, location in enumerate(GALLERY_LOCATIONS):
        for j, force in enumerate(GALLERY_FORCES):
            sim.reset(location=location, force=0.5, seed=0)
            for _ in range(30):
                frame = sim.step(force)
            image = frame.image
            cv2.imwrite(str(out / f"bmode_{location}_{force:g}N.png"), (np.clip(image, 0, 1) * 255).astype(np.uint8))
            ax = axes[i, j]
            ax.imshow(image, cmap="gray", vmin=0, vmax=1, extent=extent, aspect="auto")
            b = frame.bmode
            if b.sp_pixel is not None:
                h, w = image.shape
                ax.plot(extent[0] + (b.sp_pixel[1] + 0.5) / w * (extent[1] - extent[0]),
                        (b.sp_pixel[0] + 0.5) / h * extent[2], "r+", ms=10)
            ax.set_title(f"{location}, {force:g} N: score {scorer.score(b):.2f}\n"
                         f"coupled {b.coupled_fraction:.0%}, contrast {scorer.contrast_db(b):.1f} dB", fontsize=9)
            ax.set_xlabel("lateral (mm)")
            ax.set_ylabel("depth (mm)")
    return save_png(fig, out / "bmode_gallery.png", "Simulated B-mode vs contact force (red +: true spinous-process tip)")


def response_rows(locations: Sequence[str] = tuple(KEY_LOCATIONS), forces: Sequence[float] = RESPONSE_FORCES,
                  image_shape: tuple[int, int] = (128, 128), settle: int = 30, average: int = 10,
                  progress: bool = False) -> list[dict]:
    """``force_sweep`` with the analytic scorer at every location."""
    sim = UltrasoundSim(image_shape=image_shape)
    scorer = AnalyticScorer()
    rows = []
    iterator = locations
    if progress:
        from tqdm import tqdm

        iterator = tqdm(locations, desc="force response")
    for location in iterator:
        rows += force_sweep(sim, location, forces, scorer=scorer, settle_frames=settle, average_frames=average)
    return rows


def write_response(rows: list[dict], out: Path) -> Path:
    """CSV, Markdown table and a PNG of score, contrast and coupling vs force."""
    plt = pyplot()
    keys = list(rows[0])
    with open(out / "force_response.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)
    lines = ["| location | set-point N | measured N | indentation mm | coupled | process depth mm | contrast dB | score |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['location']} | {r['setpoint']:g} | {r['force']:.2f} | {r['indentation'] * 1e3:.1f} | "
                     f"{r['coupled_fraction']:.2f} | {r['sp_depth'] * 1e3:.1f} | {r['contrast_db']:.1f} | "
                     f"{r['score']:.3f} +- {r['score_std']:.3f} |")
    (out / "force_response.md").write_text("# Force vs image quality (analytic scorer)\n\n" + "\n".join(lines) + "\n")
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for location in dict.fromkeys(r["location"] for r in rows):
        rs = [r for r in rows if r["location"] == location]
        f = [r["setpoint"] for r in rs]
        style = "-" if location.startswith("lumbar") else "--"
        axes[0].errorbar(f, [r["score"] for r in rs], yerr=[r["score_std"] for r in rs], ls=style, marker="o",
                         ms=3, label=location)
        axes[1].plot(f, [r["contrast_db"] for r in rs], style, marker="o", ms=3, label=location)
        axes[2].plot(f, [r["coupled_fraction"] for r in rs], style, marker="o", ms=3, label=location)
    for ax, label in zip(axes, ("analytic score (P_c stand-in)", "echo contrast at the process (dB)",
                                "coupled aperture fraction"), strict=True):
        ax.axvline(10.0, color="r", lw=0.8, ls=":")
        ax.set_xlabel("contact force set-point (N)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    return save_png(fig, out / "force_response.png",
                        "Image quality vs contact force at the six key locations (red: the 10 N constraint)")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/ultrasound_figures"))
    parser.add_argument("--skip-scene", action="store_true", help="no OpenGL on this machine: skip scene.png")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.skip_scene:
        print("wrote", render_scene(args.out / "scene.png"))
    print("wrote", bmode_gallery(args.out))
    print("wrote", write_response(response_rows(progress=True), args.out))


__all__ = ["bmode_gallery", "hold_force", "render_scene", "response_rows", "write_response"]

if __name__ == "__main__":
    main()
