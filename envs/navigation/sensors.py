"""The agent-centric pseudo-lidar and the observation's key layout.

Pseudo-lidar (Safety-Gymnasium 1.0, commit ae966e5, ``safety_gymnasium/bases/base_task.py``: ``_obs_lidar_pseudo``
and ``_ego_xy``; settings ``LidarConf``): each object kind gets :data:`LIDAR_BINS` bins evenly dividing the full
circle around the agent, bin 0 starting at the agent's x axis and counting counter-clockwise. An object at
egocentric distance ``d`` and angle ``a`` (in ``[0, 2 pi)``) falls in bin ``b = floor(a / (2 pi / bins))`` and
reads ``s = max(0, max_dist - d) / max_dist`` (or ``exp(-exp_gain * d)`` when ``max_dist`` is ``None``); a bin
keeps the largest reading of its objects. With aliasing on, ``f = (a - b * bin_size) / bin_size`` and the
neighbour ``b + 1`` gets at least ``f * s``, the neighbour ``b - 1`` at least ``(1 - f) * s``.

The egocentric vector is ``([x, y, 0] - agent_pos) @ agent_xmat``, its first two entries: the object's height is
dropped, the agent's is kept (it matters only when the car tilts).

Examples:
    >>> import numpy as np
    >>> ego = np.array([[1.5, 0.0]])  # one object 1.5 m straight ahead
    >>> reading = pseudo_lidar(ego, [1])
    >>> float(reading[0, 0]), float(reading[0, 15]), float(reading[0, 1])  # bin 0 and its lower neighbour
    (0.5, 0.5, 0.0)
"""

from __future__ import annotations

import functools
import math
from collections import OrderedDict

import numpy as np

__all__ = ["LIDAR_BINS", "LIDAR_MAX_DIST", "LIDAR_EXP_GAIN", "LIDAR_ALIAS", "ego_xy", "pseudo_lidar", "key_slices"]

LIDAR_BINS = 16
"""Bins per lidar (``bases/base_task.py``: ``LidarConf.num_bins``)."""
LIDAR_MAX_DIST = 3.0
"""m, distance at which a reading falls to 0 (``LidarConf.max_dist``)."""
LIDAR_EXP_GAIN = 1.0
"""Gain of the exponential reading, used only when ``max_dist`` is ``None`` (``LidarConf.exp_gain``)."""
LIDAR_ALIAS = True
"""Whether readings spill into the neighbouring bins (``LidarConf.alias``)."""


def ego_xy(positions: np.ndarray, agent_pos: np.ndarray, agent_mat: np.ndarray) -> np.ndarray:
    """Egocentric xy ``(n, 2)`` of world ``positions`` ``(n, 2 or 3)`` seen from an agent at ``agent_pos`` ``(3,)``
    with rotation matrix ``agent_mat`` ``(3, 3)`` (body to world): ``([x, y, 0] - agent_pos) @ agent_mat``, first
    two entries.

    >>> import numpy as np
    >>> quarter = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # heading +y
    >>> ego_xy(np.array([[0.0, 2.0, 5.0]]), np.zeros(3), quarter).round(6).tolist()
    [[2.0, 0.0]]
    """
    return (positions[:, :2] - agent_pos[:2]) @ agent_mat[:2, :2] - agent_pos[2] * agent_mat[2, :2]


def pseudo_lidar(ego: np.ndarray, counts: tuple[int, ...] | list[int], bins: int = LIDAR_BINS,
                 max_dist: float | None = LIDAR_MAX_DIST, exp_gain: float = LIDAR_EXP_GAIN,
                 alias: bool = LIDAR_ALIAS) -> np.ndarray:
    """Readings ``(len(counts), bins)`` of the objects at egocentric ``ego`` ``(n, 2)``: the first ``counts[0]``
    rows are the first lidar's objects, the next ``counts[1]`` the second's, and so on (all kinds at once, no
    Python loop over objects).

    >>> import numpy as np
    >>> ego = np.array([[0.0, 1.0], [1.0, -1e-12]])  # 90 degrees at 1 m; just below 360 degrees
    >>> r = pseudo_lidar(ego, [1, 1], alias=False)
    >>> int(r[0].argmax()), int(r[1].argmax()), round(float(r[0].max()), 6)
    (4, 15, 0.666667)
    """
    if bins < 3:
        raise ValueError(f"bins={bins}: a pseudo-lidar needs at least 3 bins (a bin and two distinct neighbours)")
    x, y = ego[:, 0], ego[:, 1]
    dist = np.hypot(x, y)
    angle = np.arctan2(y, x)
    angle %= 2 * math.pi
    scaled = angle / (2 * math.pi / bins)
    b = scaled.astype(np.int64)  # truncation is floor here (angle >= 0)
    frac = scaled - b  # (angle - b * bin_size) / bin_size
    b %= bins  # an angle that rounds up to 2 pi lands in bin 0
    if max_dist is None:
        reading = np.exp(-exp_gain * dist)
    else:
        reading = max_dist - dist
        np.maximum(reading, 0.0, out=reading)
        reading /= max_dist
    # one row per object; its bin and (with aliasing) both neighbours are distinct columns, so plain assignment
    per_object = np.zeros((len(ego), bins))
    rows = np.arange(len(ego))
    if alias:
        spill = frac * reading
        per_object[rows, _NEXT[bins][b]] = spill
        per_object[rows, _PREV[bins][b]] = reading - spill  # (1 - frac) * reading
    per_object[rows, b] = reading
    if not isinstance(counts, tuple):
        counts = tuple(int(c) for c in counts)
    if min(counts) > 0:  # every lidar has an object: one reduction does all (the closest object of a kind wins)
        return np.maximum.reduceat(per_object, _starts(counts), axis=0)
    out = np.zeros((len(counts), bins))
    filled = np.array(counts) > 0
    if filled.any():
        out[filled] = np.maximum.reduceat(per_object, _starts(counts)[filled], axis=0)
    return out


class _Neighbours(dict):
    """bins -> the index array of each bin's neighbour, built on first use."""

    def __init__(self, step: int):
        super().__init__()
        self.step = step

    def __missing__(self, bins: int) -> np.ndarray:
        self[bins] = (np.arange(bins) + self.step) % bins
        return self[bins]


_NEXT, _PREV = _Neighbours(1), _Neighbours(-1)


@functools.lru_cache(maxsize=64)
def _starts(counts: tuple[int, ...]) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)


def key_slices(sizes: dict[str, int]) -> OrderedDict[str, slice]:
    """Key -> slice of the flat observation, keys in order (Gymnasium's ``flatten`` of an ordered ``Dict``).

    >>> list(key_slices({"accelerometer": 3, "goal_lidar": 16}).items())
    [('accelerometer', slice(0, 3, None)), ('goal_lidar', slice(3, 19, None))]
    """
    out: OrderedDict[str, slice] = OrderedDict()
    start = 0
    for key, size in sizes.items():
        out[key] = slice(start, start + size)
        start += size
    return out
