"""One round of going to look: which robot drives where over what the map proved drivable, to see what.

The planner's parts (:mod:`triscan.fusion.planner`: drivable ground, clearance, ways, the frontier
step, who goes where) work on arrays; this module puts them together over a
:class:`~triscan.fusion.fuser.Fuser`'s map for a whole round, the same for every caller: the
in-process exploration of the benchmark (:mod:`triscan.tools.explore`, where the simulator moves
the robots) and the fusion service's explorer (:mod:`triscan.fusion.explorer`, where the robots
drive themselves on ``cmd/goto``). How a move is carried out is the caller's: :func:`plan_round`
hands each robot's move to a ``drive`` callback, one robot after the other, and the next robot
plans around where the callback says the last one ended (a bump ends a move early).

The assumption that lets a robot with only a rear scanner move at all: the ground it was placed on,
and a strip ``blind_m`` behind its rear face its camera cannot see, are taken as drivable
(:func:`placed_ground`) except where the light showed something raised, a pit, or near a pit light
that crossed low without finding the floor (its mouth), and two cells round that
([explore.md](../docs/explore.md)).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from triscan.fusion.columns import col_max, col_min
from triscan.fusion.heightgrid import CellState
from triscan.fusion.planner import (
    Move,
    PlannerSettings,
    Target,
    assign,
    clearance,
    distance_field,
    drivable,
    footprint_mask,
    geodesic,
    path_to,
    step_towards,
    way_on,
)


@dataclass(frozen=True)
class ExploreSettings:
    """How the fleet explores. Lengths in metres, angles in radians unless named.

    Attributes
    ----------
    rounds : int
        Rounds of plan, drive and sweep after the first sweep.
    speed_m_s : float
        Driving speed (time to decide counts it).
    drift_m_per_m, drift_rad_per_m : float
        σ of the odometry error's random walk per metre driven (the simulated motion's).
    start_sigma_m, start_sigma_rad : float
        σ of the error each robot reports from the start; clearances grow by 3 σ of what the
        robots report beyond it.
    blind_m, blind_side_m : float
        The strip behind a robot's rear face taken as drivable at the start, and how far it
        reaches past the robot's sides.
    joint_step_deg : float
        Step of a stop's sweep over the need's joint range.
    full_joint_deg : (float, float)
        The joint range of a sweep after a step towards a viewpoint (the whole range, degrees).
    sweep_s_per_profile : float
        Time per Profile of a sweep (the agent's pair timing), s.
    body_m : float
        Radius of a robot's body (the cube's half-diagonal): other robots' footprints in a plan,
        and the truth's fall and bump check.
    candidates : int
        The undecided obstacles nearest a robot it tries, nearest first.
    looks : int
        Sweeps from an obstacle's own viewpoints after which, still undecided, it is left.
    progress_m : float
        How much nearer its viewpoint a step towards it must bring a robot.
    planner : PlannerSettings
    """

    rounds: int = 30
    speed_m_s: float = 0.020
    drift_m_per_m: float = 0.01
    drift_rad_per_m: float = math.radians(1.0)
    start_sigma_m: float = 0.004
    start_sigma_rad: float = math.radians(0.4)
    blind_m: float = 0.17
    blind_side_m: float = 0.04
    joint_step_deg: float = 1.0
    full_joint_deg: tuple[float, float] = (-30.0, 30.0)
    sweep_s_per_profile: float = 1.0 / 15.0
    body_m: float = 0.0707
    candidates: int = 3
    looks: int = 2
    progress_m: float = 0.03
    planner: PlannerSettings = field(default_factory=PlannerSettings)


@dataclass
class ExploreState:
    """What an exploration remembers between rounds.

    Attributes
    ----------
    placed : ndarray, shape (K, 2)
        Map points (m) of the ground the robots were placed on (:func:`placed_ground`).
    stuck : set of str
        Robots that fell or bumped: they move no more.
    looked : dict
        Sweeps from an obstacle's own viewpoints, by its id.
    turns : dict
        The headings (of 16) each robot turned to on the spot, by where it stood (map, to the cm).
    """

    placed: NDArray[np.float64]
    stuck: set[str] = field(default_factory=set)
    looked: dict[int, int] = field(default_factory=dict)
    turns: dict[str, set[tuple[tuple[int, int], int]]] = field(default_factory=dict)


@dataclass(frozen=True)
class Drive:
    """One robot's move of a round, in ``map``: the path (P, 2) m as the map places it, the heading
    to face at its end (its rear scanner looking at what it goes to see), the joint range to sweep
    there (degrees), the obstacle and what of it, and the path's length (m)."""

    robot_id: str
    obstacle_id: int
    what: str
    path_xy: NDArray[np.float64]
    yaw_rad: float
    joint_deg: tuple[float, float]
    length_m: float


#: ``drive(robot_index, move)``: carry out a planned move; returns what was driven (the path cut where
#: a bump ended it), or None when the robot did not move
DriveFn = Callable[[int, Drive], Drive | None]


def unknown_count(obstacles: list[Any]) -> int:
    """How many summary entries are ``unknown``."""
    return sum(1 for o in obstacles if o.verdict == "unknown")


def targets_of(g: Any, obstacles: list[Any]) -> list[Target]:
    """The viewpoints of the undecided obstacles' ``needs``, on the height grid ``g``'s cells."""
    out = []
    for o in obstacles:
        if o.verdict != "unknown":
            continue
        for n in o.needs:
            ab = g.floor_ab(np.array([[n.x_m, n.y_m]]))
            i, j = (int(v) for v in g.cells_of(ab)[0])
            out.append(Target(int(o.id), n.what, (i, j), float(n.yaw_rad), (float(n.joint_lo_deg),
                                                                           float(n.joint_hi_deg))))
    return out


@dataclass(frozen=True)
class PlanGrid:
    """The height grid's lattice over a wider window: cells offset by ``lo`` (2,), ``shape`` cells."""

    g: Any
    lo: NDArray[np.int64]
    shape: tuple[int, int]

    @property
    def cell_m(self) -> float:
        return float(self.g.cell_m)

    def floor_ab(self, xy: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.asarray(self.g.floor_ab(xy))

    def cells_of(self, ab: NDArray[np.float64]) -> NDArray[np.int64]:
        return np.asarray(self.g.cells_of(ab)) - self.lo

    def inside(self, ij: NDArray[np.int64]) -> NDArray[np.bool_]:
        return np.all((ij >= 0) & (ij < np.array(self.shape)), axis=1)

    def map_xy(self, cells: NDArray[np.int64]) -> NDArray[np.float64]:
        """Map xy (P, 2) m of this window's cells (P, 2)."""
        return np.asarray(self.g.map_xy(self.g.centres(np.asarray(cells) + self.lo)))


def placed_ground(pose: tuple[float, float, float], s: ExploreSettings, step_m: float = 0.005
                  ) -> NDArray[np.float64]:
    """Points (K, 2), map m, of the ground a robot was placed on at ``pose`` (x, y, yaw in map) and the
    blind strip behind it (module docstring), ``step_m`` apart."""
    x, y, yaw = pose
    c, si = math.cos(yaw), math.sin(yaw)
    half, side = 0.05, 0.05 + s.blind_side_m
    bx, by = np.meshgrid(np.arange(-half - s.blind_m, half + 1e-9, step_m), np.arange(-side, side + 1e-9, step_m))
    bx, by = bx.ravel(), by.ravel()
    return np.stack([x + c * bx - si * by, y + si * bx + c * by], axis=1)


def _placed_cells(g: PlanGrid, placed: NDArray[np.float64], doubt: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """The cells of the ground the robots were placed on (``placed`` (K, 2) map m) but where the light
    showed anything but floor (``doubt``: raised, a pit, or crossed low near a pit, as its mouth is)."""
    cells = g.cells_of(g.floor_ab(placed))
    m = np.zeros(g.shape, dtype=bool)
    ok = g.inside(cells)
    m[cells[ok, 0], cells[ok, 1]] = True
    return m & ~doubt


def _standing(g: PlanGrid, placed: NDArray[np.bool_], centre_xy: NDArray[np.float64], s: ExploreSettings
              ) -> NDArray[np.bool_]:
    """``placed`` (:func:`_placed_cells`) and, around the robot's centre (2,) now, the ground under its
    body (it stands there, free to turn)."""
    centre = g.cells_of(g.floor_ab(centre_xy[None, :]))
    return placed | footprint_mask(g.shape, centre, (s.planner.turn_clearance_m + g.cell_m) / g.cell_m)


def _choose(k: int, start: tuple[int, int], dist: NDArray[np.float64], prev: NDArray[np.int64],
            stop: NDArray[np.bool_], ground: NDArray[np.bool_], hopeful: NDArray[np.bool_], targets: list[Target],
            plan: PlanGrid, s: ExploreSettings, turned: set[tuple[tuple[int, int], int]]) -> Move | None:
    """Robot ``k``'s move this round: to the nearest undecided obstacle's viewpoint it can reach, or
    else one step towards it (the frontier nearest it by a way that might be drivable, its scanner
    turned along that way, a full sweep)."""
    g = plan.g
    order = sorted(targets, key=lambda t: math.hypot(t.cell[0] - start[0], t.cell[1] - start[1]))
    for t in order[:s.candidates]:
        got = assign([(dist, prev, stop)], [t], g.cell_m, s.planner)
        if got:
            return Move(k, got[0].target, got[0].path, got[0].length_m)
        to_goal = geodesic(hopeful, t.cell)
        step = step_towards(dist, stop, start, to_goal, ground, g.cell_m, s.progress_m)
        if step is None:
            # nothing nearer in reach: turn on the spot to look along the way on, once per place and heading
            way = way_on(to_goal, start, g.cell_m) if stop[start] else None
            if way is None:
                continue
            heading = round(math.degrees(math.atan2(way[1], way[0])) / 22.5) % 16
            xy = plan.map_xy(np.array([start]))[0]
            place = (round(float(xy[0]) * 100), round(float(xy[1]) * 100))  # the cell in map, not in this plan
            if (place, heading) in turned:
                continue
            turned.add((place, heading))
            at = start
        else:
            at, way = step
        here, there = plan.map_xy(np.array([at, (at[0] + way[0] * 10, at[1] + way[1] * 10)]))
        look = math.atan2(float(there[1] - here[1]), float(there[0] - here[0]))
        yaw = math.atan2(math.sin(look + math.pi), math.cos(look + math.pi))  # the rear scanner looks that way
        return Move(k, Target(t.obstacle_id, f"way to {t.what}", at, yaw, s.full_joint_deg),
                    path_to(prev, stop.shape, at), float(dist[at]) * g.cell_m)
    return None


def plan_round(f: Any, state: ExploreState, s: ExploreSettings, drive: DriveFn,
               obstacles: list[Any] | None = None) -> list[Drive]:
    """Plan one round over the fusion's map and hand each robot's move to ``drive``, one after the other.

    Parameters
    ----------
    f : Fuser
        The fusion core: its height grid (:meth:`~triscan.fusion.fuser.Fuser.grid`), the robots'
        poses in ``map`` and the pose covariance they last reported.
    state : ExploreState
        What the exploration remembers (updated here: what was looked at, turns, robots that
        ``drive`` reports stuck are the caller's to add).
    s : ExploreSettings
    drive : DriveFn
        Carries out a move; returns what was driven (a bump cuts the path), or None (not moved).
        Robots planned after it plan around where it ended.
    obstacles : list of Obstacle, optional
        The summary to plan from (``f.obstacles()`` when None).

    Returns
    -------
    list of Drive
        What was driven this round (empty: nothing undecided is in reach of any robot).
    """
    obstacles = f.obstacles() if obstacles is None else obstacles
    g = f.grid()
    if g is None:
        return []
    targets = targets_of(g, obstacles)
    if not targets:
        return []
    poses, ids = f.robot_poses()
    # the map is as uncertain as the least sure robot that made it: each clearance grows by 3 σ of the
    # position error the robots report (it grows as they drive), beyond the start's
    sigmas = [math.sqrt(float(tr.last_pose_cov[0, 0])) for tr in f.robots.values() if tr.last_pose_cov is not None]
    extra = 3.0 * max(0.0, max(sigmas, default=0.0) - s.start_sigma_m)
    ps = dataclasses.replace(s.planner, drive_clearance_m=s.planner.drive_clearance_m + extra,
                             turn_clearance_m=s.planner.turn_clearance_m + extra,
                             mouth_m=s.planner.mouth_m + extra)
    # the plan's grid: the height grid's cells, widened to hold every robot (unknown ground there)
    rc = g.cells_of(g.floor_ab(poses[:, :2]))
    tc = np.array([t.cell for t in targets], dtype=np.int64).reshape(-1, 2)
    every = np.vstack([rc, tc])  # the robots, and the viewpoints they may be sent to
    pad = math.ceil((s.planner.turn_clearance_m + s.blind_m + 0.1) / g.cell_m)
    lo = np.minimum(col_min(every) - pad, 0)
    hi = np.maximum(col_max(every) + pad + 1, g.shape)
    free = np.zeros(tuple(int(v) for v in hi - lo), dtype=bool)
    window = (slice(-lo[0], -lo[0] + g.shape[0]), slice(-lo[1], -lo[1] + g.shape[1]))
    free[window] = drivable(g.state == CellState.FLOOR, g.state == CellState.CLEAR,
                            g.mask(CellState.RAISED, CellState.PIT), g.cell_m, ps,
                            pit=g.state == CellState.PIT)
    plan = PlanGrid(g, lo, (int(free.shape[0]), int(free.shape[1])))
    # where a way might lead: nothing seen stands within a robot's half-width of it
    seen = np.zeros(free.shape, dtype=np.uint8)
    seen[window] = g.mask(CellState.RAISED, CellState.PIT)
    # the light showed something there: raised, or a pit (and two cells round it), or it crossed low
    # near a pit without finding the floor over more than a gap between floor lines (its mouth)
    pit = np.zeros(free.shape, dtype=np.uint8)
    pit[window] = g.mask(CellState.PIT)
    mouth = np.zeros(free.shape, dtype=bool)
    mouth[window] = g.mask(CellState.CLEAR)
    mouth &= ~free & (cv2.dilate(pit, np.ones((13, 13), np.uint8)) > 0)
    doubt = cv2.dilate(((seen > 0) | mouth).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    placed_now = _placed_cells(plan, state.placed, doubt)
    hopeful = clearance(seen == 0, np.zeros(free.shape, dtype=bool), g.cell_m) > s.planner.drive_clearance_m
    cells = rc - lo
    targets = [dataclasses.replace(t, cell=(t.cell[0] - int(lo[0]), t.cell[1] - int(lo[1]))) for t in targets]
    radius_cells = (s.body_m + s.planner.robot_gap_m) / g.cell_m
    taken: set[int] = set()
    done: list[Drive] = []
    for k, rid in enumerate(ids):  # one robot after the other: each plans around where the others are now
        if rid in state.stuck:
            continue
        others = footprint_mask(free.shape, np.delete(cells, k, axis=0), radius_cells)
        room = clearance(free | _standing(plan, placed_now, poses[k, :2], s), others, g.cell_m)
        ok = room > ps.drive_clearance_m
        start = (int(cells[k, 0]), int(cells[k, 1]))
        ok[start] = True  # where it stands
        dist, prev = distance_field(ok, start, s.planner.max_path_m / g.cell_m)
        # it may turn where it stands, and drive off over the ground under it; but a place to stop and
        # turn needs the ground round it proven, not the disc round where it stands now: with that disc,
        # each stop a few millimetres on from the last was room enough, and a robot crept 10 mm a round
        # towards ground nobody saw until it fell into a hole there (explored arena 33, round 6)
        stop = clearance(free | placed_now, others, g.cell_m) > ps.turn_clearance_m
        stop[start] = bool(room[start] > ps.turn_clearance_m)
        open_targets = [t for t in targets
                        if t.obstacle_id not in taken and state.looked.get(t.obstacle_id, 0) < s.looks]
        mv = _choose(k, start, dist, prev, stop, free, hopeful & ~others, open_targets, plan, s,
                     state.turns.setdefault(rid, set()))
        if mv is None:
            continue
        if not mv.target.what.startswith("way to "):
            state.looked[mv.target.obstacle_id] = state.looked.get(mv.target.obstacle_id, 0) + 1
        taken.add(mv.target.obstacle_id)
        path_xy = plan.map_xy(mv.path)  # the path as the map places it
        driven = drive(k, Drive(rid, mv.target.obstacle_id, mv.target.what, path_xy, mv.target.yaw_rad,
                                mv.target.joint_deg, mv.length_m))
        if driven is None:
            continue
        end = plan.cells_of(plan.floor_ab(driven.path_xy[-1:]))[0]
        cells[k] = end
        poses[k] = (driven.path_xy[-1, 0], driven.path_xy[-1, 1], driven.yaw_rad)
        done.append(driven)
    return done
