"""Learning curves of the benchmark: seeds interpolated on a common step grid, and one figure per task.

Each seed logs its rows at its own ``frames`` (env steps), and a peer's epochs need not match our
iterations, so the seeds of an algorithm are first linearly interpolated onto one grid of
:data:`GRID_POINTS` steps spanning what *all* of them cover (from the latest first row to the
earliest last row: no seed is extrapolated). The line is their mean, the band their min..max.

Examples:
    >>> grid, values = common_grid([([100, 200, 300], [0.0, 1.0, 2.0]), ([150, 250, 350], [0.0, None, 4.0])], points=3)
    >>> grid.tolist(), values.tolist()
    ([150.0, 225.0, 300.0], [[0.5, 1.25, 2.0], [0.0, 1.5, 3.0]])
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from capo_rl.benchmarks.paper.report import COLORS
from capo_rl.benchmarks.plotting import pyplot, save_png
from capo_rl.benchmarks.suite.layout import PEER_LIBRARY
from capo_rl.benchmarks.suite.results import key_order

GRID_POINTS = 100
"""Steps on the common grid of a task's curves."""
PANELS = (("return", "episode return"), ("cost", "episode cost"))
"""The figure's panels: the ``curves`` entry each draws and its axis label."""
PEER_STYLE = {"ls": ":", "lw": 2.2}
"""OmniSafe's lines: dotted and thicker, in the colour of our algorithm of the same name."""
LIMIT_STYLE = {"color": "red", "ls": "--", "lw": 1.2}
"""The cost limit (dashed, red: the paper's Fig. 9 convention, as ``capo-rl reproduce`` draws it)."""


def _points(frames: Sequence[float], values: Sequence[float | None]) -> tuple[np.ndarray, np.ndarray]:
    keep = [(x, v) for x, v in zip(frames, values, strict=True) if v is not None and np.isfinite(v)]
    xs, vs = (np.array(c, dtype=float) for c in zip(*keep, strict=True)) if keep else (np.empty(0), np.empty(0))
    return xs, vs


def common_grid(curves: Sequence[tuple[Sequence[float], Sequence[float | None]]],
                points: int = GRID_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """``(grid, values[curve, point])``: each ``(frames, values)`` curve linearly interpolated on one grid.

    Null values are dropped first; a curve left empty is left out. The grid spans the steps every
    remaining curve covers (one point when they share a single step); empty arrays when the
    curves share none.
    """
    pairs = [p for p in (_points(x, v) for x, v in curves) if len(p[0])]
    if not pairs:
        return np.empty(0), np.empty((0, 0))
    lo, hi = max(xs[0] for xs, _ in pairs), min(xs[-1] for xs, _ in pairs)
    if lo > hi:
        return np.empty(0), np.empty((0, 0))
    grid = np.linspace(lo, hi, points) if hi > lo else np.array([lo])
    return grid, np.stack([np.interp(grid, xs, vs) for xs, vs in pairs])


def curves_figure(runs: Sequence[dict[str, Any]], task: str, limit: float | None, path: str | Path) -> Path:
    """Episode return and cost against env steps at ``task``: one line per run key (mean over seeds, band
    min..max), OmniSafe's dotted, the cost limit dashed. Returns ``path``."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    at = [r for r in runs if r["task"] == task]
    for key in sorted({r["key"] for r in at}, key=key_order):
        group = [r for r in at if r["key"] == key]
        first = group[0]
        style = PEER_STYLE if first["library"] == PEER_LIBRARY else {"lw": 1.6}
        color = COLORS.get(first["algo"])
        for ax, (name, _) in zip(axes, PANELS, strict=True):
            grid, values = common_grid([(r["curves"]["frames"], r["curves"][name]) for r in group])
            if not len(grid):
                continue
            seeds = f"{len(values)} seed{'s' if len(values) != 1 else ''}"
            ax.plot(grid, values.mean(0), color=color, label=f"{first['label']} ({seeds})", **style)
            if len(values) > 1:
                ax.fill_between(grid, values.min(0), values.max(0), color=color, alpha=0.15, lw=0)
    if limit is not None:
        axes[1].axhline(limit, label=f"limit {limit:g}", **LIMIT_STYLE)
    for ax, (_, ylabel) in zip(axes, PANELS, strict=True):
        ax.set_xlabel("env steps")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    return save_png(fig, path, title=f"{task}: mean over seeds, band min..max")
