"""Robots that drive (issue 15's motion): the simulated firmware's tracks, bumps and falls, the
contact model against the truth, the agent's goto controller, and ``cmd/goto`` / ``cmd/stop``
end to end (a real Zenoh router on 127.0.0.1, the simulated MCU on a real pty, rendered cameras)."""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from sim_agent import SimAgent
from waiting import wait_until

from triscan.agent import mcu_protocol as mp
from triscan.agent.mcu import CommandRejected, SerialMcuLink
from triscan.agent.motion import Goal, GotoSettings, control, time_limit_s
from triscan.protocol import Profile, decode, keys
from triscan.protocol.session import client_config, first_reply, open_session
from triscan.sim_scenes.contact import ContactModel, body_shape
from triscan.sim_scenes.mcu_sim import FirmwareSettings, OdometrySettings, SimFirmware
from triscan.sim_scenes.plugin import SimRobot
from triscan.sim_scenes.scene import load_scene

MS = 1_000_000
FLEET = "m"
QUIET = OdometrySettings(v_noise_frac=0.0, omega_noise_frac=0.0, omega_noise_rad_s=0.0)


class Clock:
    def __init__(self) -> None:
        self.t_ns = 0

    def __call__(self) -> int:
        return self.t_ns


def command(fw: SimFirmware, clock: Clock, cmd: mp.Command, seq: int, at_ms: float) -> mp.Reply:
    clock.t_ns = round(at_ms * MS)
    (out,) = fw.receive(mp.encode_command(cmd, seq), clock.t_ns)
    (frame,) = mp.Packetizer().feed(out.data)
    return mp.decode_reply(frame)


def scene_file(tmp_path: Path, objects: str, name: str = "motion") -> Path:
    """A scene in the documented format: one robot at the origin facing +x, and ``objects``."""
    path = tmp_path / f"{name}.toml"
    path.write_text(f"""
[scene]
name = "{name}"
ambient = "office"
floor_size_m = [2.0, 2.0]
floor_center_m = [0.0, 0.0]

[[robots]]
id = "r1"
x_m = 0.0
y_m = 0.0
yaw_deg = 0.0
scanner = "rear"
{objects}
""")
    return path


def box(name: str, x: float, y: float, size: tuple[float, float, float], kind: str = "box") -> str:
    return f"""
[[objects]]
name = "{name}"
kind = "{kind}"
x_m = {x}
y_m = {y}
size_m = [{size[0]}, {size[1]}, {size[2]}]
"""


# ----------------------------------------------------------------------------- the tracks


def test_tracks_ramp_up_within_the_acceleration_and_stop_brakes_at_once() -> None:
    clock = Clock()
    fw = SimFirmware(FirmwareSettings(odometry=QUIET), clock=clock)  # 0.5 m/s², 10 ms steps
    command(fw, clock, mp.Drive(0.1, 0.0), 1, 0)
    clock.t_ns = 1000 * MS
    # 0.2 s to reach 0.1 m/s: 10 mm short of 100 mm after one second (in 10 ms steps, 9.5 mm)
    x = fw.true_pose(1000 * MS)[0]
    assert x == pytest.approx(0.1 - 0.0095, abs=2e-4)
    assert fw.true_pose(100 * MS)[0] < 0.1 * 0.1 / 2 + 1e-3  # still speeding up at 0.1 s
    command(fw, clock, mp.Stop(), 2, 1000)
    clock.t_ns = 2000 * MS
    assert fw.true_pose(2000 * MS)[0] == pytest.approx(x, abs=1e-12)
    odo = command(fw, clock, mp.ReadOdometry(), 3, 2000)
    assert isinstance(odo, mp.Ack) and isinstance(odo.body, mp.OdometryPose)
    assert odo.body.x_m == pytest.approx(x, abs=1e-6)  # quiet odometry follows the true tracks (float32)


def test_turning_on_the_spot_ramps_and_keeps_the_place() -> None:
    clock = Clock()
    fw = SimFirmware(FirmwareSettings(odometry=QUIET), clock=clock)
    command(fw, clock, mp.Drive(0.0, 1.0), 1, 0)  # 5 rad/s²: 0.2 s to full rate
    command(fw, clock, mp.Stop(), 2, 1000)
    x, y, yaw = fw.true_pose(1000 * MS)
    assert (x, y) == (0.0, 0.0)
    assert yaw == pytest.approx(1.0 - 0.095, abs=2e-3)


# ----------------------------------------------------------------------------- bumps and falls


def test_a_bump_stops_the_tracks_where_the_body_touched_and_backing_out_is_free(tmp_path: Path) -> None:
    scene = load_scene(scene_file(tmp_path, box("wall", 0.2, 0.0, (0.02, 0.4, 0.05))))  # face at x = 0.19
    model = ContactModel(scene)
    clock = Clock()
    fw = SimFirmware(FirmwareSettings(odometry=QUIET), clock=clock, contact=model.at_pose)
    command(fw, clock, mp.Drive(0.05, 0.0), 1, 0)
    clock.t_ns = 5000 * MS
    x = fw.true_pose(5000 * MS)[0]
    assert x == pytest.approx(0.19 - 0.05, abs=6e-4)  # its front face where the wall's is
    status = command(fw, clock, mp.ReadStatus(), 2, 5000)
    assert isinstance(status, mp.Ack) and isinstance(status.body, mp.McuStatus)
    assert status.body.faults & mp.Fault.BUMP and not status.body.faults & mp.Fault.FALL
    assert fw.bumped is not None and fw.bumped.what == "wall"
    # pushing on does not move it; backing out does, and the next command clears the fault
    command(fw, clock, mp.Drive(0.05, 0.0), 3, 5000)
    clock.t_ns = 6000 * MS
    assert fw.true_pose(6000 * MS)[0] == pytest.approx(x, abs=1e-9)
    command(fw, clock, mp.Drive(-0.05, 0.0), 4, 6000)
    clock.t_ns = 7000 * MS
    assert fw.true_pose(7000 * MS)[0] < x - 0.03
    status = command(fw, clock, mp.ReadStatus(), 5, 7000)
    assert isinstance(status, mp.Ack) and isinstance(status.body, mp.McuStatus)
    assert not status.body.faults & mp.Fault.BUMP


def test_a_robot_drives_across_a_narrow_trench_and_falls_into_a_wide_one(tmp_path: Path) -> None:
    objects = (box("narrow", 0.15, 0.0, (0.03, 0.4, 0.04), "hole")  # 30 mm: a track always has ground
               + box("wide", 0.40, 0.0, (0.08, 0.4, 0.04), "hole"))  # 80 mm: in it goes
    path = scene_file(tmp_path, objects)
    sim = SimRobot(str(path), "r1", seed=2, odometry_error=(0.0, 0.0, 0.0),
                   firmware_settings=FirmwareSettings(odometry=QUIET))
    link = SerialMcuLink(sim.serial_port)
    try:
        link.drive(0.1, 0.0)
        assert wait_until(lambda: sim.firmware.fallen is not None, 10)
        x = sim.true_pose(sim.firmware.now_ns())[0]
        assert x == pytest.approx(0.36 - 0.05, abs=2e-3)  # over the wide one's near rim, past the narrow one
        assert sim.firmware.fallen is not None and sim.firmware.fallen.what == "wide"
        assert link.read_status().faults & mp.Fault.FALL
        with pytest.raises(CommandRejected) as err:
            link.drive(-0.1, 0.0)
        assert err.value.code == mp.NackCode.HARDWARE_FAULT
        link.stop()
        time.sleep(0.2)
        assert sim.true_pose(sim.firmware.now_ns())[0] == pytest.approx(x, abs=1e-9)  # it moves no more
    finally:
        link.close()
        sim.close()


def test_robots_in_one_process_bump_into_each_other_where_they_truly_are(tmp_path: Path) -> None:
    path = scene_file(tmp_path, "").read_text() + """
[[robots]]
id = "r2"
x_m = 0.5
y_m = 0.0
yaw_deg = 180.0
scanner = "rear"
"""
    scene_path = tmp_path / "two.toml"
    scene_path.write_text(path)
    quiet = FirmwareSettings(odometry=QUIET)
    a = SimRobot(str(scene_path), "r1", seed=1, odometry_error=(0.0, 0.0, 0.0), firmware_settings=quiet)
    b = SimRobot(str(scene_path), "r2", seed=2, odometry_error=(0.0, 0.0, 0.0), firmware_settings=quiet)
    a.see_lasers_of(b)
    b.see_lasers_of(a)
    la, lb = SerialMcuLink(a.serial_port), SerialMcuLink(b.serial_port)
    try:
        la.drive(0.1, 0.0)
        lb.drive(0.1, 0.0)  # towards each other, meeting in the middle
        assert wait_until(lambda: a.firmware.bumped is not None or b.firmware.bumped is not None, 10)
        time.sleep(0.1)
        xa, xb = a.true_pose(a.firmware.now_ns())[0], b.true_pose(b.firmware.now_ns())[0]
        assert xb - xa == pytest.approx(0.1, abs=3e-3)  # face to face, not through each other
        assert 0.15 < xa < 0.25 and 0.25 < xb < 0.35
    finally:
        la.close()
        lb.close()
        a.close()
        b.close()


def test_contact_model_drives_over_what_the_truth_says_one_robot_drives() -> None:
    """The simulator's physics and the truth's ``drive`` verdict agree on every generated object:
    the benchmark never counts as a fall what the truth calls drivable, nor the reverse."""
    from triscan.tools.arena_gen import generate_scene
    from triscan.tools.truth import expected_obstacles

    checked = 0
    for seed in range(12):
        scene = generate_scene(seed)
        model = ContactModel(scene)
        verdicts = {t.name: t.verdict for t in expected_obstacles(scene)}
        for o in scene.objects:
            assert model.drives_over(o) == (verdicts[o.name] == "drive"), (seed, o.name, o.kind, o.size_m)
            checked += 1
    assert checked >= 40


def test_body_squares_touch_by_their_outline_and_corners() -> None:
    scene = load_scene("paper_table1")
    model = ContactModel(scene)
    # the robot's square beside object A's face (x = -0.151) by 1 mm, then into it by 1 mm
    assert model.at_pose((-0.100, -0.03, 0.0)) is None
    hit = model.at_pose((-0.102, -0.03, 0.0))
    assert hit is not None and hit.kind == "bump" and hit.what == "A" and hit.depth_m == pytest.approx(0.001, abs=1e-6)
    # another robot's corner poking into the middle of a side (between the outline's samples)
    other = [("robot:r9", body_shape((0.0, 0.05 + 0.05 * math.sqrt(2) - 0.002, math.pi / 4)))]
    assert model.at_pose((0.0, 0.0, 0.0), others=other) is not None
    assert model.at_pose((0.0, -0.01, 0.0), others=other) is None


# ----------------------------------------------------------------------------- the controller


def test_the_controller_turns_first_then_drives_then_faces_the_goal_yaw() -> None:
    s = GotoSettings()
    goal = Goal(0.0, 0.2, math.pi)
    v, w, state = control((0.0, 0.0, 0.0), goal, s)
    assert state == "turning" and v == 0.0 and w == pytest.approx(s.omega_rad_s)  # 90° to the left
    v, w, state = control((0.0, 0.0, math.pi / 2), goal, s)
    assert state == "driving" and v == pytest.approx(s.speed_m_s) and abs(w) < 1e-9
    v, _, state = control((0.0, 0.19, math.pi / 2), goal, s)
    assert state == "driving" and s.min_speed_m_s <= v < s.speed_m_s  # slowing down
    v, w, state = control((0.0, 0.2 - 0.001, math.pi / 2), goal, s)
    assert state == "turning" and v == 0.0 and w > 0  # there: to the goal's yaw
    assert control((0.0, 0.2, math.pi - 0.001), goal, s)[2] == "arrived"
    assert control((0.0, 0.2, 0.3), Goal(0.0, 0.2), s)[2] == "arrived"  # no yaw asked
    assert time_limit_s((0.0, 0.0, 0.0), goal, s) > 0.2 / s.speed_m_s


@pytest.mark.parametrize(("params", "message"), [
    ({"y_m": "0"}, "expected parameter x_m"),
    ({"x_m": "a", "y_m": "0"}, "x_m: expected a number"),
    ({"x_m": "nan", "y_m": "0"}, "x_m: expected a finite number"),
    ({"x_m": "0", "y_m": "0", "yaw_deg": "inf"}, "yaw_deg: expected a finite number"),
])
def test_a_bad_goal_is_refused_naming_the_parameter(params: dict[str, str], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        Goal.parse(params)


def test_goal_yaw_in_degrees_is_wrapped() -> None:
    assert Goal.parse({"x_m": "1", "y_m": "2", "yaw_deg": "270"}).yaw_rad == pytest.approx(-math.pi / 2)


# ----------------------------------------------------------------------------- over Zenoh


class Rig(SimAgent):
    """A simulated robot on paper_table1 (no start error), its agent, a client session."""

    def __init__(self, endpoint: str, spool: Path) -> None:
        super().__init__("paper_table1", "r1", FLEET, endpoint, spool, seed=5, sweep="-10:5:5")


@pytest.fixture
def rig(endpoint: str, tmp_path: Path) -> Iterator[Rig]:
    r = Rig(endpoint, tmp_path / "spool")
    yield r
    r.close()


@pytest.fixture
def client(endpoint: str) -> Iterator[zenoh.Session]:
    with open_session(client_config([endpoint])) as session:
        yield session


def ask(session: zenoh.Session, cmd: str, params: str = "") -> tuple[bool, dict[str, Any]]:
    key = keys.cmd_key(FLEET, "r1", *cmd.split("/"))
    reply = first_reply(session, f"{key}?{params}" if params else key, 10.0)
    assert reply is not None, f"no reply to {cmd}"
    if reply.ok is not None:
        return True, json.loads(reply.ok.payload.to_bytes())
    assert reply.err is not None
    return False, json.loads(reply.err.payload.to_bytes())


def motion(session: zenoh.Session) -> dict[str, Any]:
    ok, st = ask(session, "status")
    assert ok
    return dict(st["motion"])


def test_goto_drives_there_and_the_profiles_see_from_where_it_stands(rig: Rig, client: zenoh.Session) -> None:
    profiles: list[Profile] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        msg = decode(sample.payload.to_bytes())
        if isinstance(msg, Profile):
            with lock:
                profiles.append(msg)

    sub = client.declare_subscriber(keys.profile_key(FLEET, "r1"), on_sample)
    try:
        assert wait_until(rig.agent._listening, 5)
        ok, r = ask(client, "goto", "x_m=0.06;y_m=0.01;yaw_deg=0;speed_m_s=0.05")
        assert ok and r["queued"] and r["frame_id"] == "odom" and r["goal"]["x_m"] == 0.06
        assert wait_until(lambda: motion(client)["state"] not in ("turning", "driving"), 30)
        m = motion(client)
        assert m["state"] == "arrived", m
        x, y, yaw = rig.pose()
        # odometry drifts (2 % of speed): there by odometry within 4 mm, truly within a few mm more
        assert math.hypot(x - 0.06, y - 0.01) < 0.008 and abs(yaw) < math.radians(3)
        assert m["distance_m"] < 0.0045
        ok, _ = ask(client, "sweep/start", "sweep=-10:5:5")
        assert ok and wait_until(lambda: len(profiles) >= 4, 20)
        with lock:
            got = list(profiles)
        # the points, placed by each Profile's pose, lie on the scene's objects and floor: the camera
        # rendered from where the robot truly stands, and the pose says where that is
        from triscan.agent.kinematics import base2map
        from triscan.tools.truth import cloud_distance_m

        assert all(abs(p.pose.x_m - 0.06) < 0.006 for p in got)
        from triscan.protocol.geometry import transform_points

        pts = [transform_points(base2map(p.pose.x_m, p.pose.y_m, p.pose.yaw_rad), p.points.astype(np.float64))
               for p in got]
        d = cloud_distance_m(rig.sim.scene, np.concatenate(pts))
        assert len(d) > 500 and float(np.median(d)) < 0.002
        raw = np.concatenate([p.points for p in got]).astype(np.float64)
        assert float(np.median(cloud_distance_m(rig.sim.scene, raw))) > 0.01  # unplaced, they would not
    finally:
        sub.undeclare()


def test_goto_into_an_object_ends_bumped_and_stop_halts_a_goto(rig: Rig, client: zenoh.Session) -> None:
    # behind the robot stand A and B (faces at x = -0.151, -0.172): it turns round and drives into them
    ok, _ = ask(client, "goto", "x_m=-0.3;y_m=0;speed_m_s=0.05")
    assert ok
    assert wait_until(lambda: motion(client)["state"] not in ("turning", "driving"), 40)
    m = motion(client)
    assert m["state"] == "bumped" and "BUMP" in m["reason"], m
    x, _, yaw = rig.pose()
    assert abs(abs(yaw) - math.pi) < math.radians(5) and -0.105 < x < -0.095  # its front face on A's
    # a square flush against a face cannot turn on the spot (its corners would enter it): back off first
    ok, _ = ask(client, "drive", "v_m_s=-0.05;omega_rad_s=0")
    assert ok
    time.sleep(0.6)
    ok, _ = ask(client, "drive", "v_m_s=0;omega_rad_s=0")
    assert ok and rig.pose()[0] > -0.085
    # a long goto, stopped on the way: the tracks stop at once and stay
    ok, _ = ask(client, "goto", "x_m=0.3;y_m=0;speed_m_s=0.05")
    assert ok and wait_until(lambda: motion(client)["state"] == "driving", 30)
    time.sleep(0.5)
    ok, r = ask(client, "stop")
    assert ok and r["stopped"]
    assert motion(client)["state"] == "stopped"
    time.sleep(0.3)
    here = rig.pose()
    time.sleep(0.5)
    assert rig.pose() == pytest.approx(here, abs=1e-6) and here[0] < 0.25
    ok, r = ask(client, "goto", "x_m=zero;y_m=0")
    assert not ok and "x_m: expected a number" in r["error"]


# ----------------------------------------------------------------------------- scanning while driving


def test_scanning_while_driving_places_the_points_where_the_on_frame_saw_them(
        capsys: pytest.CaptureFixture[str]) -> None:
    """At 50 mm/s the pose read after a pair is 3–6 mm past where its ON frame was exposed, and the
    background slides between the frames; the agent interpolates the pose to the ON frame and
    subtracts the brighter of an OFF frame on either side (``triscan-bench driving``, its JSON)."""
    from triscan.tools.bench_driving import main

    assert main(["--speeds", "0,50", "--pairs", "6", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    runs = {(r["speed_mm_s"], r["agent"]): r for r in out["runs"]}
    assert set(runs) == {(0.0, "before"), (0.0, "now"), (50.0, "before"), (50.0, "now")}
    still, before, now = runs[0.0, "now"], runs[50.0, "before"], runs[50.0, "now"]
    assert still["pose_err_p95_mm"] < 0.01 and still["off_surface"] == 0.0 and still["coverage"] > 0.95
    assert before["pose_err_p50_mm"] > 2.0  # what the agent did before: it would fail this test
    assert now["pose_err_p95_mm"] < 1.0 and now["point_err_p95_mm"] < 1.5
    assert now["off_surface"] < 0.005 and now["coverage"] > 0.9
    assert all(r["pairs"] == 6 for r in out["runs"])


# ----------------------------------------------------------------------------- laser time slots


def test_slots_give_robots_that_may_see_each_other_different_times() -> None:
    from triscan.protocol.slots import SlotPlan, assign_slots

    poses = {"a": (0.0, 0.0, 0.0), "b": (0.5, 0.0, math.pi), "c": (0.2, 0.6, 0.0), "far": (9.0, 9.0, 0.0)}
    plan = assign_slots(poses, conflict_m=1.0)
    assert {s for s, _ in plan.values()} == {0, 1, 2} and all(n == 3 for _, n in plan.values())
    assert len({plan[r][0] for r in ("a", "b", "c")}) == 3  # three within 1 m of each other: three slots
    assert assign_slots(poses, conflict_m=1.0) == plan  # the same poses, the same plan
    assert all(n == 1 for _, n in assign_slots({"a": (0, 0, 0), "far": (9, 9, 0)}).values())
    p0, p1 = SlotPlan(0, 2, 4), SlotPlan(1, 2, 4)
    for now in (0, 12_345_678, 10**18 + 7):
        s0, s1 = p0.next_start_ns(now), p1.next_start_ns(now)
        assert s0 >= now and s1 >= now
        (a0, a1), (b0, b1) = p0.window_ns(s0), p1.window_ns(s1)
        assert a1 <= b0 or b1 <= a0  # never the same time
        assert (s0 // p0.slot_ns) % 2 == 0 and (s1 // p1.slot_ns) % 2 == 1
    with pytest.raises(ValueError, match="slot_frames"):
        SlotPlan(0, 2, 2)
    with pytest.raises(ValueError, match=r"slot: expected 0 \.\. 1"):
        SlotPlan(2, 2)


def test_two_facing_robots_sweeping_at_once_share_the_light_only_without_slots(tmp_path: Path) -> None:
    """Both robots in one process, each seeing the other's laser as its MCU switches it: started
    together, their lasers are lit at the same time and the extractor drops the columns where two lines
    compete; with slots 0 and 1 of 2 the MCUs' laser histories never overlap and no column competes."""
    from triscan.tools.bench_slots import run_facing

    without = run_facing(False, 4, 0, tmp_path)
    assert without["overlap_s"] > 0.0
    # six frames a slot: three spare for a loaded machine, where rendering a frame can take two periods
    # (an ON frame that ends too late is an overrun, counted: the laser may then light the next slot)
    slots = run_facing(True, 4, 0, tmp_path, slot_frames=6)
    assert slots["slot_overruns"] == 0 and slots["overlap_s"] == 0.0, slots
    assert slots["competing_columns"] == 0 and slots["false_points"] == 0 and slots["points"] > 2000
