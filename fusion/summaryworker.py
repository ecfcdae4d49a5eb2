"""One obstacle summary, from the robots' placed voxels to the obstacles: merge, floor, segmentation.

The service makes a summary whenever the map changed (:class:`~triscan.fusion.service.FusionEngine`).
Its three steps — the merge of the robots' maps (:func:`~triscan.fusion.merge.merge_rows`), the
floor (:func:`~triscan.fusion.floor.floor_of_map`) and the segmentation
(:func:`~triscan.fusion.obstacles.summarise_map`) — run in a summary worker process of their own
when there is one (:attr:`Fuser.summary_executor <triscan.fusion.fuser.Fuser.summary_executor>`), on
the other core, so that ingest keeps its interpreter: at 100 robots the merge alone took 160–310 ms
a summary in the ingest process, and ingest fell behind the Profiles arriving (``docs/fusion.md``).
The arrays go both ways through shared memory (:mod:`triscan.fusion.sharedarrays`): the robots'
voxels and the free-space cells there, the merged map back (the service's status, live view and
published cloud read it). Without a worker the same steps run in the caller's process
(:func:`summary_of`): the answers are the same (``tests/test_summary_incremental.py``).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from triscan.fusion.carving import CLEARANCE_FIELDS, merge_clearance, place_cells
from triscan.fusion.floor import FloorFit, floor_of_map
from triscan.fusion.heightgrid import HeightGrid
from triscan.fusion.incremental import SummaryCache
from triscan.fusion.membership import VoxelRobots
from triscan.fusion.merge import Merged, merge_rows
from triscan.fusion.obstacles import ObstacleSettings, summarise_map
from triscan.fusion.sharedarrays import Layout, nbytes_of, read_views, write_arrays
from triscan.protocol import Obstacle
from triscan.protocol.geometry import transform_points

log = logging.getLogger(__name__)

Clearance = tuple[NDArray[np.float64], dict[str, NDArray]]


@dataclass(frozen=True)
class SummaryContext:
    """What a summary needs besides the map's arrays (small: it is pickled to the worker).

    Attributes
    ----------
    robot_ids : tuple of str
        Robot ids in index order.
    settings : ObstacleSettings
    floor : FloorFit
        The floor of the last summary, kept while the map did not change enough.
    corrections_version : int
        The version of the robots' corrections now.
    refit_growth, fit_voxels
        :func:`~triscan.fusion.floor.floor_of_map`'s.
    poses : (P, 3) float64 or None
        Where the robots stood (x m, y m, yaw rad in ``map``): hits on their bodies are no obstacles.
    aligned : tuple of str
        The robots placed by matching their views (:meth:`Fuser.aligned_ids`).
    drift : mapping of str to float
        Each robot's odometry drift, m (:meth:`Fuser.drift_m`).
    voxel_m : float
        The fused map's voxel edge, m (the worker's merge).
    carve_cell_m : float
        The free-space cells' edge, m (the worker's merge of the robots' cells).
    """

    robot_ids: tuple[str, ...]
    settings: ObstacleSettings
    floor: FloorFit
    corrections_version: int
    refit_growth: float
    fit_voxels: int
    poses: NDArray[np.float64] | None
    aligned: tuple[str, ...]
    drift: Mapping[str, float]
    voxel_m: float
    carve_cell_m: float


@dataclass
class SummaryResult:
    """A summary's answer.

    Attributes
    ----------
    obstacles : list of Obstacle
    grid : HeightGrid or None
        Its height grid (cells only when it comes from a worker); None when it failed.
    error : str
        Why there is no summary ('' when there is one): e.g. no floor found yet.
    floor : FloorFit
        The floor it used (the context's when it failed before one).
    hits, misses : int
        Regions its cache reused and measured.
    merged : Layout or None
        Where a worker wrote the merged map (centroids ``c``, counts ``n``, membership ``offsets`` and
        ``robot``); None for a summary made in the caller's process.
    merge_s, summary_s : float
        The merge's time (a worker's: the placing and merge of the voxels and the cells) and the rest's, s.
    """

    obstacles: list[Obstacle]
    grid: HeightGrid | None
    error: str
    floor: FloorFit
    hits: int = 0
    misses: int = 0
    merged: Layout | None = None
    merge_s: float = 0.0
    summary_s: float = 0.0


def summary_of(merged: Merged, clearance: Clearance | None, ctx: SummaryContext,
               cache: SummaryCache | None) -> SummaryResult:
    """The floor and the obstacle summary of a merged map (centroids (M, 3) m, counts (M,), membership).

    A ``ValueError`` of the floor or the segmentation (no floor yet: an empty map) gives no
    obstacles and says why in ``error``; the other steps' errors propagate.
    """
    c, n, m = merged
    t0 = time.perf_counter()
    floor = ctx.floor
    try:
        if not len(c):
            raise ValueError("no floor: the map is empty")
        floor = floor_of_map(c, n, ctx.floor, ctx.corrections_version, ctx.settings.floor, ctx.refit_growth,
                             ctx.fit_voxels)
        obstacles, grid = summarise_map(c, m, n, list(ctx.robot_ids), ctx.settings, floor.plane, ctx.poses,
                                        clearance, ctx.aligned, ctx.drift, cache=cache)
    except ValueError as exc:
        return SummaryResult([], None, str(exc), floor, summary_s=time.perf_counter() - t0)
    hits, misses = (cache.hits, cache.misses) if cache is not None else (0, 0)
    return SummaryResult(obstacles, grid, "", floor, hits, misses, summary_s=time.perf_counter() - t0)


# ----------------------------------------------------------------------------- the worker's side


#: the measurements of a summary worker's last summary (one per process)
_WORKER_CACHE = SummaryCache()


def summarise_shared(rows: Layout, out_block: str, ctx: SummaryContext, incremental: bool = True) -> SummaryResult:
    """A summary in the worker process: the map's arrays read from shared memory, the merged map written
    to ``out_block``.

    ``rows`` holds the robots' voxels as their odometry placed them (``c``, ``n``; each robot's row
    count ``lengths``, index ``robots`` and correction ``corrections``) and their free-space cells
    (``clear_keys``, ``clear_<field>``; ``clear_lengths``, ``clear_corrections``): placed here as
    :meth:`RobotTrack.placed_voxels <triscan.fusion.fuser.RobotTrack.placed_voxels>` and
    :meth:`ClearanceGrid.placed <triscan.fusion.carving.ClearanceGrid.placed>` place them, then merged.
    The grid comes back with its cells only (:meth:`HeightGrid.cells_only`).
    """
    a = read_views(rows)
    t0 = time.perf_counter()
    robot = np.repeat(a["robots"].astype(np.int32), a["lengths"])
    merged = merge_rows(_placed_rows(a["c"], a["lengths"], a["corrections"]), a["n"], robot, ctx.voxel_m)
    c, n, m = merged
    layout = write_arrays(out_block, {"c": c, "n": n, "offsets": m.offsets, "robot": m.robot})
    bounds = np.concatenate([[0], np.cumsum(a["clear_lengths"])])
    parts = [place_cells(a["clear_keys"][s:e], {k: a[f"clear_{k}"][s:e] for k in CLEARANCE_FIELDS}, ctx.carve_cell_m, T)
             for s, e, T in zip(bounds[:-1], bounds[1:], a["clear_corrections"], strict=True)]
    clearance = merge_clearance(parts, ctx.carve_cell_m)
    merge_s = time.perf_counter() - t0  # the voxels' and the cells' placing and merge
    out = summary_of(merged, clearance, ctx, _WORKER_CACHE if incremental else None)
    if out.grid is not None:
        out.grid = out.grid.cells_only()
    out.merged, out.merge_s = layout, merge_s
    return out


def _placed_rows(c: NDArray[np.float64], lengths: NDArray[np.int64],
                 corrections: NDArray[np.float64]) -> NDArray[np.float64]:
    """Each robot's rows (``lengths`` of ``c`` (N, 3) in turn) under its correction (R, 4, 4), m."""
    out = np.empty_like(c)
    start = 0
    for k, T in zip(lengths.tolist(), corrections, strict=True):
        out[start:start + k] = transform_points(T, c[start:start + k])
        start += k
    return out


def merged_bytes(rows: int) -> int:
    """Bytes a block needs for a merged map of at most ``rows`` voxels (what :func:`summarise_shared` writes)."""
    return nbytes_of({"c": (np.float64, (rows, 3)), "n": (np.uint32, (rows,)),
                      "offsets": (np.int64, (rows + 1,)), "robot": (np.int32, (rows,))})


def merged_from(arrays: Mapping[str, Any]) -> Merged:
    """The merged map from the arrays :func:`summarise_shared` wrote (copied out of the block)."""
    return (arrays["c"], arrays["n"], VoxelRobots(arrays["offsets"], arrays["robot"], check=False))
