"""Going to look: which robot should stand where next, and the way there, from the map alone.

Every obstacle whose verdict is still ``unknown`` lists its ``needs``: a viewpoint from which a robot's
rear scanner would see what is missing (:mod:`triscan.fusion.views`). The planner turns them into
moves:

- **where a robot may drive** (:func:`drivable`, :func:`clearance`): only over floor the map saw
  and, in gaps between floor lines narrower than ``drive_gap_m``, cells light crossed low (nothing
  stands there, and a hole there is one a robot drives across), never beside anything raised or a
  pit, never over ground nobody saw — and the ground the robots stand on now; its
  centre keeps ``drive_clearance_m`` (half its width and a cell) from every other cell while it
  drives, ``turn_clearance_m`` (its half-diagonal) where it turns, so the body never covers unknown
  ground that might be a hole, nor anything seen, nor another robot;
- **the way** (:func:`distance_field`, :func:`path_to`): the shortest 8-connected path over those
  cells (Dijkstra from each robot: one field serves every viewpoint);
- **where to stand**: a viewpoint that is not passable is moved to the nearest passable cell within
  ``snap_m`` (the target is then seen from a little nearer or farther), else it is out of reach;
- **who goes** (:func:`assign`): greedily, the pair of robot and undecided obstacle with the
  shortest way first (information per metre, as next-best-view planners weigh it: each undecided
  obstacle is worth the same), each robot and each obstacle once per round;
- **a viewpoint out of reach** (:func:`step_towards`): the robot stops at the frontier of the ground
  proven drivable nearest the viewpoint by a way that might be drivable (:func:`geodesic`: nothing
  seen stands on it), its scanner turned along that way, and sweeps: the next round
  has more ground (a receding horizon, as nbvplanner's: a rear scanner sees 60–270 mm behind it, so
  a robot advances by about that much per sweep); a robot with no nearer cell in reach turns on the
  spot to look along the way on (:func:`way_on`) and sweeps, once per place and heading.

Pure: arrays in, arrays out; the caller moves the robots (the simulator, or ``cmd/goto``).
Lengths in metres, cells ``(i, j)`` of the height grid (floor frame).
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class PlannerSettings:
    """Lengths in metres.

    Attributes
    ----------
    drive_clearance_m : float
        How far a driving robot's centre keeps from the centres of cells not proven drivable: half
        its 100 mm width, half a cell (a cell's edge lies that much nearer than its centre) and a
        cell (a rim's floor cell holds part of the pit's mouth; the registration error between robots).
    turn_clearance_m : float
        The same where it turns on the spot (its goal): the cube's half-diagonal, 71 mm, and the same
        margins.
    robot_gap_m : float
        How far its body keeps from another robot's.
    snap_m : float
        How far from a need's viewpoint a robot may stand instead.
    max_path_m : float
        The longest way considered.
    drive_gap_m : float
        The widest gap between floor seen that a robot drives over (:func:`drivable`; under
        L/2 − δ = 40 mm, the widest gap one robot crosses).
    mouth_m : float
        Nothing is driven on this close to a cell proven pit (its mouth and rim, :func:`drivable`).
    """

    drive_clearance_m: float = 0.065
    turn_clearance_m: float = 0.086
    robot_gap_m: float = 0.03
    snap_m: float = 0.08
    max_path_m: float = 3.0
    drive_gap_m: float = 0.020
    mouth_m: float = 0.060


@dataclass(frozen=True)
class Target:
    """One undecided obstacle's viewpoint: its obstacle id, what it would show, the pose (floor-frame
    cell and heading, rad, in ``map``) and the joint range (deg)."""

    obstacle_id: int
    what: str
    cell: tuple[int, int]
    yaw_rad: float
    joint_deg: tuple[float, float]


@dataclass(frozen=True)
class Move:
    """A robot sent to a target: its index, the target, the path's cells (P, 2) and its length (m)."""

    robot: int
    target: Target
    path: NDArray[np.int64]
    length_m: float


def footprint_mask(shape: tuple[int, int], centres: NDArray[np.int64], radius_cells: float) -> NDArray[np.bool_]:
    """Cells (nx, ny) within ``radius_cells`` of any of the cells ``centres`` (K, 2)."""
    m = np.zeros(shape, dtype=np.uint8)
    r = max(1, math.ceil(radius_cells))
    for i, j in np.asarray(centres, dtype=np.int64).reshape(-1, 2):
        cv2.circle(m, (int(j), int(i)), r, 1, thickness=-1)
    return m > 0


def drivable(floor: NDArray[np.bool_], clear: NDArray[np.bool_], occupied: NDArray[np.bool_], cell_m: float,
             s: PlannerSettings, pit: NDArray[np.bool_] | None = None) -> NDArray[np.bool_]:
    """Ground (nx, ny) a robot may drive on: floor seen, and cells light crossed low without finding
    the floor (``clear``) in gaps between floor seen narrower than ``drive_gap_m`` — a hole that
    fits in such a gap is one a robot drives across (the crossing model's L/2 − δ); never a cell
    nobody saw, nor one beside a cell proven occupied (raised), nor one within ``mouth_m`` of a pit
    cell: where light went under the floor, the floor seen beside it may be the rim, registered a
    cell or two into the pit (robots fell there in arenas of two and four robots, ``triscan-bench
    explore --robots``), and the pit's near part is seen only as light crossing low.

    The rear scanner sees the floor as lines, 10–20 mm apart far from the robot, with cells only
    crossed by light between them; a closing (dilate, then erode) by the gap joins them. Unknown
    cells are never joined: a closing fills the corner of the floor seen round an object's corner,
    and there the object stands. Nor are cells within ``mouth_m`` of a ``pit`` cell: light crosses a
    pit's mouth low without finding the floor, and floor registered a few millimetres into it (a
    robot's stops after it drove) makes gaps there look narrow.
    """
    k = max(1, int(s.drive_gap_m / (2 * cell_m)))  # a closing by k cells fills gaps up to 2k cells wide
    kernel = np.ones((2 * k + 1, 2 * k + 1), np.uint8)
    closed = cv2.erode(cv2.dilate(floor.astype(np.uint8), kernel), kernel) > 0
    near = cv2.dilate(occupied.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    if pit is not None and pit.any():
        r = max(1, round(s.mouth_m / cell_m))
        mouth = cv2.dilate(pit.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)) > 0
        closed &= ~mouth
        near |= mouth
    return (floor | (closed & clear)) & ~near


def clearance(ground: NDArray[np.bool_], others: NDArray[np.bool_], cell_m: float) -> NDArray[np.float64]:
    """Distance (nx, ny) m from each cell to the nearest cell a robot may not cover: not ``ground``
    (drivable, or where this robot stands now), or under another robot (``others``). Outside the
    grid counts as not ground."""
    ok = ground & ~others
    pad = np.pad(ok.astype(np.uint8), 1)
    return cv2.distanceTransform(pad, cv2.DIST_L2, 5)[1:-1, 1:-1].astype(np.float64) * cell_m


_STEPS = ((1, 0, 1.0), (-1, 0, 1.0), (0, 1, 1.0), (0, -1, 1.0),
          (1, 1, math.sqrt(2)), (1, -1, math.sqrt(2)), (-1, 1, math.sqrt(2)), (-1, -1, math.sqrt(2)))


def distance_field(ok: NDArray[np.bool_], start: tuple[int, int], max_cells: float = math.inf
                   ) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Dijkstra over the ``ok`` cells (nx, ny) from ``start``: the way's length in cells to every cell
    (inf where unreachable) and each cell's predecessor (flat index, -1 for none)."""
    nx, ny = ok.shape
    dist = np.full(ok.shape, np.inf)
    prev = np.full(ok.size, -1, dtype=np.int64)
    si, sj = start
    if not (0 <= si < nx and 0 <= sj < ny) or not ok[si, sj]:
        return dist, prev
    dist[si, sj] = 0.0
    heap = [(0.0, si, sj)]
    while heap:
        d, i, j = heapq.heappop(heap)
        if d > dist[i, j] or d > max_cells:
            continue
        for di, dj, c in _STEPS:
            a, b = i + di, j + dj
            if 0 <= a < nx and 0 <= b < ny and ok[a, b]:
                nd = d + c
                if nd < dist[a, b]:
                    dist[a, b] = nd
                    prev[a * ny + b] = i * ny + j
                    heapq.heappush(heap, (nd, a, b))
    return dist, prev


def path_to(prev: NDArray[np.int64], shape: tuple[int, int], goal: tuple[int, int]) -> NDArray[np.int64]:
    """The cells (P, 2) from the field's start to ``goal``, following :func:`distance_field`'s predecessors."""
    ny = shape[1]
    k = goal[0] * ny + goal[1]
    out = [k]
    while prev[k] >= 0:
        k = int(prev[k])
        out.append(k)
    cells = np.array(out[::-1], dtype=np.int64)
    return np.stack([cells // ny, cells % ny], axis=1)


def snap(ok: NDArray[np.bool_], cell: tuple[int, int], radius_cells: float) -> tuple[int, int] | None:
    """The passable cell nearest ``cell`` within ``radius_cells``, or None."""
    i, j = cell
    r = math.ceil(radius_cells)
    i0, i1 = max(0, i - r), min(ok.shape[0], i + r + 1)
    j0, j1 = max(0, j - r), min(ok.shape[1], j + r + 1)
    if i0 >= i1 or j0 >= j1:
        return None
    ii, jj = np.nonzero(ok[i0:i1, j0:j1])
    if not len(ii):
        return None
    d2 = (ii + i0 - i) ** 2 + (jj + j0 - j) ** 2
    k = int(np.argmin(d2))
    if d2[k] > radius_cells ** 2:
        return None
    return int(ii[k] + i0), int(jj[k] + j0)


def geodesic(hopeful: NDArray[np.bool_], goal: tuple[int, int], max_cells: int = 10_000) -> NDArray[np.float64]:
    """Steps (nx, ny) from each cell to ``goal`` over the ``hopeful`` cells, 8-connected (inf where
    none leads there): a wavefront of dilations, one ring per step."""
    dist = np.full(hopeful.shape, np.inf)
    if not (0 <= goal[0] < hopeful.shape[0] and 0 <= goal[1] < hopeful.shape[1]):
        return dist
    front = np.zeros(hopeful.shape, dtype=np.uint8)
    front[goal] = 1
    seen = front.astype(bool)
    dist[goal] = 0.0
    kernel = np.ones((3, 3), np.uint8)
    for k in range(1, max_cells):
        grown = (cv2.dilate(front, kernel) > 0) & hopeful & ~seen
        if not grown.any():
            break
        dist[grown] = k
        seen |= grown
        front = grown.astype(np.uint8)
    return dist


#: directions tried for the way on from a stop
_WAYS = np.stack([np.cos(np.linspace(0, 2 * math.pi, 16, endpoint=False)),
                  np.sin(np.linspace(0, 2 * math.pi, 16, endpoint=False))], axis=1)


def step_towards(dist: NDArray[np.float64], stop: NDArray[np.bool_], start: tuple[int, int],
                 to_goal: NDArray[np.float64], ground: NDArray[np.bool_], cell_m: float, progress_m: float = 0.03,
                 ahead_m: tuple[float, float] = (0.06, 0.12)) -> tuple[tuple[int, int], NDArray[np.float64]] | None:
    """Where to stop next on the way to a goal out of reach, and the way on from there (unit (2,), cells).

    ``to_goal`` is the :func:`geodesic` distance to the goal over the cells that might be drivable
    (nothing seen stands there); the stop is the reachable cell (finite ``dist``, in ``stop``)
    nearest the goal by it — the frontier of the ground proven drivable, from which the next sweep
    sees farther — at least ``progress_m`` nearer than ``start``. The way on is the direction, of
    16, in which ``to_goal`` falls fastest ``ahead_m[1]`` out; a stop counts only when the ground that
    way, ``ahead_m`` from its centre (its rear face is 50 mm from it), is drivable already: a rear
    scanner never sees the strip just behind itself, so a robot that stopped at the very edge of what
    it saw could not move on after its next sweep. None when no cell gets nearer.
    """
    ok = stop & np.isfinite(dist) & np.isfinite(to_goal)
    here = to_goal[start] if np.isfinite(to_goal[start]) else np.inf
    ok &= to_goal < here - progress_m / cell_m
    if not ok.any():
        return None
    ci, cj = np.nonzero(ok)
    nx, ny = ground.shape

    def at(d_cells: float, way: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_]]:
        pi = np.round(ci + way[0] * d_cells).astype(np.int64)
        pj = np.round(cj + way[1] * d_cells).astype(np.int64)
        inside = (pi >= 0) & (pi < nx) & (pj >= 0) & (pj < ny)
        return np.clip(pi, 0, nx - 1), np.clip(pj, 0, ny - 1), inside

    far = ahead_m[1] / cell_m
    best = np.full(len(ci), np.inf)
    way = np.zeros((len(ci), 2))
    for w in _WAYS:
        pi, pj, inside = at(far, w)
        v = np.where(inside, to_goal[pi, pj], np.inf)
        better = v < best
        best[better] = v[better]
        way[better] = w
    clear = np.isfinite(best)
    for d in np.arange(ahead_m[0], ahead_m[1] + 1e-9, cell_m) / cell_m:
        pi = np.round(ci + way[:, 0] * d).astype(np.int64)
        pj = np.round(cj + way[:, 1] * d).astype(np.int64)
        inside = (pi >= 0) & (pi < nx) & (pj >= 0) & (pj < ny)
        clear &= inside & ground[np.clip(pi, 0, nx - 1), np.clip(pj, 0, ny - 1)]
    if not clear.any():
        return None
    ci, cj, way = ci[clear], cj[clear], way[clear]
    k = int(np.lexsort((dist[ci, cj], to_goal[ci, cj]))[0])
    return (int(ci[k]), int(cj[k])), way[k]


def way_on(to_goal: NDArray[np.float64], at: tuple[int, int], cell_m: float, reach_m: float = 0.12
           ) -> NDArray[np.float64] | None:
    """The direction (unit (2,), cells), of 16, in which ``to_goal`` falls fastest ``reach_m`` from ``at``;
    None when none of them leads nearer."""
    here = to_goal[at]
    best, way = here, None
    for w in _WAYS:
        i, j = round(at[0] + w[0] * reach_m / cell_m), round(at[1] + w[1] * reach_m / cell_m)
        if 0 <= i < to_goal.shape[0] and 0 <= j < to_goal.shape[1] and to_goal[i, j] < best:
            best, way = to_goal[i, j], w
    return way


def assign(fields: Sequence[tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.bool_]]],
           targets: Sequence[Target], cell_m: float, s: PlannerSettings) -> list[Move]:
    """Greedy assignment: the shortest way first, each robot and each obstacle at most once.

    ``fields[k]`` is robot ``k``'s :func:`distance_field` and the cells where it may stop and turn
    (clearance above ``turn_clearance_m``); a target is taken at its cell or snapped within ``snap_m``.
    """
    options: list[tuple[float, int, Target, tuple[int, int]]] = []
    for k, (dist, _, ok) in enumerate(fields):
        stop = ok & np.isfinite(dist)
        for t in targets:
            at = t.cell if (0 <= t.cell[0] < ok.shape[0] and 0 <= t.cell[1] < ok.shape[1]
                            and stop[t.cell]) else snap(stop, t.cell, s.snap_m / cell_m)
            if at is None or dist[at] * cell_m > s.max_path_m:
                continue
            options.append((float(dist[at]) * cell_m, k, t, at))
    options.sort(key=lambda o: (o[0], o[1], o[2].obstacle_id))
    moves: list[Move] = []
    robots_used: set[int] = set()
    obstacles_used: set[int] = set()
    for length, k, t, at in options:
        if k in robots_used or t.obstacle_id in obstacles_used or length <= 0.0:
            continue
        robots_used.add(k)
        obstacles_used.add(t.obstacle_id)
        moves.append(Move(k, Target(t.obstacle_id, t.what, at, t.yaw_rad, t.joint_deg),
                          path_to(fields[k][1], fields[k][2].shape, at), length))
    return moves
