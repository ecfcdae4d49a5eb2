"""The fusion service's explorer: live robots sent to look, over Zenoh, until the verdicts are decided.

``triscan-fusion --explore`` runs this in a thread of the service. Round after round:

1. every live robot that has not swept yet is told to sweep (``cmd/sweep/start``) and the explorer
   waits for its SweepDone (and the map to take its Profiles, and the fleet alignment);
2. one round is planned over the map (:func:`triscan.fusion.exploration.plan_round`, the plan the
   benchmark measures): one robot after the other, each drives its path — a few ``cmd/goto``
   waypoints in its own ``odom`` frame (the map's path under the inverse of the robot's correction),
   the last one turned to face what it goes to see — and the explorer waits until the robot reports
   the goto ended (``cmd/status``'s ``motion``). ``bumped``, ``fell``, ``timeout`` or ``failed`` end
   that robot's exploration;
3. the robots that drove sweep the joint range their need names, together.

It ends when a round moves no robot, after ``rounds`` rounds, or when the robots drove
``budget_m`` in all. What it did is in :meth:`Explorer.report` (the service answers
``triscan/<fleet>/fusion/explore`` with it): its ``state`` (``waiting``, ``sweeping``, ``driving``,
``done``, ``stopped``, ``failed``), ``round`` (the round under way; at the end, the last round
that drove), each leg (``round``, ``robot_id``, ``obstacle_id``, ``what``, ``length_m``,
``result``: how its goto ended, ``end_m``: where it ended in map, ``sweep_deg``), ``driven_m``,
``unknown_before`` and ``unknown_after`` (undecided entries after the first sweeps and now),
``decided`` (what was decided when: each entry undecided before a round's sweeps and decided after
them, ``round``, ``kind``, ``x_m``, ``y_m``, ``verdict``, ``robots_needed``), ``stuck`` (robots that
bumped, fell or stopped answering: they move no more).

The Zenoh side is the small :class:`RobotLink` interface, so that the explorer's logic runs the same
over a real session and in a test.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from dataclasses import dataclass, replace
from typing import Any, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from triscan.fusion.columns import col_max, col_min
from triscan.fusion.exploration import Drive, ExploreSettings, ExploreState, placed_ground, plan_round, unknown_count

log = logging.getLogger(__name__)

#: an undecided entry and one of the next summary are the same when of one kind and this close, m (entry
#: ids are the summary's order, not stable from one summary to the next)
SAME_ENTRY_M = 0.05

#: the goto states that end a goto (``triscan.agent.motion.STATES``); all but ``arrived`` end the
#: robot's exploration
ENDED = ("arrived", "bumped", "fell", "stopped", "timeout", "failed")


class RobotLink(Protocol):
    """How the explorer talks to a robot: one command, its JSON reply (None when it did not answer)."""

    def ask(self, robot: str, command: str, params: dict[str, str], timeout_s: float) -> dict[str, Any] | None:
        ...


@dataclass(frozen=True)
class ExplorerSettings:
    """The live explorer's limits.

    Attributes
    ----------
    rounds : int
        Rounds of plan, drive and sweep at most.
    budget_m : float
        Distance the robots may drive in all, m.
    speed_m_s : float
        Driving speed asked of the robots' goto.
    settle_s : float
        How long no new robot must appear before the first round (robots starting together).
    waypoint_tolerance_m : float
        A path is cut into straight gotos that stay this close to it.
    sweep_timeout_s : float
        Longest wait for a sweep's SweepDone.
    concurrent : bool
        Drive robots at once where their paths keep apart (False: one robot after the other).
    apart_m : float
        How far, beyond a body, two paths' boxes must keep apart for their robots to drive at once, m.
    """

    rounds: int = 30
    budget_m: float = 20.0
    speed_m_s: float = 0.02
    settle_s: float = 3.0
    waypoint_tolerance_m: float = 0.005
    sweep_timeout_s: float = 180.0
    concurrent: bool = True
    apart_m: float = 0.10


def waypoints(path_xy: NDArray[np.float64], tolerance_m: float) -> NDArray[np.float64]:
    """The corners (W, 2) of a path (P, 2) m that straight legs between them keep within ``tolerance_m``
    (Douglas–Peucker); the first point (where the robot stands) left out."""
    if len(path_xy) < 2:
        return np.zeros((0, 2))
    scale = 1e4  # cv2 works on float32 coordinates: keep 0.1 mm
    pts = (np.asarray(path_xy, dtype=np.float64) * scale).astype(np.float32).reshape(-1, 1, 2)
    kept = cv2.approxPolyDP(pts, tolerance_m * scale, False).reshape(-1, 2).astype(np.float64) / scale
    return kept[1:]


def decided_text(row: dict[str, Any]) -> str:
    """One row of the report's ``decided`` (:func:`newly_decided`) as a line people read."""
    robots = "" if row["robots_needed"] is None else f", {row['robots_needed']} robots"
    return (f"round {row['round']} decided a {row['kind']} at ({row['x_m']:.3f}, {row['y_m']:.3f}) m: "
            f"{row['verdict']}{robots}")


def newly_decided(before: list[Any], after: list[Any], rnd: int) -> list[dict[str, Any]]:
    """The entries of ``after`` that decide an entry ``before`` left ``unknown`` (same kind, centres within
    :data:`SAME_ENTRY_M`), as report rows of round ``rnd``."""
    out = []
    for b in before:
        if b.verdict != "unknown":
            continue
        near = [a for a in after if a.kind == b.kind and math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) <= SAME_ENTRY_M]
        if not near:
            continue
        a = min(near, key=lambda a: math.hypot(a.x_m - b.x_m, a.y_m - b.y_m))
        if a.verdict != "unknown":
            out.append({"round": rnd, "kind": a.kind, "x_m": round(float(a.x_m), 3), "y_m": round(float(a.y_m), 3),
                        "verdict": a.verdict, "robots_needed": a.robots_needed})
    return out


def to_odom(correction: NDArray[np.float64], x_m: float, y_m: float, yaw_rad: float) -> tuple[float, float, float]:
    """A map pose (x, y, yaw) in a robot's ``odom`` frame, its correction ``odom → map`` (4, 4) inverted."""
    T = np.linalg.inv(correction)
    x, y = T[:2, :2] @ np.array([x_m, y_m]) + T[:2, 3]
    yaw = yaw_rad - math.atan2(correction[1, 0], correction[0, 0])
    return float(x), float(y), math.atan2(math.sin(yaw), math.cos(yaw))


def to_map(correction: NDArray[np.float64], x_m: float, y_m: float) -> tuple[float, float]:
    """An odom position in ``map`` under the robot's correction (4, 4)."""
    x, y = correction[:2, :2] @ np.array([x_m, y_m]) + correction[:2, 3]
    return float(x), float(y)


class Explorer:
    """Sends the live robots to look (module docstring).

    Parameters
    ----------
    fuser : Fuser
    engine : FusionEngine
        Its ingest queue is waited on after a sweep, and the alignment run (``align_now``).
    link : RobotLink
    alive : callable
        The ids of the robots alive now (liveliness).
    settings : ExplorerSettings
    plan : ExploreSettings
        The round's planning (the benchmark's).
    """

    def __init__(self, fuser: Any, engine: Any, link: RobotLink, alive: Any,
                 settings: ExplorerSettings = ExplorerSettings(), plan: ExploreSettings | None = None) -> None:
        self.fuser, self.engine, self.link, self.alive = fuser, engine, link, alive
        self.settings = settings
        self.plan = plan or ExploreSettings(speed_m_s=settings.speed_m_s)
        self.state = ExploreState(np.zeros((0, 2)))
        self._placed: set[str] = set()
        self._lock = threading.Lock()
        self._report: dict[str, Any] = {"state": "waiting", "round": 0, "legs": [], "driven_m": 0.0,
                                        "unknown_before": None, "unknown_after": None, "decided": [], "stuck": []}

    # -- what it did

    def report(self) -> dict[str, Any]:
        """A JSON-able copy of the state, round, legs and undecided counts."""
        with self._lock:
            return json.loads(json.dumps(self._report))

    def _set(self, **kw: Any) -> None:
        with self._lock:
            self._report.update(kw)

    # -- the loop

    def run(self, stop: threading.Event) -> dict[str, Any]:
        """Explore until done, out of rounds or budget, or ``stop``; returns :meth:`report`."""
        s = self.settings
        seen: set[str] = set()
        quiet_since = time.monotonic()
        while not stop.is_set():  # wait for the robots to appear, and then for no more to appear
            now = set(self.alive())
            if now - seen:
                seen |= now
                quiet_since = time.monotonic()
            if seen and time.monotonic() - quiet_since >= s.settle_s:
                break
            stop.wait(0.2)
        driven_m = 0.0
        for rnd in range(1, s.rounds + 1):
            if stop.is_set():
                break
            self._first_sweeps(stop)
            obstacles = self.fuser.obstacles()
            if self._report["unknown_before"] is None:
                self._set(unknown_before=unknown_count(obstacles))
            if driven_m >= s.budget_m:
                log.info("explore: the distance budget (%.1f m) is spent", s.budget_m)
                break
            self._set(state="driving", round=rnd)
            flights = _Flights(self, rnd, stop)
            planned = plan_round(self.fuser, self.state, self.plan, flights.drive, obstacles)
            done = flights.land()
            moved = {d.robot_id: d.joint_deg for d in done}
            if not planned or stop.is_set():
                break
            driven_m += sum(d.length_m for d in done)
            self._set(driven_m=round(driven_m, 3))
            self._sweep(moved, stop)
            now = self.fuser.obstacles()
            left = unknown_count(now)
            decided = newly_decided(obstacles, now, rnd)
            for row in decided:
                log.info("explore %s", decided_text(row))
            with self._lock:
                self._report["decided"].extend(decided)
                self._report["unknown_after"] = left
            log.info("explore round %d: %d robots drove %.2f m (%.2f m in all), %d undecided", rnd, len(done),
                     sum(d.length_m for d in done), driven_m, left)
        self._set(state="stopped" if stop.is_set() else "done", unknown_after=unknown_count(self.fuser.obstacles()),
                  round=max((leg["round"] for leg in self._report["legs"]), default=0))
        log.info("explore %s: %s", self._report["state"], {k: v for k, v in self.report().items() if k != "legs"})
        return self.report()

    def _first_sweeps(self, stop: threading.Event) -> None:
        """Sweep every live robot that never swept; remember where each stood as ground it was placed on."""
        fresh = {rid: (float(self.plan.full_joint_deg[0]), float(self.plan.full_joint_deg[1]))
                 for rid in self.alive() if self._sweeps(rid) == 0 and rid not in self.state.stuck}
        if fresh:
            self._sweep(fresh, stop)
        poses, ids = self.fuser.robot_poses()
        new = [placed_ground((float(p[0]), float(p[1]), float(p[2])), self.plan)
               for rid, p in zip(ids, poses, strict=True) if rid not in self._placed]
        self._placed |= set(ids)
        if new:
            self.state.placed = np.concatenate([self.state.placed, *new])

    def _sweeps(self, robot: str) -> int:
        tr = self.fuser.robots.get(robot)
        return 0 if tr is None else int(tr.sweeps)

    def _sweep(self, joints: dict[str, tuple[float, float]], stop: threading.Event) -> None:
        """Have each robot sweep its joint range (degrees); wait for their SweepDones, the map, the alignment."""
        if not joints:
            return
        self._set(state="sweeping")
        before = {rid: self._sweeps(rid) for rid in joints}
        step = self.plan.joint_step_deg
        asked = set()
        for rid, (lo, hi) in joints.items():
            plan = f"{lo:g}:{hi:g}:{step:g}" if hi > lo else f"{lo:g}"
            reply = self.link.ask(rid, "sweep/start", {"sweep": plan}, 10.0)
            if reply is None:
                log.warning("explore: %s did not take sweep %s", rid, plan)
                continue
            log.info("explore: %s sweeps %s", rid, plan)
            asked.add(rid)
        deadline = time.monotonic() + self.settings.sweep_timeout_s
        while asked and not stop.is_set() and time.monotonic() < deadline:
            if all(self._sweeps(rid) > before[rid] for rid in asked):
                break
            stop.wait(0.2)
        late = [rid for rid in asked if self._sweeps(rid) <= before[rid]]
        if late:
            log.warning("explore: no sweep end from %s after %.0f s", ", ".join(late), self.settings.sweep_timeout_s)
        self.engine.wait_idle(30.0)
        self.engine.align_now()

    def _drive(self, rnd: int, d: Drive, stop: threading.Event) -> Drive | None:
        """Drive robot ``d.robot_id`` along ``d.path_xy`` (map) by gotos in its odom frame; what it drove."""
        tr = self.fuser.robots.get(d.robot_id)
        if tr is None:
            return None
        correction = np.array(tr.correction, dtype=np.float64)
        corners = waypoints(d.path_xy, self.settings.waypoint_tolerance_m)
        legs = [(float(x), float(y), None) for x, y in corners[:-1]]
        end = d.path_xy[-1]
        legs.append((float(end[0]), float(end[1]), d.yaw_rad))
        start = d.path_xy[0]
        result, where = "arrived", (float(start[0]), float(start[1]))
        for x, y, yaw in legs:
            if stop.is_set():
                result = "stopped"
                break
            ox, oy, oyaw = to_odom(correction, x, y, 0.0 if yaw is None else yaw)
            params = {"x_m": f"{ox:.4f}", "y_m": f"{oy:.4f}", "speed_m_s": f"{self.settings.speed_m_s:g}"}
            if yaw is not None:
                params["yaw_rad"] = f"{oyaw:.4f}"
            result, odom_xy = self._goto(d.robot_id, params, math.hypot(x - where[0], y - where[1]), stop)
            if odom_xy is not None:
                where = to_map(correction, *odom_xy)
            if result != "arrived":
                break
        leg = {"round": rnd, "robot_id": d.robot_id, "obstacle_id": d.obstacle_id, "what": d.what,
               "length_m": round(d.length_m, 3), "result": result, "end_m": [round(where[0], 3), round(where[1], 3)],
               "sweep_deg": list(d.joint_deg)}
        with self._lock:
            self._report["legs"].append(leg)
        log.info("explore round %d: %s to obstacle %d (%s), %.2f m: %s", rnd, d.robot_id, d.obstacle_id, d.what,
                 d.length_m, result)
        if result == "arrived":
            return d
        with self._lock:  # a bump, a fall, a robot that stopped answering: it moves no more
            self.state.stuck.add(d.robot_id)
            self._report["stuck"] = sorted(self.state.stuck)
        cut = np.array([d.path_xy[0], where])
        return replace(d, path_xy=cut, length_m=float(np.hypot(*(cut[1] - cut[0])))) if result != "failed" else None

    def _goto(self, robot: str, params: dict[str, str], length_m: float, stop: threading.Event
              ) -> tuple[str, tuple[float, float] | None]:
        """One goto: send it, wait until it ends; the final state and odom position (None: unknown)."""
        reply = self.link.ask(robot, "goto", params, 10.0)
        if reply is None or "goal_id" not in reply:
            log.warning("explore: %s refused goto %s: %s", robot, params, reply)
            return "failed", None
        goal_id = reply["goal_id"]
        deadline = time.monotonic() + 60.0 + 4.0 * length_m / self.settings.speed_m_s
        xy: tuple[float, float] | None = None
        while not stop.is_set() and time.monotonic() < deadline:
            stop.wait(0.5)
            st = self.link.ask(robot, "status", {}, 10.0)
            motion = (st or {}).get("motion") or {}
            if motion.get("goal_id") != goal_id:
                continue
            pose = motion.get("pose")
            if pose:
                xy = (float(pose[0]), float(pose[1]))
            if motion.get("state") in ENDED:
                return str(motion["state"]), xy
        self.link.ask(robot, "stop", {}, 5.0)
        return ("stopped" if stop.is_set() else "timeout"), xy


def path_region(path_xy: NDArray[np.float64], margin_m: float) -> tuple[float, float, float, float]:
    """The box (x0, y0, x1, y1), m, of a path (P, 2) grown by ``margin_m``: where a robot driving it may be."""
    p = np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)
    lo, hi = col_min(p) - margin_m, col_max(p) + margin_m
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def regions_meet(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> bool:
    """Whether two boxes (x0, y0, x1, y1) overlap."""
    return a[0] <= b[2] and b[0] <= a[2] and a[1] <= b[3] and b[1] <= a[3]


class _Flights:
    """One round's drives, several at once where they keep apart (``ExplorerSettings.concurrent``).

    :func:`~triscan.fusion.exploration.plan_round` plans each robot around where the robots planned
    before it will end; :meth:`drive` starts the robot on its way and hands that planned end back at
    once. A drive whose region (its path's box grown by a body and ``apart_m``) meets the region of a
    drive already started waits for that one first, and does not start when that one did not arrive
    (it was planned around where the other robot would have been).
    """

    def __init__(self, explorer: Explorer, rnd: int, stop: threading.Event) -> None:
        self.explorer, self.rnd, self.stop = explorer, rnd, stop
        self.margin_m = explorer.plan.body_m + explorer.settings.apart_m
        self._flights: list[tuple[tuple[float, float, float, float], threading.Thread, list[Drive | None]]] = []

    def drive(self, k: int, d: Drive) -> Drive | None:
        region = path_region(d.path_xy, self.margin_m)
        for other, thread, got in self._flights:
            if self.explorer.settings.concurrent and not regions_meet(region, other):
                continue
            thread.join()
            if got[0] is not got[1]:  # _drive hands back the planned drive itself only when it arrived
                log.info("explore round %d: %s waits for the next round (a drive near its way did not arrive)",
                         self.rnd, d.robot_id)
                return None
        result: list[Drive | None] = [None, d]
        thread = threading.Thread(target=self._fly, args=(d, result), name=f"explore-{d.robot_id}", daemon=True)
        self._flights.append((region, thread, result))
        thread.start()
        return d

    def _fly(self, d: Drive, result: list[Drive | None]) -> None:
        try:
            result[0] = self.explorer._drive(self.rnd, d, self.stop)
        except Exception:
            log.exception("explore round %d: the drive of %s failed", self.rnd, d.robot_id)
            with self.explorer._lock:
                self.explorer.state.stuck.add(d.robot_id)

    def land(self) -> list[Drive]:
        """Wait for every drive of the round; what each drove (robots that did not move left out)."""
        out = []
        for _, thread, got in self._flights:
            thread.join()
            if got[0] is not None:
                out.append(got[0])
        return out


class ZenohRobotLink:
    """:class:`RobotLink` over a Zenoh session: ``triscan/<fleet>/robot/<id>/cmd/<command>?k=v;...``."""

    def __init__(self, session: Any, fleet: str) -> None:
        self.session, self.fleet = session, fleet

    def ask(self, robot: str, command: str, params: dict[str, str], timeout_s: float) -> dict[str, Any] | None:
        from triscan.protocol import keys

        selector = keys.cmd_key(self.fleet, robot, *command.split("/"))
        if params:
            selector += "?" + ";".join(f"{k}={v}" for k, v in params.items())
        try:
            for reply in self.session.get(selector, timeout=timeout_s):
                if reply.ok is None:
                    log.warning("robot %s refused %s: %s", robot, command,
                                reply.err.payload.to_bytes().decode(errors="replace"))
                    return None
                return dict(json.loads(reply.ok.payload.to_bytes()))
        except Exception as exc:  # a closing session, a robot gone, a reply that is not JSON
            log.warning("%s to %s failed: %s", command, robot, exc)
        return None
