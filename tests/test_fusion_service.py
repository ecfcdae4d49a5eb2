"""triscan-fusion over real Zenoh: an embedded router on 127.0.0.1 (multicast off), real clients.

In-process: one service with its router, a client that publishes two synthetic robots' sweeps
(boxes on a floor), duplicates and malformed messages, holds liveliness tokens, queries the cloud
and the export, and listens to the summaries and the status. As subprocesses (``python -m
triscan.fusion.service``): SIGTERM exports and exits 0, a restart on the same ``--state`` restores
the same voxels and keeps dropping duplicates, ``--record`` + ``triscan-fusion replay`` gives the
live map, a corrupt checkpoint exits 2 with a message.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import procs
import pytest

from triscan.fusion.export import read_occupancy, read_ply
from triscan.fusion.fuser import Fuser
from triscan.fusion.service import FusionService, export_key, main
from triscan.fusion.settings import FusionSettings
from triscan.protocol import FusionStatus, ObstacleSummary, decode, encode, keys
from triscan.protocol.messages import OBSTACLE_JSON_KEYS as JSON_KEYS
from triscan.protocol.session import (
    client_config,
    data_publisher,
    declare_alive,
    first_reply,
    local_endpoint,
    open_session,
    router_config,
    wait_for_subscribers,
)
from triscan.tools.bench_fusion import Box, ScanSettings, SweepOf, SyntheticRobot, SyntheticScene, sweep

FLEET = "t"
SCENE = SyntheticScene((Box(0.35, 0.05, 0.08, 0.12, 0.08, 0.3), Box(0.45, -0.15, 0.10, 0.06, 0.12, -0.5),
                        Box(0.22, -0.06, 0.07, 0.07, 0.06, 0.9)))
SCAN = ScanSettings(profiles=30, points=400)


def _wait(predicate: Callable[[], object], timeout_s: float = 30.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return bool(predicate())


@pytest.fixture(scope="module")
def sweeps() -> list[SweepOf]:
    rng = np.random.default_rng(11)
    # r1 reports that it knows its pose (0.3 mm, 0.03 deg), r2 that it is unsure (10 mm, 1 deg)
    robots = [SyntheticRobot("r1", 0.0, 0.0, 0.0, boot_id=1, odom_sigma=(3e-4, 3e-4, math.radians(0.03))),
              SyntheticRobot("r2", 0.03, 0.10, -0.2, (0.012, -0.009, math.radians(1.5)), boot_id=2,
                             odom_sigma=(0.01, 0.01, math.radians(1.0)))]
    return [sweep(SCENE, r, rng, SCAN) for r in robots]


#: the module's fleet (robots r1, r2, r7, the base station on 127.0.0.1): set by the ``fleet_keys`` fixture
KEYS: Path = Path()


@pytest.fixture(scope="module", autouse=True)
def fleet_keys(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The services here run secured: a throw-away fleet CA for the module."""
    global KEYS
    from triscan.protocol.pki import FleetCA

    ca = FleetCA.init(tmp_path_factory.mktemp("keys") / "ca", FLEET)
    ca.issue("base", "base", ("127.0.0.1",))
    for rid in ("r1", "r2", "r7"):
        ca.issue(rid)
    KEYS = ca.dir
    return ca.dir


def secured(*args: str) -> list[str]:
    """A service's CLI flags as the base station of the module's fleet."""
    return [*args, "--keys", str(KEYS / "base")]


def secure_router(ep: str) -> Any:
    from triscan.protocol.pki import KeyFolder
    from triscan.protocol.session import secure_router_config

    return secure_router_config(KeyFolder.load(KEYS / "base"), [ep])


class Client:
    """Robot-side Zenoh clients: publish what robots would, and what a broken one might.

    Secured (the default), each robot publishes from its own session with its own certificate (the
    router's access control lets it put under its own keys only), and :attr:`session` is the base
    station's own client (status, summaries, queries).
    """

    def __init__(self, endpoint: str, secure: bool = True) -> None:
        from triscan.protocol.pki import KeyFolder

        self.endpoint, self.secure = endpoint, secure
        identity = KeyFolder.load(KEYS / "base") if secure else None
        self.session = open_session(client_config([endpoint], identity=identity))
        self._robots: dict[str, Any] = {}
        self._pubs: dict[str, Any] = {}

    def robot(self, rid: str) -> Any:
        """The session robot ``rid`` publishes from."""
        from triscan.protocol.pki import KeyFolder

        if not self.secure:
            return self.session
        if rid not in self._robots:
            self._robots[rid] = open_session(client_config([self.endpoint], identity=KeyFolder.load(KEYS / rid)))
        return self._robots[rid]

    def put(self, key: str, payload: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            rid = keys.parse_key(key).robot
            pub = self._pubs[key] = data_publisher(self.robot(rid) if rid else self.session, key)
            assert wait_for_subscribers(pub, 10.0), f"no subscriber on {key}"
        pub.put(payload)

    def publish(self, sw: SweepOf, profiles: slice = slice(None), done: bool = True) -> None:
        rid = sw.robot.robot_id
        for p in sw.profiles[profiles]:
            self.put(keys.profile_key(FLEET, rid), encode(p))
        if done and sw.done is not None:
            self.put(keys.sweep_key(FLEET, rid), encode(sw.done))

    def get(self, selector: str, timeout_s: float = 60.0) -> bytes:
        reply = first_reply(self.session, selector, timeout_s)
        assert reply is not None, f"no reply to {selector}"
        if reply.ok is None:
            raise AssertionError(reply.err.payload.to_bytes().decode(errors="replace"))
        return bytes(reply.ok.payload.to_bytes())

    def close(self) -> None:
        for p in self._pubs.values():
            p.undeclare()
        for sess in self._robots.values():
            sess.close()
        self.session.close()


# ----------------------------------------------------------------------------- in-process service


class Live:
    """The in-process service after the client published everything."""

    def __init__(self, service: FusionService, client: Client, summaries: list[ObstacleSummary],
                 statuses: list[FusionStatus], n_profiles: int, endpoint: str) -> None:
        self.service, self.client, self.summaries, self.statuses = service, client, summaries, statuses
        self.n_profiles, self.endpoint = n_profiles, endpoint


@pytest.fixture(scope="module")
def live(sweeps: list[SweepOf]) -> Iterator[Live]:
    ep = local_endpoint()
    settings = FusionSettings(fleet=FLEET)
    with open_session(secure_router(ep)) as router:
        service = FusionService(Fuser(settings), router, settings)
        client = Client(ep)
        summaries: list[ObstacleSummary] = []
        statuses: list[FusionStatus] = []
        lock = threading.Lock()

        def collect(into: list[Any]) -> Callable[[Any], None]:
            def cb(sample: Any) -> None:
                with lock:
                    into.append(decode(sample.payload.to_bytes()))
            return cb

        subs = [client.session.declare_subscriber(keys.fusion_key(FLEET, "obstacles"), collect(summaries)),
                client.session.declare_subscriber(keys.fusion_key(FLEET, "status"), collect(statuses))]
        tokens = [declare_alive(client.robot("r1"), FLEET, "r1"), declare_alive(client.robot("r2"), FLEET, "r2")]
        assert _wait(lambda: service.robots_alive == ("r1", "r2"))
        tokens[1].undeclare()
        assert _wait(lambda: service.robots_alive == ("r1",))
        for sw in sweeps:
            client.publish(sw)
        n = sum(len(sw.profiles) for sw in sweeps)
        # duplicates: a spool re-sent after a crash
        client.publish(sweeps[0], slice(0, 5), done=False)
        # malformed: garbage bytes, and a Profile of r1 on r2's key
        client.put(keys.profile_key(FLEET, "r1"), b"\x00garbage")
        client.put(keys.profile_key(FLEET, "r2"), encode(sweeps[0].profiles[0]))
        assert _wait(lambda: service.fuser.counters.duplicates == 5 and service.engine.rejected() == 2)
        assert service.engine.wait_idle(30)
        # the background alignment (a worker process) settles r2 after the SweepDones
        assert _wait(lambda: all(r.settled for r in service.fuser.robots.values()), 60)
        try:
            yield Live(service, client, summaries, statuses, n, ep)
        finally:
            for s in subs:
                s.undeclare()
            tokens[0].undeclare()
            client.close()
            service.close()


def test_map_fills_and_duplicates_and_malformed_are_counted(live: Live) -> None:
    c = live.service.fuser.counters
    assert c.profiles == live.n_profiles
    assert c.duplicates == 5
    assert live.service.engine.receiver.stats().rejected == 2
    assert live.service.fuser.counters.points == sum(
        r.points for r in live.service.fuser.robots.values())
    voxels = len(live.service.fuser.fused()[0])
    assert 1000 < voxels < c.points
    assert set(live.service.fuser.robot_ids) == {"r1", "r2"}


def test_status_is_published_with_the_counters(live: Live) -> None:
    def latest() -> FusionStatus | None:
        return live.statuses[-1] if live.statuses else None

    voxels = len(live.service.fuser.fused()[0])
    obstacles = len(live.service.fuser.obstacles())
    # the status reports the last summary's voxels and obstacles (it computes none of its own): at most
    # a summary behind the map
    assert _wait(lambda: (s := latest()) is not None and s.profiles_accepted == live.n_profiles
                 and s.voxels == voxels and s.obstacles == obstacles, 10), (latest(), voxels, obstacles)
    s = latest()
    assert s is not None
    assert s.fleet == FLEET and s.robots_alive == ("r1",)
    assert s.profiles_duplicate == 5 and s.profiles_rejected == 2
    assert s.obstacles > 0


def test_summary_is_published_when_it_changes(live: Live) -> None:
    assert _wait(lambda: live.summaries and len(live.summaries[-1].obstacles) >= 3, 20)
    seqs = [s.seq for s in live.summaries]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    for a, b in zip(live.summaries, live.summaries[1:], strict=False):  # only changes are sent
        assert [o.to_json() for o in a.obstacles] != [o.to_json() for o in b.obstacles]
    last = live.summaries[-1]
    raised = [o for o in last.obstacles if o.kind != "gateway"]
    assert len(raised) >= 3
    heights = sorted(o.height_mm for o in raised)[-3:]
    assert np.allclose(heights, [60, 80, 120], atol=8), heights
    # nothing changes while nothing arrives: no new summary
    time.sleep(0.3)
    n = len(live.summaries)
    time.sleep(0.5)
    assert len(live.summaries) == n


def test_cloud_query_returns_ply_every_reader_opens(live: Live, tmp_path: Path) -> None:
    import open3d as o3d
    import plyfile
    import trimesh

    data = live.client.get(keys.fusion_key(FLEET, "cloud"))
    assert data.startswith(b"ply\nformat binary_little_endian 1.0")
    path = tmp_path / "cloud.ply"
    path.write_bytes(data)
    c, n, _m = live.service.fuser.fused()
    assert len(o3d.io.read_point_cloud(path).points) == len(c)
    tm = trimesh.load(path)
    assert isinstance(tm, trimesh.PointCloud) and len(tm.vertices) == len(c)
    ply = plyfile.PlyData.read(str(path))
    assert ply["vertex"].count == len(c)
    assert set(np.unique(ply["vertex"]["robot"])) == {0, 1}
    ours = read_ply(path)
    # the PLY names the robots in the map's index order (which came first is the liveliness events' order)
    assert ours.robot_ids == live.service.fuser.robot_ids and sorted(ours.robot_ids) == ["r1", "r2"]
    assert np.allclose(ours.points, c, atol=1e-6)
    assert np.array_equal(ours.extras["count"], n)


def test_export_query_returns_the_files(live: Live, tmp_path: Path) -> None:
    from triscan.fusion.bundle import unpack

    out = tmp_path / "export"
    paths = unpack(live.client.get(export_key(FLEET)), out)  # the caller writes them; the service wrote nothing
    assert set(paths) == {"ply", "obstacles", "topview", "occupancy", "occupancy_yaml"}
    assert {p.parent for p in paths.values()} == {out}
    occ, _, res = read_occupancy(out / "occupancy.pgm")
    assert res == pytest.approx(0.01) and (occ == 0).any() and (occ == 100).any()
    doc = json.loads((out / "obstacles.json").read_text())
    assert len(doc["obstacles"]) >= 3
    for ob in doc["obstacles"]:
        assert set(JSON_KEYS) <= set(ob)
    assert (out / "topview.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    cloud = read_ply(out / "fused.ply")
    assert len(cloud.points) == len(live.service.fuser.fused()[0])
    # r2's odometry was off by 15 mm / 1.5 deg; the export aligned it
    corr = live.service.fuser.robots["r2"].correction
    assert live.service.fuser.robots["r2"].settled
    assert abs(math.degrees(math.atan2(corr[1, 0], corr[0, 0])) + 1.5) < 0.2


def test_export_query_error_is_a_reply_not_a_crash(live: Live, tmp_path: Path) -> None:
    with pytest.raises(AssertionError, match="color_by"):
        live.client.get(f"{export_key(FLEET)}?color_by=height")
    # no request names a path the service writes to
    with pytest.raises(AssertionError, match="out= is not accepted"):
        live.client.get(f"{export_key(FLEET)}?out={tmp_path / 'elsewhere'}")
    assert not (tmp_path / "elsewhere").exists()
    assert live.service.fuser.counters.profiles == live.n_profiles


def test_profiles_lost_on_the_way_are_asked_for_and_arrive(tmp_path: Path) -> None:
    # a robot whose sweep lost three profiles on the way (what Zenoh's matching status can let
    # happen while a subscriber closes): the service sees the gap from the SweepDone, asks the
    # robot's cmd/resend for exactly those, and the map ends up complete
    rng = np.random.default_rng(5)
    sw = sweep(SCENE, SyntheticRobot("r7", 0.0, 0.0, 0.0, boot_id=77), rng, SCAN)
    withheld = {3, 4, 17}
    asked: list[str] = []
    ep = local_endpoint()
    settings = FusionSettings(fleet=FLEET, align=False, resend_after_s=0.3)
    with open_session(secure_router(ep)) as router:
        service = FusionService(Fuser(settings), router, settings)
        client = Client(ep)
        try:
            def on_resend(query: Any) -> None:  # the robot's side of cmd/resend
                params = dict(query.parameters)
                asked.append(str(params["seqs"]))
                assert int(params["boot"]) == 77
                for p in sw.profiles:
                    if p.seq in keys.parse_seqs(str(params["seqs"])):
                        client.put(keys.profile_key(FLEET, "r7"), encode(p))
                query.reply(query.key_expr, json.dumps({"resent": 3, "missing": ""}))

            client.robot("r7").declare_queryable(keys.cmd_key(FLEET, "r7", "resend"), on_resend)
            for p in sw.profiles:
                if p.seq not in withheld:
                    client.put(keys.profile_key(FLEET, "r7"), encode(p))
            assert sw.done is not None
            client.put(keys.sweep_key(FLEET, "r7"), encode(sw.done))
            fuser = service.fuser
            assert _wait(lambda: fuser.counters.profiles == len(sw.profiles), 30.0), fuser.counters
            # asked for exactly the gap (again, if the answer took longer than resend_after_s)
            assert asked[0] == "3-4,17" and all(set(keys.parse_seqs(a)) <= withheld for a in asked)
            assert fuser.counters.profiles_missed == 3 and fuser.counters.resend_requests >= 1
            time.sleep(1.0)  # once complete, nothing more is asked for and nothing is counted lost
            n_asked = len(asked)
            time.sleep(1.0)
            assert len(asked) == n_asked and fuser.counters.profiles_lost == 0
        finally:
            client.close()
            service.close()


def test_live_robots_near_each_other_are_given_different_laser_slots(tmp_path: Path) -> None:
    """``laser_slots``: from the robots' corrected poses the service assigns slots
    (``assign_slots``) and sends each robot its own over ``cmd/laser_slot``, through the secured
    router; robots near each other get different ones, and a slot is sent again only when it changes."""
    from triscan.protocol.session import declare_alive

    rng = np.random.default_rng(6)
    robots = {"r1": SyntheticRobot("r1", 0.0, 0.0, 0.0, boot_id=11), "r7": SyntheticRobot("r7", 0.0, 0.4, 0.0,
                                                                                          boot_id=17)}
    sweeps = {rid: sweep(SCENE, r, rng, ScanSettings(profiles=4, points=100)) for rid, r in robots.items()}
    asked: dict[str, list[tuple[int, int]]] = {rid: [] for rid in robots}
    ep = local_endpoint()
    settings = FusionSettings(fleet=FLEET, align=False, laser_slots=True, laser_conflict_m=1.0)
    with open_session(secure_router(ep)) as router:
        service = FusionService(Fuser(settings), router, settings)
        client = Client(ep)
        try:
            tokens = []
            for rid in robots:
                def on_slot(query: Any, rid: str = rid) -> None:  # the robot's side of cmd/laser_slot
                    params = dict(query.parameters)
                    asked[rid].append((int(params["slot"]), int(params["slots"])))
                    query.reply(query.key_expr, json.dumps({"slot": int(params["slot"])}))

                client.robot(rid).declare_queryable(keys.cmd_key(FLEET, rid, "laser_slot"), on_slot)
                tokens.append(declare_alive(client.robot(rid), FLEET, rid))
                client.publish(sweeps[rid])
            assert _wait(lambda: all(asked.values()), 30.0), asked
            (a,), (b,) = asked["r1"], asked["r7"]
            assert a[1] == b[1] == 2 and a[0] != b[0]  # 400 mm apart: two slots, one each
            # the service records a slot once the robot's reply is back: a moment after the robot saw it
            assert _wait(lambda: len(service.slots_sent) == 2, 10.0), service.slots_sent
            assert service.slots_sent == {"r1": a, "r7": b}
            time.sleep(2.5)  # nothing changed: nothing sent again
            assert [len(v) for v in asked.values()] == [1, 1]
        finally:
            client.close()
            service.close()


# ----------------------------------------------------------------------------- the CLI as a process


class Proc:
    """``python -m triscan.fusion.service ARGS`` with its output in a file."""

    def __init__(self, args: list[str], log: Path) -> None:
        self.log = log
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self._fh = log.open("wb")
        self.proc = subprocess.Popen([sys.executable, "-m", "triscan.fusion.service", *args],
                                     stdout=self._fh, stderr=subprocess.STDOUT, env=env)

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def wait_for(self, needle: str, timeout_s: float = 60.0) -> None:
        ok = _wait(lambda: needle in self.text() or self.proc.poll() is not None, timeout_s)
        assert ok and needle in self.text(), self.text()

    def terminate(self) -> int:
        self.proc.send_signal(signal.SIGTERM)
        rc = self.proc.wait(60)
        self._fh.close()
        return rc


def _status_of(client: Client) -> Callable[[], FusionStatus | None]:
    box: list[FusionStatus] = []
    client.session.declare_subscriber(keys.fusion_key(FLEET, "status"),
                                      lambda s: box.append(decode(s.payload.to_bytes())))
    return lambda: box[-1] if box else None


def _voxels(state: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    f = Fuser.restore(state, FusionSettings(fleet=FLEET))
    return {rid: (r.voxmap.keys(), r.voxmap.counts()) for rid, r in f.robots.items()}


def test_sigterm_exports_restart_restores_and_replay_matches(sweeps: list[SweepOf], tmp_path: Path) -> None:
    ep = local_endpoint()
    state, rec = tmp_path / "state", tmp_path / "live.mcap"
    base = secured("--listen", ep, "--fleet", FLEET, "--state", str(state), "--log-level", "WARNING")
    n = sum(len(sw.profiles) for sw in sweeps)

    first = Proc([*base, "--record", str(rec)], tmp_path / "first.log")
    first.wait_for("listening on")
    client = Client(ep)
    status = _status_of(client)
    for sw in sweeps:
        client.publish(sw)
    assert _wait(lambda: (s := status()) is not None and s.profiles_accepted == n, 30), status()
    client.close()
    assert first.terminate() == 0, first.text()
    assert "exported" in first.text()
    for name in ("fused.ply", "obstacles.json", "topview.png", "state.json"):
        assert (state / name).exists(), name
    before = _voxels(state)
    live_cloud = read_ply(state / "fused.ply")

    # restart on the same state: same voxels, and the re-sent sweeps are duplicates
    second = Proc(base, tmp_path / "second.log")
    second.wait_for("listening on")
    client = Client(ep)
    status = _status_of(client)
    assert _wait(lambda: status() is not None, 10)
    s = status()
    assert s is not None and s.profiles_accepted == n and s.voxels == len(live_cloud.points)
    for sw in sweeps:
        client.publish(sw, done=False)
    assert _wait(lambda: (s := status()) is not None and s.profiles_duplicate == n, 30), status()
    assert status().profiles_accepted == n  # type: ignore[union-attr]
    client.close()
    assert second.terminate() == 0, second.text()
    after = _voxels(state)
    assert before.keys() == after.keys()
    for rid in before:
        assert np.array_equal(before[rid][0], after[rid][0]) and np.array_equal(before[rid][1], after[rid][1])

    # the recording replays to the live map
    out = tmp_path / "replayed"
    assert main(["replay", str(rec), "--out", str(out), "--fleet", FLEET, "--log-level", "WARNING"]) == 0
    replayed = read_ply(out / "fused.ply")
    assert len(replayed.points) == len(live_cloud.points)
    assert np.allclose(replayed.points, live_cloud.points, atol=1e-6)
    assert np.array_equal(replayed.extras["count"], live_cloud.extras["count"])


def _checkpoint(tmp_path: Path, sweeps: list[SweepOf]) -> Path:
    f = Fuser(FusionSettings(fleet=FLEET))
    for p in sweeps[0].profiles:
        f.ingest(p)
    state = tmp_path / "state"
    f.checkpoint(state)
    return state


@pytest.mark.parametrize("damage", ["state_json", "robot_npz", "voxel_size"])
def test_corrupt_checkpoint_is_a_clear_error(damage: str, sweeps: list[SweepOf], tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    state = _checkpoint(tmp_path, sweeps)
    extra: list[str] = []
    if damage == "state_json":
        (state / "state.json").write_text('{"version": 2, "robots": [')
        needle = "state.json"
    elif damage == "robot_npz":
        npz = next(state.glob("robot-r1-*.npz"))
        npz.write_bytes(npz.read_bytes()[:100])
        needle = npz.name
    else:
        extra = ["--voxel-mm", "10"]
        needle = "voxel size"
    rc = main(["--state", str(state), "--listen", local_endpoint(), "--no-multicast", "--insecure", *extra])
    err = capsys.readouterr().err
    assert rc == 2
    assert needle in err and "checkpoint" in err and "Traceback" not in err
    assert main(["export", "--state", str(state), "--out", str(tmp_path / "o"), *extra]) == 2
    assert needle in capsys.readouterr().err


def test_bad_config_and_busy_port_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "fusion.toml"
    cfg.write_text("[fusion]\nvoxel_mm = 5\n")
    assert main(["--config", str(cfg), "--listen", local_endpoint(), "--no-multicast", "--insecure"]) == 2
    assert "voxel_mm" in capsys.readouterr().err
    ep = local_endpoint()
    with open_session(router_config([ep])):
        assert main(["--listen", ep, "--no-multicast", "--insecure", "--fleet", FLEET]) == 2
    assert "cannot open the Zenoh router" in capsys.readouterr().err


def test_killed_service_restarts_from_its_periodic_checkpoint(sweeps: list[SweepOf], tmp_path: Path) -> None:
    ep = local_endpoint()
    state, cfg = tmp_path / "state", tmp_path / "fusion.toml"
    cfg.write_text(f'[fusion]\nfleet = "{FLEET}"\ncheckpoint_period_s = 0.3\n')
    base = secured("--listen", ep, "--config", str(cfg), "--state", str(state), "--log-level", "WARNING")
    n = len(sweeps[0].profiles)
    first = Proc(base, tmp_path / "first.log")
    first.wait_for("listening on")
    client = Client(ep)
    client.publish(sweeps[0])

    def checkpointed() -> bool:
        try:
            return bool(json.loads((state / "state.json").read_text())["counters"]["profiles"] == n)
        except (OSError, ValueError, KeyError):
            return False

    assert _wait(checkpointed, 30)
    client.close()
    assert _wait(lambda: len(procs.descendants(first.proc.pid)) >= 1, 30)  # the alignment worker
    children = procs.descendants(first.proc.pid)
    first.proc.kill()  # a crash: no shutdown export, no final checkpoint
    first.proc.wait(30)
    assert not (state / "fused.ply").exists()
    # its children die with it (the alignment worker, its resource tracker), none left to PID 1
    assert _wait(lambda: not [c for c in children if procs.alive(c)], 15), [procs.cmdline(c) for c in children]
    second = Proc(base, tmp_path / "second.log")
    second.wait_for("listening on")
    client = Client(ep)
    status = _status_of(client)
    client.publish(sweeps[0], slice(0, 10), done=False)  # the agent's spool, re-sent
    assert _wait(lambda: (s := status()) is not None and s.profiles_duplicate == 10, 30), status()
    assert status().profiles_accepted == n  # type: ignore[union-attr]
    client.close()
    assert second.terminate() == 0, second.text()
    assert (state / "fused.ply").exists()


def test_export_command_asks_the_running_service(
    live: Live, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``triscan-fusion export --out DIR`` with no --state: the running service writes the files."""
    out = tmp_path / "cli-export"
    assert main(["export", "--out", str(out), "--connect", live.endpoint, "--keys", str(KEYS / "base")]) == 0
    assert {"ply", "obstacles", "topview"} <= {line.split(":")[0] for line in capsys.readouterr().out.splitlines()}
    assert read_ply(out / "fused.ply").points.shape[1] == 3
    # keys of one fleet cannot ask for another's: a clear error, exit 2
    assert main(["export", "--out", str(out), "--fleet", "nobody", "--connect", live.endpoint,
                 "--keys", str(KEYS / "base"), "--timeout-s", "2"]) == 2
    assert "--fleet nobody but" in capsys.readouterr().err
    # no service answering (plain TCP to a router that speaks only TLS): a clear error, exit 2
    assert main(["export", "--out", str(out), "--connect", live.endpoint, "--no-multicast", "--insecure",
                 "--timeout-s", "2"]) == 2
    assert "triscan-fusion export:" in capsys.readouterr().err


def test_export_command_writes_the_running_services_map_for_foxglove_and_ros2(
    live: Live, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``triscan-fusion export --mcap F --rosbag DIR`` against the running service: its map now, as
    one summary, read back with mcap and rosbags (the bag's files land in DIR, nothing else is written)."""
    from mcap.reader import make_reader
    from rosbags.rosbag2 import Reader

    from triscan.fusion.runexport import typestore

    run_mcap, bag = tmp_path / "now" / "run.mcap", tmp_path / "bag"
    assert main(["export", "--mcap", str(run_mcap), "--rosbag", str(bag), "--connect", live.endpoint,
                 "--keys", str(KEYS / "base")]) == 0
    printed = {line.split(":")[0] for line in capsys.readouterr().out.splitlines()}
    assert printed == {"mcap", "rosbag"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag", "now"]
    ts = typestore()
    with Reader(bag) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        clouds = [ts.deserialize_cdr(raw, c.msgtype) for c, _, raw in reader.messages()
                  if c.topic == "/triscan/fused_cloud"]
    assert topics["/map"] == "nav_msgs/msg/OccupancyGrid" and topics["/tf"] == "tf2_msgs/msg/TFMessage"
    assert len(clouds) == 1 and clouds[0].width == len(live.service.fuser.fused()[0])
    with open(run_mcap, "rb") as f:
        schemas = {ch.topic: sc.name for sc, ch, _ in make_reader(f).iter_messages()}
    assert schemas["/triscan/obstacles"] == "foxglove.SceneUpdate"
    # the bag folder exists now: a second export is refused before it asks, exit 2
    assert main(["export", "--rosbag", str(bag), "--connect", live.endpoint, "--keys", str(KEYS / "base")]) == 2
    assert "exists" in capsys.readouterr().err
    with pytest.raises(Exception, match="viewers="):
        live.client.get(f"{export_key(FLEET)}?viewers=png")


def test_replay_of_a_damaged_or_foreign_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A file that is no recording is a clear error (exit 2); a truncated one replays what it holds."""
    from triscan.fusion.recording import Recorder
    from triscan.protocol import encode, keys
    from triscan.protocol.samples import random_profile

    foreign = tmp_path / "scene.toml"
    foreign.write_text('[scene]\nname = "x"\n')
    assert main(["replay", str(foreign), "--log-level", "WARNING"]) == 2
    assert "not an MCAP file" in capsys.readouterr().err
    rec = tmp_path / "run.mcap"
    rng = np.random.default_rng(5)
    with Recorder(rec, overwrite=True, chunk_size=16 * 1024) as recorder:  # many chunks to cut between
        for seq in range(40):
            profile = random_profile(rng, 640, robot_id="r1", seq=seq)
            recorder.append(keys.profile_key("default", "r1"), encode(profile))
    data = rec.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    assert main(["replay", str(cut), "--json", "--log-level", "WARNING"]) == 0
    done = json.loads(capsys.readouterr().out)
    assert 0 < done["profiles"] < 40


def test_one_service_per_state_folder_and_an_unwritable_one_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    state = tmp_path / "state"
    first = Proc(["--listen", local_endpoint(), "--no-multicast", "--insecure", "--fleet", FLEET, "--state", str(state),
                  "--log-level", "WARNING"], tmp_path / "first.log")
    first.wait_for("listening on")
    assert main(["--listen", local_endpoint(), "--no-multicast", "--insecure", "--state", str(state)]) == 2
    err = capsys.readouterr().err
    assert f"is held by pid {first.proc.pid}" in err and "one fusion service per state folder" in err
    assert first.terminate() == 0, first.text()
    assert (state / "fused.ply").exists()  # the second one touched nothing
    # a state folder that cannot be written is refused at start, not at the first checkpoint
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert main(["--listen", local_endpoint(), "--no-multicast", "--insecure", "--state", str(blocker / "s")]) == 2
    assert "cannot use as the state folder" in capsys.readouterr().err


def test_a_json5_config_is_honoured_where_flags_are_silent(tmp_path: Path) -> None:
    """The service's default listen and mode give way to the Zenoh file's."""
    from triscan.protocol.session import file_sets, settings_from_args

    ep = local_endpoint()
    cfg = tmp_path / "zenoh.json5"
    cfg.write_text(f'{{ mode: "router", listen: {{ endpoints: ["{ep}"] }} }}')
    assert file_sets(cfg, "listen/endpoints") and file_sets(cfg, "mode") and not file_sets(cfg, "connect/endpoints")
    proc = Proc(["--config", str(cfg), "--no-multicast", "--insecure", "--fleet", FLEET, "--log-level", "WARNING"],
                tmp_path / "svc.log")
    try:
        proc.wait_for("listening on")
        client = Client(ep, secure=False)  # reachable on the file's endpoint, not on tcp/0.0.0.0:7447
        assert client.get(keys.fusion_key(FLEET, "cloud"), 30).startswith(b"ply")
        client.close()
    finally:
        assert proc.terminate() == 0, proc.text()
    client_cfg = tmp_path / "client.json5"
    client_cfg.write_text('{ mode: "peer" }')
    from triscan.fusion.service import build_parser

    args = build_parser().parse_args(["--config", str(client_cfg), "--insecure"])
    assert settings_from_args(args).to_config().get_json("mode") == '"peer"'  # the file's, not the default router
    assert settings_from_args(build_parser().parse_args(["--insecure"])).mode == "router"


@pytest.mark.parametrize(("line", "needle"), [
    ("checkpoint_period_s = 0", "checkpoint_period_s: expected a number in [0.1, 86400], got 0"),
    ("resend_attempts = -1", "resend_attempts: expected an integer in [0, 100], got -1"),
    ("max_robots = 1000000", "max_robots: expected an integer in [1, 100000]"),
    ("voxel_mm = 5", "unknown key(s) in [fusion]"),
    ("align = 1", "align: expected true or false"),
    ('fleet = "a/b"', "fleet"),
    ("summary_period_s = nan", "summary_period_s"),
])
def test_every_fusion_setting_has_a_checked_range(tmp_path: Path, line: str, needle: str) -> None:
    cfg = tmp_path / "fusion.toml"
    cfg.write_text(f"[fusion]\n{line}\n")
    with pytest.raises(ValueError) as err:
        FusionSettings.from_toml(cfg)
    assert str(err.value).startswith(str(cfg)) and needle in str(err.value)


def test_an_export_that_cannot_be_written_goes_to_the_state_folder_and_the_exit_says_so(
    sweeps: list[SweepOf], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    # an --out that cannot be written is refused at start
    assert main(["--listen", local_endpoint(), "--no-multicast", "--insecure", "--out", str(blocker / "o")]) == 2
    assert "cannot write there" in capsys.readouterr().err
    # one that stops being writable while the service runs: the export goes to the state folder
    ep = local_endpoint()
    state, out = tmp_path / "state", tmp_path / "out"
    svc = Proc(secured("--listen", ep, "--fleet", FLEET, "--state", str(state), "--out", str(out),
                       "--log-level", "WARNING"), tmp_path / "svc.log")
    svc.wait_for("listening on")
    client = Client(ep)
    status = _status_of(client)
    client.publish(sweeps[0])
    assert _wait(lambda: (s := status()) is not None and s.profiles_accepted == len(sweeps[0].profiles), 30)
    client.close()
    out.rmdir()
    out.write_text("")  # the folder is gone, a file in its place
    assert svc.terminate() == 1, svc.text()  # something failed, and it says what
    text = svc.text()
    assert f"export to {out} failed" in text and "Traceback" not in text
    assert (state / "fused.ply").exists() and (state / "obstacles.json").exists()  # the map is not lost


def test_accepted_means_durable_a_kill_9_before_any_checkpoint_loses_nothing(
    sweeps: list[SweepOf], tmp_path: Path
) -> None:
    ep = local_endpoint()
    state, cfg = tmp_path / "state", tmp_path / "fusion.toml"
    cfg.write_text(f'[fusion]\nfleet = "{FLEET}"\ncheckpoint_period_s = 3600\n')  # no checkpoint before the kill
    base = secured("--listen", ep, "--config", str(cfg), "--state", str(state), "--log-level", "WARNING")
    n = sum(len(sw.profiles) for sw in sweeps)
    first = Proc(base, tmp_path / "first.log")
    first.wait_for("listening on")
    client = Client(ep)
    status = _status_of(client)
    for sw in sweeps:
        client.publish(sw)
    assert _wait(lambda: (s := status()) is not None and s.profiles_accepted == n, 30), status()
    client.close()
    first.proc.kill()
    first.proc.wait(30)
    assert not (state / "state.json").exists()  # nothing but the log holds them
    second = Proc(base, tmp_path / "second.log")
    second.wait_for("listening on")
    assert "recovered" in second.text()
    client = Client(ep)
    status = _status_of(client)
    assert _wait(lambda: status() is not None, 30)
    assert status().profiles_accepted == n  # type: ignore[union-attr]
    client.publish(sweeps[0], slice(0, 5), done=False)  # re-sent: still duplicates, the seen seqs came back
    assert _wait(lambda: (s := status()) is not None and s.profiles_duplicate == 5, 30), status()
    client.close()
    assert second.terminate() == 0, second.text()
    restored = Fuser.restore(state, FusionSettings(fleet=FLEET))
    assert restored.counters.profiles == n and sum(r.sweeps for r in restored.robots.values()) == len(sweeps)
    from triscan.fusion.wal import read_segments

    assert list(read_segments(state / "wal")) == []  # the final checkpoint holds everything


def test_a_log_the_checkpoint_already_holds_replays_without_counting_duplicates(
        sweeps: list[SweepOf], tmp_path: Path) -> None:
    """Killed after writing a checkpoint but before dropping the write-ahead log it holds: the restart
    replays the log into a map that has it all, and counts none of it as a robot's duplicate."""
    from triscan.fusion.service import WAL_DIR, FusionEngine, recover
    from triscan.fusion.wal import WriteAheadLog

    sw = sweeps[0]
    settings = FusionSettings(fleet=FLEET, align=False)
    state = tmp_path / "state"
    wal = WriteAheadLog(state / WAL_DIR)
    engine = FusionEngine(Fuser(settings), align_in_background=False, wal=wal)
    rid = sw.robot.robot_id
    for p in sw.profiles:
        engine.submit(keys.profile_key(FLEET, rid), encode(p))
    engine.submit(keys.profile_key(FLEET, rid), encode(sw.profiles[0]))  # a robot's own duplicate
    assert engine.wait_idle(60)
    engine.fuser.checkpoint(state)  # the checkpoint written, the log not dropped: the kill's window
    engine.close()
    wal.close()
    restored = Fuser.restore(state, settings)
    assert restored.counters.duplicates == 1
    assert recover(restored, state) == len(sw.profiles) + 1  # every message of the log replayed
    assert restored.counters.profiles == len(sw.profiles)
    assert restored.counters.duplicates == 1  # the robot's one, not the log's


def test_the_checkpoint_keeps_the_resend_bookkeeping_and_the_rejects(sweeps: list[SweepOf], tmp_path: Path) -> None:
    """A sweep whose gap was not filled yet, and the rejects, come back with a restart."""
    from triscan.fusion.service import FusionEngine

    sw = sweeps[0]
    settings = FusionSettings(fleet=FLEET, align=False, resend_after_s=0.05)
    engine = FusionEngine(Fuser(settings), align_in_background=False)
    rid = sw.robot.robot_id
    for p in sw.profiles[:-3]:  # the last three never arrive
        engine.submit(keys.profile_key(FLEET, rid), encode(p))
    engine.submit(keys.sweep_key(FLEET, rid), encode(sw.done))
    engine.submit(keys.profile_key(FLEET, rid), b"garbage")
    assert engine.wait_idle(60)
    engine.checkpoint(tmp_path / "state")
    engine.close()
    doc = json.loads((tmp_path / "state" / "state.json").read_text())
    assert doc["version"] == 3 and sum(doc["rejects"].values()) == 1 and doc["resend"]
    restored = Fuser.restore(tmp_path / "state", settings)
    again = FusionEngine(restored, align_in_background=False)
    try:
        assert again.rejected() == 1
        missing = restored.missing_profiles(now=time.monotonic() + 1.0)
        assert missing == [(rid, sw.robot.boot_id, [p.seq for p in sw.profiles[-3:]])]
    finally:
        again.close()
    # a state folder of layout version 2 (before this bookkeeping) is read, with none of it
    doc["version"] = 2
    del doc["resend"], doc["rejects"]
    (tmp_path / "state" / "state.json").write_text(json.dumps(doc))
    old = Fuser.restore(tmp_path / "state", settings)
    assert old.counters.profiles == len(sw.profiles) - 3 and old.restored_rejects == {}


def test_a_state_folder_that_stops_being_writable_shows_in_the_status(tmp_path: Path) -> None:
    ep = local_endpoint()
    state = tmp_path / "state"
    settings = FusionSettings(fleet=FLEET, align=False, checkpoint_period_s=0.1)
    with open_session(router_config([ep])) as router:
        service = FusionService(Fuser(settings), router, settings, state)
        try:
            state.rename(tmp_path / "moved")  # the folder is gone, a file in its place
            state.write_text("")
            assert _wait(lambda: service.status().state_errors >= 1, 10)
            assert service.checkpoint_error is not None and str(state) in service.checkpoint_error
            assert decode(encode(service.status())).state_errors >= 1  # type: ignore[union-attr]
        finally:
            state.unlink()
            (tmp_path / "moved").rename(state)
            service.close()
