"""SerialMcuLink through pyserial against the C reference firmware's host build on a real pty:
what tests/test_mcu_link.py checks against the Python simulated firmware, and the recovery from
a killed and restarted firmware process (a power cut)."""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import serial
from firmware_build import host_binary, needs_host_toolchain
from hypothesis import example, given, settings
from hypothesis import strategies as st
from waiting import wait_until

from triscan.agent import mcu_protocol as mp
from triscan.agent.mcu import CommandRejected, LinkTimeout, McuLink, McuStatus, OdometryPose, SerialMcuLink
from triscan.sim_scenes.c_firmware import HostFirmware
from triscan.sim_scenes.mcu_sim import FaultSettings, FirmwareSettings, SimFirmware

pytestmark = needs_host_toolchain
TIMEOUT_S = 0.05
ENCODER_RAD = math.radians(0.1)

Factory = Callable[..., tuple[HostFirmware, SerialMcuLink]]


@pytest.fixture(scope="module")
def binary(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return host_binary(tmp_path_factory)


@pytest.fixture
def mcu(binary: Path, tmp_path: Path) -> Iterator[Factory]:
    """Start the C firmware on a pty and open a link to it; both are closed after the test."""
    opened: list[tuple[HostFirmware, SerialMcuLink]] = []

    def start(settings: FirmwareSettings | None = None, extra: tuple[str, ...] = (),
              **link_kwargs: float) -> tuple[HostFirmware, SerialMcuLink]:
        folder = tmp_path / f"fw{len(opened)}"
        folder.mkdir()
        fw = HostFirmware(folder, settings, binary=binary, extra_args=extra)
        link = SerialMcuLink(fw.port, **{"timeout_s": TIMEOUT_S, "retries": 4, **link_kwargs})  # type: ignore[arg-type]
        opened.append((fw, link))
        return fw, link

    yield start
    for fw, link in opened:
        link.close()
        fw.close()


def test_every_command_round_trips(mcu: Factory) -> None:
    settings = FirmwareSettings(initial_x_m=0.5, initial_y_m=-0.25, initial_yaw_rad=0.3,
                                initial_sigma=(0.004, 0.004, 0.007))
    fw, link = mcu(settings, timeout_s=0.5)  # generous: this test asserts that nothing was retried
    assert isinstance(link, McuLink)
    link.set_laser("rear", True, power_mw=0.8)
    link.set_laser(mp.Scanner.FRONT, True)
    time.sleep(0.07)  # two frame boundaries: the changes are out
    rear, front = fw.laser_history("rear")[-1], fw.laser_history("front")[-1]
    assert (rear.on, rear.power_mw, front.on, front.power_mw) == (True, pytest.approx(0.8), True, 1.0)
    link.set_joint(math.radians(-5.0))
    link.drive(0.02, -0.1)
    link.stop()
    pose = link.read_odometry()
    assert isinstance(pose, OdometryPose)
    assert (pose.x_m, pose.y_m, pose.yaw_rad) == pytest.approx((0.5, -0.25, 0.3), abs=0.01)
    assert pose.covariance[0] >= 0.004**2 * 0.999 and pose.covariance[8] >= 0.007**2 * 0.999
    status = link.read_status()
    assert isinstance(status, McuStatus) and status.battery_v > 7.0 and status.faults == mp.Fault.NONE
    assert status.temperature_c == pytest.approx(31.0)
    boot_id = fw.boot_id
    link.reset()
    # the C firmware's side channel (a file the test reads) may lag the BOOT notice on the pty a moment
    assert wait_until(lambda: fw.boot_id != boot_id, 2.0)
    assert link.last_boot is not None and link.last_boot.boot_id == fw.boot_id
    assert link.last_boot.reason == mp.BootReason.COMMAND
    assert link.read_status().uptime_s < 1.0
    assert not fw.laser_on("rear", fw.now_ns())  # a reset turns the lasers off
    assert link.read_odometry().x_m == pytest.approx(0.5, abs=1e-6)  # odometry back at its origin
    c = link.counters
    assert c.commands == 10 and c.resets == 0 and c.resyncs == 0 and c.timeouts == 0


@pytest.mark.parametrize("angle_deg", [-30.0, -7.3, 12.0])
def test_joint_settles_at_the_commanded_angle_within_encoder_resolution(mcu: Factory, angle_deg: float) -> None:
    fw, link = mcu()
    reading = link.move_joint(math.radians(angle_deg), settle_s=0.03, timeout_s=2.0)
    assert abs(reading - math.radians(angle_deg)) <= ENCODER_RAD / 2 + 1e-6
    assert abs(link.read_joint() - reading) < 1e-9
    assert fw.joint_rad(fw.now_ns()) == pytest.approx(math.radians(angle_deg), abs=1e-6)


def test_move_joint_waits_for_travel(mcu: Factory) -> None:
    fw, link = mcu()
    t0 = fw.now_ns()
    link.move_joint(math.radians(30.0), settle_s=0.0)
    assert fw.now_ns() - t0 >= 500_000_000  # 30 deg at 60 deg/s


def test_out_of_range_and_non_finite_values_are_rejected(mcu: Factory) -> None:
    fw, link = mcu()
    with pytest.raises(CommandRejected, match=r"SET_JOINT: rejected by the firmware \(BAD_VALUE\)") as info:
        link.set_joint(math.radians(45.0))
    assert info.value.code == mp.NackCode.BAD_VALUE
    with pytest.raises(CommandRejected, match=r"DRIVE: .*BAD_VALUE"):
        link.drive(0.5, 0.0)  # beyond 0.2 m/s
    with pytest.raises(CommandRejected, match=r"SET_LASER: .*BAD_VALUE"):
        link.set_laser("rear", True, power_mw=9.0)  # beyond 5 mW
    assert link.counters.nacks == 3 and link.counters.retries == 0
    # frames the Python codec would not build: NaN angle, scanner 2, a payload of the wrong size
    with serial.Serial(fw.port, 115200, timeout=0.5) as port:
        for frame, code in ((mp.Frame(mp.MsgType.SET_JOINT, 1, b"\x00\x00\xc0\x7f"), mp.NackCode.BAD_VALUE),
                            (mp.Frame(mp.MsgType.SET_LASER, 2, b"\x02\x01\xff\xff"), mp.NackCode.BAD_VALUE),
                            (mp.Frame(mp.MsgType.SET_JOINT, 3, b"\x00\x00"), mp.NackCode.BAD_LENGTH),
                            (mp.Frame(0x77, 4, b""), mp.NackCode.UNKNOWN_TYPE)):
            port.write(mp.encode_frame(frame))
            reply = _read_reply(port)
            assert isinstance(reply, mp.Nack) and (reply.seq, reply.command_type, reply.code) == (
                frame.seq, frame.msg_type, code)


def _read_reply(port: serial.Serial) -> mp.Reply:
    p = mp.Packetizer()
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        frames = p.feed(port.read(max(1, port.in_waiting)))
        if frames:
            return mp.decode_reply(frames[0])
    raise AssertionError("no reply from the firmware")


def test_laser_state_changes_at_frame_boundaries(mcu: Factory) -> None:
    period_s = 0.02
    fw, link = mcu(FirmwareSettings(frame_period_s=period_s))
    period_ns = round(period_s * 1e9)
    commanded = []
    for k in range(6):
        commanded.append(time.monotonic_ns())
        link.set_laser("rear", k % 2 == 0)
        time.sleep(1.5 * period_s)
    changes = fw.laser_history("rear")[1:]  # the first is the boot's "off"
    assert [c.on for c in changes] == [True, False, True, False, True, False]
    assert fw.frame_period_ns == period_ns
    for t_cmd, c in zip(commanded, changes, strict=True):
        assert (c.effective_ns - fw.frame_epoch_ns) % period_ns == 0  # on the VSYNC grid
        assert 0 < c.effective_ns - t_cmd <= period_ns + 5_000_000  # the next boundary after the command
        assert fw.laser_on("rear", c.effective_ns) == c.on
        assert fw.laser_on("rear", c.effective_ns - 1) != c.on  # the frame exposing meanwhile is unchanged


def test_a_repeated_frame_is_answered_from_the_cache_not_run_twice(mcu: Factory) -> None:
    fw, link = mcu()
    link.close()
    wire = mp.encode_command(mp.SetJoint(math.radians(4.0)), 0x0BAD)
    with serial.Serial(fw.port, 115200, timeout=0.5) as port:
        port.write(wire)
        first = _read_reply(port)
        time.sleep(0.15)  # the joint has moved on: a second execution would report another angle
        port.write(wire)
        second = _read_reply(port)
    assert first == second and isinstance(first, mp.Ack)
    assert fw.counters.executed == 1 and fw.counters.duplicates == 1


@pytest.mark.parametrize(
    ("fault", "counter"),
    [("noise_at", "resyncs"), ("truncate_at", "resyncs"), ("drop_at", "timeouts"), ("delay_at", "timeouts")],
)
def test_reply_faults_are_survived_by_retries(mcu: Factory, fault: str, counter: str) -> None:
    faults = FaultSettings(**{fault: frozenset({1, 3, 4})}, noise_bytes=6, delay_s=0.2)
    fw, link = mcu(FirmwareSettings(faults=faults))
    angles = [link.read_joint() for _ in range(5)]
    link.set_laser("rear", True)
    time.sleep(0.05)
    assert angles == [0.0] * 5 and fw.laser_history("rear")[-1].on
    c = link.counters
    assert getattr(c, counter) >= 1
    if fault != "noise_at":
        assert c.retries >= 3
    assert fw.counters.executed == 6 and fw.counters.injected == 3  # retries came from the cache


def test_random_faults_at_modest_rates_never_fail_a_command(mcu: Factory) -> None:
    faults = FaultSettings(noise_rate=0.05, drop_rate=0.05, truncate_rate=0.05)
    fw, link = mcu(FirmwareSettings(faults=faults, seed=3), retries=6)
    for k in range(60):
        link.set_joint(math.radians(k % 20 - 10))
        assert abs(link.read_joint_state().target_rad - math.radians(k % 20 - 10)) < 1e-6
    assert fw.counters.injected > 0 and link.counters.commands == 120


def test_a_hung_firmware_is_restarted_by_its_watchdog_and_the_link_recovers(mcu: Factory) -> None:
    fw, link = mcu(FirmwareSettings(faults=FaultSettings(reset_at=frozenset({2})), boot_time_s=0.03),
                   extra=("--watchdog-ms", "60"), retries=6)
    link.set_laser("rear", True)
    link.set_joint(math.radians(5.0))
    status = link.read_status()  # the main loop hangs on this one; the watchdog restarts the MCU
    assert status.faults & mp.Fault.WATCHDOG_RESET
    assert link.counters.resets == 1 and link.last_boot is not None
    assert link.last_boot.reason == mp.BootReason.WATCHDOG and fw.boots[-1][2] == mp.BootReason.WATCHDOG
    assert not fw.laser_on("rear", fw.now_ns())


def test_a_killed_and_restarted_firmware_is_recovered_by_the_link(mcu: Factory) -> None:
    fw, link = mcu(timeout_s=0.05, retries=2)
    link.move_joint(math.radians(7.0), settle_s=0.0)
    link.set_laser("rear", True)
    first_pid, boot1 = fw.pid, fw.boot_id
    fw.kill()  # a power cut: silence on the line
    with pytest.raises(LinkTimeout, match="READ_STATUS: no valid reply after 3 attempts"):
        link.read_status()
    assert not fw.laser_on("rear", fw.now_ns())
    fw.restart()  # power on: same port, a BOOT notice
    status = link.read_status()
    assert status.uptime_s < 1.0 and fw.pid != first_pid and fw.boot_id != boot1
    assert link.counters.resets == 1 and link.last_boot is not None
    assert link.last_boot.reason == mp.BootReason.POWER_ON
    assert link.read_joint() == pytest.approx(math.radians(7.0), abs=ENCODER_RAD)  # the joint stayed put
    link.set_laser("rear", True)  # the caller re-applies what a reset cleared
    time.sleep(0.05)
    assert fw.laser_on("rear", fw.now_ns())


def test_silent_firmware_gives_link_timeout_naming_port_and_command(mcu: Factory) -> None:
    _, link = mcu(FirmwareSettings(faults=FaultSettings(drop_rate=1.0)), retries=2)
    with pytest.raises(LinkTimeout, match="READ_STATUS: no valid reply after 3 attempts") as info:
        link.read_status()
    assert info.value.port == link.port and link.counters.timeouts == 3


def test_odometry_follows_the_tracks(mcu: Factory) -> None:
    fw, link = mcu()
    link.drive(0.1, 0.5)
    time.sleep(0.4)
    link.stop()
    pose = link.read_odometry()
    x, y, yaw = fw.true_pose(fw.now_ns())
    assert x > 0.03 and yaw > 0.15
    assert (pose.x_m, pose.y_m, pose.yaw_rad) == pytest.approx((x, y, yaw), abs=2e-3)  # encoder counts of 0.1 mm
    assert pose.covariance[0] > 0 and pose.covariance[8] > 0  # it grew with the driving
    later = link.read_odometry()
    assert (later.x_m, later.yaw_rad) == (pose.x_m, pose.yaw_rad)  # stopped: it stays


def test_pty_speaks_to_plain_pyserial(mcu: Factory) -> None:
    """The docs' worked example, by hand: SET_JOINT +10 degrees, seq 0x0102."""
    fw, link = mcu()
    link.close()
    with serial.Serial(fw.port, 115200, timeout=1.0) as port:
        port.write(bytes.fromhex("00 06 01 20 02 01 04 07 c2 b8 32 3e 1e a5 00"))
        reply = _read_reply(port)
    assert isinstance(reply, mp.Ack) and reply.seq == 0x0102 and isinstance(reply.body, mp.JointState)
    assert reply.body.target_rad == pytest.approx(math.radians(10.0), abs=1e-6) and reply.body.moving


# ----------------------------------------------------------------------------- the same verdicts


_F32 = st.floats(width=32, allow_nan=True, allow_infinity=True)


@st.composite
def command_frames(draw: st.DrawFn) -> mp.Frame:
    """Commands of every type with right-sized payloads of good and bad values, wrong sizes, unknown types."""
    t = draw(st.sampled_from([0x10, 0x20, 0x21, 0x30, 0x31, 0x32, 0x40, 0x00, 0x77, 0x80, 0xFF]))
    seq = draw(st.integers(0, 0xFFFF))
    kind = draw(st.sampled_from(["values", "values", "random"]))
    if kind == "random":
        payload = draw(st.binary(max_size=12))
    elif t == 0x10:
        payload = bytes([draw(st.integers(0, 3)), draw(st.integers(0, 2))]) + draw(
            st.sampled_from([0, 1000, 4999, 5000, 5001, 0xFFFE, 0xFFFF]) | st.integers(0, 0xFFFF)).to_bytes(2, "little")
    elif t == 0x20:
        payload = struct.pack("<f", draw(_F32 | st.floats(-0.625, 0.625, width=32)))
    elif t == 0x30:
        payload = struct.pack("<ff", draw(_F32 | st.floats(-0.25, 0.25, width=32) | st.sampled_from([0.2, -0.2, 0.0])),
                              draw(_F32 | st.floats(-2.5, 2.5, width=32) | st.sampled_from([0.2, -0.2, 2.0, -2.0])))
    else:
        payload = b""
    return mp.Frame(t, seq, payload)


def verdict(reply: mp.Reply) -> tuple[object, ...]:
    if isinstance(reply, mp.Nack):
        return ("NACK", reply.seq, reply.command_type, int(reply.code))
    assert isinstance(reply, mp.Ack)
    return ("ACK", reply.seq, reply.command_type)


@pytest.fixture(scope="module")
def shared_fw(binary: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[HostFirmware]:
    with HostFirmware(tmp_path_factory.mktemp("fw-verdicts"), binary=binary) as fw:
        yield fw


_LIMITS = [  # every limit exactly, as float32 carries it, and just past it
    mp.Frame(0x30, 1, struct.pack("<ff", 0.2, 2.0)), mp.Frame(0x30, 2, struct.pack("<ff", -0.2, -2.0)),
    mp.Frame(0x30, 3, struct.pack("<ff", 0.2001, 0.0)), mp.Frame(0x30, 4, struct.pack("<ff", 0.0, 2.0001)),
    mp.Frame(0x20, 5, struct.pack("<f", math.radians(30.0))), mp.Frame(0x20, 6, struct.pack("<f", math.radians(-30.0))),
    mp.Frame(0x20, 7, struct.pack("<f", math.radians(30.001))),
    mp.Frame(0x10, 8, bytes([1, 1]) + (5000).to_bytes(2, "little")),
    mp.Frame(0x10, 9, bytes([1, 1]) + (5001).to_bytes(2, "little")),
]


@settings(max_examples=40, deadline=None)
@given(frames=st.lists(command_frames(), min_size=1, max_size=6))
@example(frames=_LIMITS)
def test_the_c_and_the_python_firmware_accept_and_refuse_the_same_commands(
        shared_fw: HostFirmware, frames: list[mp.Frame]) -> None:
    sim = SimFirmware()
    with serial.Serial(shared_fw.port, 115200, timeout=0.5) as port:
        for frame in frames:
            wire = mp.encode_frame(frame)
            port.write(wire)
            c_reply = _read_reply(port)
            (out,) = sim.receive(wire)
            (py_frame,) = mp.Packetizer().feed(out.data)
            assert verdict(c_reply) == verdict(mp.decode_reply(py_frame)), frame


def test_a_bad_option_is_a_clear_error_and_leaves_nothing_running(binary: Path, tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match=r"exited with 2: triscan-fw-host: bad value for --watchdog-ms: 0"):
        HostFirmware(tmp_path, binary=binary, extra_args=("--watchdog-ms", "0"))
    with pytest.raises(FileNotFoundError, match="make -C firmware host"):
        HostFirmware(tmp_path, binary=tmp_path / "no-such-build")
