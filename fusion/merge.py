"""The fused map from the robots' own maps: their voxels, placed by their corrections, merged into one grid.

One stable sort of all rows (the robots taken in index order, so each voxel's rows come out by
robot) and one compiled pass over them (:func:`~triscan.fusion.summary_kernel.merge_sorted`: the
sums numpy's ``reduceat`` gave, bit for bit, a third of its time). The service merges at each summary, in its summary
worker (:mod:`triscan.fusion.summaryworker`) or, without one, in its own process
(:meth:`triscan.fusion.fuser.Fuser.fused`): both call :func:`merge_rows`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from triscan.fusion.membership import VoxelRobots
from triscan.fusion.summary_kernel import merge_sorted, voxel_keys
from triscan.fusion.voxelmap import KEY_BITS, MAX_VOXEL_INDEX, pack_keys

Merged = tuple[npt.NDArray[np.float64], npt.NDArray[np.uint32], VoxelRobots]


def merge_rows(c: npt.NDArray[np.float64], n: npt.ArrayLike, row_robot: npt.ArrayLike, voxel_m: float) -> Merged:
    """Merge voxel rows of several robots into one voxel grid.

    Parameters
    ----------
    c : (N, 3) float64
        The rows' centroids, m (``map``), grouped by robot in ascending robot index.
    n : (N,)
        The points behind each row.
    row_robot : (N,) int
        Each row's robot index (non-decreasing).
    voxel_m : float
        The fused grid's voxel edge, m.

    Returns
    -------
    centroids : (M, 3) float64
        Count-weighted means of the rows in each voxel, m, in key order.
    counts : (M,) uint32
        Their points, added.
    robots : VoxelRobots
        The robots whose rows fell in each voxel.
    """
    if not len(c):
        return np.empty((0, 3)), np.empty(0, np.uint32), VoxelRobots.empty()
    nf = np.asarray(n, dtype=np.float64)
    cf = np.ascontiguousarray(c, dtype=np.float64)
    keys, ok = voxel_keys(cf, voxel_m, MAX_VOXEL_INDEX + 1, KEY_BITS, MAX_VOXEL_INDEX)
    if not ok:
        pack_keys(np.floor(cf / voxel_m).astype(np.int64))  # raises, naming the range
    order = np.argsort(keys, kind="stable")
    starts, centroids, tot = merge_sorted(cf, nf, order, keys[order])
    robot = np.asarray(row_robot, dtype=np.int32)[order]
    return centroids, tot.astype(np.uint32), VoxelRobots.from_sorted_rows(starts, robot)


def merge_voxels(
    centroids: Sequence[npt.NDArray[np.float64]],
    counts: Sequence[npt.NDArray[np.uint32]],
    robots: Sequence[int],
    voxel_m: float,
) -> Merged:
    """Merge robots' voxel sets (centroids (M_i, 3) m, counts (M_i,), robot index) into one voxel grid.

    Set ``i`` was seen by robot index ``robots[i]``. Centroids are count-weighted means, counts
    add, and each voxel's robots are those of the sets that had it. Returns centroids (M, 3) m,
    counts (M,) and the robots of each voxel (:class:`~triscan.fusion.membership.VoxelRobots`),
    in key order (:func:`merge_rows` of the sets taken in robot order).
    """
    if not len(centroids) == len(counts) == len(robots):
        raise ValueError(f"expected as many counts and robots as centroid sets ({len(centroids)}), "
                         f"got {len(counts)} and {len(robots)}")
    parts = [i for i in sorted(range(len(robots)), key=lambda i: robots[i]) if len(centroids[i])]
    if not parts:
        return np.empty((0, 3)), np.empty(0, np.uint32), VoxelRobots.empty()
    return merge_rows(np.concatenate([centroids[i] for i in parts]), np.concatenate([counts[i] for i in parts]),
                      np.repeat(np.array([robots[i] for i in parts], dtype=np.int32),
                                [len(centroids[i]) for i in parts]), voxel_m)
