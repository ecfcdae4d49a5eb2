"""SerialMcuLink through pyserial against the simulated firmware on a real pseudo-terminal."""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Callable, Iterator

import pytest
import serial

from triscan.agent import mcu_protocol as mp
from triscan.agent.mcu import (
    CommandRejected,
    LinkError,
    LinkTimeout,
    McuLink,
    McuStatus,
    OdometryPose,
    SerialMcuLink,
)
from triscan.sim_scenes.mcu_sim import FaultSettings, FirmwareSettings, PtyFirmware, SimFirmware

TIMEOUT_S = 0.05
ENCODER_RAD = math.radians(0.1)

Factory = Callable[..., tuple[SimFirmware, SerialMcuLink]]


@pytest.fixture
def mcu() -> Iterator[Factory]:
    """Start firmware on a pty and open a link to it; both are closed after the test."""
    opened: list[tuple[PtyFirmware, SerialMcuLink]] = []

    def start(settings: FirmwareSettings | None = None, **link_kwargs: float) -> tuple[SimFirmware, SerialMcuLink]:
        pty = PtyFirmware(SimFirmware(settings)).start()
        kwargs: dict = {"timeout_s": TIMEOUT_S, "retries": 4, **link_kwargs}
        link = SerialMcuLink(pty.port, **kwargs)
        opened.append((pty, link))
        return pty.firmware, link

    yield start
    for pty, link in opened:
        link.close()
        pty.close()


def test_every_command_round_trips(mcu: Factory) -> None:
    settings = FirmwareSettings(initial_x_m=0.5, initial_y_m=-0.25, initial_yaw_rad=0.3)
    fw, link = mcu(settings, timeout_s=0.5)  # generous: this test asserts that nothing was retried
    assert isinstance(link, McuLink)
    link.set_laser("rear", True, power_mw=0.8)
    link.set_laser(mp.Scanner.FRONT, True)
    rear, front = fw.laser_history("rear")[-1], fw.laser_history("front")[-1]
    assert (rear.on, rear.power_mw, front.on, front.power_mw) == (True, pytest.approx(0.8), True, 1.0)
    link.set_joint(math.radians(-5.0))
    assert fw.laser_history("rear")[-1].on
    link.drive(0.02, -0.1)
    link.stop()
    pose = link.read_odometry()
    assert isinstance(pose, OdometryPose)
    assert (pose.x_m, pose.y_m) == pytest.approx((0.5, -0.25), abs=0.01)
    status = link.read_status()
    assert isinstance(status, McuStatus) and status.battery_v > 7.0 and status.faults == mp.Fault.NONE
    boot_id = fw.boot_id
    link.reset()
    assert fw.boot_id != boot_id and link.last_boot is not None and link.last_boot.boot_id == fw.boot_id
    assert link.read_status().uptime_s < 1.0
    assert not fw.laser_on("rear", fw.now_ns())  # a reset turns the lasers off
    c = link.counters
    assert c.commands == 9 and c.resets == 0 and c.resyncs == 0 and c.timeouts == 0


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
    # 30 deg at 60 deg/s takes 0.5 s of firmware time: the link must not return early
    assert fw.now_ns() - t0 >= 500_000_000


def test_move_joint_times_out_naming_the_port(mcu: Factory) -> None:
    _, link = mcu()
    with pytest.raises(LinkTimeout, match=r"joint did not settle at 30\.00 deg") as info:
        link.move_joint(math.radians(30.0), timeout_s=0.1)
    assert info.value.port == link.port and info.value.command == "MOVE_JOINT"


def test_out_of_range_joint_is_rejected(mcu: Factory) -> None:
    _, link = mcu()
    with pytest.raises(CommandRejected, match="SET_JOINT: rejected by the firmware \\(BAD_VALUE\\)") as info:
        link.set_joint(math.radians(45.0))
    assert info.value.code == mp.NackCode.BAD_VALUE and link.port in str(info.value)
    assert link.counters.nacks == 1 and link.counters.retries == 0


def test_laser_state_changes_at_frame_boundaries(mcu: Factory) -> None:
    period_s = 0.02
    fw, link = mcu(FirmwareSettings(frame_period_s=period_s))
    period_ns = round(period_s * 1e9)
    for k in range(6):
        link.set_laser("rear", k % 2 == 0)
        time.sleep(1.5 * period_s)  # one change per frame, so each is visible on its own
    changes = fw.laser_history("rear")[1:]
    assert [c.on for c in changes] == [True, False, True, False, True, False]
    epoch = fw.frame_epoch_ns
    assert fw.frame_period_ns == period_ns
    for c in changes:
        assert (c.effective_ns - epoch) % period_ns == 0
        assert 0 < c.effective_ns - c.command_ns <= period_ns
        assert fw.laser_on("rear", c.effective_ns) == c.on
        # the frame that was exposing when the command came is unchanged
        assert fw.laser_on("rear", c.command_ns) != c.on or c.command_ns >= c.effective_ns


@pytest.mark.parametrize(
    ("fault", "counter"),
    [("noise_at", "resyncs"), ("truncate_at", "resyncs"), ("drop_at", "timeouts"), ("delay_at", "timeouts")],
)
def test_reply_faults_are_survived_by_retries(mcu: Factory, fault: str, counter: str) -> None:
    faults = FaultSettings(**{fault: frozenset({1, 3, 4})}, noise_bytes=6, delay_s=0.2)
    fw, link = mcu(FirmwareSettings(faults=faults))
    angles = [link.read_joint() for _ in range(5)]
    link.set_laser("rear", True)
    assert angles == [0.0] * 5 and fw.laser_history("rear")[-1].on
    c = link.counters
    assert getattr(c, counter) >= 1
    if fault != "noise_at":  # noise may land between frames and cost nothing
        assert c.retries >= 3
    assert fw.counters.executed == 6  # retries were answered from the cache, not run again


def test_delayed_reply_is_recognised_as_stale(mcu: Factory) -> None:
    fw, link = mcu(FirmwareSettings(faults=FaultSettings(delay_at=frozenset({0}), delay_s=0.08)))
    link.set_joint(math.radians(3.0))  # the first reply comes late; the retry gets the cached one
    time.sleep(0.1)  # the late reply arrives meanwhile and waits in the input buffer
    link.read_joint()  # it is read first: a reply to an older command, ignored
    assert link.counters.stale_replies == 1
    assert fw.counters.duplicates >= 1


def test_spontaneous_reset_is_survived_and_counted(mcu: Factory) -> None:
    fw, link = mcu(FirmwareSettings(faults=FaultSettings(reset_at=frozenset({2})), boot_time_s=0.03))
    link.set_laser("rear", True)
    link.set_joint(math.radians(5.0))
    status = link.read_status()  # the firmware resets on this one, the link retries
    assert status.faults & mp.Fault.WATCHDOG_RESET
    assert link.counters.resets == 1 and link.last_boot is not None
    assert link.last_boot.reason == mp.BootReason.WATCHDOG
    assert not fw.laser_on("rear", fw.now_ns())  # the caller learns it from counters/status


def test_random_faults_at_modest_rates_never_fail_a_command(mcu: Factory) -> None:
    faults = FaultSettings(noise_rate=0.05, drop_rate=0.05, truncate_rate=0.05)
    fw, link = mcu(FirmwareSettings(faults=faults, seed=3), retries=6)
    for k in range(60):
        link.set_joint(math.radians(k % 20 - 10))
        assert abs(link.read_joint_state().target_rad - math.radians(k % 20 - 10)) < 1e-6
    injected = fw.counters.injected
    assert injected["noise"] + injected["drop"] + injected["truncate"] > 0
    assert link.counters.commands == 120


def test_silent_firmware_gives_link_timeout_naming_port_and_command(mcu: Factory) -> None:
    _, link = mcu(FirmwareSettings(faults=FaultSettings(drop_rate=1.0)), retries=2)
    with pytest.raises(LinkTimeout, match="READ_STATUS: no valid reply after 3 attempts") as info:
        link.read_status()
    err = info.value
    assert err.port == link.port and err.command == "READ_STATUS" and err.attempts == 3
    assert str(err).startswith(link.port)
    assert link.counters.timeouts == 3 and link.counters.retries == 2


def test_loop_url_hears_only_its_own_commands() -> None:
    with SerialMcuLink("loop://", timeout_s=0.02, retries=1) as link:
        with pytest.raises(LinkTimeout, match="loop://: STOP"):
            link.stop()
        assert link.counters.stale_replies == 2  # its own two STOP frames came back


def test_bad_port_is_a_link_error(tmp_path: os.PathLike[str]) -> None:
    with pytest.raises(LinkError, match="cannot open the port") as info:
        SerialMcuLink(os.path.join(tmp_path, "no-such-tty"))
    assert info.value.command == "open"


def test_closed_link_raises(mcu: Factory) -> None:
    _, link = mcu()
    with link:
        link.read_joint()
    with pytest.raises(LinkError, match="the link is closed"):
        link.read_joint()


def test_firmware_gone_is_a_link_error() -> None:
    pty = PtyFirmware(SimFirmware()).start()
    link = SerialMcuLink(pty.port, timeout_s=TIMEOUT_S, retries=1)
    link.read_status()
    pty.close()
    with pytest.raises(LinkError):
        link.read_status()
    link.close()


def test_link_is_thread_safe(mcu: Factory) -> None:
    _, link = mcu(timeout_s=0.5)
    errors: list[BaseException] = []

    def hammer(call: Callable[[], object]) -> None:
        try:
            for _ in range(40):
                call()
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=hammer, args=(f,)) for f in (link.read_joint, link.read_status, link.stop)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert link.counters.commands == 120 and link.counters.stale_replies == 0


def test_pty_speaks_to_plain_pyserial(mcu: Factory) -> None:
    """The port is an ordinary tty: a bare pyserial client gets an answer to hand-made bytes."""
    _, link = mcu()
    link.close()
    with serial.Serial(link.port, 115200, timeout=1.0) as port:
        port.write(bytes.fromhex("00 06 01 20 02 01 04 07 c2 b8 32 3e 1e a5 00"))  # docs: SET_JOINT 10 deg
        data = b""
        while not data.endswith(b"\x00") or len(data) < 3:
            chunk = port.read(1)
            assert chunk, "no reply from the firmware"
            data += chunk
    (frame,) = mp.Packetizer().feed(data)
    reply = mp.decode_reply(frame)
    assert isinstance(reply, mp.Ack) and reply.seq == 0x0102
    assert isinstance(reply.body, mp.JointState)
    assert reply.body.target_rad == pytest.approx(math.radians(10.0), abs=1e-6)
