"""Compiled per-sample loops of the B-mode simulator (``bmode.py``): where each scanline meets skin and
bone, and the tissue's echo field.

``BModeSimulator.render`` sets up the pose and does the whole-array passes (point-spread function,
noise, log compression) in numpy; these two numba kernels do the per-sample work in between, sample by
sample and in the same float32 operation order as the vectorized numpy formulation of ``bmode.py``'s
module docstring (their images are equal bit for bit: ``tests/envs/test_bmode_kernels.py``):

1. ``scan_columns``: per scanline, the first tissue sample (where the beam enters the skin) and the
   first bone sample (where it ends), with the bone crossing's two heights and its table cell.
2. ``tissue_field``: the deformed tissue's layered echo level times its gains, and the hashed
   scatterer lattice interpolated in elevation and material depth: the complex echo before the PSF.
3. ``noisy_envelope``: the receiver noise (the caller draws its bits) added to the PSF-filtered echo,
   and the envelope power ``I^2 + Q^2``.

Why compiled: in numpy these are some 60 whole-array passes of 5-30 us each, with temporaries; one
loop keeps each sample in registers. A whole 128 x 128 render takes 0.66-0.74 ms against 0.95-1.02 ms
with the numpy passes (one lumbar pose, 300 frames, this 2-core machine, 2026-12-17). Compiled on
first use and cached on disk (numba's ``cache=True``). The PSF's shifted multiply-adds stay in numpy,
which ran them faster than a numba loop did here (123 against 178 us for the lateral PSF).

Integers follow numpy's: table indices truncate toward zero (``astype(int32)``), the scatterer hash wraps
at 32 bits (computed in uint64, every product masked back to 32 bits).

Examples:
    >>> import numpy as np
    >>> per_col = np.zeros((4, 1), np.float32)  # one scanline at table cell (0, 0), lens at height 0
    >>> per_row = np.array([[0, 0, 0], [0, 0, 0], [0, 0, 0], [0, -1, -2], [0, 1, 2]], np.float32)  # 3 rows, 1 m apart
    >>> skin, bone = np.array([-0.5], np.float32), np.array([-1.5], np.float32)
    >>> entry, hit, g_before, g_hit, cell = scan_columns(per_col, per_row, skin, bone, 1, 1)
    >>> entry.tolist(), hit.tolist(), g_before.tolist(), g_hit.tolist()  # skin at row 1, bone at row 2
    ([1], [2], [0.5], [-0.5])
    >>> echo = np.array([[3.0, 4.0, 0.0, 0.0]], np.float32)  # one scanline, two rows of (I, Q)
    >>> lut = np.array([[1.0, 0.0]], np.float32)  # every noise sample 1 + 0j
    >>> noisy_envelope(echo, np.zeros(2, np.uint16), lut, np.array([0.0, 2.0], np.float32)).tolist()  # |3+4j|^2, |2|^2
    [[25.0, 4.0]]
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["noisy_envelope", "scan_columns", "tissue_field"]

_MASK32 = 0xFFFFFFFF
_ENVELOPE_FLOOR = np.float32(1e-30)
"""Added to the envelope power before the log (a sample of exactly zero power stays finite)."""


@numba.njit(cache=True, nogil=True)
def _cell(fx_j, fx_i, fy_j, fy_i, nx, ny):
    """The table cell (flat index) under a sample: nearest cell, clamped to the table's edges."""
    ix = min(max(np.int32(fx_j + fx_i), 0), nx - 1)
    iy = min(max(np.int32(fy_j + fy_i), 0), ny - 1)
    return iy * nx + ix, ix, iy


@numba.njit(cache=True, nogil=True)
def scan_columns(per_col, per_row, skin, bone, nx, ny):
    """Per scanline: (first tissue row or ``H - 1``, first bone row or ``H``, bone height above it at the row
    before (or at row 0) and at the bone row, the bone row's table cell). ``per_col`` (4, W) and ``per_row``
    (5, H) are the affine sample coordinates of ``BModeSimulator.render``."""
    W, H = per_col.shape[1], per_row.shape[1]
    entry = np.full(W, H - 1, np.int64)
    hit = np.full(W, H, np.int64)
    g_before = np.zeros(W, np.float32)
    g_hit = np.zeros(W, np.float32)
    cell_hit = np.zeros(W, np.int64)
    for i in range(W):
        found_entry = False
        g_prev = np.float32(0.0)
        for j in range(H):
            flat, _, _ = _cell(per_row[0, j], per_col[0, i], per_row[1, j], per_col[1, i], nx, ny)
            zs = per_row[3, j] + per_col[3, i]
            if not found_entry and skin[flat] - zs >= 0:
                entry[i] = j
                found_entry = True
            if hit[i] == H:
                g = zs - bone[flat]
                if g <= 0:
                    hit[i] = j
                    g_hit[i] = g
                    g_before[i] = g if j == 0 else g_prev
                    cell_hit[i] = flat
                g_prev = g
            if found_entry and hit[i] < H:
                break
    return entry, hit, g_before, g_hit, cell_hit


@numba.njit(cache=True, nogil=True)
def _u32(value):
    """An int32's bits as a uint64 below 2^32 (numpy's ``view(np.uint32)``)."""
    return np.uint64(np.int64(value) & _MASK32)


@numba.njit(cache=True, nogil=True)
def _unit_weights(f):
    """(1 - f, f) / sqrt((1 - f)^2 + f^2) in float32: two independent nodes summed at unit power."""
    a = np.float32(1.0) - f
    norm = np.float32(np.sqrt(a * a + f * f))
    return a / norm, f / norm


@numba.njit(cache=True, nogil=True)
def tissue_field(per_col, per_row, skin, inv_thick, fascia, nx, ny, hit, levels, thresholds, row_gain, col_gain,
                 scatter_lut, hashes):
    """The tissue's complex echo field ``(H, 2 W)`` float32, I and Q interleaved (before the point-spread
    function; zero in gel and at and below each scanline's first bone row ``hit``).

    ``levels``: skin, fascia, fat, muscle amplitudes; ``thresholds``: skin thickness, fascia half
    thickness, the strain floor ``1 - MAX_COLUMN_STRAIN``, ``1 / SCATTERER_AXIAL_M`` (all float32);
    ``hashes`` (uint64): seed mix, x, elevation and depth multipliers, the finalizer, the LUT's index shift.
    """
    W, H = per_col.shape[1], per_row.shape[1]
    skin_level, fascia_level, fat_level, muscle_level = levels[0], levels[1], levels[2], levels[3]
    skin_thickness, fascia_half, strain_floor, per_node = thresholds[0], thresholds[1], thresholds[2], thresholds[3]
    seed_mix, hash_x, hash_e, hash_q, hash_mix, shift = (hashes[0], hashes[1], hashes[2], hashes[3], hashes[4],
                                                         hashes[5])
    zero, one = np.float32(0.0), np.float32(1.0)
    mask, half = np.uint64(_MASK32), np.uint64(16)
    field = np.zeros((H, 2 * W), np.float32)
    for i in range(W):
        for j in range(hit[i]):  # rows at and below the bone are shadow: no tissue echo
            flat, ix, iy = _cell(per_row[0, j], per_col[0, i], per_row[1, j], per_col[1, i], nx, ny)
            zs = per_row[3, j] + per_col[3, i]
            a = skin[flat] - zs  # depth below the undeformed skin
            if a < 0:  # gel: no echo
                continue
            v = per_row[4, j]
            stretch = max(one - max(a - v, zero) * inv_thick[flat], strain_floor)
            dm = min(a, v) / stretch  # material depth below the undeformed skin
            df = dm - fascia[iy]
            level = fat_level if df < 0 else muscle_level
            if abs(df) < fascia_half:
                level = fascia_level
            if dm < skin_thickness:
                level = skin_level
            level = level * (row_gain[j] * col_gain[i])
            fe = per_row[2, j] + per_col[2, i]
            ie = np.int32(fe)
            fe = fe - np.float32(ie)
            dq = dm * per_node
            q = np.int32(dq)
            dq = dq - np.float32(q)
            w_e0, w_e1 = _unit_weights(fe)
            w_q0, w_q1 = _unit_weights(dq)
            hx = ((_u32(ix) * hash_x) & mask) ^ seed_mix
            he = (_u32(ie) * hash_e) & mask
            hq = (_u32(q) * hash_q) & mask
            re, im = zero, zero
            for a_e in range(2):
                h_e = hx ^ (he if a_e == 0 else (he + hash_e) & mask)
                level_e = level * (w_e0 if a_e == 0 else w_e1)
                for a_q in range(2):
                    h = h_e ^ (hq if a_q == 0 else (hq + hash_q) & mask)
                    h ^= h >> half
                    h = ((h * hash_mix) & mask) >> shift
                    weight = level_e * (w_q0 if a_q == 0 else w_q1)
                    re += scatter_lut[h, 0] * weight
                    im += scatter_lut[h, 1] * weight
            field[j, 2 * i] = re
            field[j, 2 * i + 1] = im
    return field




@numba.njit(cache=True, nogil=True)
def noisy_envelope(echo, noise_raw, noise_lut, noise_gain):
    """Envelope power ``(W, H)`` of the scanline-major I/Q echo ``echo`` ((W, 2H) float32) plus receiver
    noise: ``noise_lut`` ((2^16, 2) unit complex Gaussians) at each sample's 16 random bits ``noise_raw``
    (``i * H + j``), times the row's gain ``noise_gain`` (H,); plus a 1e-30 floor (the log stays finite)."""
    W, H = echo.shape[0], echo.shape[1] // 2
    env2 = np.empty((W, H), np.float32)
    for i in range(W):
        for j in range(H):
            r = noise_raw[i * H + j]
            re = echo[i, 2 * j] + noise_lut[r, 0] * noise_gain[j]
            im = echo[i, 2 * j + 1] + noise_lut[r, 1] * noise_gain[j]
            env2[i, j] = (re * re + im * im) + _ENVELOPE_FLOOR
    return env2
