"""The compiled B-mode kernels against an independent oracle: the vectorized numpy formulation of the
same per-sample model (whole-array passes, the renderer's code before the kernels), equal bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from capo_rl.envs.imaging import bmode
from capo_rl.envs.physics.phantom import Phantom

LOCATIONS = ("lumbar_1", "lumbar_2", "lumbar_3", "thoracic_1", "thoracic_2", "thoracic_3")


def _unit_power_weights(f):
    """Weights (1 - f, f) / sqrt((1 - f)^2 + f^2) of two independent nodes, whole-array float32."""
    a = np.float32(1.0) - f
    norm = a * a
    norm += f * f
    np.sqrt(norm, out=norm)
    a /= norm
    return a, f / norm


def reference_scan(sim, per_col, per_row):
    """Whole-array numpy: every sample's table cell, height, skin and bone; the first tissue and bone rows."""
    nx, ny = sim._nx, sim._ny
    H = per_row.shape[1]
    fx_j, fy_j, _, z_j, _ = per_row[:, :, None]
    fx_i, fy_i, _, z_i = per_col
    ix = np.clip((fx_j + fx_i).astype(np.int32), 0, nx - 1)
    iy = np.clip((fy_j + fy_i).astype(np.int32), 0, ny - 1)
    flat = iy * np.int32(nx) + ix
    zs = z_j + z_i
    a = sim._skin.take(flat) - zs
    tissue = a >= 0
    g = zs - sim._bone.take(flat)
    inbone = g <= 0
    hit = np.where(inbone.any(axis=0), inbone.argmax(axis=0), H)
    entry = np.where(tissue.any(axis=0), tissue.argmax(axis=0), H - 1)
    return dict(ix=ix, iy=iy, flat=flat, a=a, g=g, hit=hit, entry=entry)


def reference_field(sim, per_col, per_row, hit, col_gain):
    """Whole-array numpy: deformation, layered level, gains and the hashed, interpolated scatterer lattice."""
    s = reference_scan(sim, per_col, per_row)
    H, W = per_row.shape[1], per_col.shape[1]
    fe_j, v = per_row[2][:, None], per_row[4][:, None]
    fe_i = per_col[2]
    a, ix, iy = s["a"], s["ix"], s["iy"]
    mask = (np.arange(H)[:, None] < hit) & (a >= 0)
    stretch = np.maximum(a - v, np.float32(0.0)) * sim._inv_thick.take(s["flat"])
    stretch = np.maximum(np.float32(1.0) - stretch, np.float32(1.0 - bmode.MAX_COLUMN_STRAIN))
    dm = np.minimum(a, v) / stretch
    df = dm - sim._fascia.take(iy)
    sk, fa, ft, mu = sim._levels
    level = np.where(df < 0, ft, mu)
    np.copyto(level, fa, where=np.abs(df) < np.float32(bmode.FASCIA_HALF_THICKNESS_M))
    np.copyto(level, sk, where=dm < np.float32(bmode.SKIN_THICKNESS_M))
    level *= (sim._row_gain[:, None] * col_gain) * mask
    fe = fe_j + fe_i
    ie = fe.astype(np.int32)
    fe -= ie
    dm *= np.float32(1.0 / bmode.SCATTERER_AXIAL_M)
    q = dm.astype(np.int32)
    dm -= q
    w_e, w_q = _unit_power_weights(fe), _unit_power_weights(dm)
    hx = ix.view(np.uint32) * np.uint32(bmode._HASH_X) ^ sim._seed_mix
    he = ie.view(np.uint32) * np.uint32(bmode._HASH_E)
    hq = q.view(np.uint32) * np.uint32(bmode._HASH_Q)
    field = np.zeros((H, W), np.complex64)
    for a_e, h_e in enumerate((hx ^ he, hx ^ (he + np.uint32(bmode._HASH_E)))):
        for a_q, h_q in enumerate((hq, hq + np.uint32(bmode._HASH_Q))):
            h = h_e ^ h_q
            h ^= h >> np.uint32(16)
            h *= np.uint32(bmode._HASH_MIX)
            h >>= np.uint32(32 - bmode._SCATTER_LUT_BITS)
            term = sim._scatter_lut.take(h)
            term *= (level * w_e[a_e]) * w_q[a_q]
            field += term
    return field.view(np.float32)


def random_pose(ph, rs, location):
    x, y = ph.key_location(location)
    x, y = x + rs.uniform(-0.03, 0.03), y + rs.uniform(-0.01, 0.01)
    z = float(ph.skin_height(x, y)) + rs.uniform(-0.012, 0.004)  # pressed in by up to 12 mm, or up to 4 mm off
    R = Rotation.from_rotvec(rs.normal(0.0, 0.15, 3)).as_matrix()
    return bmode.ProbeFrame(np.array([x, y, z]), R @ np.array([1.0, 0, 0]), R @ np.array([0, 0, -1.0]))


@pytest.mark.parametrize("phantom_seed", [None, 2003])
def test_kernels_equal_the_vectorized_formulation_bit_for_bit(phantom_seed, monkeypatch):
    ph = Phantom() if phantom_seed is None else Phantom(phantom_seed=phantom_seed)
    sim = bmode.BModeSimulator(ph, image_shape=(96, 64))
    calls = []
    scan, field = bmode.scan_columns, bmode.tissue_field

    def spy_scan(*args):
        out = scan(*args)
        calls.append(("scan", args, out))
        return out

    def spy_field(*args):
        out = field(*args)
        calls.append(("field", args, out))
        return out

    monkeypatch.setattr(bmode, "scan_columns", spy_scan)
    monkeypatch.setattr(bmode, "tissue_field", spy_field)
    rs = np.random.default_rng(7)
    hits, gel = 0, 0
    for k in range(24):
        T = np.clip(rs.uniform(-0.2, 1.2, 64), 0.0, 1.0) if k % 3 else np.ones(64)
        sim.render(random_pose(ph, rs, LOCATIONS[k % 6]), T, rs.uniform(0, 0.01) * (k % 2), np.random.default_rng(k))
        (_, (per_col, per_row, *_), (entry, hit, g_before, g_hit, cell)), (_, fargs, got) = calls[-2:]
        ref = reference_scan(sim, per_col, per_row)
        np.testing.assert_array_equal(hit, ref["hit"])
        np.testing.assert_array_equal(entry, ref["entry"])
        cols = np.flatnonzero(hit < per_row.shape[1])
        rows = hit[cols]
        np.testing.assert_array_equal(g_hit[cols], ref["g"][rows, cols])
        np.testing.assert_array_equal(g_before[cols], ref["g"][np.maximum(rows - 1, 0), cols])
        np.testing.assert_array_equal(cell[cols], ref["flat"][rows, cols])
        np.testing.assert_array_equal(got, reference_field(sim, per_col, per_row, hit, fargs[11]))
        hits += cols.size > 0
        gel += bool((ref["a"] < 0).any())
    assert hits >= 12 and gel >= 12  # the poses exercise bone hits and lens-off-skin gel alike


def test_rendered_images_keep_their_physics_after_compilation():
    """An independent check on the compiled path's output: bone shadow, speckle statistics and coupling."""
    ph = Phantom()
    sim = bmode.BModeSimulator(ph)
    x, y = ph.key_location("lumbar_2")
    frame = bmode.ProbeFrame(np.array([x, y, float(ph.skin_height(x, y)) - 0.003]), np.array([1.0, 0, 0]),
                             np.array([0, 0, -1.0]))
    b = sim.render(frame, np.ones(128), 0.0, np.random.default_rng(0))
    r, c = (int(round(v)) for v in b.sp_pixel)
    echo = b.image[r - 1:r + 2, c - 2:c + 3].mean()
    shadow = b.image[r + 8:r + 16, c - 2:c + 3].mean()
    assert echo > shadow + 0.3  # the tip echo over its acoustic shadow
    muscle = b.image[10:r - 6, :].ravel()
    assert 0.05 < muscle.std() < 0.3  # speckle: a spread of grey levels, neither flat nor saturated
    dark = sim.render(frame, np.zeros(128), 0.0, np.random.default_rng(0))
    assert dark.coupled_fraction == 0.0 and dark.image[:r].mean() < b.image[:r].mean() - 0.2  # no coupling, no echo
