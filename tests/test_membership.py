"""VoxelRobots (which robots saw each voxel of the fused map) and the merge that builds it, against sets."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from triscan.fusion.fuser import merge_voxels
from triscan.fusion.membership import VoxelRobots
from triscan.fusion.voxelmap import pack_keys

VOXEL_M = 0.01


def _reference(parts: list[tuple[int, np.ndarray]]) -> dict[int, set[int]]:
    """Voxel key -> the robots whose rows fell in it, one row at a time."""
    out: dict[int, set[int]] = {}
    for robot, pts in parts:
        for key in pack_keys(np.floor(pts / VOXEL_M).astype(np.int64)).tolist():
            out.setdefault(key, set()).add(robot)
    return out


@st.composite
def robot_parts(draw: st.DrawFn) -> list[tuple[int, np.ndarray]]:
    """Up to 6 robot sets (robot indices up to 300, repeats allowed) of points in a few voxels."""
    n = draw(st.integers(0, 6))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    robots = draw(st.lists(st.integers(0, 300), min_size=n, max_size=n))
    return [(r, rng.integers(-3, 3, size=(draw(st.integers(0, 12)), 3)) * VOXEL_M + 0.5 * VOXEL_M) for r in robots]


@settings(max_examples=150, deadline=None)
@given(robot_parts())
def test_merge_builds_the_membership_of_every_voxel(parts: list[tuple[int, np.ndarray]]) -> None:
    c, n, m = merge_voxels([p for _, p in parts], [np.ones(len(p), np.uint32) for _, p in parts],
                           [r for r, _ in parts], VOXEL_M)
    ref = _reference(parts)
    assert len(c) == len(n) == len(m) == len(ref)
    keys = pack_keys(np.floor(c / VOXEL_M).astype(np.int64))
    assert np.all(np.diff(keys) > 0)  # key order
    VoxelRobots(m.offsets, m.robot)  # the layout checks pass
    for v, key in enumerate(keys.tolist()):
        assert m.of(v).tolist() == sorted(ref[key])
    assert m.count().tolist() == [len(ref[k]) for k in keys.tolist()]
    assert m.first().tolist() == [min(ref[k]) for k in keys.tolist()]
    for r in {r for r, _ in parts} | {301}:
        assert m.seen_by(r).tolist() == [r in ref[k] for k in keys.tolist()]
        assert m.voxels_of(r).tolist() == [v for v, k in enumerate(keys.tolist()) if r in ref[k]]
    assert m.union(np.arange(len(m))).tolist() == sorted(set().union(*ref.values()))


SETS = [{3}, set(), {0, 70, 129}, {129}, {5, 3}]


def _of_sets(sets: list[set[int]]) -> VoxelRobots:
    ids = [f"r{i}" for i in range(130)]
    return VoxelRobots.from_sets([{ids[i] for i in s} for s in sets], ids)


def test_queries_on_a_membership_beyond_64_robots() -> None:
    m = _of_sets(SETS)
    assert len(m) == 5
    assert m.offsets.tolist() == [0, 1, 1, 4, 5, 7] and m.robot.tolist() == [3, 0, 70, 129, 129, 3, 5]
    assert m.count().tolist() == [1, 0, 3, 1, 2]
    assert m.first().tolist() == [3, -1, 0, 129, 3]
    assert m.seen_by(129).tolist() == [False, False, True, True, False]
    assert not m.seen_by(64).any() and not m.seen_by(1000).any()
    assert m.voxels_of(3).tolist() == [0, 4] and m.voxels_of(129).tolist() == [2, 3]
    assert not m.voxels_of(3).flags.writeable
    assert m.union([0, 4]).tolist() == [3, 5]
    assert m.union(np.array([False, True, False, True, False])).tolist() == [129]
    assert m.union([]).tolist() == [] and m.union([1]).tolist() == []
    assert m.nbytes == 6 * 8 + 7 * 4
    sub = m.subset(np.array([True, False, True, False, True]))
    assert sub == _of_sets([SETS[0], SETS[2], SETS[4]])
    assert m.subset([4, 0, 4]) == _of_sets([SETS[4], SETS[0], SETS[4]])
    assert m.subset(np.zeros(5, bool)) == VoxelRobots.empty(0)
    assert m != VoxelRobots.empty(5) and VoxelRobots.empty(5).first().tolist() == [-1] * 5
    # a tuple holding one compares as numpy compares objects (the checkpoint round trip does)
    assert np.array_equal(m, _of_sets(SETS))


def test_bit_masks_and_sets_give_the_same_membership() -> None:
    masks = np.array([0b1000, 0, 1 | 1 << 40 | 1 << 63, 1 << 63, 0b101000], dtype=np.uint64)
    sets = [{3}, set(), {0, 40, 63}, {63}, {3, 5}]
    assert VoxelRobots.from_masks(masks) == _of_sets(sets)
    assert VoxelRobots.from_masks(np.zeros(0, np.uint64)) == VoxelRobots.empty(0)
    with pytest.raises(ValueError, match=r"robot_mask\[1\]: robot 'x' not in robot_ids"):
        VoxelRobots.from_sets([{"a"}, {"x"}], ["a"], name="robot_mask")


@pytest.mark.parametrize(
    ("offsets", "robot", "match"),
    [
        ([1, 2], [0, 1], r"offsets: expected shape \(M \+ 1,\) starting at 0"),
        ([], [], r"offsets: expected shape \(M \+ 1,\) starting at 0"),
        ([0, 2], [0], r"robot: expected shape \(2,\)"),
        ([0, 2, 1, 2], [0, 1], "non-decreasing"),
        ([0, 1], [-1], ">= 0"),
        ([0, 2, 3], [4, 4, 1], r"ascending unique robot indices within each voxel, got \[4, 4\] for voxel 0"),
        ([0, 1, 3], [0, 5, 2], r"got \[5, 2\] for voxel 1"),
    ],
)
def test_a_bad_layout_says_what_is_wrong(offsets: list[int], robot: list[int], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        VoxelRobots(offsets, robot)


def test_bad_voxel_indices() -> None:
    m = _of_sets(SETS)
    with pytest.raises(IndexError, match=r"expected indices in 0..4, got -1..0"):
        m.union([-1, 0])
    with pytest.raises(IndexError, match="got 5"):
        m.of(5)
    with pytest.raises(ValueError, match=r"mask of shape \(5,\)"):
        m.subset(np.ones(4, bool))
    with pytest.raises(ValueError, match="integer indices"):
        m.union([0.5])


def test_merge_of_nothing_and_mismatched_arguments() -> None:
    c, n, m = merge_voxels([], [], [], VOXEL_M)
    assert c.shape == (0, 3) and len(n) == 0 and len(m) == 0
    c, n, m = merge_voxels([np.empty((0, 3))], [np.empty(0, np.uint32)], [7], VOXEL_M)
    assert len(c) == 0 and len(m) == 0
    with pytest.raises(ValueError, match=r"as many counts and robots as centroid sets \(1\), got 1 and 2"):
        merge_voxels([np.zeros((1, 3))], [np.ones(1, np.uint32)], [0, 1], VOXEL_M)
