"""VoxelMap: sums, counts, masks and intensities against a brute-force reference; checkpoints."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from triscan.fusion.voxelmap import (
    MAX_VOXEL_INDEX,
    CheckpointError,
    VoxelMap,
    pack_keys,
    unpack_keys,
)


def reference_map(batches, voxel_m):
    """Dict-based accumulation: voxel index -> [sum(3), count, mask, isum, icount]."""
    acc: dict[tuple[int, int, int], list] = defaultdict(lambda: [np.zeros(3), 0, 0, 0.0, 0])
    for pts, robots, inten in batches:
        robots = np.broadcast_to(robots, (len(pts),))
        for i, p in enumerate(pts):
            if not np.isfinite(p).all():
                continue
            key = tuple(int(v) for v in np.floor(p / voxel_m))
            e = acc[key]
            e[0] = e[0] + p
            e[1] += 1
            e[2] |= 1 << int(robots[i])
            if inten is not None and np.isfinite(inten[i]):
                e[3] += inten[i]
                e[4] += 1
    return acc


def assert_matches(vmap: VoxelMap, ref) -> None:
    assert len(vmap) == len(ref)
    ijk = vmap.voxel_indices()
    cents, counts, masks = vmap.centroids(), vmap.counts(), vmap.robot_masks()
    for row, key in enumerate(map(tuple, ijk.tolist())):
        s, c, m, _, _ = ref[key]
        assert counts[row] == c
        assert int(masks[row]) == m
        np.testing.assert_allclose(cents[row], s / c, rtol=0, atol=1e-12)


def test_pack_unpack_round_trip_and_order():
    rng = np.random.default_rng(1)
    ijk = rng.integers(-MAX_VOXEL_INDEX, MAX_VOXEL_INDEX + 1, size=(1000, 3))
    keys = pack_keys(ijk)
    np.testing.assert_array_equal(unpack_keys(keys), ijk)
    # key order is lexicographic (i, j, k) order
    lex = np.lexsort((ijk[:, 2], ijk[:, 1], ijk[:, 0]))
    np.testing.assert_array_equal(np.argsort(keys, kind="stable"), lex)
    with pytest.raises(ValueError, match=r"expected voxel indices within"):
        pack_keys([[MAX_VOXEL_INDEX + 1, 0, 0]])
    with pytest.raises(ValueError, match=r"shape \(N, 3\), got \(3,\)"):
        pack_keys([1, 2, 3])


def test_matches_reference_with_many_robots_and_merges():
    rng = np.random.default_rng(2)
    voxel = 0.01
    batches = []
    for b in range(40):
        pts = rng.normal(0.0, 0.15, size=(300, 3))
        robots = int(b % 7) if b % 2 else rng.integers(0, 64, size=300)
        batches.append((pts, robots, None))
    vmap = VoxelMap(voxel, max_robots=64)
    for i, (pts, robots, _) in enumerate(batches):
        assert vmap.insert(pts, robots) == 300
        if i == 20:
            assert len(vmap) > 0  # a read in the middle forces a merge
    assert_matches(vmap, reference_map(batches, voxel))
    assert vmap.points_inserted == 40 * 300


def test_large_batch_triggers_pending_merge_and_stays_sorted():
    rng = np.random.default_rng(3)
    vmap = VoxelMap(0.005)
    total = 0
    for _ in range(8):  # > 65536 new voxels pending -> merged during insert
        pts = rng.uniform(-20, 20, size=(30_000, 3))
        total += vmap.insert(pts, 3)
    keys = vmap.keys()
    assert (np.diff(keys) > 0).all()
    assert vmap.counts().sum() == total
    assert (vmap.robot_masks() == np.uint64(1 << 3)).all()


def test_memory_follows_occupied_voxels_not_points():
    rng = np.random.default_rng(4)
    pts = rng.uniform(0, 1, size=(20_000, 3))
    vmap = VoxelMap(0.02)
    vmap.insert(pts, 0)
    n_vox, nbytes = len(vmap), vmap.nbytes
    for r in range(1, 20):
        vmap.insert(pts, r)
    assert len(vmap) == n_vox
    assert vmap.nbytes == nbytes
    assert vmap.nbytes == n_vox * 44
    assert vmap.counts().sum() == 20 * 20_000
    assert (vmap.robots_per_voxel() == 20).all()


def test_intensity_mean_and_nan_when_absent():
    vmap = VoxelMap(1.0)
    vmap.insert([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2]], 0)  # no intensity yet
    vmap.insert([[0.3, 0.3, 0.3], [5.5, 0.5, 0.5]], 1, intensity=[10.0, 20.0])
    vmap.insert([[0.4, 0.4, 0.4], [9.5, 0.5, 0.5]], 1, intensity=[30.0, np.nan])
    mi = vmap.mean_intensity()
    ijk = vmap.voxel_indices().tolist()
    got = dict(zip(map(tuple, ijk), mi.tolist(), strict=True))
    assert got[(0, 0, 0)] == pytest.approx(20.0)
    assert got[(5, 0, 0)] == pytest.approx(20.0)
    assert np.isnan(got[(9, 0, 0)])
    assert vmap.counts()[ijk.index([0, 0, 0])] == 4
    assert VoxelMap().mean_intensity().shape == (0,)


def test_non_finite_rows_are_skipped_and_counted():
    vmap = VoxelMap(0.01)
    pts = np.array([[0.0, 0.0, 0.0], [np.nan, 0, 0], [0.001, 0.002, 0.003], [np.inf, 1, 1]])
    assert vmap.insert(pts, [0, 1, 2, 3]) == 2
    assert vmap.points_rejected == 2
    assert len(vmap) == 1
    assert int(vmap.robot_masks()[0]) == 0b101
    assert vmap.insert(np.full((3, 3), np.nan), 0) == 0


def test_seen_by_and_robot_ids():
    vmap = VoxelMap(0.1, max_robots=3)
    a, b = vmap.robot_index("alpha"), vmap.robot_index("bravo")
    assert (a, b, vmap.robot_index("alpha")) == (0, 1, 0)
    vmap.insert([[0.05, 0, 0], [1.05, 0, 0]], a)
    vmap.insert([[1.06, 0, 0]], b)
    np.testing.assert_array_equal(vmap.seen_by(a), [True, True])
    np.testing.assert_array_equal(vmap.seen_by(b), [False, True])
    vmap.robot_index("charlie")
    with pytest.raises(ValueError, match="at most 3 robots"):
        vmap.robot_index("delta")


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (([1.0, 2.0, 3.0], 0), r"points_map: expected shape \(N, 3\), got \(3,\)"),
        ((np.zeros((2, 3)), 64), r"expected robot_index in 0..63, got range \[64, 64\]"),
        ((np.zeros((2, 3)), [0, 1, 2]), r"expected robot_index an int or of shape \(2,\)"),
        ((np.zeros((2, 3)), 0.5), r"expected an integer robot_index"),
        ((np.array([[1e5, 0, 0]]), 0), r"expected points within"),
    ],
)
def test_insert_validation(args, match):
    with pytest.raises(ValueError, match=match):
        VoxelMap(0.005).insert(*args)


def test_constructor_validation():
    with pytest.raises(ValueError, match=r"voxel_m > 0"):
        VoxelMap(0.0)
    with pytest.raises(ValueError, match=r"max_robots in 1..64, got 65"):
        VoxelMap(0.005, max_robots=65)
    with pytest.raises(ValueError, match=r"intensity of shape \(1,\)"):
        VoxelMap().insert([[0, 0, 0]], 0, intensity=[1.0, 2.0])


def test_checkpoint_round_trip(tmp_path: Path):
    rng = np.random.default_rng(5)
    vmap = VoxelMap(0.02, max_robots=8)
    for rid in ("r1", "r2"):
        vmap.insert(rng.uniform(0, 1, (5000, 3)), vmap.robot_index(rid), rng.uniform(0, 255, 5000))
    path = vmap.to_npz(tmp_path / "map.npz")
    assert [p.name for p in tmp_path.iterdir()] == ["map.npz"]  # no temp file left behind
    back = VoxelMap.from_npz(path)
    assert (back.voxel_m, back.max_robots, back.robot_ids) == (0.02, 8, ["r1", "r2"])
    np.testing.assert_array_equal(back.keys(), vmap.keys())
    np.testing.assert_array_equal(back.centroids(), vmap.centroids())
    np.testing.assert_array_equal(back.counts(), vmap.counts())
    np.testing.assert_array_equal(back.robot_masks(), vmap.robot_masks())
    np.testing.assert_array_equal(back.mean_intensity(), vmap.mean_intensity())
    assert back.points_inserted == 10_000
    # a restored map keeps accumulating
    back.insert(vmap.centroids()[:10], 1)
    assert back.counts().sum() == 10_010


def test_checkpoint_replaces_previous_atomically(tmp_path: Path):
    path = tmp_path / "map.npz"
    a = VoxelMap(0.1)
    a.insert([[0, 0, 0]], 0)
    a.to_npz(path)
    a.insert([[1, 1, 1]], 0)
    a.to_npz(path)
    assert len(VoxelMap.from_npz(path)) == 2
    assert len(list(tmp_path.iterdir())) == 1


def test_corrupt_checkpoints_raise_checkpoint_error(tmp_path: Path):
    vmap = VoxelMap(0.1)
    vmap.insert(np.random.default_rng(6).uniform(0, 3, (2000, 3)), 0)
    good = vmap.to_npz(tmp_path / "good.npz").read_bytes()

    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(good[: len(good) // 2])
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"\x00not a zip at all" * 10)
    empty = tmp_path / "empty.npz"
    empty.write_bytes(b"")
    for bad in (truncated, garbage, empty):
        with pytest.raises(CheckpointError, match=str(bad.name)) as info:
            VoxelMap.from_npz(bad)
        assert info.value.path == bad
    with pytest.raises(CheckpointError, match="no such file"):
        VoxelMap.from_npz(tmp_path / "missing.npz")

    # a readable zip with inconsistent content
    other = tmp_path / "other.npz"
    np.savez(other, version=np.array(1), voxel_m=np.array(0.1), max_robots=np.array(64),
             robot_ids=np.array([], dtype=np.str_), keys=np.array([3, 2], dtype=np.int64),
             sums=np.zeros((2, 3)), counts=np.ones(2, np.uint32), masks=np.ones(2, np.uint64))
    with pytest.raises(CheckpointError, match="strictly increasing"):
        VoxelMap.from_npz(other)
    np.savez(other, version=np.array(99))
    with pytest.raises(CheckpointError, match="missing arrays"):
        VoxelMap.from_npz(other)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.lists(
                st.tuples(*[st.floats(-2.0, 2.0, allow_nan=False)] * 3), min_size=1, max_size=30
            ),
            st.integers(0, 63),
        ),
        min_size=1,
        max_size=6,
    ),
    st.sampled_from([0.005, 0.05, 0.5]),
)
def test_property_matches_reference(batches, voxel):
    data = [(np.array(pts, dtype=float), r, None) for pts, r in batches]
    vmap = VoxelMap(voxel)
    for pts, r, _ in data:
        vmap.insert(pts, r)
    assert_matches(vmap, reference_map(data, voxel))


def test_points_held_back_for_a_batch_are_reduced_the_same_whenever_read():
    # inserts are held and reduced in batches (a Profile's reduction is mostly fixed cost); reads in
    # between, buffers the caller reuses and batches with and without intensities change nothing
    rng = np.random.default_rng(11)
    data = []
    for k in range(40):
        pts = rng.uniform(-0.3, 0.3, (int(rng.integers(1, 900)), 3))
        inten = rng.uniform(0, 255, len(pts)) if k % 3 else None
        data.append((pts, k % 5, inten))
    held, read = VoxelMap(0.01), VoxelMap(0.01)
    buf = np.empty((900, 3))
    for k, (pts, r, inten) in enumerate(data):
        buf[:len(pts)] = pts
        held.insert(buf[:len(pts)], r, inten)  # the caller reuses its buffer after each insert
        read.insert(pts, r, inten)
        if k % 7 == 0:
            assert len(read) > 0  # a read reduces what is held
    buf[:] = 99.0
    ref = reference_map(data, 0.01)
    assert_matches(held, ref)
    assert_matches(read, ref)
    assert held.points_inserted == read.points_inserted == sum(len(d[0]) for d in data)
    np.testing.assert_allclose(held.mean_intensity(), read.mean_intensity(), rtol=0, atol=1e-9, equal_nan=True)
    keys = held.voxel_indices()
    isum: dict[tuple[int, ...], list[float]] = defaultdict(lambda: [0.0, 0])
    for pts, _, inten in data:
        if inten is None:
            continue
        for p, v in zip(pts, inten, strict=True):
            e = isum[tuple(int(c) for c in np.floor(p / 0.01))]
            e[0] += v
            e[1] += 1
    want = np.array([isum[tuple(k)][0] / isum[tuple(k)][1] if isum[tuple(k)][1] else np.nan for k in keys.tolist()])
    np.testing.assert_allclose(held.mean_intensity(), want, rtol=0, atol=1e-9, equal_nan=True)


def test_a_point_out_of_range_is_refused_at_its_insert_and_loses_nothing_held():
    vmap = VoxelMap(0.005)
    vmap.insert(np.array([[0.1, 0.1, 0.0], [0.2, 0.1, 0.0]]), 0)
    with pytest.raises(ValueError, match="within"):
        vmap.insert(np.array([[1e9, 0.0, 0.0]]), 0)
    assert len(vmap) == 2 and vmap.points_inserted == 2
