"""Obstacle summaries that rest on evidence: what the map proves, what it bounds, what it leaves open.

The pipeline is pure array maths, one concept per module:

1. the floor (:mod:`triscan.fusion.floor`), from which every height is measured;
2. the height grid (:mod:`triscan.fusion.heightgrid`): per floor cell the hits (voxels) and the rays
   (:mod:`triscan.fusion.carving`), and the state they prove — floor, clear, raised, pit or unknown;
3. raised obstacles (:mod:`triscan.fusion.steps`), pits (:mod:`triscan.fusion.pits`) and gateways
   (:mod:`triscan.fusion.gateways`), each dimension an interval (:mod:`triscan.fusion.extent`):
   measured with an uncertainty, a bound, or unknown;
4. the crossing rules on those intervals (:mod:`triscan.fusion.rules`): a verdict only where the
   evidence decides it, else ``unknown`` with the fewest robots the evidence allows and what to
   observe, from where (:mod:`triscan.fusion.views`);
5. one record per obstacle, :class:`triscan.protocol.Obstacle` — the same for ``obstacles.json`` and
   the wire.

The safety rule: a decided verdict never needs fewer robots than any size the evidence allows, and
never says ``drive`` or ``pass`` without the evidence for it.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from triscan.fusion.crossing import CrossingSettings
from triscan.fusion.extent import Interval
from triscan.fusion.floor import FloorPlane, FloorSettings, fit_floor
from triscan.fusion.gateways import Gateway, GatewaySettings, gateways
from triscan.fusion.heightgrid import GridSettings, HeightGrid, build_grid
from triscan.fusion.incremental import SummaryCache
from triscan.fusion.membership import VoxelRobots
from triscan.fusion.pits import Pit, PitSettings, pits
from triscan.fusion.rules import Verdict, gap_verdict, gateway_verdict, step_verdict
from triscan.fusion.steps import RaisedRegion, RaisedSettings, raised_regions
from triscan.fusion.summary_kernel import on_robot_tiles
from triscan.fusion.views import ViewSettings, far_side, view_of
from triscan.protocol import Dimension, Need, Obstacle
from triscan.protocol.checks import check_points

log = logging.getLogger(__name__)

KINDS = ("obstacle", "wall", "step", "hole", "trench", "gateway")


@dataclass(frozen=True)
class ObstacleSettings:
    """How obstacles are found, measured and decided (the ``[obstacles]`` table). Lengths in metres.

    Attributes
    ----------
    crossing : CrossingSettings
        The crossing model's parameters (``[crossing]``).
    floor : FloorSettings
        The floor fit's parameters.
    voxel_m : float
        The map's voxel edge (uncertainty floor of measured sizes).
    cell_m : float
        Edge of the height grid's cells (the carving's cells).
    raised_min_m : float
        A hit this high above the floor is raised (below h_solo + a margin: a step one robot
        cannot climb must not look like floor).
    pit_min_m : float
        A hit this deep below the floor proves a pit.
    below_samples : int
        Ray samples below the floor that prove a pit in a cell.
    min_voxels : int
        Fewest voxels of a raised obstacle.
    merge_gap_m, fragment_gap_m : float
        Raised parts closer than ``merge_gap_m`` are one; within ``fragment_gap_m`` too when nothing
        is proven between them.
    flat_tol_m, bracket_m : float
        Height tolerance of a top; a ray this far above a top's highest hit brackets it.
    tight_m : float
        Bounds of a size within this of each other make it measured.
    reach_m : float
        How far beyond an end bounding evidence is looked for.
    wall_aspect, step_min_side_m : float
        Kinds: a top proven ``step_min_side_m`` wide is a step (climbed along its longer side); a
        region proven ``wall_aspect`` times longer than wide is a wall.
    trench_aspect : float
        A pit this many times longer than wide is a trench.
    pit_join_m : float
        Pit parts closer than this with no floor seen between them are one pit.
    gateway_min_m, gateway_max_m : float
        Free gaps between raised obstacles reported as gateways.
    gateway_facing_fraction, gateway_min_proven, gateway_open_fraction : float
        See :class:`triscan.fusion.gateways.GatewaySettings`.
    robot_margin_m : float
        Margin around a robot's cube within which hits are its body, not obstacles.
    view_distance_m, view_laser_height_m, view_laser_tilt_deg, view_joint_limit_deg : float
        Viewpoints of the ``needs`` (:class:`triscan.fusion.views.ViewSettings`).
    """

    crossing: CrossingSettings = field(default_factory=CrossingSettings)
    floor: FloorSettings = field(default_factory=FloorSettings)
    voxel_m: float = 0.005
    cell_m: float = 0.010
    raised_min_m: float = 0.005
    pit_min_m: float = 0.004
    below_samples: int = 2
    min_voxels: int = 8
    merge_gap_m: float = 0.015
    fragment_gap_m: float = 0.06
    flat_tol_m: float = 0.010
    bracket_m: float = 0.015
    tight_m: float = 0.025
    reach_m: float = 0.5
    wall_aspect: float = 4.0
    step_min_side_m: float = 0.150
    trench_aspect: float = 3.0
    pit_join_m: float = 0.04
    gateway_min_m: float = 0.050
    gateway_max_m: float = 0.400
    gateway_facing_fraction: float = 0.5
    gateway_min_proven: float = 0.5
    gateway_open_fraction: float = 0.5
    robot_margin_m: float = 0.025
    view_distance_m: float = 0.25
    view_laser_height_m: float = 0.070
    view_laser_tilt_deg: float = -7.0
    view_joint_limit_deg: float = 30.0

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name in ("crossing", "floor"):
                continue
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"{f.name}: expected a finite number, got {v!r}")
        for name in ("voxel_m", "cell_m", "raised_min_m", "pit_min_m", "flat_tol_m", "tight_m", "reach_m",
                     "step_min_side_m", "gateway_min_m", "gateway_max_m", "robot_margin_m", "view_distance_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected a number > 0, got {getattr(self, name)!r}")
        if self.cell_m < self.voxel_m:
            raise ValueError(f"cell_m: expected >= voxel_m ({self.voxel_m} m), got {self.cell_m!r}")
        for name in ("wall_aspect", "trench_aspect"):
            if not getattr(self, name) >= 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)!r}")
        for name in ("merge_gap_m", "fragment_gap_m", "pit_join_m", "bracket_m"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: expected >= 0, got {getattr(self, name)!r}")
        if self.min_voxels < 1 or self.below_samples < 1:
            raise ValueError("min_voxels and below_samples: expected >= 1")
        if self.gateway_min_m >= self.gateway_max_m:
            raise ValueError(f"gateway_min_m: expected < gateway_max_m ({self.gateway_max_m}), "
                             f"got {self.gateway_min_m}")

    # the parts' own settings, from the one flat table
    @property
    def grid(self) -> GridSettings:
        return GridSettings(self.cell_m, self.raised_min_m, self.pit_min_m, self.below_samples,
                            free_max_m=self.crossing.solo_step_m)

    @property
    def raised(self) -> RaisedSettings:
        return RaisedSettings(min_voxels=self.min_voxels, merge_gap_m=self.merge_gap_m,
                              fragment_gap_m=self.fragment_gap_m, flat_tol_m=self.flat_tol_m, bracket_m=self.bracket_m,
                              tight_m=self.tight_m, reach_m=self.reach_m, step_min_side_m=self.step_min_side_m,
                              wall_aspect=self.wall_aspect, voxel_m=self.voxel_m)

    @property
    def pit(self) -> PitSettings:
        return PitSettings(min_cells=1, join_m=self.pit_join_m, tight_m=self.tight_m, reach_m=self.reach_m,
                           trench_aspect=self.trench_aspect, bottom_tol_m=0.005, voxel_m=self.voxel_m,
                           agree_m=3 * self.voxel_m)

    @property
    def gateway(self) -> GatewaySettings:
        return GatewaySettings(self.gateway_min_m, self.gateway_max_m, self.gateway_facing_fraction,
                               self.gateway_min_proven, self.gateway_open_fraction, self.voxel_m, self.crossing.cube_m)

    @property
    def views(self) -> ViewSettings:
        return ViewSettings(self.view_distance_m, self.view_laser_height_m, self.view_laser_tilt_deg,
                            self.view_joint_limit_deg)


# ---------------------------------------------------------------------------- who saw what


class _Observers:
    """Which robots saw a set of voxels: the fused map's :class:`VoxelRobots`, a ``uint64`` bit
    mask (M,) or M sets of robot ids, normalised to a :class:`VoxelRobots`."""

    def __init__(self, robots: Any, robot_ids: Sequence[str], m: int) -> None:
        self.ids = list(robot_ids)
        if isinstance(robots, VoxelRobots):
            if len(robots) != m:
                raise ValueError(f"robot_mask: expected {m} voxels, got {len(robots)}")
            self.robots = robots
        elif isinstance(robots, np.ndarray) and np.issubdtype(robots.dtype, np.integer):
            if robots.shape != (m,):
                raise ValueError(f"robot_mask: expected shape ({m},), got {robots.shape}")
            self.robots = VoxelRobots.from_masks(robots)
        else:
            sets = list(robots)
            if len(sets) != m:
                raise ValueError(f"robot_mask: expected {m} robot sets, got {len(sets)}")
            self.robots = VoxelRobots.from_sets(sets, self.ids, name="robot_mask")
        self.keep = np.arange(m)

    def select(self, keep: NDArray[np.bool_]) -> None:
        """Keep only the voxels ``keep`` (M,) (the rest were robot bodies)."""
        self.keep = np.flatnonzero(keep)

    def of(self, vox: NDArray[np.int64]) -> tuple[str, ...]:
        """Sorted ids of the robots that saw voxels ``vox`` (indices after :meth:`select`)."""
        return tuple(sorted(self.ids[int(r)] for r in self.robots.union(self.keep[vox]) if r < len(self.ids)))


def _confidence(voxels: int, robots: int) -> float:
    """0..1: saturates with the voxels seen (scale 50), and counts a second robot's view."""
    return float((1.0 - math.exp(-voxels / 50.0)) * (0.6 + 0.4 * min(1.0, robots / 2.0)))


def on_robots(p: NDArray[np.float64], poses: ArrayLike, half_m: float) -> NDArray[np.bool_]:
    """Which points (M, 3) lie within ``half_m`` of a robot's centre in its own x and y.

    O(M·K): a robot's square, whatever its yaw, lies within ``√2·half_m`` of its centre, so within
    the floor tiles (edge ``half_m``) its bounding box touches; each point is tested exactly, but
    only against the K robots (at most a few) whose boxes touch its tile. Testing every point
    against every robot cost 0.7–1.1 s per summary with 100 robots on 724,000 voxels.
    """
    q = np.asarray(poses, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 3 or not np.all(np.isfinite(q)):
        raise ValueError(f"robot_poses: expected finite shape (R, 3) (x_m, y_m, yaw_rad), got {q.shape}")
    out = np.zeros(len(p), dtype=bool)
    if not len(q) or not len(p):
        return out
    tile, reach = half_m, math.sqrt(2.0) * half_m
    lo = q[:, :2].min(axis=0) - reach
    hi = q[:, :2].max(axis=0) + reach
    wide = int((hi[1] - lo[1]) / tile) + 2  # tiles per row: keys i * wide + j are unique

    # the tiles each robot's box touches (at most 4 x 4), as (tile key, robot) pairs
    steps = np.arange(4)
    first = np.floor((q[:, :2] - reach - lo) / tile).astype(np.int64)
    last = np.floor((q[:, :2] + reach - lo) / tile).astype(np.int64)
    ti = first[:, 0, None, None] + steps[None, :, None]
    tj = first[:, 1, None, None] + steps[None, None, :]
    ok = (ti <= last[:, 0, None, None]) & (tj <= last[:, 1, None, None])
    pair_key = (ti * wide + tj)[ok]
    pair_robot = np.broadcast_to(np.arange(len(q))[:, None, None], ok.shape)[ok]
    order = np.argsort(pair_key, kind="stable")
    pair_key, pair_robot = pair_key[order], pair_robot[order]
    tiles, start = np.unique(pair_key, return_index=True)
    rank = np.arange(len(pair_key)) - np.repeat(start, np.diff(np.append(start, len(pair_key))))
    slots = np.full((len(tiles), int(rank.max()) + 1), -1, dtype=np.int64)
    slots[np.searchsorted(tiles, pair_key), rank] = pair_robot
    # each point against the robots whose boxes touch its tile (compiled: one loop over the points)
    qx, qy = np.ascontiguousarray(q[:, 0]), np.ascontiguousarray(q[:, 1])
    return on_robot_tiles(np.ascontiguousarray(p, dtype=np.float64), lo, hi, tile, wide, tiles, slots, qx, qy,
                          np.cos(q[:, 2]), np.sin(q[:, 2]), half_m)


# ---------------------------------------------------------------------------- the summary


@dataclass
class _Entry:
    kind: str
    centre_ab: NDArray[np.float64]
    u: NDArray[np.float64]  # the crossing direction (floor frame)
    height: Interval
    width: Interval
    length: Interval
    verdict: Verdict
    voxels: NDArray[np.int64]
    dims: list[tuple[str, Interval]]
    views: list[Need]
    top_depth: Interval | None = None
    open_confirmed: bool | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def warm_up() -> int:
    """Load what a first summary would load on the way: Open3D, for the regions' nearest-neighbour search,
    and the compiled loops (:mod:`~triscan.fusion.summary_kernel`; about a second each, compiled the first
    time on a machine: the first summary of a new worker would pay it, and every Profile waiting on that
    summary with it). Returns 0; a summary worker runs it as it starts."""
    from triscan.fusion.align import NearestNeighbours
    from triscan.fusion.merge import merge_rows
    from triscan.fusion.summary_kernel import cell_evidence, closeness, row_extents_of, trimmed_span

    NearestNeighbours(np.zeros((1, 3))).query(np.zeros((1, 3)))
    merge_rows(np.zeros((1, 3)), np.ones(1, np.uint32), np.zeros(1, np.int32), 0.005)
    cell_evidence(np.zeros((1, 2)), np.zeros(1), np.full(2, -1.0), 1.0, 3, 9, 0.005, 0.004)
    on_robots(np.zeros((1, 3)), np.zeros((1, 3)), 0.05)
    closeness(np.zeros((1, 2)), np.zeros((1, 2)), 0.01)
    trimmed_span(np.zeros((2, 2)), 0.005)
    row_extents_of(np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1), 0.0, 0.01, 1, 0.1, 0.0)
    return 0


def summarise(*args: Any, **kwargs: Any) -> list[Obstacle]:
    """The obstacles of :func:`summarise_map` (same arguments), without the height grid."""
    return summarise_map(*args, **kwargs)[0]


#: how many standard deviations of a robot's odometry drift its hits of two stops may lie apart more than
#: they are (as the explorer's clearances grow: :func:`~triscan.fusion.exploration.plan_round`)
DRIFT_SIGMAS = 3.0


def summarise_map(
    points_map: ArrayLike,
    robot_mask: Any,
    counts: ArrayLike,
    robot_ids: Sequence[str],
    settings: ObstacleSettings | None = None,
    floor: FloorPlane | None = None,
    robot_poses: ArrayLike | None = None,
    clearance: tuple[NDArray[np.float64], dict[str, NDArray]] | None = None,
    aligned: Collection[str] = (),
    drift: Mapping[str, float] | None = None,
    cache: SummaryCache | None = None,
) -> tuple[list[Obstacle], HeightGrid]:
    """Segment the evidence map into obstacles, measure each and decide what it takes to cross.

    Parameters
    ----------
    points_map : ArrayLike
        Voxel centroids in ``map``, shape (M, 3), metres.
    robot_mask : VoxelRobots, uint64 array (M,) or M sets of robot ids
        Which robots saw each voxel (index r / bit r for ``robot_ids[r]``).
    counts : ArrayLike
        Raw points behind each voxel, shape (M,).
    robot_ids : Sequence[str]
        Robot ids in index order.
    settings : ObstacleSettings | None
    floor : FloorPlane | None
        A floor already fitted to these points; fitted here when None.
    robot_poses : ArrayLike | None
        Robot poses (R, 3): x_m, y_m, yaw_rad in ``map``. Hits on their bodies are left out.
    clearance : tuple | None
        The fused free-space evidence (:func:`triscan.fusion.carving.merge_clearance`); without
        it nothing is known free (hits alone: every verdict that needs free space is unknown).
    aligned : Collection[str]
        Ids of the robots whose corrections come from matching their views to the others'
        (:mod:`triscan.fusion.fleet_align`): a region only such robots saw spans their registration
        error, ``aligned_registration_m``, else ``registration_m`` (:class:`~triscan.fusion.steps.RaisedSettings`).
    drift : Mapping[str, float] | None
        How far each robot's odometry drifted since it was placed, by id, m (1 σ:
        :meth:`~triscan.fusion.fuser.Fuser.drift_m`). A robot that drove placed the hits of one stop
        and of another that much apart more than they are: the sides' lower ends of what it saw, and a
        gateway's width measured between two faces, lose :data:`DRIFT_SIGMAS` times the largest drift
        of the robots that saw them; the pits' upper ends and a gateway corridor's lower end the
        largest drift of all robots.
    cache : SummaryCache | None
        The measurements of the last summary's regions (:mod:`triscan.fusion.incremental`): a
        region whose inputs did not change is not measured again. The result is the same.

    Returns
    -------
    list[triscan.protocol.Obstacle]
        Ordered by x then y, ids from 1.
    HeightGrid
        The cells the summary was made from (their states give the floor occupancy grid).

    Raises
    ------
    ValueError
        On malformed input, or when no floor is found.
    """
    s = settings or ObstacleSettings()
    p = check_points(points_map, "points_map")
    m = len(p)
    cnt = np.asarray(counts, dtype=np.float64)
    if cnt.shape != (m,):
        raise ValueError(f"counts: expected shape ({m},), got {cnt.shape}")
    who = _Observers(robot_mask, robot_ids, m)
    observers_xy = np.zeros((0, 2))
    if robot_poses is not None:
        poses = np.asarray(robot_poses, dtype=np.float64)
        keep = ~on_robots(p, poses, s.crossing.cube_m / 2 + s.robot_margin_m)
        who.select(keep)
        p, cnt = np.compress(keep, p, axis=0), cnt[keep]  # compress: a boolean index of (M, 3) rows took 4x
        observers_xy = poses[:, :2] if len(poses) else observers_xy
    if len(p) == 0:
        raise ValueError("no floor: expected map points, got none")
    plane = floor if floor is not None else fit_floor(p, cnt, s.floor)
    g = build_grid(p, cnt, plane, s.grid, clearance)
    obs_ab = g.floor_ab(observers_xy) if len(observers_xy) else np.zeros((0, 2))
    if cache is not None:
        cache.begin(s.raised)
    # a region several robots saw spans their registration error too (steps._registered)
    settled = frozenset(aligned)
    drifted = {rid: DRIFT_SIGMAS * d for rid, d in (drift or {}).items() if d > 0}
    drift_all = max(drifted.values(), default=0.0)  # pits and gateways: the largest

    def moved(ids: Sequence[str]) -> float:  # the largest drift margin of the robots that saw something
        return max((drifted.get(rid, 0.0) for rid in ids), default=0.0)

    def registration(vox: NDArray[np.int64]) -> float:
        ids = who.of(vox)
        if len(ids) <= 1:
            return moved(ids)
        return moved(ids) + (s.raised.aligned_registration_m if settled.issuperset(ids) else s.raised.registration_m)

    raised = raised_regions(g, s.raised, cache, registration=registration)
    if cache is not None:
        cache.end()
    entries = [_raised_entry(g, r, s, obs_ab) for r in raised]
    # a rim's floor seen from one stop may lie inside the pit another placed
    pit_s = replace(s.pit, rim_margin_m=s.pit.rim_margin_m + drift_all) if drift_all else s.pit
    entries += [_pit_entry(g, pit, s, obs_ab) for pit in pits(g, pit_s)]
    # every pair within gateway_max_m, seen between or not (issue 10): a narrow one is impassable
    # without more evidence (two parts of one object whose top nobody saw get one too, and it sends
    # no robot through a solid), a wide one unknown with the floor in the gap to look at
    gw_s = replace(s.gateway, drift_m=drift_all) if drift_all else s.gateway

    def face_drift(i: int, j: int) -> float:  # a width between two faces: the drift of who saw them
        return moved(who.of(np.concatenate([raised[i].voxels, raised[j].voxels])))

    entries += [_gateway_entry(g, gw, raised, s, obs_ab) for gw in gateways(g, raised, gw_s, face_drift)]
    return _records(g, entries, who, cnt), g


def _raised_entry(g: HeightGrid, r: RaisedRegion, s: ObstacleSettings, obs_ab: NDArray[np.float64]) -> _Entry:
    v = step_verdict(r.height, r.top_depth, s.crossing)
    views = []
    top = r.height.headline
    if "top_depth" in v.undecided:
        # look along the axis the evidence leaves most open (a face seen from one side: into it)
        open_u, open_v = r.width.hi - r.width.lo, r.length.hi - r.length.lo
        axis, extent = (r.rect.u, r.width.lo) if open_u >= open_v else (r.rect.v, r.length.lo)
        side = far_side(r.centre, axis, obs_ab)
        half = extent / 2
        target = r.centre + side * axis * half
        views.append(view_of(g, "top depth", target, -side * axis, top, s.views))
    if "height" in v.undecided:
        toward = r.centre - obs_ab.mean(axis=0) if len(obs_ab) else r.rect.u
        toward = toward / max(float(np.linalg.norm(toward)), 1e-12)
        views.append(view_of(g, "top height", r.centre, toward, top, s.views))
    dims = [("height", r.height), ("width", r.width), ("length", r.length), ("top_depth", r.top_depth)]
    return _Entry(r.kind, r.centre, r.rect.u, r.height, r.width, r.length, v, r.voxels, dims, views,
                  top_depth=r.top_depth)


def _pit_entry(g: HeightGrid, pit: Pit, s: ObstacleSettings, obs_ab: NDArray[np.float64]) -> _Entry:
    v = gap_verdict(pit.width, s.crossing)
    views = []
    if v.verdict == "unknown":
        side = far_side(pit.centre, pit.u, obs_ab)
        target = pit.centre + side * pit.u * (pit.width.lo / 2)
        views.append(view_of(g, "far edge", target, -side * pit.u, 0.0, s.views))
    dims = [("depth", pit.depth), ("width", pit.width), ("length", pit.length)]
    return _Entry(pit.kind, pit.centre, pit.u, pit.depth, pit.width, pit.length, v, pit.voxels, dims, views)


def _gateway_entry(g: HeightGrid, gw: Gateway, raised: list[RaisedRegion], s: ObstacleSettings,
                   obs_ab: NDArray[np.float64]) -> _Entry:
    v = gateway_verdict(gw.width, gw.open_confirmed, s.crossing)
    views = []
    t = np.array([-gw.d[1], gw.d[0]])
    if v.verdict == "unknown":
        side = far_side(gw.centre, t, obs_ab)
        views.append(view_of(g, "floor in the gap", gw.centre, side * t, 0.0, s.views))
    a, b = raised[gw.a], raised[gw.b]
    lo = min(a.height.lo, b.height.lo)
    height = Interval.bound(lo) if not (a.height.measured and b.height.measured) else (
        a.height if a.height.value <= b.height.value else b.height)
    length = Interval.bound(gw.length_m)
    dims = [("width", gw.width), ("length", length), ("height", height)]
    return _Entry("gateway", gw.centre, gw.d, height, gw.width, length, v,
                  np.concatenate([a.voxels, b.voxels]), dims, views, open_confirmed=gw.open_confirmed,
                  extra={"proven_rows": gw.proven_rows, "rows": gw.rows})


def _records(g: HeightGrid, entries: list[_Entry], who: _Observers, cnt: NDArray[np.float64]) -> list[Obstacle]:
    rows = []
    for e in entries:
        xy = g.map_xy(e.centre_ab[None, :])[0]
        rows.append((float(xy[0]), float(xy[1]), e))
    rows.sort(key=lambda r: (round(r[0], 4), round(r[1], 4), r[2].kind))
    out = []
    for k, (x, y, e) in enumerate(rows, start=1):
        robots = who.of(e.voxels)
        c = e.verdict.crossing
        pit = e.kind in ("hole", "trench")
        raised = e.kind in ("obstacle", "wall", "step")
        extra = {"bounds_mm": {name: iv.bounds_mm() for name, iv in e.dims}, **e.extra}
        try:
            out.append(Obstacle(
                id=k, kind=e.kind, x_m=round(x, 4), y_m=round(y, 4),
                height_mm=round(1e3 * e.height.headline, 1), width_mm=round(1e3 * e.width.headline, 1),
                length_mm=round(1e3 * e.length.headline, 1), robots_needed=e.verdict.robots_needed,
                feasible=e.verdict.feasible, rule=e.verdict.rule,
                bridge_robots=c.bridge_robots if pit else None,
                top_depth_known=(e.top_depth is not None and "top_depth" not in e.verdict.undecided) if raised
                else None,
                observed_by=robots, points=int(cnt[e.voxels].sum()) if len(e.voxels) else 0,
                confidence=round(_confidence(len(e.voxels), len(robots)), 3), verdict=e.verdict.verdict,
                robots_needed_min=e.verdict.robots_needed_min,
                heading_deg=round(math.degrees(g.direction_map(e.u)), 1), voxels=len(e.voxels),
                top_depth_mm=None if e.top_depth is None else round(1e3 * e.top_depth.headline, 1),
                organism_width=c.organism_width if e.kind == "gateway" else None,
                open_confirmed=e.open_confirmed,
                dimensions=tuple(Dimension(**iv.to_dimension(name)) for name, iv in e.dims),
                needs=tuple(e.views),
                extra=extra,
            ))
        except ValueError as exc:  # a record the protocol refuses: say which, keep the others
            log.error("summary entry %d (%s at %.3f, %.3f m) dropped: %s", k, e.kind, x, y, exc)
    log.debug("summarise: %d obstacles", len(out))
    return out


__all__ = ["KINDS", "ObstacleSettings", "on_robots", "summarise", "summarise_map"]


def need_text(o: Obstacle) -> str:
    """How many robots ``o`` takes, in words: ``2 robots``, ``>=2 robots`` (a bound while unknown), or ``-``."""
    if o.robots_needed is not None:
        return f"{o.robots_needed} robot{'s' if o.robots_needed != 1 else ''}"
    if o.robots_needed_min:
        return f">={o.robots_needed_min} robots"
    return "-"


def obstacle_label(o: Obstacle) -> str:
    """The label of an obstacle's box: ``#3 obstacle 60 mm: climb, 2 robots`` (depth for holes and trenches)."""
    return f"#{o.id} {o.kind} {o.height_mm:.0f} mm: {o.verdict}, {need_text(o)}"
