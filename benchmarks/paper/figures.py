"""PNG figures of coronal VPI reconstructions (``envs/analysis/reconstruction.py``) and their Cobb estimates.

``save_figure`` draws one projection, ``save_stages_figure`` several side by side (e.g. at stages of
learning): x lateral (mm), y along the back (mm from S1), the estimated centreline in red
(``envs/analysis/cobb.py``), the true one dashed. matplotlib is the bench extra (``benchmarks/plotting.py``).

Examples:
    >>> import tempfile
    >>> from capo_rl.benchmarks.plotting import PNG_SIGNATURE
    >>> from capo_rl.envs.analysis.cobb import estimate_cobb
    >>> from capo_rl.envs.analysis.reconstruction import compound, project, synthetic_record
    >>> from capo_rl.envs.physics.phantom import Phantom
    >>> ph = Phantom()
    >>> projection = project(compound(synthetic_record(ph.centreline, 0.0, 0.3, image_shape=(32, 32)), spacing=(1e-3,) * 3))
    >>> path = save_figure(projection, Path(tempfile.mkdtemp()) / "vpi.png", estimate=estimate_cobb(projection),
    ...                    truth=ph.centreline)
    >>> path.read_bytes()[:8] == PNG_SIGNATURE
    True
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from capo_rl.benchmarks.plotting import pyplot, save_png
from capo_rl.envs.analysis.cobb import CobbEstimate
from capo_rl.envs.analysis.reconstruction import Projection

TITLE_SIZE = 10.0
"""Font size (points) of a figure's title: the panels' own titles are 9 points."""


def _extent_mm(projection: Projection) -> list[float]:
    """[left, right, bottom, top] of the image's pixels, mm."""
    dx, dy = projection.spacing
    return [1e3 * (projection.x[0] - dx / 2), 1e3 * (projection.x[-1] + dx / 2),
            1e3 * (projection.y[0] - dy / 2), 1e3 * (projection.y[-1] + dy / 2)]


def _draw(ax, projection: Projection, statistic: str, estimate: CobbEstimate | None, truth: Callable | None,
          label: str, limits: list[float]) -> None:
    image = projection.image(statistic)
    mm = 1e3
    extent = _extent_mm(projection)
    ax.set_facecolor("#3a2a4a")  # unscanned columns (NaN) show in this colour, not as black tissue
    ax.imshow(np.ma.masked_invalid(image), cmap="gray", vmin=0.0, vmax=1.0, origin="lower", extent=extent,
              interpolation="nearest")
    if truth is not None:
        ax.plot(np.asarray(truth(projection.y)) * mm, projection.y * mm, "c--", lw=1.0, label="true centreline")
    if estimate is not None:
        ax.plot(estimate.x * mm, estimate.y * mm, "r-", lw=1.0, label=f"estimate: Cobb {estimate.angle_deg:.1f} deg")
        ax.legend(loc="upper right", fontsize=7)
    ax.set_title(label, fontsize=9)
    ax.set_xlabel("lateral x (mm)")
    ax.set_ylabel("along the back y (mm from S1)")
    ax.set_xlim(limits[0], limits[1])
    ax.set_ylim(limits[2], limits[3])
    ax.set_aspect("equal")


def save_figure(projection: Projection, path: str | Path, title: str = "", statistic: str = "mean",
                estimate: CobbEstimate | None = None, truth: Callable | None = None) -> Path:
    """A PNG of the coronal VPI image: x lateral (mm), y along the back (mm); the estimated centreline
    (red) if ``estimate`` is given, the true one (``truth``, e.g. ``phantom.centreline``; dashed) if given."""
    plt = pyplot()
    limits = _extent_mm(projection)
    fig, ax = plt.subplots(figsize=_panel_inches(limits))
    band = f"band {projection.band[0] * 1e3:+.1f}..{projection.band[1] * 1e3:+.1f} mm ({projection.reference}), {statistic}"
    _draw(ax, projection, statistic, estimate, truth, band, limits)
    return save_png(fig, path, title or "VPI coronal reconstruction", title_size=TITLE_SIZE)


def save_stages_figure(projections: Sequence[Projection], labels: Sequence[str], path: str | Path, title: str = "",
                       statistic: str = "mean", estimates: Sequence[CobbEstimate | None] | None = None,
                       truth: Callable | None = None) -> Path:
    """Several projections side by side in one PNG (e.g. the reconstruction at stages of learning)."""
    if len(projections) == 0 or len(labels) != len(projections):
        raise ValueError(f"got {len(projections)} projections and {len(labels)} labels: give one label each, at least one")
    if estimates is not None and len(estimates) != len(projections):
        raise ValueError(f"got {len(estimates)} estimates for {len(projections)} projections: give one each (or None)")
    plt = pyplot()
    extents = np.array([_extent_mm(p) for p in projections])
    limits = [extents[:, 0].min(), extents[:, 1].max(), extents[:, 2].min(), extents[:, 3].max()]
    width, height = _panel_inches(limits)
    fig, axes = plt.subplots(1, len(projections), figsize=(width * len(projections), height), squeeze=False)
    for i, (ax, p, label) in enumerate(zip(axes[0], projections, labels, strict=True)):
        _draw(ax, p, statistic, None if estimates is None else estimates[i], truth, label, limits)
        if i:
            ax.set_ylabel("")
    return save_png(fig, path, title or "VPI coronal reconstructions", title_size=TITLE_SIZE)


def _panel_inches(limits: list[float]) -> tuple[float, float]:
    """Figure inches for one panel of ``limits`` (mm) at equal aspect: ~9 in tall for a whole back."""
    x_mm, y_mm = limits[1] - limits[0], limits[3] - limits[2]
    image_h = 1.5 + 6.5 * min(1.0, y_mm / 250.0)
    return max(2.8, 1.4 + image_h * x_mm / max(y_mm, 1e-9)), image_h + 1.4
