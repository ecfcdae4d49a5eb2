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

import numpy as np
from numpy.typing import NDArray

from triscan.fusion.exploration import (
    Drive,
    ExploreSettings,
    ExploreState,
    placed_ground,
    plan_round,
    unknown_count,
)
from triscan.protocol import Profile, SweepDone
from triscan.sim_scenes.contact import Contact, ContactModel, path_outline
from triscan.sim_scenes.shapes import Shape

__all__ = ["ExploreResult", "ExploreSettings", "Leg", "explore_scene", "fuse_stops"]

log = logging.getLogger(__name__)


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


class _SimMotion:
    """The simulator's motion of one round (:data:`~triscan.fusion.exploration.DriveFn`): a robot follows
    its path in its own frame (the truth is shifted by where it truly stands), stops where its body
    touches something (BUMP) or falls, and its odometry error grows with the distance driven."""

    def __init__(self, rnd: int, now: Any, poses: NDArray[np.float64], s: ExploreSettings, state: ExploreState,
                 res: ExploreResult, errors: dict[str, NDArray[np.float64]], var: dict[str, NDArray[np.float64]],
                 rng: np.random.Generator) -> None:
        self.rnd, self.now, self.poses, self.s, self.state, self.res = rnd, now, poses, s, state, res
        self.errors, self.var, self.rng = errors, var, rng
        self.true = {r.id: r for r in now.robots}
        #: the joint angles each robot that moved sweeps, by id
        self.moved: dict[str, tuple[float, ...]] = {}
        #: the longest drive and sweep of the round, s
        self.longest = 0.0

    def __call__(self, k: int, d: Drive) -> Drive:
        s, rid = self.s, d.robot_id
        spec = self.true[rid]
        belief = d.path_xy
        path_xy = belief - belief[0] + [spec.x_m, spec.y_m]
        reach, hit = _first_contact(self.now, path_xy, [(o.x_m, o.y_m) for o in self.true.values() if o.id != rid],
                                    s.body_m)
        if hit:  # it stops where it touched (the firmware's BUMP), or falls and moves no more
            self.res.falls.append(f"round {self.rnd}: {rid} {hit}")
            log.warning("round %d: %s %s on its way to obstacle %d", self.rnd, rid, hit, d.obstacle_id)
            self.state.stuck.add(rid)
            keep = max(1, reach)
            path_xy, belief = path_xy[:keep], belief[:keep]
            d = dataclasses.replace(d, path_xy=belief, length_m=float(np.sum(np.hypot(*np.diff(belief, axis=0).T))))
        step = d.length_m
        self.errors[rid] = self.errors[rid] + self.rng.normal(0.0, 1.0, 3) * [
            s.drift_m_per_m * step, s.drift_m_per_m * step, s.drift_rad_per_m * step]
        self.var[rid] = self.var[rid] + np.array([s.drift_m_per_m * step, s.drift_rad_per_m * step]) ** 2
        yaw = d.yaw_rad - float(self.poses[k, 2]) + spec.yaw_rad  # the turn, in its frame
        self.true[rid] = dataclasses.replace(spec, x_m=float(path_xy[-1, 0]), y_m=float(path_xy[-1, 1]),
                                             yaw_deg=math.degrees(math.atan2(math.sin(yaw), math.cos(yaw))))
        j_lo, j_hi = d.joint_deg
        self.moved[rid] = tuple(float(a) for a in np.arange(j_lo, j_hi + 1e-9, s.joint_step_deg))
        self.res.legs.append(Leg(self.rnd, rid, d.obstacle_id, d.what, path_xy, d.length_m))
        self.longest = max(self.longest, d.length_m / s.speed_m_s + len(self.moved[rid]) * s.sweep_s_per_profile)
        return d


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
    state = ExploreState(np.concatenate([placed_ground((r.x_m, r.y_m, r.yaw_rad), s) for r in scene.robots]))
    sweep(scene, [r.id for r in scene.robots], 1, {})
    before = f.obstacles()
    res = ExploreResult(scene, before, f.grid(), f)
    sweep_s = len(RaycastSettings().joint_deg) * s.sweep_s_per_profile
    res.sim_time_s = res.decided_time_s = sweep_s
    undecided = unknown_count(before)
    now = scene
    for rnd in range(1, s.rounds + 1):
        motion = _SimMotion(rnd, now, f.robot_poses()[0], s, state, res, errors, var, rng)
        driven = plan_round(f, state, s, motion)
        if not driven:
            break
        res.rounds_run = rnd
        now = dataclasses.replace(now, robots=tuple(motion.true[r.id] for r in now.robots))
        sweep(now, list(motion.moved), rnd + 1, motion.moved)
        res.sim_time_s += motion.longest
        left = unknown_count(f.obstacles())
        if left < undecided:
            res.decided_time_s = res.sim_time_s
        undecided = left
        log.info("round %d: %d robots drove %.2f m, %d undecided (%.1f s)", rnd, len(motion.moved),
                 sum(d.length_m for d in driven), left, time.perf_counter() - t0)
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
