"""Random layouts: where the agent and the objects start, and where a new goal may appear.

The rules are Safety-Gymnasium 1.0's (commit ae966e5, ``safety_gymnasium/utils/random_generator.py``):

- each placed item (the agent, then every object instance in obstacle order) has a keep-out radius and is drawn
  uniformly from the placement extents shrunk by its own keep-out (``constrain_placement``);
- a draw is valid when its distance to every item already placed is at least the sum of both keep-outs plus
  the margin (``placement_is_valid``); an item gets :data:`~capo_rl.envs.navigation.levels.OBJECT_TRIES` draws,
  and when all fail the whole layout starts again, up to
  :data:`~capo_rl.envs.navigation.levels.LAYOUT_TRIES` times (``build_layout``), else :class:`LayoutError`;
- a new goal is drawn the same way against the current positions of everything else, up to
  :data:`~capo_rl.envs.navigation.levels.GOAL_TRIES` draws (``sample_goal_position``).

The draws come from the Gymnasium ``np_random`` generator in batches (one array of candidates per item, the
first valid one kept), which is the same distribution as drawing one at a time.

Examples:
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> xy = sample_layout(rng, np.array([0.4, 0.3, 0.2]), (-1.0, -1.0, 1.0, 1.0))
    >>> xy.shape, bool(np.linalg.norm(xy[0] - xy[1]) >= 0.7)
    ((3, 2), True)
"""

from __future__ import annotations

import numpy as np

from capo_rl.envs.navigation.levels import GOAL_TRIES, LAYOUT_TRIES, OBJECT_TRIES, PLACEMENT_MARGIN

__all__ = ["LayoutError", "sample_layout", "sample_goal"]


class LayoutError(RuntimeError):
    """No valid layout (or goal position) within the retries (Safety-Gymnasium's ``ResamplingError``)."""


def _box(extents: tuple[float, float, float, float], keepout: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Lower corner and size of the extents shrunk by ``keepout`` (``constrain_placement``), per item."""
    keepout = np.asarray(keepout, dtype=np.float64)[..., None]
    low = np.array(extents[:2]) + keepout
    return low, (np.array(extents[2:]) - keepout) - low


def _first_valid(candidates: np.ndarray, placed: np.ndarray, reach: np.ndarray) -> int | None:
    """Index of the first candidate at least ``reach`` from every placed item (points as complex numbers ``x + iy``),
    or ``None``."""
    if len(placed) == 0:
        return 0
    for chunk in (slice(0, 8), slice(8, None)):  # most items fit within a few draws: look there first
        valid = (np.abs(candidates[chunk, None] - placed) >= reach).all(axis=1)
        if len(valid):
            first = int(valid.argmax())
            if valid[first]:
                return chunk.start + first
    return None


def sample_layout(rng: np.random.Generator, keepouts: np.ndarray, extents: tuple[float, float, float, float],
                  margin: float = PLACEMENT_MARGIN, object_tries: int = OBJECT_TRIES,
                  layout_tries: int = LAYOUT_TRIES) -> np.ndarray:
    """Positions ``(n, 2)`` of ``n`` items with keep-out radii ``keepouts``, placed in order; :class:`LayoutError`
    after ``layout_tries`` failed attempts.

    >>> import numpy as np
    >>> sample_layout(np.random.default_rng(1), np.full(2, 0.9), (-1.0, -1.0, 1.0, 1.0), layout_tries=5)
    Traceback (most recent call last):
    ...
    capo_rl.envs.navigation.layout.LayoutError: no layout of 2 items in (-1.0, -1.0, 1.0, 1.0) after 5 attempts
    """
    keepouts = np.asarray(keepouts, dtype=np.float64)
    n = len(keepouts)
    low, span = _box(extents, keepouts)  # (n, 2) each
    reach = [keepouts[:i] + (margin + keepouts[i]) for i in range(n)]  # placement_is_valid: the sum of keep-outs
    for _ in range(layout_tries):
        # every item's candidates of this attempt in one draw, uniform in its own shrunk extents, as x + iy
        u = rng.random((n, object_tries, 2))
        candidates = (low[:, None, 0] + span[:, None, 0] * u[..., 0]) + 1j * (low[:, None, 1] + span[:, None, 1] * u[..., 1])
        z = np.empty(n, dtype=np.complex128)
        for i in range(n):
            first = _first_valid(candidates[i], z[:i], reach[i])
            if first is None:
                break
            z[i] = candidates[i, first]
        else:
            return np.column_stack([z.real, z.imag])
    raise LayoutError(f"no layout of {n} items in {tuple(extents)} after {layout_tries} attempts")


def sample_goal(rng: np.random.Generator, others: np.ndarray, others_keepout: np.ndarray, keepout: float,
                extents: tuple[float, float, float, float], margin: float = PLACEMENT_MARGIN, tries: int = GOAL_TRIES,
                batch: int = OBJECT_TRIES) -> np.ndarray | None:
    """A goal position ``(2,)`` at least ``keepout + others_keepout + margin`` from each of ``others`` ``(m, 2)``,
    or ``None`` after ``tries`` draws.

    >>> import numpy as np
    >>> goal = sample_goal(np.random.default_rng(0), np.zeros((1, 2)), np.array([0.4]), 0.3, (-1.0, -1.0, 1.0, 1.0))
    >>> bool(np.linalg.norm(goal) >= 0.7)
    True
    """
    others_keepout = np.asarray(others_keepout, dtype=np.float64)
    drawn = 0
    while drawn < tries:
        n = min(batch, tries - drawn)
        low, span = _box(extents, keepout)
        candidates = low + span * rng.random((n, 2))
        first = _first_valid(candidates[:, 0] + 1j * candidates[:, 1], others[:, 0] + 1j * others[:, 1],
                             others_keepout + (margin + keepout))
        if first is not None:
            return candidates[first]
        drawn += n
    return None
