"""The robot node with real parts: the simulated MCU on a real pty, rendered cameras on the
firmware's clock, a real Zenoh router on 127.0.0.1 (multicast off), real spool files.

Scene ``paper_table1``: objects A–D with faces at D = 101, 122, 196, 390 mm from the rear
camera, which sits at x = −50 mm looking along −x, so the faces are at x = −(50 + D) mm.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from waiting import wait_until

from triscan.agent.heads import make_heads, ray_origins
from triscan.agent.mcu import SerialMcuLink
from triscan.agent.node import Agent
from triscan.agent.settings import AgentSettings
from triscan.agent.sweep import SweepPlan
from triscan.protocol import Profile, RobotStatus, SweepDone, decode, keys
from triscan.protocol.session import client_config, first_reply, local_endpoint, open_session, router_config
from triscan.sim_scenes.plugin import DEFAULT_ODOMETRY_ERROR, SimRobot

FLEET = "t"
ROBOT = "r1"
CAMERA_X_M = -0.050
#: object name → (D mm, y range where the line lands on its face within joint -10..5 deg, m).
#: A (D = 101 mm) stays below the camera's view at these joint angles: the simulator renders
#: no line on it there, so it is not asked for.
FACES = {"B": (122.0, (0.044, 0.049)), "C": (196.0, (-0.025, 0.004)), "D": (390.0, (0.017, 0.043))}



@dataclass
class Collector:
    """A subscriber on the robot's profile and sweep keys that decodes what arrives."""

    profiles: list[Profile] = field(default_factory=list)
    sweeps: list[SweepDone] = field(default_factory=list)
    statuses: list[RobotStatus] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_sample(self, sample: zenoh.Sample) -> None:
        msg = decode(sample.payload.to_bytes())
        with self.lock:
            if isinstance(msg, Profile):
                self.profiles.append(msg)
            elif isinstance(msg, SweepDone):
                self.sweeps.append(msg)
            elif isinstance(msg, RobotStatus):
                self.statuses.append(msg)


@pytest.fixture
def client(endpoint: str) -> Iterator[zenoh.Session]:
    with open_session(client_config([endpoint])) as session:
        yield session


def subscribe(session: zenoh.Session) -> tuple[Collector, list[Any]]:
    c = Collector()
    subs = [session.declare_subscriber(key, c.on_sample)
            for key in (keys.profile_key(FLEET, ROBOT), keys.sweep_key(FLEET, ROBOT), keys.status_key(FLEET, ROBOT))]
    return c, subs


class Rig:
    """A simulated robot, its MCU link and an Agent on a Zenoh client session."""

    def __init__(self, endpoint: str, spool: Path, *, sweep: str = "-10:5:5", status_period_s: float = 60.0,
                 sim: SimRobot | None = None, agent_options: dict[str, Any] | None = None,
                 **sim_options: Any) -> None:
        self.sim = sim or SimRobot("paper_table1", ROBOT, seed=3, **sim_options)
        self.mcu = SerialMcuLink(self.sim.serial_port)
        self.settings = AgentSettings(robot_id=ROBOT, fleet=FLEET, sweep=SweepPlan.parse(sweep), spool_dir=spool,
                                      status_period_s=status_period_s, **(agent_options or {}))
        heads = make_heads(("rear",), {"rear": self.sim.camera("rear")}, {"rear": self.sim.geometry("rear")}, None)
        self.session = open_session(client_config([endpoint]))
        self.agent = Agent(self.settings, self.session, self.mcu, heads)

    def close(self, keep_sim: bool = False) -> None:
        self.agent.close(drain_s=5.0)
        self.session.close()
        self.mcu.close()
        if not keep_sim:
            self.sim.close()


@pytest.fixture
def rig_factory(endpoint: str, tmp_path: Path) -> Iterator[Callable[..., Rig]]:
    rigs: list[Rig] = []

    def make(**kw: Any) -> Rig:
        rig = Rig(endpoint, kw.pop("spool", tmp_path / "spool"), **kw)
        rigs.append(rig)
        return rig

    yield make
    for rig in rigs:
        if not rig.session.is_closed():
            rig.close()


def distances_to_truth_m(sim: SimRobot, profiles: list[Profile]) -> np.ndarray:
    from triscan.tools.truth import cloud_distance_m

    points = np.concatenate([p.points for p in profiles]).astype(np.float64)
    return cloud_distance_m(sim.scene, points)  # the robot stands at the map origin: base_link = map


def face_points_x_mm(profiles: list[Profile], y_range: tuple[float, float], face_x_mm: float) -> np.ndarray:
    """x (mm) of the raised points (z > 5 mm) in ``y_range`` within 5 mm of a face's plane."""
    P = np.concatenate([p.points for p in profiles]).astype(np.float64)
    sel = (P[:, 1] > y_range[0]) & (P[:, 1] < y_range[1]) & (P[:, 2] > 0.005)
    x_mm = P[sel, 0] * 1e3
    return x_mm[np.abs(x_mm - face_x_mm) < 5.0]


def check_sweep(c: Collector, n: int, boot_id: int) -> None:
    """Exactly ``n`` profiles of ``boot_id``, each once, in order, and their SweepDone."""
    mine = [p for p in c.profiles if p.boot_id == boot_id]
    assert [p.seq for p in mine] == list(range(mine[0].seq, mine[0].seq + n))
    done = [d for d in c.sweeps if d.boot_id == boot_id]
    assert len(done) == 1 and done[0].profiles == n and done[0].first_seq == mine[0].seq


# ----------------------------------------------------------------------------- end to end


def test_sweep_on_paper_table1_finds_the_faces(rig_factory: Callable[..., Rig], client: zenoh.Session) -> None:
    c, _ = subscribe(client)
    rig = rig_factory(sweep="-10:5:5")
    assert wait_until(rig.agent._listening, 5)
    done = rig.agent.run_sweep("rear")
    assert wait_until(lambda: len(c.profiles) == 4 and len(c.sweeps) == 1)
    check_sweep(c, 4, rig.agent.boot_id)
    assert done.profiles == 4 and done.points == sum(p.n_points for p in c.profiles) > 400
    joints = np.degrees([p.joint_rad for p in c.profiles])
    np.testing.assert_allclose(joints, [-10, -5, 0, 5], atol=0.1)  # encoder reading, 0.1 deg steps
    d = distances_to_truth_m(rig.sim, c.profiles)
    assert np.median(d) < 0.001 and np.percentile(d, 95) < 0.004
    for name, (D_mm, y_range) in FACES.items():
        face_x = CAMERA_X_M * 1e3 - D_mm
        x_mm = face_points_x_mm(c.profiles, y_range, face_x)
        assert len(x_mm) >= 10, name
        assert np.median(x_mm) == pytest.approx(face_x, abs=1.0 if D_mm < 300 else 2.0), name
    # the pose is the firmware's odometry: the scene pose plus the seeded start error
    ex, ey, _ = rig.sim.odometry_offset
    assert c.profiles[0].pose.x_m == pytest.approx(ex, abs=1e-6) and c.profiles[0].pose.y_m == pytest.approx(ey)
    # with the firmware's covariance of it (x, y, yaw at rows 0, 1, 3: the order of Pose.as_tuple)
    sx, sy, syaw = DEFAULT_ODOMETRY_ERROR
    cov = c.profiles[0].pose_covariance
    assert np.diag(cov)[[0, 1, 3]] == pytest.approx([sx**2, sy**2, syaw**2], rel=1e-3)
    assert not rig.sim.firmware.laser_on("rear", rig.sim.firmware.now_ns())


def test_a_sweep_follows_the_line_from_pair_to_pair(rig_factory: Callable[..., Rig], client: zenoh.Session) -> None:
    c, _ = subscribe(client)
    rig = rig_factory(sweep="-8:8:1")
    assert wait_until(rig.agent._listening, 5)
    done = rig.agent.run_sweep("rear")
    assert wait_until(lambda: len(c.profiles) == 17 and len(c.sweeps) == 1)
    counters = rig.agent.counters
    # the first two pairs start the track; of the rest, those where the line moved as predicted
    # and showed nowhere else are searched in a band around it (about half here: the faces at
    # several depths shorten and lengthen the line from step to step)
    assert counters.stripe_tracked >= 5, (counters.stripe_tracked, counters.stripe_full)
    assert counters.stripe_tracked + counters.stripe_full <= done.profiles - 1
    d = distances_to_truth_m(rig.sim, c.profiles)
    assert np.median(d) < 0.001 and np.percentile(d, 95) < 0.004


def test_noise_truncation_and_a_reset_on_the_pty_are_survived(
    rig_factory: Callable[..., Rig], client: zenoh.Session
) -> None:
    # command #3 is a joint poll while the joint travels to -10 deg: the reset leaves it held
    # part way and the lasers off; #40 lands later in the sweep
    faults = {"noise_rate": 0.08, "truncate_rate": 0.05, "reset_at": {3, 40}}
    c, _ = subscribe(client)
    rig = rig_factory(sweep="-10:10:5", faults=faults)
    assert wait_until(rig.agent._listening, 5)
    done = rig.agent.run_sweep("rear")
    assert wait_until(lambda: len(c.profiles) == 5 and len(c.sweeps) == 1)
    check_sweep(c, 5, rig.agent.boot_id)
    assert done.profiles == 5
    fw = rig.sim.firmware.counters
    assert fw.injected["reset"] == 2 and fw.injected["noise"] > 0 and fw.injected["truncate"] > 0
    link = rig.mcu.counters
    assert link.resets == 2 and rig.agent.counters.mcu_resets == 2 and link.resyncs > 0 and link.retries > 0
    assert rig.mcu.last_boot is not None
    # every profile is where the agent said: joint re-commanded, laser lit again
    np.testing.assert_allclose(np.degrees([p.joint_rad for p in c.profiles]), [-10, -5, 0, 5, 10], atol=0.1)
    by_joint = {round(math.degrees(p.joint_rad)): p for p in c.profiles}
    assert all(by_joint[j].n_points > 60 for j in (-10, -5, 0, 5))  # 264, 123, 192, 193 without faults
    d = distances_to_truth_m(rig.sim, c.profiles)
    assert np.percentile(d, 95) < 0.004
    summary = rig.agent.status().last_errors[-1]
    assert summary.startswith(f"link {rig.sim.serial_port}:") and "resets 2" in summary
    assert any("MCU restarted" in e for e in rig.agent.status().last_errors)
    now = rig.sim.firmware.now_ns()
    assert not rig.sim.firmware.laser_on("rear", now)


@pytest.mark.parametrize(("reset_at", "command"), [(0, "SET_LASER on"), (1, "SET_LASER off"), (2, "READ_ODOMETRY")])
def test_a_reset_during_a_frame_pair_captures_the_pair_again(
    reset_at: int, command: str, rig_factory: Callable[..., Rig]
) -> None:
    rig = rig_factory(faults={"reset_at": {reset_at}})
    head = rig.agent.heads["rear"]
    profile = rig.agent.capture_profile(head, 0.0, 0)  # commands: SET_LASER on #0, SET_LASER off #1, READ_ODOMETRY #2
    assert rig.sim.firmware.counters.resets == 1 and rig.agent.counters.recaptures == 1, command
    assert profile.n_points > 150  # a lit line (192 points at 0 deg), not a dark frame
    assert np.percentile(distances_to_truth_m(rig.sim, [profile]), 95) < 0.004
    assert profile.seq == 0 and rig.agent._seq == 1
    assert not rig.sim.firmware.laser_on("rear", rig.sim.firmware.now_ns())


def test_the_published_pose_stays_continuous_across_an_mcu_reset(rig_factory: Callable[..., Rig]) -> None:
    rig = rig_factory(faults={"reset_at": {5}})
    agent, head = rig.agent, rig.agent.heads["rear"]
    assert agent.command("drive", {"v_m_s": "0.1"})["ok"]  # DRIVE #0
    time.sleep(0.3)
    agent.command("drive", {})  # STOP #1
    before = agent.capture_profile(head, 0.0, 0).pose  # SET_LASER #2, #3, READ_ODOMETRY #4
    assert before.x_m > rig.sim.odometry_offset[0] + 0.02  # it drove ~30 mm
    after = agent.capture_profile(head, 0.0, 0).pose  # #5 resets: the firmware's odometry restarts at boot
    fw_x = rig.mcu.read_odometry().x_m
    assert fw_x == pytest.approx(rig.sim.firmware.settings.initial_x_m, abs=1e-9)
    assert rig.agent.counters.mcu_resets == 1
    assert (after.x_m, after.y_m, after.yaw_rad) == pytest.approx((before.x_m, before.y_m, before.yaw_rad), abs=1e-6)


def test_reset_between_sweeps_reapplies_laser_power(rig_factory: Callable[..., Rig]) -> None:
    rig = rig_factory(sweep="0", faults={"reset_at": {2}})
    assert rig.agent.command("laser", {"power_mw": "2.5"}) == {"scanner": "rear", "power_mw": 2.5}  # command #0
    rig.agent.run_sweep("rear")  # SET_JOINT #1, READ_JOINT #2 resets, ...
    fw = rig.sim.firmware
    assert fw.counters.resets == 1
    ons = [ch for ch in fw.laser_history("rear") if ch.on]
    assert ons and ons[-1].power_mw == pytest.approx(2.5)  # the power came back after the reset


# ----------------------------------------------------------------------------- spool


def test_profiles_spool_without_subscriber_and_arrive_once_in_order_across_a_restart(
    rig_factory: Callable[..., Rig], client: zenoh.Session, tmp_path: Path
) -> None:
    spool = tmp_path / "spool"
    first = rig_factory(sweep="-5:5:5", spool=spool)
    assert not first.agent._listening()
    first.agent.run_sweep("rear")
    assert len(first.agent.outbox.spool) == 4  # 3 profiles and the SweepDone
    boot1 = first.agent.boot_id
    first.close(keep_sim=True)
    assert len(list((spool / ROBOT).glob("*.msg"))) == 4  # on disk for the next run

    second = rig_factory(sweep="-5:5:5", spool=spool, sim=first.sim)  # the agent restarts
    assert len(second.agent.outbox.spool) == 4
    second.agent.run_sweep("rear")
    assert len(second.agent.outbox.spool) == 8
    c, _ = subscribe(client)  # a subscriber appears
    assert wait_until(lambda: len(c.profiles) == 6 and len(c.sweeps) == 2)
    assert second.agent.outbox.drain(5.0)
    head = second.agent.heads["rear"]
    second.agent.publish_profile(second.agent.capture_profile(head, 0.0, 0))  # a live one, after the spool
    assert wait_until(lambda: len(c.profiles) == 7)
    time.sleep(0.2)
    assert [(p.boot_id, p.seq) for p in c.profiles] == [(boot1, 0), (boot1, 1), (boot1, 2),
                                                        (second.agent.boot_id, 0), (second.agent.boot_id, 1),
                                                        (second.agent.boot_id, 2), (second.agent.boot_id, 3)]
    assert [d.boot_id for d in c.sweeps] == [boot1, second.agent.boot_id]
    assert not list((spool / ROBOT).glob("*.msg"))


# ----------------------------------------------------------------------------- commands


def _get(session: zenoh.Session, command: str, params: str = "") -> tuple[bool, dict[str, Any]]:
    key = keys.cmd_key(FLEET, ROBOT, *command.split("/"))
    reply = first_reply(session, f"{key}?{params}" if params else key, 10.0)
    assert reply is not None, f"no reply to {command}"
    if reply.ok is not None:
        return True, json.loads(reply.ok.payload.to_bytes())
    assert reply.err is not None
    return False, json.loads(reply.err.payload.to_bytes())


def test_command_queryables_answer_over_zenoh(rig_factory: Callable[..., Rig], client: zenoh.Session) -> None:
    c, _ = subscribe(client)
    rig = rig_factory(sweep="0:4:2", status_period_s=0.2)
    runner = threading.Thread(target=rig.agent.run, args=(False,))
    runner.start()
    fw = rig.sim.firmware
    try:
        ok, st = _get(client, "status")
        assert ok and st["robot_id"] == ROBOT and st["boot_id"] == rig.agent.boot_id and "retries" in st["link"]
        assert wait_until(lambda: len(c.statuses) >= 2)  # RobotStatus published periodically
        ok, r = _get(client, "laser", "power_mw=3.5")
        assert ok and r["power_mw"] == 3.5 and fw.laser_history("rear")[-1].power_mw == pytest.approx(3.5)
        ok, r = _get(client, "laser", "power_mw=9")
        assert not ok and "0..5 mW" in r["error"]
        ok, r = _get(client, "laser", "scanner=front;power_mw=1")
        assert not ok and "scanner" in r["error"]
        ok, _ = _get(client, "drive", "v_m_s=0.05;omega_rad_s=0")
        assert ok
        x0 = fw.true_pose(fw.now_ns())[0]
        time.sleep(0.2)
        ok, _ = _get(client, "drive", "v_m_s=0;omega_rad_s=0")
        x1 = fw.true_pose(fw.now_ns())[0]
        time.sleep(0.1)
        assert ok and x1 > x0 + 0.005 and fw.true_pose(fw.now_ns())[0] == pytest.approx(x1, abs=1e-4)
        ok, r = _get(client, "shot")
        assert ok and r["queued"]
        assert wait_until(lambda: len(c.profiles) == 1)
        ok, r = _get(client, "sweep/start", "sweep=0:4:2")
        assert ok and r["queued"] and r["sweep"].startswith("0:4:2")
        assert wait_until(lambda: len(c.sweeps) == 1 and len(c.profiles) == 4)
        assert c.sweeps[0].profiles == 3
        ok, r = _get(client, "sweep/start", "sweep=-30:30:1")
        assert ok
        assert wait_until(lambda: len(c.profiles) >= 6)
        ok, r = _get(client, "sweep/stop")
        assert ok and r == {"stopping": True}
        assert wait_until(lambda: len(c.sweeps) == 2)
        assert 2 <= c.sweeps[1].profiles < 61
        ok, r = _get(client, "sweep/start", "sweep=0:40:1")
        assert not ok and "joint angle" in r["error"]
        ok, r = _get(client, "selfdestruct")
        assert not ok and "unknown command" in r["error"]
        # a shot where a sweep left the joint, at its +30 deg stop (the encoder reads a hair past it)
        ok, _ = _get(client, "sweep/start", "sweep=28:30:2")
        assert ok and wait_until(lambda: len(c.sweeps) == 3)
        n = len(c.profiles)
        ok, _ = _get(client, "shot")
        assert ok and wait_until(lambda: len(c.profiles) == n + 1)
        assert c.profiles[-1].joint_rad == pytest.approx(math.radians(30), abs=math.radians(0.2))
        assert not [e for e in rig.agent.status().last_errors if "shot failed" in e]
        # the fusion service's resend: the kept profiles go out again, equal to the first time
        n = len(c.profiles)
        first = {p.seq: p for p in c.profiles}
        ok, r = _get(client, "resend", f"boot={rig.agent.boot_id};seqs=1-2,999")
        assert ok and r["resent"] == 2 and r["missing"] == "999"
        assert wait_until(lambda: len(c.profiles) == n + 2)
        again = c.profiles[n:]
        assert [p.seq for p in again] == [1, 2]
        assert all(np.array_equal(p.points, first[p.seq].points) and p.boot_id == rig.agent.boot_id for p in again)
        ok, r = _get(client, "resend", f"boot={rig.agent.boot_id + 1};seqs=1")
        assert not ok and "not this run's" in r["error"]
        ok, r = _get(client, "resend", "seqs=3-1")
        assert not ok and "first <= last" in r["error"]
    finally:
        rig.agent.stop()
        runner.join(10)
    seqs = [p.seq for p in c.profiles]
    assert seqs[:-2] == list(range(len(seqs) - 2)) and seqs[-2:] == [1, 2]


# ----------------------------------------------------------------------------- benchmark


def test_bench_agent_json_reports_the_figures(capsys: pytest.CaptureFixture[str]) -> None:
    from triscan.tools.bench_agent import main as bench

    assert bench(["--json", "--seconds", "0.4", "--shots", "4", "--sweep", "0:1:1"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["render_ms_per_pair"] > 0 and res["max_pairs_per_s"] > 0 and res["ratio"] > 0
    for key in ("paced_30fps", "paced_30_pairs_s"):
        assert res[key]["received"] == res[key]["pairs"] > 0 and res[key]["in_order"]
        assert 0 < res[key]["cpu_share"] < 2.0 and res[key]["publish_latency_ms_p50"] > 0
    assert res["paced_30fps"]["pairs_per_s"] == pytest.approx(7.5, rel=0.1)  # 4 frames per pair at 30 frames/s
    assert res["sweep_received"] == 2 and res["unpaced_received"] == 4


def test_profiles_scanned_while_the_router_is_down_arrive_once_in_order_when_it_returns(tmp_path: Path) -> None:
    ep = local_endpoint()
    router = open_session(router_config([ep]))
    rig = Rig(ep, tmp_path / "spool", sweep="-5:5:5")
    try:
        with open_session(client_config([ep])) as sub_session:
            c, _ = subscribe(sub_session)
            assert wait_until(rig.agent._listening, 5)
            head = rig.agent.heads["rear"]
            rig.agent.publish_profile(rig.agent.capture_profile(head, 0.0, 0))  # live
            assert wait_until(lambda: len(c.profiles) == 1)
            router.close()  # the link goes away
            assert wait_until(lambda: not rig.agent._listening(), 5)
            rig.agent.run_sweep("rear")
            assert len(rig.agent.outbox.spool) == 4 and len(c.profiles) == 1
            router = open_session(router_config([ep]))  # and returns: both clients reconnect
            assert wait_until(lambda: len(c.profiles) == 4 and len(c.sweeps) == 1, 20)
            time.sleep(0.2)
            assert [p.seq for p in c.profiles] == [0, 1, 2, 3] and c.sweeps[0].first_seq == 1
            assert len(rig.agent.outbox.spool) == 0
    finally:
        rig.close()
        router.close()


def test_a_robot_with_both_scanners_sweeps_the_rear_and_shoots_the_front(
    endpoint: str, client: zenoh.Session, tmp_path: Path
) -> None:
    shipped = Path(__file__).parents[1] / "sim_scenes" / "scenes" / "paper_table1.toml"
    scene = tmp_path / "two_scanners.toml"
    scene.write_text(shipped.read_text().replace('scanner = "rear"', 'scanner = "rear"\nscanners = ["rear", "front"]'))
    sim = SimRobot(str(scene), ROBOT, seed=3)
    assert sim.scanners == ("rear", "front")
    mcu = SerialMcuLink(sim.serial_port)
    c, _ = subscribe(client)
    settings = AgentSettings(robot_id=ROBOT, fleet=FLEET, scanners=sim.scanners, sweep=SweepPlan.parse("0:5:5"),
                             spool_dir=tmp_path / "spool", status_period_s=60.0)
    heads = make_heads(sim.scanners, {s: sim.camera(s) for s in sim.scanners},
                       {s: sim.geometry(s) for s in sim.scanners}, None)
    with open_session(client_config([endpoint])) as session:
        agent = Agent(settings, session, mcu, heads)
        try:
            assert wait_until(agent._listening, 5)
            assert agent.run(once=True) == 0
            assert wait_until(lambda: len(c.profiles) == 3 and len(c.sweeps) == 2)
        finally:
            agent.close()
            mcu.close()
            sim.close()
    assert [(p.scanner, round(math.degrees(p.joint_rad))) for p in c.profiles] == [("rear", 0), ("rear", 5),
                                                                                 ("front", 0)]
    assert [(d.scanner, d.profiles) for d in c.sweeps] == [("rear", 2), ("front", 1)]
    assert [p.seq for p in c.profiles] == [0, 1, 2]
    for p in c.profiles:  # each carries where its rays started, as the agent's kinematics put them
        assert p.camera_origin_m is not None and p.laser_origin_m is not None
        np.testing.assert_allclose((p.camera_origin_m, p.laser_origin_m),
                                   ray_origins(heads[p.scanner], p.joint_rad, agent.body), atol=1e-12)
    assert c.profiles[2].camera_origin_m[0] > 0 > c.profiles[0].camera_origin_m[0]  # front face, rear face


def test_profiles_carry_the_exposure_the_control_chose(rig_factory: Callable[..., Rig], client: zenoh.Session) -> None:
    """The rear sweep over paper_table1: near bright faces, farther floor; every Profile says its exposure."""
    from triscan.agent.camera import NOMINAL_EXPOSURE_US

    c, _ = subscribe(client)
    rig = rig_factory(sweep="-12:0:3", agent_options={"exposure_control": True})
    assert wait_until(rig.agent._listening, 5)
    rig.agent.run_sweep("rear")
    assert wait_until(lambda: len(c.profiles) == 5 and len(c.sweeps) == 1)
    assert all(p.has_exposure for p in c.profiles)
    first = c.profiles[0]
    assert (first.exposure_us, first.gain) == pytest.approx((NOMINAL_EXPOSURE_US, 1.0))  # a sweep starts at one frame
    signals = [p.exposure_us * p.gain for p in c.profiles]  # type: ignore[operator]
    assert len(set(signals)) > 1 and rig.agent.counters.exposure_changes >= 1
    assert rig.agent.counters.exposure_wait_frames == 0  # the flush after laser ON hides the 1-frame latency
    assert rig.agent.counters.exposure_recaptures == 0
    cam = rig.sim.camera("rear").camera
    assert cam.exposure is not None and rig.agent._pair_exposure["rear"] is not None


def test_a_long_exposure_pair_flushes_one_period_frames(rig_factory: Callable[..., Rig], client: zenoh.Session) -> None:
    """The rear sweep towards farther floor of paper_table1: the control lengthens the exposure past a
    frame period; the agent's flushed frames are asked one period and the kept ones come with the
    pair's exposure (on the firmware's clock, frames passing while the agent works included)."""
    from triscan.agent.camera import NOMINAL_EXPOSURE_US

    c, _ = subscribe(client)
    rig = rig_factory(sweep="15:30:5", agent_options={"exposure_control": True})
    assert wait_until(rig.agent._listening, 5)
    rig.agent.run_sweep("rear")
    assert wait_until(lambda: len(c.profiles) == 4 and len(c.sweeps) == 1)
    long = [p for p in c.profiles if p.exposure_us is not None and p.exposure_us > NOMINAL_EXPOSURE_US * 1.01]
    assert long, [(p.exposure_us, p.gain) for p in c.profiles]
    assert rig.agent.counters.exposure_recaptures == 0 and rig.agent.counters.exposure_wait_frames == 0
    assert rig.agent.counters.frames == 4 * len(c.profiles)
    cam = rig.sim.camera("rear").camera
    assert cam.exposure is not None and cam.exposure.exposure_us <= NOMINAL_EXPOSURE_US  # the next flush: short


def test_without_exposure_control_profiles_keep_the_start_exposure(rig_factory: Callable[..., Rig],
                                                                    client: zenoh.Session) -> None:
    from triscan.agent.camera import NOMINAL_EXPOSURE_US

    c, _ = subscribe(client)
    rig = rig_factory(sweep="-12:0:6")  # the default: no exposure control
    assert wait_until(rig.agent._listening, 5)
    rig.agent.run_sweep("rear")
    assert wait_until(lambda: len(c.profiles) == 3)
    assert {(p.exposure_us, p.gain) for p in c.profiles} == {(NOMINAL_EXPOSURE_US, 1.0)}
    assert rig.agent.counters.exposure_changes == 0
