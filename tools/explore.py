"""Robots that go and look, in process: the planner sends them to the ``needs`` of what is undecided.

A generated arena's fleet sweeps once where the scene put it (the ideal ray-cast scanner,
:mod:`triscan.sim_scenes.raycast`); the fusion core (:class:`~triscan.fusion.fuser.Fuser`, every
message through the wire's codec) makes the summary; then, round by round, the planner
(:mod:`triscan.fusion.planner`) picks for each robot the undecided obstacle whose viewpoint it
reaches by the shortest way over ground the map proved free, the robot drives there and sweeps the
joint range the need names, and the fusion takes the new Profiles — until nothing undecided has a
reachable viewpoint or the rounds run out.

What stands in for the real parts, and what is real:

- **motion** is the simulator's: a robot follows its planned path exactly in its odometry frame,
  so its true pose drifts from what it reports by a random walk (σ ``drift_m_per_m`` and
  ``drift_rad_per_m`` per metre driven, on top of the error it started with); it drives at
  ``speed_m_s`` (the paper's 20 mm/s). The agent's ``cmd/goto`` and the simulated firmware's
  driving exist (:mod:`triscan.agent.motion`, :mod:`triscan.sim_scenes.mcu_sim`) but are not used
  here: this harness moves the robots itself, in process;
- **the ground a robot stands on** at the start, and the strip behind it its rear camera cannot
  see (``blind_m`` long, ``blind_side_m`` past its sides: the nearest floor line lies 60–90 mm
  behind its rear face, and the camera's view is narrower than the robot up to some 110 mm
  behind it), are taken as drivable — where it was placed — except where the light showed
  something raised, a pit, or near a pit crossed low without finding the floor (its mouth), and
  two cells round that. A robot with only a
  rear scanner can never prove the ground its own body is about to cover; this assumption is what
  lets it back out at all. Everything else it drives over was proven drivable by the map;
- **falls and bumps** are judged on the truth, by the simulator's contact model
  (:mod:`triscan.sim_scenes.contact`): a body (its square along each step, its turning circle where
  it turns) that overlaps an object it cannot drive over, a pit it cannot drive across or another
  robot along the true path counts, whatever the map said;
- each stop's sweep is fused with the robot's one rigid correction (:meth:`Fuser.realign`), so the
  drift between a robot's stops stays in the map the exploration plans on; :func:`fuse_stops` fuses
  the same Profiles afterwards as a pose graph over the stops (a correction per stop, odometry
  edges between a robot's stops), for the benchmark's ``rms_graph_mm``.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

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
from triscan.protocol import Profile, SweepDone
from triscan.sim_scenes.contact import Contact, ContactModel, path_outline
from triscan.sim_scenes.shapes import Shape

log = logging.getLogger(__name__)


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
        σ of the odometry error's random walk per metre driven.
    start_sigma_m, start_sigma_rad : float
        σ of the error each robot reports from the start.
    blind_m, blind_side_m : float
        The strip behind a robot's rear face taken as drivable at the start, and how far it
        reaches past the robot's sides.
    joint_step_deg : float
        Step of a stop's sweep over the need's joint range.
    sweep_s_per_profile : float
        Time per Profile of a sweep (the agent's pair timing), s.
    body_m : float
        Radius of a robot's body for the truth's fall and bump check (the cube's half-diagonal).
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
    sweep_s_per_profile: float = 1.0 / 15.0
    body_m: float = 0.0707
    candidates: int = 3
    looks: int = 2
    progress_m: float = 0.03
    planner: PlannerSettings = field(default_factory=PlannerSettings)


@dataclass
class Leg:
    """One robot's drive in one round: robot id, the obstacle it went to look at, what for, the path
    driven (true, map xy (P, 2) m) and its length (m)."""

    round: int
    robot_id: str
    obstacle_id: int
    what: str
    path_xy: NDArray[np.float64]
    length_m: float


@dataclass
class ExploreResult:
    """What an exploration did: the summaries before and after, the fusion core, every leg, the falls
    and bumps (descriptions), the light (a FleetScan of every sweep, for scoring), simulated times (s)."""

    scene: Any
    before: list[Any]
    grid_before: Any
    fuser: Any
    after: list[Any] = field(default_factory=list)
    legs: list[Leg] = field(default_factory=list)
    falls: list[str] = field(default_factory=list)
    scan: Any = None
    rounds_run: int = 0
    sim_time_s: float = 0.0
    decided_time_s: float = 0.0


def _unknown(obstacles: list[Any]) -> int:
    return sum(1 for o in obstacles if o.verdict == "unknown")


def _targets(g: Any, obstacles: list[Any]) -> list[Target]:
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
class _PlanGrid:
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


def _placed_ground(pose: tuple[float, float, float], s: ExploreSettings, step_m: float) -> NDArray[np.float64]:
    """Points (K, 2), map m, of the ground a robot was placed on and the blind strip behind it (module
    docstring), ``step_m`` apart."""
    x, y, yaw = pose
    c, si = math.cos(yaw), math.sin(yaw)
    half, side = 0.05, 0.05 + s.blind_side_m
    bx, by = np.meshgrid(np.arange(-half - s.blind_m, half + 1e-9, step_m), np.arange(-side, side + 1e-9, step_m))
    bx, by = bx.ravel(), by.ravel()
    return np.stack([x + c * bx - si * by, y + si * bx + c * by], axis=1)


def _placed_cells(g: Any, placed: NDArray[np.float64], doubt: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """The cells of the ground the robots were placed on (``placed`` (K, 2) map m) but where the light
    showed anything but floor (``doubt``: raised, a pit, or crossed low near a pit, as its mouth is)."""
    cells = g.cells_of(g.floor_ab(placed))
    m = np.zeros(g.shape, dtype=bool)
    ok = g.inside(cells)
    m[cells[ok, 0], cells[ok, 1]] = True
    return m & ~doubt


def _standing(g: Any, placed: NDArray[np.bool_], centre_xy: NDArray[np.float64], s: ExploreSettings
              ) -> NDArray[np.bool_]:
    """``placed`` (:func:`_placed_cells`) and, around the robot's centre (2,) now, the ground under its
    body (it stands there, free to turn)."""
    centre = g.cells_of(g.floor_ab(centre_xy[None, :]))
    return placed | footprint_mask(g.shape, centre, (s.planner.turn_clearance_m + g.cell_m) / g.cell_m)


def _first_contact(scene: Any, path_xy: NDArray[np.float64], others_xy: list[tuple[float, float]],
                   body_m: float) -> tuple[int, str]:
    """Along a true path (P, 2): how many of its points a robot reaches before its body touches
    something (P when nothing), and what (the simulator's :class:`~triscan.sim_scenes.contact.ContactModel`:
    objects it cannot drive over or across, and other robots' squares within its turning circle
    ``body_m``)."""
    model = ContactModel(scene)
    others = [(f"robot at ({ox:.3f}, {oy:.3f})", Shape(np.zeros((4, 2)), np.array([ox, oy]), body_m))
              for ox, oy in others_xy]

    def hit(k: int) -> Contact | None:
        return model.touches(path_outline(path_xy[:k], model.settings), others)

    first = hit(len(path_xy))
    if first is None:
        return len(path_xy), ""
    for k in range(1, len(path_xy) + 1):
        if (c := hit(k)) is not None:
            return k - 1, c.describe()
    return len(path_xy), first.describe()


def _choose(k: int, start: tuple[int, int], dist: NDArray[np.float64], prev: NDArray[np.int64],
            stop: NDArray[np.bool_], ground: NDArray[np.bool_], hopeful: NDArray[np.bool_], targets: list[Target],
            plan: _PlanGrid, s: ExploreSettings, turned: set[tuple[tuple[int, int], int]]) -> Move | None:
    """Robot ``k``'s move this round: to the nearest undecided obstacle's viewpoint it can reach, or
    else one step towards it (the frontier nearest it by a way that might be drivable, its scanner
    turned along that way, a full sweep)."""
    from triscan.sim_scenes.raycast import RaycastSettings

    full = RaycastSettings().joint_deg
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
            xy = g.map_xy(g.centres(np.array([start]) + plan.lo))[0]
            place = (round(float(xy[0]) * 100), round(float(xy[1]) * 100))  # the cell in map, not in this plan
            if (place, heading) in turned:
                continue
            turned.add((place, heading))
            at = start
        else:
            at, way = step
        here, there = g.map_xy(g.centres(np.array([at, (at[0] + way[0] * 10, at[1] + way[1] * 10)]) + plan.lo))
        look = math.atan2(float(there[1] - here[1]), float(there[0] - here[0]))
        yaw = math.atan2(math.sin(look + math.pi), math.cos(look + math.pi))  # the rear scanner looks that way
        return Move(k, Target(t.obstacle_id, f"way to {t.what}", at, yaw, (full[0], full[-1])),
                    path_to(prev, stop.shape, at), float(dist[at]) * g.cell_m)
    return None


def explore_scene(scene: Any, seed: int = 0, settings: ExploreSettings = ExploreSettings(),
                  fusion_settings: Any = None) -> ExploreResult:
    """Sweep, fuse, then plan, drive, sweep and fuse for ``settings.rounds`` rounds (module docstring).

    Parameters
    ----------
    scene : Scene
        The arena (its robots' poses are where they start).
    seed : int
        Seeds the scanner's noise and the odometry errors.
    settings : ExploreSettings
    fusion_settings : FusionSettings, optional
        The fusion core's settings (defaults when None).
    """
    from triscan.agent.kinematics import RobotBody
    from triscan.fusion.fuser import Fuser
    from triscan.fusion.heightgrid import CellState
    from triscan.fusion.settings import FusionSettings
    from triscan.sim_scenes.raycast import Lit, RaycastSettings, robot_sweep
    from triscan.sim_scenes.world import World
    from triscan.tools.fleetscan import FleetScan, LitSurfaces, feed_through_wire, raycast_lit

    s = settings
    body = RobotBody()
    rng = np.random.default_rng(seed)
    f = Fuser(fusion_settings or FusionSettings(fleet="explore"))
    errors = {r.id: rng.normal(0.0, 1.0, 3) * [s.start_sigma_m, s.start_sigma_m, s.start_sigma_rad]
              for r in scene.robots}
    var = {r.id: np.array([s.start_sigma_m, s.start_sigma_rad]) ** 2 for r in scene.robots}
    by_robot: dict[str, list[LitSurfaces]] = {}
    profiles: list[Profile] = []
    sweeps: list[SweepDone] = []

    def sweep(now: Any, ids: list[str], boot: int, joints: dict[str, tuple[float, ...]]) -> None:
        world = World(now, body)
        lit = Lit()
        msgs: list[Any] = []
        for spec in now.robots:
            if spec.id in ids:
                sd = np.sqrt(var[spec.id])  # the odometry's σ so far: the Profiles report it, as the firmware does
                rs = RaycastSettings(joint_deg=joints.get(spec.id, RaycastSettings().joint_deg),
                                     odometry_sigma_m=float(sd[0]), odometry_sigma_rad=float(sd[1]))
                msgs += robot_sweep(world, spec, rs, rng, errors[spec.id], body, boot, lit)
        raycast_lit(world, lit, by_robot)
        profiles.extend(m for m in msgs if isinstance(m, Profile))
        sweeps.extend(m for m in msgs if isinstance(m, SweepDone))
        feed_through_wire(f, msgs)
        f.realign()

    t0 = time.perf_counter()
    placed = np.concatenate([_placed_ground((r.x_m, r.y_m, r.yaw_rad), s, 0.005) for r in scene.robots])
    stuck: set[str] = set()  # robots that fell: they move no more
    # sweeps from an obstacle's own viewpoints, by its id: one that stays undecided after ``looks`` of
    # them is left (its viewpoint may show nothing new: a top above every camera)
    looked: dict[int, int] = {}
    # the headings (of 16) a robot turned to on the spot, by where it stood (its map position to the cm)
    turns: dict[str, set[tuple[tuple[int, int], int]]] = {}
    sweep(scene, [r.id for r in scene.robots], 1, {})
    before = f.obstacles()
    res = ExploreResult(scene, before, f.grid(), f)
    sweep_s = len(RaycastSettings().joint_deg) * s.sweep_s_per_profile
    res.sim_time_s = res.decided_time_s = sweep_s
    undecided = _unknown(before)
    now = scene
    for rnd in range(1, s.rounds + 1):
        obstacles = f.obstacles()
        g = f.grid()
        targets = _targets(g, obstacles)
        if g is None or not targets:
            break
        poses, ids = f.robot_poses()
        # the map is as uncertain as the least sure robot that made it: each clearance grows by 3 σ of the
        # position error the robots report (it grows as they drive), beyond the start's
        sigma = max(math.sqrt(float(tr.last_pose_cov[0, 0])) for tr in f.robots.values()
                    if tr.last_pose_cov is not None)
        extra = 3.0 * max(0.0, sigma - s.start_sigma_m)
        ps = dataclasses.replace(s.planner, drive_clearance_m=s.planner.drive_clearance_m + extra,
                                 turn_clearance_m=s.planner.turn_clearance_m + extra,
                                 mouth_m=s.planner.mouth_m + extra)
        # the plan's grid: the height grid's cells, widened to hold every robot (unknown ground there)
        rc = g.cells_of(g.floor_ab(poses[:, :2]))
        tc = np.array([t.cell for t in targets], dtype=np.int64).reshape(-1, 2)
        every = np.vstack([rc, tc])  # the robots, and the viewpoints they may be sent to
        pad = math.ceil((s.planner.turn_clearance_m + s.blind_m + 0.1) / g.cell_m)
        lo = np.minimum(every.min(axis=0) - pad, 0)
        hi = np.maximum(every.max(axis=0) + pad + 1, g.shape)
        free = np.zeros(tuple(int(v) for v in hi - lo), dtype=bool)
        window = (slice(-lo[0], -lo[0] + g.shape[0]), slice(-lo[1], -lo[1] + g.shape[1]))
        free[window] = drivable(g.state == CellState.FLOOR, g.state == CellState.CLEAR,
                                g.mask(CellState.RAISED, CellState.PIT), g.cell_m, ps,
                                pit=g.state == CellState.PIT)
        plan = _PlanGrid(g, lo, (int(free.shape[0]), int(free.shape[1])))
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
        placed_now = _placed_cells(plan, placed, doubt)
        hopeful = clearance(seen == 0, np.zeros(free.shape, dtype=bool), g.cell_m) > s.planner.drive_clearance_m
        cells = rc - lo
        targets = [dataclasses.replace(t, cell=(t.cell[0] - int(lo[0]), t.cell[1] - int(lo[1]))) for t in targets]
        radius_cells = (s.body_m + s.planner.robot_gap_m) / g.cell_m
        true = {r.id: r for r in now.robots}
        moved: dict[str, tuple[float, ...]] = {}
        longest = 0.0
        taken: set[int] = set()
        driven = 0.0
        for k, rid in enumerate(ids):  # one robot after the other: each plans around where the others are now
            if rid in stuck:
                continue
            others = footprint_mask(free.shape, np.delete(cells, k, axis=0), radius_cells)
            room = clearance(free | _standing(plan, placed_now, poses[k, :2], s), others, g.cell_m)
            drive = room > ps.drive_clearance_m
            start = (int(cells[k, 0]), int(cells[k, 1]))
            drive[start] = True  # where it stands
            dist, prev = distance_field(drive, start, s.planner.max_path_m / g.cell_m)
            stop = room > ps.turn_clearance_m
            mv = _choose(k, start, dist, prev, stop, free, hopeful & ~others,
                         [t for t in targets if t.obstacle_id not in taken and looked.get(t.obstacle_id, 0) < s.looks],
                         plan, s, turns.setdefault(rid, set()))
            if mv is None:
                continue
            if not mv.target.what.startswith("way to "):
                looked[mv.target.obstacle_id] = looked.get(mv.target.obstacle_id, 0) + 1
            taken.add(mv.target.obstacle_id)
            spec = true[rid]
            belief = g.map_xy(g.centres(mv.path + lo))  # the path as the map places it
            # the robot follows it in its own frame: the truth is shifted by where it truly stands
            path_xy = belief - belief[0] + [spec.x_m, spec.y_m]
            reach, hit = _first_contact(now, path_xy, [(o.x_m, o.y_m) for o in true.values() if o.id != rid],
                                        s.body_m)
            if hit:  # it stops where it touched (the firmware's BUMP), or falls and moves no more
                res.falls.append(f"round {rnd}: {rid} {hit}")
                log.warning("round %d: %s %s on its way to obstacle %d", rnd, rid, hit, mv.target.obstacle_id)
                stuck.add(rid)
                keep = max(1, reach)
                path_xy, belief = path_xy[:keep], belief[:keep]
                mv = Move(mv.robot, mv.target, mv.path[:keep], float(np.sum(np.hypot(*np.diff(belief, axis=0).T))))
            step = mv.length_m
            errors[rid] = errors[rid] + rng.normal(0.0, 1.0, 3) * [s.drift_m_per_m * step, s.drift_m_per_m * step,
                                                                   s.drift_rad_per_m * step]
            var[rid] = var[rid] + np.array([s.drift_m_per_m * step, s.drift_rad_per_m * step]) ** 2
            yaw = mv.target.yaw_rad - float(poses[k, 2]) + spec.yaw_rad  # the turn, in its frame
            true[rid] = dataclasses.replace(spec, x_m=float(path_xy[-1, 0]), y_m=float(path_xy[-1, 1]),
                                            yaw_deg=math.degrees(math.atan2(math.sin(yaw), math.cos(yaw))))
            j_lo, j_hi = mv.target.joint_deg
            moved[rid] = tuple(float(a) for a in np.arange(j_lo, j_hi + 1e-9, s.joint_step_deg))
            cells[k] = mv.path[-1]
            poses[k] = (belief[-1, 0], belief[-1, 1], mv.target.yaw_rad)
            res.legs.append(Leg(rnd, rid, mv.target.obstacle_id, mv.target.what, path_xy, mv.length_m))
            longest = max(longest, mv.length_m / s.speed_m_s + len(moved[rid]) * s.sweep_s_per_profile)
            driven += mv.length_m
        if not moved:
            break
        res.rounds_run = rnd
        now = dataclasses.replace(now, robots=tuple(true[r.id] for r in now.robots))
        sweep(now, list(moved), rnd + 1, moved)
        res.sim_time_s += longest
        left = _unknown(f.obstacles())
        if left < undecided:
            res.decided_time_s = res.sim_time_s
        undecided = left
        log.info("round %d: %d robots drove %.2f m, %d undecided (%.1f s)", rnd, len(moved), driven, left,
                 time.perf_counter() - t0)
    res.after = f.obstacles()
    res.scan = FleetScan(now, tuple(profiles), tuple(sweeps), {r.id: (r.x_m, r.y_m, r.yaw_rad) for r in now.robots},
                         {}, {k: (float(v[0]), float(v[1]), float(v[2])) for k, v in errors.items()},
                         {rid: LitSurfaces.concat(parts) for rid, parts in by_robot.items()}, len(profiles),
                         time.perf_counter() - t0)
    return res


#: a stop's view in :func:`fuse_stops`: the robot's id and its stop (the sweep's boot) joined by this
STOP_SEPARATOR = "."


def fuse_stops(profiles: list[Profile], sweeps: list[SweepDone], settings: Any = None) -> Any:
    """The Profiles of an exploration fused as a pose graph over the robots' stops.

    Each stop (a robot's Profiles of one boot: the harness sweeps once per stop, a new boot each)
    becomes a view of its own (robot id ``<robot>.<boot>``) with its own correction, held by its
    pose covariance and tied to the robot's previous stop by an odometry edge: the growth of the
    covariance its Profiles reported between the two (:attr:`~triscan.fusion.fuser.Fuser.view_links`,
    :func:`~triscan.fusion.align.align_fleet`). The views are aligned once, at the end.

    Returns
    -------
    Fuser
    """
    from triscan.fusion.fleet_align import odometry_covariance
    from triscan.fusion.fuser import Fuser
    from triscan.fusion.settings import FusionSettings
    from triscan.tools.fleetscan import feed_through_wire

    def view(robot_id: str, boot: int) -> str:
        return f"{robot_id}{STOP_SEPARATOR}{boot}"

    f = Fuser(settings or FusionSettings(fleet="explore"))
    msgs: list[Any] = [dataclasses.replace(p, robot_id=view(p.robot_id, p.boot_id)) for p in profiles]
    msgs += [dataclasses.replace(d, robot_id=view(d.robot_id, d.boot_id)) for d in sweeps]
    feed_through_wire(f, msgs)
    cov: dict[str, dict[int, NDArray[np.float64]]] = {}
    for p in profiles:
        cov.setdefault(p.robot_id, {})[p.boot_id] = odometry_covariance(p.pose_covariance)
    for rid, by_boot in cov.items():
        boots = sorted(by_boot)
        for a, b in itertools.pairwise(boots):
            grown = by_boot[b] - by_boot[a]  # the odometry's own drift between the two stops
            w, v = np.linalg.eigh((grown + grown.T) / 2)
            f.view_links[(view(rid, a), view(rid, b))] = (v * np.maximum(w, 0.0)) @ v.T
    f.realign()
    return f
