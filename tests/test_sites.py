"""Several base stations over a Zenoh router mesh (issue 16, ``docs/sites.md``).

Unit tests of the site file, the routing of Profiles to regions, the per-region acknowledgements
and the merge of the regions' obstacle entries; then, on 127.0.0.1 over mutual TLS with access
control, three regional fusion services (``python -m triscan.fusion.service --site --region``),
each with its own router, meshed; six real agents (simulated MCUs on ptys) connected to different
routers replay a generated arena's ray-cast Profiles through their own publishing path; one
service is killed (-9) and restarted on its ``--state`` meanwhile; ``triscan-fusion export``
gathers the site with one query, and the merged entries must match one service's result on the
same Profiles, with ``false_safe`` 0 against the arena's truth.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from triscan.agent.pending import Pending
from triscan.agent.routing import RegionRouter
from triscan.fusion.gather import RegionPart, SiteSummary, merge_obstacles, same_obstacle
from triscan.protocol import Obstacle, Pose, Profile, SweepDone, decode, encode, keys
from triscan.protocol.site import Site, load_site, site_from_tables, site_to_toml, tiles_along_x

FLEET = "site"
REGIONS = ("west", "middle", "east")
#: the generated arena (2 m across), cut at x = -0.2 m and 0.3 m: both cuts run through obstacles
SEED, X_EDGES_M, MARGIN_M = 2, (-0.2, 0.3), 0.3
ROBOTS = ("r1", "r2", "r3", "r4", "r5", "r6")


def _wait(predicate: Callable[[], object], timeout_s: float = 30.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return bool(predicate())


def the_site() -> Site:
    return tiles_along_x(REGIONS, (-5.0, *X_EDGES_M, 5.0), -5.0, 5.0, MARGIN_M)


# ----------------------------------------------------------------------------- the site file


def test_site_file_round_trip_and_tiles_or_polygons(tmp_path: Path) -> None:
    f = tmp_path / "site.toml"
    f.write_text('[site]\nname = "hall"\nmargin_m = 0.25\n\n[regions.west]\ntile_m = [-3.0, -2.0, 0.0, 2.0]\n\n'
                 '[regions.east]\npolygon_m = [[0.0, -2.0], [3.0, -2.0], [3.0, 2.0], [0.0, 2.0]]\n')
    site = load_site(f)
    assert site.names == ("west", "east") and site.margin_m == 0.25 and site.name == "hall"
    again = tmp_path / "again.toml"
    again.write_text(site_to_toml(site))
    back = load_site(again)
    assert back.names == site.names and back.margin_m == site.margin_m
    for a, b in zip(site.regions, back.regions, strict=True):
        np.testing.assert_allclose(a.polygon_m, b.polygon_m)
    assert site.owner([(-1.0, 0.0), (1.0, 0.0), (9.0, 0.0), (-9.0, 5.0)]) == ["west", "east", "east", "west"]


def test_the_example_site_file_loads_and_the_agent_and_service_take_it(tmp_path: Path) -> None:
    from triscan.agent.cli import build_parser as agent_parser
    from triscan.agent.settings import settings_from as agent_settings
    from triscan.fusion.service import build_parser as fusion_parser

    example = Path(__file__).resolve().parents[1] / "examples" / "site.toml"
    site = load_site(example)
    assert site.names == ("west", "middle", "east") and site.margin_m == 0.3
    args = agent_parser().parse_args(["--robot", "r1", "--site", str(example), "--insecure"])
    assert agent_settings(args, ("rear",)).site == site
    cfg = tmp_path / "agent.toml"
    cfg.write_text(f'[agent]\nsite = "{example}"\n')
    args = agent_parser().parse_args(["--robot", "r1", "--config", str(cfg), "--insecure"])
    assert agent_settings(args, ("rear",)).site is not None
    args = fusion_parser().parse_args(["--site", str(example), "--region", "east"])
    assert (args.site, args.region) == (example, "east")


@pytest.mark.parametrize(("text", "needle"), [
    ("[regions.a]\ntile_m = [0, 0, 1, 1]\n[regions.b]\ntile_m = [0.5, 0, 2, 1]\n", "overlap"),
    ("[regions.a]\ntile_m = [0, 0, 1]\n", "x_min, y_min, x_max, y_max"),
    ("[regions.a]\ntile_m = [1, 0, 0, 1]\n", "x_min < x_max"),
    ('[regions."a/b"]\ntile_m = [0, 0, 1, 1]\n', "region name"),
    ("[regions.a]\npolygon_m = [[0, 0], [1, 1]]\n", "at least 3"),
    ("[regions.a]\npolygon_m = [[0, 0], [1, 1], [2, 2]]\n", "area"),
    ("[regions.a]\ntile_m = [0, 0, 1, 1]\npolygon_m = [[0, 0], [1, 0], [0, 1]]\n", "exactly one"),
    ("[site]\nmargin_m = -1\n[regions.a]\ntile_m = [0, 0, 1, 1]\n", "margin_m"),
    ("[site]\nmargin = 1\n[regions.a]\ntile_m = [0, 0, 1, 1]\n", "takes name and margin_m"),
    ("[site]\n", "expected [regions"),
    ("[region.a]\ntile_m = [0, 0, 1, 1]\n", "unknown tables"),
])  # fmt: skip
def test_a_bad_site_file_is_a_clear_error(text: str, needle: str, tmp_path: Path) -> None:
    f = tmp_path / "site.toml"
    f.write_text(text)
    with pytest.raises(ValueError, match=r"site\.toml") as info:
        load_site(f)
    assert needle in str(info.value)


def test_tiles_touching_along_an_edge_are_no_overlap() -> None:
    site_from_tables({"regions": {"a": {"tile_m": [0, 0, 1, 1]}, "b": {"tile_m": [1, 0, 2, 1]},
                                  "c": {"polygon_m": [[0, 1], [2, 1], [1, 2]]}}})


def test_a_profile_goes_to_the_regions_within_the_margin_of_its_evidence() -> None:
    site = the_site()  # west x < -0.2, middle -0.2..0.3, east > 0.3; margin 0.3
    assert site.regions_for(np.array([[-1.5, 0.0, 0.0], [-1.2, 0.1, 0.0]])) == ("west",)
    assert site.regions_for(np.array([[-0.45, 0.0, 0.0]])) == ("west", "middle")  # 0.25 from middle
    assert site.regions_for(np.array([[0.05, 0.0, 0.0]])) == REGIONS  # 0.25 from either neighbour
    assert site.regions_for(np.array([[0.05, 0.0, 0.0]]), margin_m=0.2) == ("middle",)
    assert site.regions_for(np.array([[-0.1, 0.0, 0.0]]), margin_m=0.15) == ("west", "middle")
    assert site.regions_for(np.array([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])) == REGIONS  # a box over all three
    island = site_from_tables({"regions": {"a": {"tile_m": [0, 0, 1, 1]}, "b": {"tile_m": [5, 0, 6, 1]}}})
    assert island.regions_for(np.array([[2.0, 0.5]])) == ("a",)  # beyond every margin: the nearest


def _profile(robot: str, seq: int, x_m: float, pts_base: list[tuple[float, float, float]], boot: int = 7) -> Profile:
    n = len(pts_base)
    return Profile(robot_id=robot, boot_id=boot, seq=seq, sweep_id=1, capture_time_ns=1_800_000_000_000_000_000,
                   joint_rad=0.0, scanner="rear", points=np.array(pts_base, dtype=np.float32),
                   intensity=np.full(n, 200, np.uint8), quality=np.full(n, 255, np.uint8),
                   pose=Pose(x_m, 0.0, 0.0, math.pi, 0.0, 0.0), camera_origin_m=(-0.05, 0.0, 0.03),
                   laser_origin_m=(-0.05, 0.0, 0.07))


def test_the_router_writes_the_regions_after_the_per_robot_prefix_and_says_what_went_elsewhere() -> None:
    site = the_site()
    router = RegionRouter(FLEET, "r1", site)
    # the robot at x = -1.0 looking back (-x in base_link is +x in map when turned by pi): points at -1.4
    far = _profile("r1", 0, -1.0, [(0.4, 0.0, 0.0)])
    near = _profile("r1", 1, -0.55, [(0.1, 0.0, 0.0), (0.15, 0.02, 0.0)])  # at -0.65..-0.7, robot -0.55: west+middle
    k0, k1 = router.profile_key(far), router.profile_key(near)
    assert k0 == "triscan/site/robot/r1/profile/west"
    assert k1 == "triscan/site/robot/r1/profile/middle/west"  # sorted: one key per set of regions
    assert router.sweep_key() == "triscan/site/robot/r1/sweep/east/middle/west"
    assert keys.parse_key(k1).robot == "r1" and keys.parse_key(k1).regions == ("middle", "west")
    for key, p in ((k0, far), (k1, near)):
        router.note(key, p.boot_id, p.seq)
    assert router.elsewhere("middle", 7, [0, 1, 2]) == ([0], [1, 2])  # 2 was never sent: not known elsewhere
    assert router.elsewhere("east", 7, [0, 1]) == ([0, 1], [])
    assert router.elsewhere("east", 8, [0]) == ([], [0])  # another boot: nothing known
    plain = RegionRouter(FLEET, "r1", None)
    assert plain.profile_key(far) == keys.profile_key(FLEET, "r1") and plain.listen_key == keys.profile_key(FLEET, "r1")


def test_a_message_is_forgotten_once_every_region_it_went_to_has_acknowledged_it(tmp_path: Path) -> None:
    pending = Pending(tmp_path / "unacked")
    both = keys.region_key(FLEET, "r1", "profile", ["east", "middle"])
    one = keys.region_key(FLEET, "r1", "profile", ["east"])
    for seq, key in ((0, both), (1, one), (2, both)):
        assert pending.add(key, encode(_profile("r1", seq, 0.0, [(0.1, 0.0, 0.0)])))
    assert pending.ack(7, 3, 0, "east") == 1  # seq 1 went to east only
    assert len(pending) == 2
    # offered again, an entry goes only to the regions still waiting for it
    assert sorted(k for k, _ in pending.due(time.monotonic() + 10, 1.0)) == [keys.region_key(FLEET, "r1", "profile",
                                                                                           ["middle"])] * 2
    assert pending.ack(7, 1, 0, "middle") == 1  # seq 0: now both have it
    assert pending.ack(7, 3, 0, "west") == 0  # a region it never went to acknowledges nothing of it
    assert pending.ack(7, 3, 0, None) == 1  # the whole fleet's service holds all of it
    assert len(pending) == 0


def test_access_control_lets_routers_forward_and_robots_see_regional_subscriptions_but_put_only_their_own() -> None:
    from triscan.protocol.acl import identity_rules

    def allowed(rules: list[dict[str, Any]], flow: str, message: str) -> set[str]:
        return {k for r in rules if flow in r["flows"] and message in r["messages"] for k in r["key_exprs"]}

    robot = identity_rules(FLEET, "r1", "robot")
    assert allowed(robot, "ingress", "put") == {f"triscan/{FLEET}/robot/r1/**"}  # its regional keys are under it
    assert f"triscan/{FLEET}/robot/*/profile/**" in allowed(robot, "egress", "declare_subscriber")
    assert allowed(robot, "egress", "put") == {f"triscan/{FLEET}/fusion/ack/r1/**"}  # its acks, every region's
    base = identity_rules(FLEET, "base-west", "base")
    for message in ("put", "declare_subscriber", "liveliness_token", "query", "reply", "declare_queryable"):
        # another router of the mesh: what it may send, it may be sent
        assert allowed(base, "ingress", message) <= allowed(base, "egress", message), message
    assert f"triscan/{FLEET}/robot/*/profile/**" in allowed(base, "ingress", "put")
    assert f"triscan/{FLEET}/robot/*/cmd/**" not in allowed(base, "ingress", "put")  # commands are queries
    operator = identity_rules(FLEET, "op", "operator")
    assert f"triscan/{FLEET}/fusion/export/**" in allowed(operator, "ingress", "query")
    viewer = identity_rules(FLEET, "v", "viewer")
    assert not any("export" in k for k in allowed(viewer, "ingress", "query"))


def _obstacle(i: int, kind: str, x: float, y: float, w: float = 60.0, length: float = 60.0) -> Obstacle:
    return Obstacle(id=i, kind=kind, x_m=x, y_m=y, height_mm=80.0, width_mm=w, length_mm=length, robots_needed=None,
                    feasible=False, rule="r", bridge_robots=None, top_depth_known=None, observed_by=("r1",),
                    points=10, confidence=1.0, verdict="impassable")


def test_the_merge_keeps_one_entry_per_obstacle_owned_by_the_region_it_lies_in() -> None:
    site = the_site()
    west, middle, east = (site.region(n) for n in REGIONS)
    # a block on the west/middle boundary (x = -0.2) seen by both; a wall in middle seen whole by both,
    # a block deep in east that only west saw (a robot west never heard of): dropped; one only middle saw
    parts = [
        RegionPart("west", west, (_obstacle(1, "obstacle", -0.21, 0.0), _obstacle(2, "wall", -0.05, 0.5, 20, 300),
                                  _obstacle(3, "obstacle", 0.8, 0.0)), margin_m=MARGIN_M),
        RegionPart("middle", middle, (_obstacle(1, "obstacle", -0.185, 0.002),
                                      _obstacle(2, "wall", -0.04, 0.52, 20, 300), _obstacle(3, "step", 0.1, -0.5)),
                   margin_m=MARGIN_M),
        RegionPart("east", east, (), margin_m=MARGIN_M),
    ]
    merged = merge_obstacles(parts)
    assert [(o.id, o.kind, o.x_m) for o in merged] == [(1, "obstacle", -0.185), (2, "wall", -0.04), (3, "step", 0.1)]
    assert same_obstacle(_obstacle(1, "step", 0.0, 0.0, 300, 300), _obstacle(2, "obstacle", 0.1, 0.0))  # a partial view
    assert not same_obstacle(_obstacle(1, "hole", 0.0, 0.0), _obstacle(2, "obstacle", 0.0, 0.0))
    assert not same_obstacle(_obstacle(1, "obstacle", 0.0, 0.0), _obstacle(2, "obstacle", 0.2, 0.0))
    # one service: its entries as they were (renumbered)
    alone = merge_obstacles([RegionPart("", None, parts[0].obstacles)])
    assert [o.x_m for o in alone] == [-0.21, -0.05, 0.8]


# ----------------------------------------------------------------------------- over Zenoh


@dataclass
class Arena:
    scene: Any
    scene_file: Path
    scan: Any
    messages: list[Profile | SweepDone]


@pytest.fixture(scope="module")
def arena(tmp_path_factory: pytest.TempPathFactory) -> Arena:
    from triscan.tools.arena_gen import generate_scene, scene_to_toml
    from triscan.tools.fleetscan import raycast_scene

    scene = generate_scene(SEED, robots=len(ROBOTS))
    path = tmp_path_factory.mktemp("arena") / "arena.toml"
    path.write_text(scene_to_toml(scene))
    scan = raycast_scene(scene, seed=SEED)
    # sweep 1 of each robot (the ray caster numbers it 0; an agent's first sweep is 1)
    msgs = [replace(m, sweep_id=1) for m in scan.messages]
    return Arena(scene, path, scan, msgs)


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from triscan.protocol.pki import FleetCA

    ca = FleetCA.init(tmp_path_factory.mktemp("keys") / "ca", FLEET)
    for r in REGIONS:  # one base station per region: each router sees the others as base identities
        ca.issue(f"base-{r}", "base", ("127.0.0.1",))
    for rid in ROBOTS:
        ca.issue(rid)
    ca.issue("op", "operator")
    return ca.dir


class Service:
    """``python -m triscan.fusion.service --site --region`` with its output in a file."""

    def __init__(self, args: list[str], log: Path) -> None:
        self.log = log
        self._fh = log.open("ab")
        self.proc = subprocess.Popen([sys.executable, "-m", "triscan.fusion.service", *args], stdout=self._fh,
                                     stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1"))

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def wait_for(self, needle: str, count: int = 1, timeout_s: float = 60.0) -> None:
        ok = _wait(lambda: self.text().count(needle) >= count or self.proc.poll() is not None, timeout_s)
        assert ok and self.text().count(needle) >= count, self.text()

    def stop(self, sig: int = signal.SIGTERM) -> int:
        self.proc.send_signal(sig)
        rc = self.proc.wait(60)
        self._fh.close()
        return rc


class Robot:
    """A real agent (its MCU simulated on a pty) on its own mTLS session, fed recorded Profiles."""

    def __init__(self, rid: str, arena: Arena, fleet: Path, site: Site, endpoint: str, spool: Path) -> None:
        from triscan.agent.mcu import SerialMcuLink
        from triscan.agent.node import Agent
        from triscan.agent.settings import AgentSettings
        from triscan.protocol.pki import KeyFolder
        from triscan.protocol.session import client_config, open_session
        from triscan.sim_scenes.plugin import SimRobot

        self.sim = SimRobot(str(arena.scene_file), rid, seed=1)
        self.mcu = SerialMcuLink(self.sim.serial_port)
        settings = AgentSettings(robot_id=rid, fleet=FLEET, spool_dir=spool, site=site, reoffer_s=1.0,
                                 ack_wait_s=20.0, status_period_s=30.0)
        self.session = open_session(client_config([endpoint], identity=KeyFolder.load(fleet / rid)))
        self.agent = Agent(settings, self.session, self.mcu, {})
        boot = self.agent.boot_id
        mine = [replace(m, boot_id=boot) for m in arena.messages if m.robot_id == rid]
        self.profiles = [m for m in mine if isinstance(m, Profile)]
        self.done = next(m for m in mine if isinstance(m, SweepDone))

    def close(self) -> None:
        self.agent.close(drain_s=5.0)
        self.session.close()
        self.mcu.close()
        self.sim.close()


def _obstacle_table(obstacles: list[Obstacle]) -> str:
    return "\n".join(f"  {o.kind:8s} ({o.x_m:+.3f}, {o.y_m:+.3f}) w {o.width_mm:.1f} l {o.length_mm:.1f} "
                     f"h {o.height_mm:.1f} {o.verdict} {o.robots_needed}" for o in obstacles)


#: sizes may differ by 5 mm (the issue's tolerance) and the 0.1 mm the JSON rounds to: a service refits its floor
#: when its map has grown by ``floor_refit_growth`` (fusion.toml), so services on different shares of the
#: Profiles fit it at different moments, and a size on the edge of a voxel moves by one voxel (5 mm)
DIMENSION_TOLERANCE_MM = 5.0 + 0.1


def match_entries(merged: list[Obstacle], single: list[Obstacle]) -> list[str]:
    """What differs between the merged site and one service: each of one service's entries must have
    one merged entry of its kind with the centre within 10 mm, sizes within 5 mm, the same verdict and
    robots needed; and no merged entry is left over."""
    problems, used = [], set()
    for o in single:
        cands = [m for m in merged if m.kind == o.kind and m.id not in used
                 and 1e3 * math.hypot(m.x_m - o.x_m, m.y_m - o.y_m) <= 10.0]
        if not cands:
            problems.append(f"no merged entry for {o.kind} at ({o.x_m:.3f}, {o.y_m:.3f})")
            continue
        m = min(cands, key=lambda m: math.hypot(m.x_m - o.x_m, m.y_m - o.y_m))
        used.add(m.id)
        for name in ("width_mm", "length_mm", "height_mm"):
            a, b = getattr(m, name), getattr(o, name)
            if not (math.isinf(a) and math.isinf(b)) and abs(a - b) > DIMENSION_TOLERANCE_MM:
                problems.append(f"{o.kind} at ({o.x_m:.3f}, {o.y_m:.3f}): {name} {a:.1f} merged, {b:.1f} alone")
        if (m.verdict, m.robots_needed) != (o.verdict, o.robots_needed):
            problems.append(f"{o.kind} at ({o.x_m:.3f}, {o.y_m:.3f}): {m.verdict}/{m.robots_needed} merged, "
                            f"{o.verdict}/{o.robots_needed} alone")
    problems += [f"merged entry {m.kind} at ({m.x_m:.3f}, {m.y_m:.3f}) has no match" for m in merged
                 if m.id not in used]
    return problems


def one_service(messages: list[Profile | SweepDone], tmp_path: Path, site: Site) -> tuple[list[Obstacle], Any]:
    """One service for the whole fleet (in process, on its own router, no site) fed the same messages on the
    site's keys, which it takes as it takes the keys without regions: its export's entries and cloud."""
    from triscan.fusion.bundle import unpack
    from triscan.fusion.export import read_ply
    from triscan.fusion.fuser import Fuser
    from triscan.fusion.service import FusionService, export_key
    from triscan.fusion.settings import FusionSettings
    from triscan.protocol.session import (
        client_config,
        data_publisher,
        first_reply,
        local_endpoint,
        open_session,
        router_config,
        wait_for_subscribers,
    )

    ep = local_endpoint()
    settings = FusionSettings(fleet=FLEET)
    with open_session(router_config([ep])) as router, open_session(client_config([ep])) as client:
        service = FusionService(Fuser(settings), router, settings)
        try:
            pubs: dict[str, Any] = {}
            for m in messages:
                router = RegionRouter(FLEET, m.robot_id, site)
                key = router.profile_key(m) if isinstance(m, Profile) else router.sweep_key()
                if key not in pubs:
                    pubs[key] = data_publisher(client, key)
                    assert wait_for_subscribers(pubs[key], 10.0)
                pubs[key].put(encode(m))
            n = sum(isinstance(m, Profile) for m in messages)
            assert _wait(lambda: service.fuser.counters.profiles == n, 30)
            reply = first_reply(client, export_key(FLEET), 60.0)
            assert reply is not None and reply.ok is not None
            files = unpack(reply.ok.payload.to_bytes(), tmp_path / "one-service")
        finally:
            for pub in pubs.values():
                pub.undeclare()
            service.close()
    return ([Obstacle.from_json(e) for e in json.loads(files["obstacles"].read_text())["obstacles"]],
            read_ply(files["ply"]))


@pytest.fixture
def services(fleet: Path, tmp_path: Path) -> Iterator[dict[str, Any]]:
    from triscan.protocol.session import local_endpoint

    site_file = tmp_path / "site.toml"
    site_file.write_text(site_to_toml(the_site()))
    eps = {r: local_endpoint() for r in REGIONS}
    running: dict[str, Service] = {}

    def start(region: str) -> Service:
        args = ["--keys", str(fleet / f"base-{region}"), "--site", str(site_file), "--region", region,
                "--state", str(tmp_path / "state" / region), "--listen", eps[region], "--log-level", "WARNING"]
        for other in REGIONS:  # a full mesh: each router connects to the others (a router down is retried)
            if other != region:
                args += ["--connect", eps[other]]
        running[region] = Service(args, tmp_path / f"{region}.log")
        return running[region]

    for r in REGIONS:
        start(r)
    for r in REGIONS:
        running[r].wait_for("listening on")
    yield {"start": start, "running": running, "endpoints": eps, "site_file": site_file}
    for svc in running.values():
        if svc.proc.poll() is None:
            svc.stop(signal.SIGKILL)


def test_three_regional_services_meshed_give_one_services_map(arena: Arena, fleet: Path, services: dict[str, Any],
                                                             tmp_path: Path) -> None:
    from triscan.fusion.service import main as fusion_main
    from triscan.protocol import FusionStatus
    from triscan.protocol.pki import KeyFolder
    from triscan.protocol.session import client_config, open_session
    from triscan.tools import fleetscan
    from triscan.tools.bench_obstacles import lit_object, score_scene

    site = the_site()
    eps, running = services["endpoints"], services["running"]
    profiles = [m for m in arena.messages if isinstance(m, Profile)]
    # what each region must end up with: the Profiles whose evidence lies within its margin
    expected = {r: sum(r in RegionRouter(FLEET, p.robot_id, site).regions_of_profile(p) for p in profiles)
                for r in REGIONS}
    assert all(0 < n < len(profiles) for n in expected.values()), expected  # routed, not broadcast
    assert sum(expected.values()) > len(profiles)  # Profiles near a boundary reach both sides

    statuses: dict[str, FusionStatus] = {}
    op = open_session(client_config([eps["west"]], identity=KeyFolder.load(fleet / "op")))
    op.declare_subscriber(f"triscan/{FLEET}/fusion/status/*", lambda s: statuses.__setitem__(
        keys.parse_key(str(s.key_expr)).regions[0], decode(s.payload.to_bytes())))
    live = SiteSummary(site)  # the regions' live summaries (fusion/obstacles/<region>), merged as they come
    live.subscribe(op, FLEET)
    # robots on every router: each sends to the services its Profiles concern, wherever they are
    robots = [Robot(rid, arena, fleet, site, eps[REGIONS[i % 3]], tmp_path / "spool") for i, rid in enumerate(ROBOTS)]
    try:
        assert _wait(lambda: all(r.agent._listening() for r in robots), 30)
        half = min(len(r.profiles) for r in robots) // 2
        for r in robots:
            for p in r.profiles[:half]:
                r.agent.publish_profile(p)
        first = {reg: sum(reg in RegionRouter(FLEET, p.robot_id, site).regions_of_profile(p)
                          for r in robots for p in r.profiles[:half]) for reg in REGIONS}
        assert _wait(lambda: all(reg in statuses and statuses[reg].profiles_accepted >= first[reg]
                                 for reg in REGIONS), 30), (statuses, first)
        # the middle service crashes (no final checkpoint): what it accepted is in its write-ahead log
        assert running["middle"].stop(signal.SIGKILL) != 0
        for r in robots:  # the robots go on meanwhile: what only middle needed waits, unacknowledged
            for p in r.profiles[half:]:
                r.agent.publish_profile(p)
            r.agent.publish_sweep_done(r.done)
        time.sleep(1.5)
        statuses.pop("middle", None)
        services["start"]("middle").wait_for("listening on", count=2)
        # everything acknowledged by every region it went to (the agents' unacknowledged stores empty); 60 s
        # was not always enough on a fresh clone (the re-offers to the restarted region wait while its
        # acknowledgements still advance, then come every few seconds): the test is of what arrives
        assert _wait(lambda: all(len(r.agent.outbox.pending) == 0 for r in robots), 180), \
            {r.agent.settings.robot_id: len(r.agent.outbox.pending) for r in robots}
        assert _wait(lambda: all(reg in statuses and statuses[reg].profiles_accepted == expected[reg]
                                 for reg in REGIONS), 30), (statuses, expected)
        assert all(statuses[reg].profiles_rejected == 0 for reg in REGIONS), statuses
        # one query on fusion/export/** that every service answers, asked through the east router
        out = tmp_path / "export"
        rc = fusion_main(["export", "--keys", str(fleet / "op"), "--connect", eps["east"], "--out", str(out),
                          "--site", str(services["site_file"]), "--timeout-s", "60", "--log-level", "WARNING"])
        assert rc == 0
        doc = json.loads((out / "obstacles.json").read_text())
        merged = [Obstacle.from_json(e) for e in doc["obstacles"]]
        # the live merge comes to the export's once the last summaries are out
        assert _wait(lambda: live.regions == REGIONS and not match_entries(live.merged(), merged), 30), \
            match_entries(live.merged(), merged)
        assert live.rejected == 0
    finally:
        for r in robots:
            r.close()
        op.close()
    assert doc["regions"] == sorted(REGIONS) and doc["frame_id"] == "map"
    for r in REGIONS:
        assert (out / r / "fused.ply").exists() and (out / r / "region.json").exists()
    from triscan.fusion.export import read_ply

    site_cloud = read_ply(out / "fused.ply")  # each region's voxels in its own region: the whole map, once
    assert sorted(site_cloud.robot_ids) == list(ROBOTS)
    # one service for the whole fleet on the same Profiles
    single, single_cloud = one_service(arena.messages, tmp_path, site)
    assert abs(len(site_cloud.points) - len(single_cloud.points)) <= 0.01 * len(single_cloud.points)
    problems = match_entries(merged, single)
    tables = f"\nmerged:\n{_obstacle_table(merged)}\nalone:\n{_obstacle_table(single)}"
    assert not problems, "\n".join(problems) + tables

    def observed(t: Any) -> bool:
        return lit_object(arena.scan, t)

    def deciding(t: Any) -> bool:
        return fleetscan.deciding_observed(arena.scan, t, extractable_only=True)

    assert score_scene(SEED, arena.scene, merged, None, observed, deciding).false_safe == 0
    assert score_scene(SEED, arena.scene, single, None, observed, deciding).false_safe == 0
    for r in REGIONS:
        assert running[r].stop() == 0, running[r].text()
