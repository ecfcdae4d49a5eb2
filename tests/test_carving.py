"""Free space carved along rays: the sparse cells, the sampling, and what it may never claim."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from triscan.fusion.carving import (
    CLEARANCE_FIELDS,
    CarveSettings,
    ClearanceGrid,
    batch_rays,
    carve_cells,
    floor_gaps,
    merge_clearance,
    ray_ends,
)
from triscan.fusion.sparsecells import Field, SparseCells, pack_cells, unpack_cells
from triscan.tools.bench_fusion import Box, ScanSettings, SyntheticRobot, SyntheticScene, sweep


def reference_samples(starts: np.ndarray, ends: np.ndarray, s: CarveSettings) -> np.ndarray:
    """The samples of :func:`ray_samples`, one ray at a time in plain Python."""
    out = []
    for o, e in zip(starts, ends, strict=True):
        d = e - o
        length = float(np.linalg.norm(d))
        if length > s.max_ray_m:
            continue
        usable = length * (1 - s.margin_fraction) - s.margin_m
        for k in range(1, math.floor(usable / s.step_m) + 1):
            out.append(o + d * (k * s.step_m / length))
    return np.array(out).reshape(-1, 3)


def test_pack_cells_round_trip_and_order() -> None:
    rng = np.random.default_rng(0)
    ij = rng.integers(-100_000, 100_000, (500, 2))
    keys = pack_cells(ij)
    assert (keys > 0).all()
    assert np.array_equal(unpack_cells(keys), ij)
    order = np.lexsort((ij[:, 1], ij[:, 0]))
    assert np.array_equal(np.argsort(keys, kind="stable"), order)
    with pytest.raises(ValueError, match="shape"):
        pack_cells(np.zeros(3))


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(-5, 5), st.floats(-1, 1)), min_size=1, max_size=200), st.integers(1, 4))
def test_sparse_cells_match_a_dict(samples: list[tuple[int, float]], batches: int) -> None:
    table = SparseCells({"lo": Field(np.float64, "min", math.inf), "hi": Field(np.float64, "max", -math.inf),
                         "n": Field(np.int64, "sum")})
    ref: dict[int, list[float]] = {}
    for part in np.array_split(np.arange(len(samples)), batches):
        keys = np.array([samples[i][0] for i in part], dtype=np.int64)
        vals = np.array([samples[i][1] for i in part])
        table.insert(keys, {"lo": vals, "hi": vals, "n": np.ones(len(part))})
        for k, v in zip(keys.tolist(), vals.tolist(), strict=True):
            ref.setdefault(k, []).append(v)
    assert table.keys().tolist() == sorted(ref)
    assert table.values("lo").tolist() == [min(ref[k]) for k in sorted(ref)]
    assert table.values("hi").tolist() == [max(ref[k]) for k in sorted(ref)]
    assert table.values("n").tolist() == [len(ref[k]) for k in sorted(ref)]


def test_carve_cells_equal_the_plain_sampling() -> None:
    s = CarveSettings()
    rng = np.random.default_rng(1)
    starts = rng.uniform(-1, 1, (400, 3))
    starts[:, 2] = rng.uniform(0.02, 0.08, 400)
    ends = starts + rng.normal(0, 0.3, (400, 3))
    ends[:, 2] = rng.uniform(-0.05, 0.1, 400)
    keys, vals = carve_cells(starts, ends, s)
    smp = reference_samples(starts, ends, s)
    ref = SparseCells(CLEARANCE_FIELDS)
    ref.insert(pack_cells(np.floor(smp[:, :2] / s.cell_m).astype(np.int64)),
               {"zmin": smp[:, 2], "n": np.ones(len(smp)), "n_below": smp[:, 2] < -s.below_floor_m,
                "n_gap": np.zeros(len(smp))})
    assert np.array_equal(keys, ref.keys())
    assert np.array_equal(vals["n"], ref.values("n"))
    # heights are rounded up to 0.5 mm (float32 arithmetic may land a hair below)
    dz = vals["zmin"] - ref.values("zmin")
    assert dz.min() > -3e-4 and dz.max() < 6e-4
    assert np.abs(vals["n_below"].astype(int) - ref.values("n_below")).max() <= 1


def test_the_compiled_pass_equals_the_sort_cell_for_cell() -> None:
    """carve_cells' compiled reduction (carve_kernel) against its sort of the packed samples: the same
    cells, lowest heights, counts and counts below the floor, on random rays (short, long, steep,
    level, from and below the floor, thinned fans' begins) and on a simulated robot's Profiles."""
    s = CarveSettings()
    rng = np.random.default_rng(7)
    cases = []
    for n, reach, z0 in ((400, 0.3, 0.05), (3000, 1.0, 0.02), (50, 0.05, 0.0), (1, 0.4, 0.07)):
        starts = rng.uniform(-2, 2, (n, 3))
        starts[:, 2] = rng.uniform(z0, z0 + 0.08, n)
        ends = starts + rng.normal(0, reach, (n, 3))
        ends[:, 2] = rng.uniform(-0.08, 0.15, n)
        begins = np.where(rng.random(n) < 0.5, rng.uniform(0, 0.3, n), 0.0)
        cases += [(starts, ends, None), (starts, ends, begins)]
    sw = sweep(SyntheticScene((Box(0.4, 0.1, 0.12, 0.1, 0.06, 0.3),)), SyntheticRobot("a", 0.0, 0.0, 0.2),
               np.random.default_rng(3), ScanSettings(profiles=12))
    for p in sw.profiles:
        T = p.pose.to_matrix()
        pts = p.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        o = np.array([p.camera_origin_m, p.laser_origin_m]) @ T[:3, :3].T + T[:3, 3]
        cases.append(batch_rays([o], [pts], s))
    for starts, ends, begins in cases:
        k1, v1 = carve_cells(starts, ends, s, begins)
        k2, v2 = carve_cells(starts, ends, s, begins, dense=False)
        assert len(k1) > 0 and np.array_equal(k1, k2)
        for name in CLEARANCE_FIELDS:
            assert v1[name].dtype == v2[name].dtype and np.array_equal(v1[name], v2[name]), name


def test_a_batch_keeps_each_profile_s_first_point_per_cube_as_ray_ends_does() -> None:
    """The compiled decimation of a batch (carve_kernel.first_in_cubes) against ray_ends (np.unique)
    Profile by Profile: random lines, lines that come back into a cube they left, negative
    coordinates, a Profile of one point and an empty one."""
    from triscan.fusion.carve_kernel import first_in_cubes

    rng = np.random.default_rng(11)
    profiles = []
    for n in (640, 1, 0, 300, 57):
        t = np.linspace(0, 1, n)
        line = np.stack([np.cos(6 * t) * 0.3 - 0.5, np.sin(9 * t) * 0.2, 0.01 * rng.standard_normal(n)], axis=1)
        profiles.append(line + rng.normal(0, 0.004, (n, 3)))
    counts = np.array([len(p) for p in profiles], dtype=np.int64)
    got = first_in_cubes(np.concatenate(profiles), counts, 0.01)
    offsets = np.cumsum(counts) - counts
    want = np.concatenate([ray_ends(p, 0.01) + o for p, o in zip(profiles, offsets, strict=True)])
    assert np.array_equal(got, want)


def test_rays_stop_short_of_their_point_and_never_carve_below_a_floor_hit() -> None:
    # a camera 30 mm up sees the floor 100..600 mm away: no sample may go below the floor
    s = CarveSettings()
    far = np.linspace(0.1, 0.6, 200)
    ends = np.stack([far, np.zeros_like(far), np.zeros_like(far)], axis=1)
    starts = np.tile([0.0, 0.0, 0.03], (len(ends), 1))
    keys, vals = carve_cells(starts, ends, s)
    assert vals["n_below"].sum() == 0
    assert vals["zmin"].min() > 0
    ij = unpack_cells(keys)
    assert ((ij[:, 0] + 1) * s.cell_m).max() < 0.6  # not up to the farthest point itself


def test_a_ray_into_a_pit_proves_the_floor_absent_past_the_rim() -> None:
    # camera 30 mm up, a point on a pit's far wall 300 mm away, 20 mm down: the ray crosses the
    # floor 180 mm out; beyond that (less the margin) it is below the floor
    s = CarveSettings()
    keys, vals = carve_cells(np.array([[0.0, 0.0, 0.03]]), np.array([[0.3, 0.0, -0.02]]), s)
    x = (unpack_cells(keys)[:, 0] + 0.5) * s.cell_m
    below = x[vals["n_below"] > 0]
    assert len(below) and below.min() > 0.18 and below.max() < 0.3


def test_long_rays_are_not_carved() -> None:
    s = CarveSettings(max_ray_m=0.5)
    keys, _ = carve_cells(np.zeros((1, 3)), np.array([[0.8, 0, 0]]), s)
    assert len(keys) == 0


def test_ray_ends_keep_one_ray_per_spacing() -> None:
    line = np.stack([np.linspace(0, 0.3, 601), np.zeros(601), np.zeros(601)], axis=1)
    idx = ray_ends(line, 0.01)
    assert idx[0] == 0 and idx[-1] == 600
    assert 29 <= len(idx) <= 32
    assert np.diff(line[idx, 0]).max() <= 0.01 + 0.0005 + 1e-9  # a spacing, plus one point of rounding


def test_grid_batches_carve_the_same_as_one_call() -> None:
    s = CarveSettings()
    rng = np.random.default_rng(2)
    g1, g2 = ClearanceGrid(s, batch_rays=1), ClearanceGrid(s, batch_rays=10_000)
    origins = np.array([[0.0, 0.0, 0.03], [0.0, 0.0, 0.07]])
    for _ in range(20):
        pts = rng.uniform(-0.4, 0.4, (64, 3))
        pts[:, 2] = 0.0
        g1.carve(origins, pts)
        g2.carve(origins, pts)
    c1, v1 = g1.placed()
    c2, v2 = g2.placed()
    assert np.array_equal(c1, c2) and all(np.array_equal(v1[k], v2[k]) for k in v1)
    assert g1.rays == g2.rays > 0


def test_merge_places_each_robot_under_its_correction() -> None:
    s = CarveSettings()
    g = ClearanceGrid(s)
    g.carve(np.array([[0.0, 0.0, 0.05]]), np.array([[0.3, 0.0, 0.0]]))
    shift = np.eye(4)
    shift[1, 3] = 0.1
    c, v = merge_clearance([g.placed(), g.placed(shift)], s.cell_m)
    ys = np.unique(np.round(c[:, 1], 3))
    assert ys.tolist() == [0.005, 0.105]
    assert v["n"].sum() == 2 * g.placed()[1]["n"].sum()


# ----------------------------------------------------------------------------- floor gaps

LASER = np.array([0.0, 0.0, 0.07])


def laser_line(ys: np.ndarray, z: np.ndarray | float = 0.0, x: float = -0.15) -> np.ndarray:
    """Points (N, 3), in line order, on the laser rays from LASER to the floor line at ``x``, at heights ``z``."""
    floor = np.column_stack([np.full(len(ys), x), ys, np.zeros(len(ys))])
    t = (LASER[2] - np.broadcast_to(z, ys.shape)) / LASER[2]  # where each ray is at its height
    return LASER + (floor - LASER) * t[:, None]


def test_a_gap_in_a_line_s_floor_is_sampled_between_the_floor_either_side() -> None:
    s = CarveSettings()
    ys = np.arange(-0.08, 0.08, 0.0005)
    hole = (ys > -0.02) & (ys < 0.03)
    gaps = floor_gaps([laser_line(ys[~hole])], s)
    assert len(gaps) > 0
    assert np.allclose(gaps[:, 0], -0.15)  # on the line where the laser plane meets the floor
    a, b = ys[~hole & (ys < 0)].max(), ys[~hole & (ys > 0)].min()  # the floor either side
    skipped = (s.gap_stride - 1) * 0.0005  # floor points between those looked at
    assert a + s.gap_margin_m - skipped - 1e-9 <= gaps[:, 1].min() <= a + s.gap_margin_m + 1e-9
    assert b - s.gap_margin_m - s.gap_step_m - 1e-9 <= gaps[:, 1].max() <= b - s.gap_margin_m + skipped + 1e-9
    assert a < gaps[:, 1].min() and gaps[:, 1].max() < b  # never on the floor seen
    assert np.diff(np.sort(gaps[:, 1])).max() <= s.gap_step_m + 1e-9
    # where the light went on below the floor, the floor is not there either: the same gap
    below = laser_line(ys, np.where(hole, -0.03, 0.0))
    assert np.allclose(np.sort(floor_gaps([below], s)[:, 1]), np.sort(gaps[:, 1]))


def test_something_above_the_floor_between_is_no_gap() -> None:
    s = CarveSettings()
    ys = np.arange(-0.08, 0.08, 0.0005)
    hole = (ys > -0.02) & (ys < 0.03)
    front = (ys > 0.0) & (ys < 0.01)  # a post in the laser's way: the gap may be its shadow
    keep = ~hole | front
    assert len(floor_gaps([laser_line(ys[~hole])], s))
    assert len(floor_gaps([laser_line(ys[keep], np.where(front, 0.02, 0.0)[keep])], s)) == 0
    # a gap shorter than gap_min_m (an extractor's dropped columns) is none; a line without floor has none
    short = (ys > 0.0) & (ys < s.gap_min_m - 0.005)  # (less the floor points gap_stride skips)
    assert len(floor_gaps([laser_line(ys[~short])], s)) == 0
    assert len(floor_gaps([laser_line(ys, -0.02)], s)) == 0
    assert len(floor_gaps([laser_line(ys, 0.03)], s)) == 0
    assert len(floor_gaps([], s)) == 0


def test_floor_gaps_of_a_batch_are_those_of_each_profile() -> None:
    s = CarveSettings()
    rng = np.random.default_rng(4)
    lines, each = [], []
    for k in range(6):
        ys = np.sort(rng.uniform(-0.1, 0.1, 300))
        ys = ys[(ys < -0.03 + 0.01 * k) | (ys > 0.02 + 0.005 * k)]
        pts = np.column_stack([np.full(len(ys), -0.1 - 0.02 * k), ys, rng.normal(0.0, 0.0005, len(ys))])
        lines.append(pts)
        each.append(floor_gaps([pts], s))
    batch = floor_gaps(lines, s)
    assert len(batch) == sum(len(e) for e in each) > 0
    assert np.allclose(batch, np.vstack(each))  # no gap joins the end of one line to the start of the next


def test_gap_cells_are_kept_placed_merged_and_checkpointed(tmp_path: Path) -> None:
    s = CarveSettings()
    g = ClearanceGrid(s)
    ys = np.arange(-0.08, 0.08, 0.0005)
    pts = laser_line(ys[(ys < -0.02) | (ys > 0.03)])
    camera = np.array([0.0, 0.02, 0.03])
    g.carve(np.array([camera, LASER]), pts, gaps=True)
    c, v = g.placed()
    assert g.gap_samples > 0 and v["n_gap"].sum() == g.gap_samples
    only_gaps = v["n"] == 0
    assert only_gaps.any() and np.isinf(c[only_gaps, 2]).all() and np.isfinite(c[~only_gaps, 2]).all()
    turn = np.eye(4)
    turn[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]
    ct, _ = g.placed(turn)
    assert np.isinf(ct[only_gaps, 2]).all() and np.isfinite(ct[:, :2]).all()
    merged, mv = merge_clearance([g.placed(), g.placed(turn)], s.cell_m)
    assert mv["n_gap"].sum() == 2 * g.gap_samples and np.isfinite(merged[:, :2]).all()
    back = ClearanceGrid.from_npz(g.to_npz(tmp_path / "c.npz"), s)
    assert all(np.array_equal(back.placed()[1][k], v[k]) for k in v)
    # a checkpoint of version 1 (before the gaps) is read with none
    arrays = {k: val for k, val in g.cells.arrays().items() if k != "n_gap"}
    np.savez(tmp_path / "v1.npz", version=np.array(1), cell_m=np.array(s.cell_m), rays=np.array(1),
             samples=np.array(1), **arrays)
    old = ClearanceGrid.from_npz(tmp_path / "v1.npz", s)
    assert old.placed()[1]["n_gap"].sum() == 0 and len(old) == len(g)
    plain = ClearanceGrid(s)
    plain.carve(np.array([camera, LASER]), pts)  # gaps are asked for, not assumed
    assert plain.placed()[1]["n_gap"].sum() == 0


@pytest.mark.parametrize("with_begins", [False, True])
def test_prepare_rays_equals_the_numpy_arithmetic(with_begins: bool) -> None:
    """carve_cells' preparation of a batch (carve_kernel.prepare_rays) against the numpy it replaced."""
    from triscan.fusion.carve_kernel import prepare_rays
    from triscan.fusion.carving import _Z_BIAS, _Z_QUANTUM_M

    rng = np.random.default_rng(7)
    s = CarveSettings()
    o = rng.normal(size=(500, 3)) * 0.05 + [0.0, 0.0, 0.03]
    e = rng.uniform(-1.5, 1.5, size=(500, 3)) * [1, 1, 0.05]
    e[:5] = o[:5]  # zero-length rays
    e[5] = [np.nan, 0.0, 0.0]
    e[6] = o[6] + [4.0, 0.0, 0.0]  # beyond max_ray_m
    begins = rng.uniform(0, 0.5, 500) if with_begins else None
    d = e - o
    length = np.sqrt(np.einsum("ij,ij->i", d, d))
    usable = length * (1.0 - s.margin_fraction) - s.margin_m
    usable[(length > s.max_ray_m) | ~np.isfinite(length)] = 0.0
    n = np.floor(usable / s.step_m).astype(np.int64)
    first = (np.zeros(len(n), np.int64) if begins is None
             else np.maximum(0, np.ceil(begins / s.step_m).astype(np.int64) - 1))
    keep = n > first
    o2, d2, length2, n2, first2 = o[keep], d[keep], length[keep], n[keep], first[keep]
    lo = np.floor(np.minimum(o2[:, :2], o2[:, :2] + d2[:, :2]).min(axis=0) / s.cell_m).astype(np.int64)
    hi = np.floor(np.maximum(o2[:, :2], o2[:, :2] + d2[:, :2]).max(axis=0) / s.cell_m).astype(np.int64)
    scale = np.array([1.0 / s.cell_m, 1.0 / s.cell_m, 1.0 / _Z_QUANTUM_M])
    unit = (d2 * (scale * s.step_m / length2[:, None])).astype(np.float32)
    base = ((o2 * scale) - [lo[0], lo[1], -_Z_BIAS]).astype(np.float32)
    got = prepare_rays(o, e, np.zeros(500) if begins is None else begins, begins is not None, 1.0 - s.margin_fraction,
                       s.margin_m, s.max_ray_m, s.step_m, s.cell_m, _Z_QUANTUM_M, _Z_BIAS)
    assert 0 < keep.sum() < len(keep) - 6
    for a, b in zip(got, (base, unit, first2, n2, lo, hi), strict=True):
        assert a.dtype == b.dtype and np.array_equal(a, b)


def test_batch_rays_equals_the_numpy_it_replaced() -> None:
    """batch_rays' per-ray part (carve_kernel.fan_rays) against the numpy of before, written here."""
    from triscan.fusion.carve_kernel import first_in_cubes
    from triscan.fusion.carving import batch_rays

    rng = np.random.default_rng(3)
    s = CarveSettings()
    points = [np.column_stack([np.linspace(-0.3, 0.3, n), 0.4 + rng.normal(0, 0.01, n), rng.normal(0, 0.02, n)])
              for n in (640, 3, 1, 200, 640)]
    origins = [np.array([[0.0, 0.0, 0.03], [0.02, 0.0, 0.05]]) + rng.normal(0, 0.01, (2, 3)) for _ in points]
    counts = np.array([len(p) for p in points], dtype=np.int64)
    pts = np.concatenate(points)
    first = first_in_cubes(pts, counts, float(s.ray_spacing_m))
    ends, rpid = pts[first], np.repeat(np.arange(len(points)), counts)[first]
    n_rays = np.bincount(rpid, minlength=len(points))
    start = np.cumsum(n_rays) - n_rays
    j = np.arange(len(ends)) - start[rpid]
    m = np.where(j == 0, 1 << 30, j & -j).astype(np.float64)
    o_all = np.stack(origins)
    last = start + np.maximum(n_rays - 1, 0)
    out_s, out_b = [], []
    for k in range(o_all.shape[1]):
        o = o_all[:, k, :]
        a, b = ends[start] - o, ends[last] - o
        cos = np.einsum("ij,ij->i", a, b) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-12)
        alpha = np.arccos(np.clip(cos, -1.0, 1.0)) / np.maximum(n_rays - 1, 1)
        alpha[n_rays < 3] = 0.0
        with np.errstate(divide="ignore"):
            begin = np.where(alpha[rpid] > 1e-9, s.cell_m / (np.maximum(alpha[rpid], 1e-12) * m), 0.0)
        out_s.append(o[rpid])
        out_b.append(begin)
    ref = (np.concatenate(out_s), np.tile(ends, (o_all.shape[1], 1)), np.concatenate(out_b))
    got = batch_rays(origins, points, s)
    assert (got[2] > 0).any() and (got[2] == 0).any()
    for a_, b_ in zip(got, ref, strict=True):
        assert a_.dtype == b_.dtype and np.array_equal(a_, b_)
