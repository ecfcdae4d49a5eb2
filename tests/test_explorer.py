"""The fusion service's explorer (``--explore``): live robots sent to look over Zenoh.

The end-to-end test runs the real parts: a fusion service on a Zenoh router on 127.0.0.1, a
simulated robot's agent (its MCU on a pseudo-terminal, its camera rendering the scene from where
the simulated firmware truly drove it) as a client of that router. The explorer has it sweep, plans
a round over the map, sends it ``cmd/goto`` waypoints in its odom frame and a sweep there.
"""

from __future__ import annotations

import itertools
import json
import math
import threading
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sim_agent import SimAgent
from waiting import wait_until

from triscan.fusion.explorer import newly_decided, to_map, to_odom, waypoints
from triscan.fusion.fuser import Fuser
from triscan.fusion.service import FusionService
from triscan.fusion.settings import FusionSettings
from triscan.protocol import keys
from triscan.protocol.session import client_config, first_reply, local_endpoint, open_session, router_config

FLEET = "explore"


def test_waypoints_keep_a_path_within_the_tolerance_and_leave_out_the_start() -> None:
    # an L-shaped path of 10 mm cells with a one-cell wobble on its first leg
    leg1 = np.column_stack([np.arange(0, 0.2, 0.01), np.zeros(20)])
    leg1[7, 1] = 0.003
    leg2 = np.column_stack([np.full(15, 0.2), np.arange(0.0, 0.15, 0.01)])
    path = np.vstack([leg1, leg2])
    w = waypoints(path, 0.005)
    assert len(w) == 2  # the corner and the end; the wobble (3 mm) is within the tolerance
    assert np.allclose(w[0], (0.2, 0.0), atol=0.011) and np.allclose(w[-1], path[-1])
    # every path point lies within the tolerance of the straight legs through the start and the corners
    legs = np.vstack([path[:1], w])
    for p in path:
        d = min(_segment_distance(p, a, b) for a, b in itertools.pairwise(legs))
        assert d <= 0.005 + 1e-6
    assert len(waypoints(path, 0.0001)) > 2  # a tighter tolerance keeps the wobble
    assert waypoints(path[:1], 0.005).shape == (0, 2)


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


def test_what_was_decided_is_matched_by_kind_and_place_not_by_id() -> None:
    from types import SimpleNamespace as E

    before = [E(id=1, kind="hole", x_m=0.0, y_m=0.0, verdict="unknown", robots_needed=None),
              E(id=2, kind="step", x_m=0.5, y_m=0.0, verdict="unknown", robots_needed=None),
              E(id=3, kind="gateway", x_m=1.0, y_m=0.0, verdict="pass", robots_needed=1)]
    after = [E(id=1, kind="step", x_m=0.0, y_m=0.0, verdict="climb", robots_needed=3),  # another kind there
             E(id=2, kind="hole", x_m=0.02, y_m=0.01, verdict="bridge", robots_needed=2),  # the hole, renumbered
             E(id=3, kind="step", x_m=0.6, y_m=0.0, verdict="climb", robots_needed=3),  # 100 mm off: not the step
             E(id=4, kind="gateway", x_m=1.0, y_m=0.0, verdict="pass", robots_needed=1)]  # decided before already
    rows = newly_decided(before, after, 4)
    assert rows == [{"round": 4, "kind": "hole", "x_m": 0.02, "y_m": 0.01, "verdict": "bridge", "robots_needed": 2}]


def test_map_goals_go_to_odom_by_the_inverse_of_the_correction_and_back() -> None:
    from triscan.protocol.messages import pose_matrix

    c = pose_matrix(0.03, -0.02, math.radians(4.0))  # odom -> map
    x, y, yaw = to_odom(c, 0.5, 0.25, math.radians(30.0))
    back = c @ pose_matrix(x, y, yaw)
    assert np.allclose(back[:2, 3], (0.5, 0.25), atol=1e-12)
    assert math.isclose(math.atan2(back[1, 0], back[0, 0]), math.radians(30.0), abs_tol=1e-12)
    assert np.allclose(to_map(c, x, y), (0.5, 0.25), atol=1e-12)


@pytest.fixture
def service_and_robot(tmp_path: Path) -> Iterator[tuple[FusionService, SimAgent, str]]:
    ep = local_endpoint()
    settings = FusionSettings(fleet=FLEET, explore=True, explore_rounds=2, explore_speed_m_s=0.05)
    with open_session(router_config([ep])) as router:
        service = FusionService(Fuser(settings), router, settings)
        robot = SimAgent("steps", "r1", FLEET, ep, tmp_path / "spool", seed=3)
        try:
            yield service, robot, ep
        finally:
            robot.close()
            service.close()


def test_the_service_sends_a_robot_to_look_and_the_map_decides_what_one_sweep_left_unknown(
        service_and_robot: tuple[FusionService, SimAgent, str]) -> None:
    """``steps``: one robot, a step whose top its first sweep cannot see (unknown). The explorer has it
    sweep, drive to the step's viewpoint by gotos in its odom frame, sweep there; the step is then
    decided, the robot truly went where the plan said (the firmware's true pose), fell nowhere, and
    its Profiles from there are placed on the scene's surfaces."""
    from triscan.tools.truth import cloud_distance_m

    service, robot, ep = service_and_robot
    start = robot.pose()
    explorer = service.explorer
    assert explorer is not None
    assert wait_until(lambda: explorer.report()["state"] in ("done", "stopped", "failed"), 400, period_s=1.0), \
        explorer.report()
    rep = explorer.report()
    assert rep["state"] == "done", rep
    assert rep["unknown_before"] >= 1 and rep["unknown_after"] < rep["unknown_before"], rep
    legs = rep["legs"]
    assert legs and all(leg["result"] == "arrived" for leg in legs), legs
    # what was decided when: rows of the rounds that drove, as many as the undecided count fell
    assert rep["decided"] and {row["round"] for row in rep["decided"]} <= {leg["round"] for leg in legs}, rep
    assert all(row["verdict"] != "unknown" for row in rep["decided"])
    assert not robot.sim.firmware.fallen and not robot.sim.firmware.bumped
    x, y, _ = robot.pose()
    moved = math.hypot(x - start[0], y - start[1])
    assert moved > 0.05, (start, (x, y))
    # it stands where the last leg ended, by the map (its correction) and truly (the start error is 0)
    end = legs[-1]["end_m"]
    assert math.hypot(x - end[0], y - end[1]) < 0.02, (end, (x, y))
    # two sweeps or more, the Profiles of every one placed on the scene
    tr = service.fuser.robots["r1"]
    assert tr.sweeps >= 2
    centroids = service.fuser.fused()[0]
    d = cloud_distance_m(robot.sim.scene, centroids)
    assert float(np.median(d)) < 0.003
    # the report over Zenoh, as the demo polls it
    with open_session(client_config([ep])) as client:
        reply = first_reply(client, keys.regional_fusion_key(FLEET, "explore", None), 10.0)
        assert reply is not None and reply.ok is not None
        assert json.loads(reply.ok.payload.to_bytes())["state"] == "done"


def test_explore_settings_come_from_the_flags_and_are_checked() -> None:
    from triscan.fusion.service import build_parser, settings_from

    s = settings_from(build_parser().parse_args(["--insecure", "--explore", "--explore-rounds", "3",
                                                 "--explore-budget-m", "2.5", "--explore-speed-m-s", "0.05"]))
    assert (s.explore, s.explore_rounds, s.explore_budget_m, s.explore_speed_m_s) == (True, 3, 2.5, 0.05)
    off = settings_from(build_parser().parse_args(["--insecure"]))
    assert not off.explore and off.explore_rounds == 30
    with pytest.raises(ValueError, match="explore_rounds"):
        FusionSettings(explore_rounds=0)
    with pytest.raises(ValueError, match="explore_speed_m_s"):
        FusionSettings(explore_speed_m_s=0.5)  # faster than any goto takes
    with pytest.raises(ValueError, match="explore: expected true or false"):
        FusionSettings(explore="yes")  # type: ignore[arg-type]


class FakeFleet:
    """Robots' side of ``cmd/goto`` and ``cmd/status`` over a real Zenoh session: each goto ends after
    ``drive_s`` as ``ends[robot]`` says (``arrived``, ``bumped``), at the goal."""

    def __init__(self, session: Any, ends: dict[str, str], drive_s: float = 1.0) -> None:
        self.ends, self.drive_s = ends, drive_s
        self.gotos: dict[str, list[float]] = {rid: [] for rid in ends}
        self._motion: dict[str, dict[str, Any]] = {rid: {} for rid in ends}
        self._lock = threading.Lock()
        self._qs = []
        for rid in ends:
            self._qs.append(session.declare_queryable(keys.cmd_key(FLEET, rid, "goto"),
                                                      lambda q, rid=rid: self._goto(q, rid)))
            self._qs.append(session.declare_queryable(keys.cmd_key(FLEET, rid, "status"),
                                                      lambda q, rid=rid: self._status(q, rid)))

    def _goto(self, query: Any, rid: str) -> None:
        p = dict(query.parameters)
        with self._lock:
            self.gotos[rid].append(time.monotonic())
            gid = len(self.gotos[rid])
            self._motion[rid] = {"goal_id": gid, "state": "driving", "t": time.monotonic(),
                                 "pose": [float(p["x_m"]), float(p["y_m"]), 0.0]}
        query.reply(query.key_expr, json.dumps({"queued": True, "goal_id": gid}))

    def _status(self, query: Any, rid: str) -> None:
        with self._lock:
            m = dict(self._motion[rid])
        if m and time.monotonic() - m.pop("t") >= self.drive_s:
            m["state"] = self.ends[rid]
        query.reply(query.key_expr, json.dumps({"motion": m}))


def test_drives_that_keep_apart_run_at_once_and_one_near_a_bump_waits() -> None:
    """Two robots whose paths keep apart drive at once (the second goto sent before the first drive
    ended); a drive whose way comes near a robot that bumped is not started (it was planned around
    where that robot would have been), and the robot that bumped moves no more."""
    from triscan.fusion.exploration import Drive
    from triscan.fusion.explorer import Explorer, ExplorerSettings, ZenohRobotLink, _Flights, path_region, regions_meet
    from triscan.tools.bench_fusion import ScanSettings, SyntheticRobot, arena_scene, sweep

    assert path_region(np.array([[0.0, 0.0], [0.1, 0.0]]), 0.1) == pytest.approx((-0.1, -0.1, 0.2, 0.1))
    assert regions_meet(path_region(np.array([[0.0, 0.0], [0.1, 0.0]]), 0.1), (0.19, -1.0, 1.0, 1.0))
    assert not regions_meet(path_region(np.array([[0.0, 0.0], [0.1, 0.0]]), 0.1), (0.21, -1.0, 1.0, 1.0))
    fuser = Fuser(FusionSettings(fleet=FLEET, align=False))
    rng = np.random.default_rng(1)
    for rid, x in (("r1", 0.0), ("r2", 1.0), ("r3", 0.05)):
        one = sweep(arena_scene(), SyntheticRobot(rid, x, 0.0, 0.0), rng, ScanSettings(profiles=1, points=20))
        assert all(fuser.ingest(p) for p in one.profiles)
    ep = local_endpoint()
    with open_session(router_config([ep])) as router, open_session(client_config([ep])) as robots:
        fleet = FakeFleet(robots, {"r1": "arrived", "r2": "arrived", "r3": "bumped"}, drive_s=2.0)
        # a queryable is reachable a moment after it is declared: wait until every robot answers
        assert all(wait_until(lambda rid=rid: first_reply(router, keys.cmd_key(FLEET, rid, "status"), 1.0)
                              is not None, 10) for rid in ("r1", "r2", "r3"))
        explorer = Explorer(fuser, None, ZenohRobotLink(router, FLEET), lambda: ("r1", "r2", "r3"),
                            ExplorerSettings(speed_m_s=0.05))
        stop = threading.Event()
        d1 = Drive("r1", 1, "top height", np.array([[0.0, 0.0], [0.1, 0.0]]), 0.0, (0.0, 10.0), 0.1)
        d2 = Drive("r2", 2, "far edge", np.array([[1.0, 0.0], [1.1, 0.0]]), 0.0, (0.0, 10.0), 0.1)
        flights = _Flights(explorer, 1, stop)
        assert flights.drive(0, d1) is d1 and flights.drive(1, d2) is d2  # both under way
        assert [d.robot_id for d in flights.land()] == ["r1", "r2"]
        (t1,), (t2,) = fleet.gotos["r1"], fleet.gotos["r2"]
        assert t2 - t1 < fleet.drive_s  # r2 set off while r1 was still driving
        # round 2: r3 bumps on its way; r1's way comes within a body of r3's: it waits, and stays put
        d3 = Drive("r3", 3, "top depth", np.array([[0.05, 0.0], [0.05, 0.1]]), 0.0, (0.0, 10.0), 0.1)
        flights = _Flights(explorer, 2, stop)
        assert flights.drive(0, d3) is d3
        assert flights.drive(1, replace(d1, path_xy=np.array([[0.1, 0.0], [0.2, 0.05]]))) is None
        landed = flights.land()
        assert [d.robot_id for d in landed] == ["r3"] and landed[0] is not d3  # cut where it bumped
        rep = explorer.report()
        assert rep["stuck"] == ["r3"] and len(fleet.gotos["r1"]) == 1
        # (the legs of one round are listed as they end: r1 and r2 drove at once, either may end first)
        assert sorted((leg["round"], leg["robot_id"], leg["result"]) for leg in rep["legs"]) == [
            (1, "r1", "arrived"), (1, "r2", "arrived"), (2, "r3", "bumped")]
