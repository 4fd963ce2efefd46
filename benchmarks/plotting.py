"""matplotlib for every benchmark figure: pyplot on the file-only Agg backend, and one way to save a PNG.

matplotlib comes with the ``bench`` extra; without it ``pyplot()`` raises an ``ImportError`` whose
one line says how to install it. The import happens when a figure is drawn, never when a benchmark
module is imported, so the benchmarks' tables and JSON work without matplotlib.

Examples:
    >>> import tempfile
    >>> plt = pyplot()
    >>> fig, ax = plt.subplots(figsize=(2, 2))
    >>> _ = ax.plot([0, 1], [0, 1])
    >>> path = save_png(fig, Path(tempfile.mkdtemp()) / "new_folder" / "line.png", title="a line")
    >>> path.read_bytes()[:8] == PNG_SIGNATURE, path.parent.name
    (True, 'new_folder')
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

BACKEND = "Agg"
"""matplotlib's raster backend that draws to files only: no display, safe on a headless machine or in a worker."""
DPI = 110
"""Default resolution of the saved PNGs (dots per inch)."""
MISSING_MATPLOTLIB = 'the figures need matplotlib, the bench extra: pip install "capo-rl[bench]"'
"""The one line ``pyplot`` raises without matplotlib (``setup.cfg``: ``[options.extras_require] bench``)."""
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
"""The first eight bytes of every PNG file (PNG specification, section 5.2)."""


def require_pyplot() -> None:
    """Fail now, before any work, where a later figure would: an ``ImportError`` naming the bench extra.

    Only looks the package up (no import): cheap enough for the first line of a command.
    """
    import importlib.util

    if importlib.util.find_spec("matplotlib") is None:
        raise ImportError(MISSING_MATPLOTLIB)


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the ``BACKEND`` (Agg); an ``ImportError`` naming the bench extra without matplotlib."""
    try:
        import matplotlib
    except ImportError as err:
        raise ImportError(MISSING_MATPLOTLIB) from err
    matplotlib.use(BACKEND)
    import matplotlib.pyplot as plt

    return plt


def save_png(fig: Any, path: str | Path, title: str = "", dpi: int = DPI, title_size: float | None = None) -> Path:
    """Title ``fig`` (``suptitle``, if ``title``; at ``title_size`` points if given), lay it out tightly, write it to
    ``path`` (its folder created) at ``dpi``, close it and return ``path``."""
    if title:
        fig.suptitle(title, **({} if title_size is None else {"fontsize": title_size}))
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)
    return path
