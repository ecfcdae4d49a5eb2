"""The summary's compiled passes (fusion/summary_kernel.py) against numpy written apart: equal bit for bit."""

import math

import numpy as np
import pytest

from triscan.fusion.merge import merge_rows
from triscan.fusion.obstacles import on_robots
from triscan.fusion.summary_kernel import cell_evidence, closeness
from triscan.fusion.voxelmap import pack_keys


def _numpy_cells(ab, h, origin, cell, ny, size, raised_min, pit_min):
    ij = np.floor((ab - origin) / cell).astype(np.int64)
    flat = ij[:, 0] * ny + ij[:, 1]
    hit_max = np.full(size, -np.inf, dtype=np.float32)
    hit_min = np.full(size, np.inf, dtype=np.float32)
    np.maximum.at(hit_max, flat, h.astype(np.float32))
    np.minimum.at(hit_min, flat, h.astype(np.float32))
    hit_max[~np.isfinite(hit_max)] = np.nan
    hit_min[~np.isfinite(hit_min)] = np.nan
    raised, below = h > raised_min, h < -pit_min
    counts = [np.bincount(flat[m], minlength=size).astype(np.int32) for m in (raised, below, ~raised & ~below)]
    return (ij, flat, hit_max, hit_min, *counts)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cell_evidence_equals_numpy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    m, cell = 5000, 0.01
    ab = rng.uniform(-0.7, 0.9, size=(m, 2))
    ab[:10] = np.round(ab[:10] / cell) * cell  # on cell edges
    h = np.concatenate([rng.normal(0, 0.003, m // 2), rng.uniform(-0.1, 0.2, m - m // 2)])
    origin = (np.floor(ab.min(axis=0) / cell) - 1) * cell
    ny = int((ab[:, 1].max() - origin[1]) / cell) + 2
    nx = int((ab[:, 0].max() - origin[0]) / cell) + 2
    got = cell_evidence(ab, h, origin, cell, ny, nx * ny, 0.005, 0.004)
    ref = _numpy_cells(ab, h, origin, cell, ny, nx * ny, 0.005, 0.004)
    for a, b in zip(got, ref, strict=True):
        assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)
    assert got[4].sum() + got[5].sum() + got[6].sum() == m


def test_cell_evidence_refuses_a_voxel_outside_the_grid() -> None:
    ab = np.array([[0.0, 0.0], [0.5, 0.5]])
    with pytest.raises(ValueError, match="outside the grid"):
        cell_evidence(ab, np.zeros(2), np.zeros(2), 0.01, 10, 100, 0.005, 0.004)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_on_robots_equals_every_point_against_every_robot(seed: int) -> None:
    rng = np.random.default_rng(seed)
    poses = np.column_stack([rng.uniform(-1, 1, 12), rng.uniform(-1, 1, 12), rng.uniform(-math.pi, math.pi, 12)])
    p = np.column_stack([rng.uniform(-1.2, 1.2, 20000), rng.uniform(-1.2, 1.2, 20000), rng.uniform(0, 0.1, 20000)])
    p[:12, :2] = poses[:, :2] + 0.0549  # near the edges of the squares
    half = 0.055
    dx = p[:, None, 0] - poses[None, :, 0]
    dy = p[:, None, 1] - poses[None, :, 1]
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    brute = ((np.abs(c * dx + s * dy) <= half) & (np.abs(-s * dx + c * dy) <= half)).any(axis=1)
    got = on_robots(p, poses, half)
    assert 0 < got.sum() < len(p) and np.array_equal(got, brute)


@pytest.mark.parametrize("k", [1, 62, 1000])
def test_closeness_equals_numpy(k: int) -> None:
    rng = np.random.default_rng(k)
    p = rng.normal(size=(k, 2)) * 0.1
    t = np.radians(np.arange(0.0, 90.0, 1.0))
    c1 = p @ np.stack([np.cos(t), np.sin(t)])
    c2 = p @ np.stack([-np.sin(t), np.cos(t)])
    d1 = np.minimum(c1.max(axis=0) - c1, c1 - c1.min(axis=0))
    d2 = np.minimum(c2.max(axis=0) - c2, c2 - c2.min(axis=0))
    ref = (1.0 / np.maximum(np.minimum(d1, d2), 0.01)).sum(axis=0)
    assert np.array_equal(closeness(c1, c2, 0.01), ref)


def _numpy_merge(c, n, robot, voxel_m):
    keys = pack_keys(np.floor(c / voxel_m).astype(np.int64))
    order = np.argsort(keys, kind="stable")
    sk = keys[order]
    first = np.r_[True, sk[1:] != sk[:-1]]
    starts = np.flatnonzero(first)
    ns = n.astype(np.float64)[order]
    sums = np.add.reduceat(c[order] * ns[:, None], starts, axis=0)
    tot = np.add.reduceat(ns, starts)
    return sums / tot[:, None], tot.astype(np.uint32)


@pytest.mark.parametrize("rows_per_voxel", [1, 7, 8, 9, 40, 129, 700])
def test_merge_rows_equals_numpy_reduceat(rows_per_voxel: int) -> None:
    """Voxels of 1 to 700 rows: numpy's pairwise sums (8 accumulators, halves above 128) reproduced."""
    rng = np.random.default_rng(rows_per_voxel)
    m = 6000
    c = rng.normal(size=(m, 3)) * 0.05 + 0.5
    c[: m // 3] = 0.5012 + rng.normal(size=(m // 3, 3)) * 1e-4  # one crowded voxel
    k = rows_per_voxel * 5
    c[m // 3: m // 3 + k] = np.repeat(rng.normal(size=(5, 3)) * 0.1, rows_per_voxel, axis=0) + 1e-4
    n = rng.integers(1, 60, m).astype(np.uint32)
    robot = np.sort(rng.integers(0, 6, m)).astype(np.int32)
    got_c, got_n, _ = merge_rows(c, n, robot, 0.005)
    ref_c, ref_n = _numpy_merge(c, n, robot, 0.005)
    assert np.array_equal(got_c, ref_c) and np.array_equal(got_n, ref_n)


def test_merge_rows_refuses_points_beyond_the_key_range() -> None:
    c = np.array([[0.0, 0.0, 0.0], [1e9, 0.0, 0.0]])
    with pytest.raises(ValueError, match="voxel indices within"):
        merge_rows(c, np.ones(2, np.uint32), np.zeros(2, np.int32), 0.005)


@pytest.mark.parametrize("k", [2, 3, 9, 317, 1500, 2999])
def test_trimmed_span_equals_numpy_quantile(k: int) -> None:
    from triscan.fusion.summary_kernel import trimmed_span

    rng = np.random.default_rng(k)
    for pts in (rng.normal(size=(k, 2)), np.round(rng.normal(size=(k, 2)), 1)):  # ties too
        phi = np.radians(np.arange(0.0, 180.0, 2.5))
        p = pts @ np.stack([np.cos(phi), np.sin(phi)])
        lo, hi = trimmed_span(p, 0.005)
        ref = np.quantile(p, [0.005, 0.995], axis=0)
        assert np.array_equal(lo, ref[0]) and np.array_equal(hi, ref[1])


@pytest.mark.parametrize("k", [1, 3])
def test_sum_sorted_equals_numpy_reduceat(k: int) -> None:
    from triscan.fusion.summary_kernel import sum_sorted

    rng = np.random.default_rng(k)
    groups = np.concatenate([np.full(s, i) for i, s in enumerate([1, 2, 7, 8, 9, 129, 700, 3, 1])])
    x = rng.normal(size=(len(groups), k)) * 10
    order = rng.permutation(len(groups))
    keys = groups[np.argsort(order)]  # rows of each group scattered, gathered by order
    order = np.argsort(keys, kind="stable")
    starts = np.flatnonzero(np.r_[True, keys[order][1:] != keys[order][:-1]])
    assert np.array_equal(sum_sorted(x, order, starts), np.add.reduceat(x[order], starts, axis=0))


def _numpy_row_extents(member_u, member_v, bound_u, bound_v, v_lo, v_hi, row_m, reach_m, overlap_m):
    """fusion.extent.row_extents as it was in numpy (ufunc.at), before it was compiled."""
    n_rows = max(1, math.ceil((v_hi - v_lo) / row_m))
    span_lo, span_hi = np.full(n_rows, np.inf), np.full(n_rows, -np.inf)
    rm = np.floor((member_v - v_lo) / row_m).astype(np.int64)
    ok = (rm >= 0) & (rm < n_rows)
    np.minimum.at(span_lo, rm[ok], member_u[ok])
    np.maximum.at(span_hi, rm[ok], member_u[ok])
    has = np.isfinite(span_lo)
    span_lo[~has] = np.nan
    span_hi[~has] = np.nan
    before, after = np.full(n_rows, -np.inf), np.full(n_rows, np.inf)
    rb = np.floor((bound_v - v_lo) / row_m).astype(np.int64)
    okb = (rb >= 0) & (rb < n_rows)
    rb, bu = rb[okb], bound_u[okb]
    if len(rb):
        lo_r, hi_r = span_lo[rb], span_hi[rb]
        valid = np.isfinite(lo_r)
        ov = np.where(hi_r - lo_r >= 4 * overlap_m, overlap_m, 0.0)
        left = valid & (bu < lo_r + ov) & (bu >= lo_r - reach_m) & (bu <= (lo_r + hi_r) / 2)
        right = valid & (bu > hi_r - ov) & (bu <= hi_r + reach_m) & (bu >= (lo_r + hi_r) / 2)
        np.maximum.at(before, rb[left], bu[left])
        np.minimum.at(after, rb[right], bu[right])
    return span_lo, span_hi, before, after


@pytest.mark.parametrize("seed", range(6))
def test_row_extents_equal_numpy(seed: int) -> None:
    from triscan.fusion.extent import row_extents

    rng = np.random.default_rng(seed)
    n, b = int(rng.integers(1, 3000)), int(rng.integers(0, 800))
    mu, mv = rng.normal(0.0, 0.05, n), rng.uniform(-0.06, 0.06, n)
    mv[: n // 10] = np.round(mv[: n // 10] / 0.01) * 0.01  # on row edges
    bu, bv = rng.uniform(-0.25, 0.25, b), rng.uniform(-0.08, 0.08, b)  # some beyond the rows and the reach
    overlap = float(rng.choice([0.0, 0.002, 0.03]))
    got = row_extents(mu, mv, bu, bv, -0.05, 0.05, 0.01, 0.1, overlap)
    ref = _numpy_row_extents(mu, mv, bu, bv, -0.05, 0.05, 0.01, 0.1, overlap)
    for a, r in zip((got.span_lo, got.span_hi, got.before, got.after), ref, strict=True):
        assert np.array_equal(a, r, equal_nan=True)
    assert (np.isfinite(got.before).any() and np.isfinite(got.after).any()) or b < 20
    # members in the lower rows only: the others hold none (NaN) and no bound counts there
    low = mv < 0
    half = row_extents(mu[low], mv[low], bu, bv, -0.05, 0.05, 0.01, 0.1, overlap)
    ref = _numpy_row_extents(mu[low], mv[low], bu, bv, -0.05, 0.05, 0.01, 0.1, overlap)
    for a, r in zip((half.span_lo, half.span_hi, half.before, half.after), ref, strict=True):
        assert np.array_equal(a, r, equal_nan=True)
    assert np.isnan(half.span_lo[6:]).all() and np.isinf(half.before[6:]).all()
