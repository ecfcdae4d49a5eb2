"""The simulated firmware on its own (no pty): joint, laser timing, odometry, duplicates, faults.

Time is given explicitly (``receive(data, now_ns)`` and a settable clock), so every figure is exact.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from triscan.agent import mcu_protocol as mp
from triscan.sim_scenes.mcu_sim import (
    FaultSettings,
    FirmwareSettings,
    JointSettings,
    OdometrySettings,
    SimFirmware,
)

MS = 1_000_000  # ns


class Clock:
    """A clock the test moves by hand."""

    def __init__(self, t_ns: int = 0) -> None:
        self.t_ns = t_ns

    def __call__(self) -> int:
        return self.t_ns


def replies(fw: SimFirmware, command: mp.Command, seq: int, now_ns: int) -> list[tuple[int, mp.Reply]]:
    out = fw.receive(mp.encode_command(command, seq), now_ns)
    packetizer = mp.Packetizer()
    return [(o.send_at_ns, mp.decode_reply(f)) for o in out for f in packetizer.feed(o.data)]


def ack(fw: SimFirmware, command: mp.Command, seq: int, now_ns: int) -> mp.Ack:
    ((_, reply),) = replies(fw, command, seq, now_ns)
    assert isinstance(reply, mp.Ack), reply
    assert reply.seq == seq and reply.command_type == command.msg_type
    return reply


def test_joint_moves_at_finite_speed_and_settles() -> None:
    fw = SimFirmware(FirmwareSettings(joint=JointSettings(settle_s=0.02)), clock=Clock())
    target = math.radians(30.0)
    state = ack(fw, mp.SetJoint(target), 1, 0).body
    assert isinstance(state, mp.JointState) and state.moving and state.angle_rad == 0.0
    # 60 deg/s: half way after 0.25 s, there after 0.5 s, settled 0.02 s later
    assert fw.joint_rad(250 * MS) == pytest.approx(math.radians(15.0))
    assert fw.joint_rad(500 * MS) == pytest.approx(target)
    mid = ack(fw, mp.ReadJoint(), 2, 250 * MS).body
    assert isinstance(mid, mp.JointState) and mid.moving
    assert mid.angle_rad == pytest.approx(math.radians(15.0), abs=math.radians(0.05) + 1e-9)
    arrived = ack(fw, mp.ReadJoint(), 3, 510 * MS).body
    assert isinstance(arrived, mp.JointState) and arrived.moving  # still settling
    settled = ack(fw, mp.ReadJoint(), 4, 521 * MS).body
    assert isinstance(settled, mp.JointState) and not settled.moving
    assert abs(settled.angle_rad - target) <= math.radians(0.1)


def test_encoder_reads_in_counts_of_its_resolution() -> None:
    fw = SimFirmware(clock=Clock())
    ack(fw, mp.SetJoint(math.radians(12.34)), 1, 0)
    state = ack(fw, mp.ReadJoint(), 2, 1000 * MS).body
    assert isinstance(state, mp.JointState)
    counts = math.degrees(state.angle_rad) / 0.1
    assert counts == pytest.approx(round(counts), abs=1e-3)
    assert math.degrees(state.angle_rad) == pytest.approx(12.3, abs=1e-4)


def test_joint_redirected_mid_move_starts_from_where_it_is() -> None:
    fw = SimFirmware(clock=Clock())
    ack(fw, mp.SetJoint(math.radians(30.0)), 1, 0)
    ack(fw, mp.SetJoint(math.radians(-30.0)), 2, 250 * MS)  # at +15 deg, now heading down
    assert fw.joint_rad(500 * MS) == pytest.approx(0.0, abs=1e-9)
    assert fw.joint_rad(1000 * MS) == pytest.approx(math.radians(-30.0))
    assert fw.joint_rad(100 * MS) == pytest.approx(math.radians(6.0))  # the past is kept for the camera


def test_joint_out_of_range_is_nacked() -> None:
    fw = SimFirmware(clock=Clock())
    ((_, reply),) = replies(fw, mp.SetJoint(math.radians(31.0)), 1, 0)
    assert reply == mp.Nack(1, mp.MsgType.SET_JOINT, mp.NackCode.BAD_VALUE)


@pytest.mark.parametrize(("frame", "code"), [
    (mp.Frame(mp.MsgType.SET_JOINT, 1, b"\x00\x00\xc0\x7f"), mp.NackCode.BAD_VALUE),  # NaN
    (mp.Frame(mp.MsgType.SET_LASER, 1, b"\x02\x01\xff\xff"), mp.NackCode.BAD_VALUE),  # scanner 2
    (mp.Frame(mp.MsgType.DRIVE, 1, b"\x00\x00\x80\x7f" * 2), mp.NackCode.BAD_VALUE),  # infinite speed
    (mp.Frame(mp.MsgType.SET_JOINT, 1, b"\x00\x00"), mp.NackCode.BAD_LENGTH),
    (mp.Frame(mp.MsgType.STOP, 1, b"\x00"), mp.NackCode.BAD_LENGTH),
    (mp.Frame(0x77, 1, b""), mp.NackCode.UNKNOWN_TYPE),
])
def test_nack_codes_follow_the_contract(frame: mp.Frame, code: mp.NackCode) -> None:
    """docs/mcu-protocol.md: BAD_VALUE is "out of range, not finite", BAD_LENGTH a payload of the
    wrong size (the C firmware answers the same, tests/test_firmware_link.py)."""
    fw = SimFirmware(clock=Clock())
    (out,) = fw.receive(mp.encode_frame(frame), 0)
    (reply_frame,) = mp.Packetizer().feed(out.data)
    assert mp.decode_reply(reply_frame) == mp.Nack(1, frame.msg_type, code)


def test_drive_at_exactly_the_speed_limits_is_accepted() -> None:
    """0.2 m/s and 2 rad/s travel as float32 a hair above 0.2 and 2: still the limit, not above it."""
    fw = SimFirmware(clock=Clock())
    ack(fw, mp.Drive(0.2, -2.0), 1, 0)
    ((_, reply),) = replies(fw, mp.Drive(0.2001, 0.0), 2, MS)
    assert reply == mp.Nack(2, mp.MsgType.DRIVE, mp.NackCode.BAD_VALUE)


def test_laser_changes_at_the_next_frame_boundary() -> None:
    period_s = 1 / 30
    fw = SimFirmware(FirmwareSettings(frame_period_s=period_s, frame_epoch_ns=0), clock=Clock())
    period_ns = round(period_s * 1e9)
    t_cmd = 50 * MS  # inside frame 1 (33.3 .. 66.7 ms)
    state = ack(fw, mp.SetLaser(mp.Scanner.REAR, True, 1.5), 1, t_cmd).body
    assert state == mp.LaserState(mp.Scanner.REAR, True, 1.5)
    boundary = 2 * period_ns
    assert not fw.laser_on("rear", t_cmd)
    assert not fw.laser_on("rear", boundary - 1)
    assert fw.laser_on("rear", boundary)
    assert fw.laser_power_mw("rear", boundary) == 1.5
    assert not fw.laser_on("front", boundary)  # the other scanner is untouched
    (change,) = fw.laser_history("rear")[1:]
    assert (change.command_ns, change.effective_ns) == (t_cmd, boundary)
    # a command exactly on a boundary waits for the next one: the frame being exposed stays as it was
    ack(fw, mp.SetLaser(mp.Scanner.REAR, False), 2, 3 * period_ns)
    assert fw.laser_on("rear", 4 * period_ns - 1) and not fw.laser_on("rear", 4 * period_ns)
    assert fw.laser_history("rear")[-1].power_mw == 1.5  # None keeps the power


def test_repeated_command_is_answered_from_cache_not_run_twice() -> None:
    fw = SimFirmware(clock=Clock())
    wire = mp.encode_command(mp.SetJoint(math.radians(10.0)), 77)
    first = fw.receive(wire, 0)
    again = fw.receive(wire, 300 * MS)  # a retry after a lost ACK
    assert [o.data for o in first] == [o.data for o in again]
    assert fw.counters.executed == 1 and fw.counters.duplicates == 1
    # same sequence number, another command: runs
    ack(fw, mp.ReadJoint(), 77, 400 * MS)
    assert fw.counters.executed == 2


def test_odometry_without_noise_follows_the_commands() -> None:
    quiet = OdometrySettings(v_noise_frac=0.0, omega_noise_frac=0.0, omega_noise_rad_s=0.0,
                             accel_m_s2=math.inf, alpha_rad_s2=math.inf)  # tracks at speed at once
    fw = SimFirmware(FirmwareSettings(odometry=quiet, initial_x_m=1.0, initial_y_m=2.0,
                                      initial_yaw_rad=math.pi / 2), clock=Clock())  # fmt: skip
    ack(fw, mp.Drive(0.1, 0.0), 1, 0)
    ack(fw, mp.Stop(), 2, 1000 * MS)
    pose = ack(fw, mp.ReadOdometry(), 3, 2000 * MS).body
    assert isinstance(pose, mp.OdometryPose)
    assert (pose.x_m, pose.y_m) == pytest.approx((1.0, 2.1), abs=1e-6)
    assert pose.yaw_rad == pytest.approx(math.pi / 2, abs=1e-6)
    assert pose.stamp_s == pytest.approx(2.0)
    assert fw.true_pose(500 * MS) == pytest.approx((1.0, 2.05, math.pi / 2), abs=1e-9)


def test_true_pose_on_an_arc_is_exact() -> None:
    instant = OdometrySettings(accel_m_s2=math.inf, alpha_rad_s2=math.inf)
    fw = SimFirmware(FirmwareSettings(odometry=instant), clock=Clock())
    ack(fw, mp.Drive(0.1, 0.5), 1, 0)
    x, y, yaw = fw.true_pose(2000 * MS)
    # a circle of radius v/omega = 0.2 m about (0, 0.2), swept by 1 rad (commands travel as float32)
    assert (x, y, yaw) == pytest.approx((0.2 * math.sin(1.0), 0.2 - 0.2 * math.cos(1.0), 1.0), abs=1e-7)


def test_odometry_drifts_repeatably_and_its_covariance_grows() -> None:
    def run(seed: int) -> list[mp.OdometryPose]:
        fw = SimFirmware(FirmwareSettings(seed=seed, odometry=OdometrySettings(v_noise_frac=0.05)), clock=Clock())
        ack(fw, mp.Drive(0.1, 0.2), 1, 0)
        poses = []
        for k in range(1, 4):
            body = ack(fw, mp.ReadOdometry(), 1 + k, k * 1000 * MS).body
            assert isinstance(body, mp.OdometryPose)
            poses.append(body)
        truth = fw.true_pose(3000 * MS)
        assert math.hypot(poses[-1].x_m - truth[0], poses[-1].y_m - truth[1]) > 1e-5  # it drifts
        assert math.hypot(poses[-1].x_m - truth[0], poses[-1].y_m - truth[1]) < 0.03  # but not wildly
        return poses

    a, b, c = run(4), run(4), run(5)
    assert a == b
    assert a != c
    traces = [np.trace(np.reshape(p.covariance, (3, 3))) for p in a]
    assert traces[0] < traces[1] < traces[2]
    for p in a:
        cov = np.reshape(p.covariance, (3, 3))
        np.testing.assert_allclose(cov, cov.T, atol=1e-12)
        assert np.all(np.linalg.eigvalsh(cov) > -1e-12)


def test_status_reports_battery_temperature_and_faults() -> None:
    faults = FaultSettings(status_faults=mp.Fault.JOINT_STALL)
    fw = SimFirmware(FirmwareSettings(faults=faults, battery_v=7.0, battery_drain_v_s=0.1), clock=Clock())
    early = ack(fw, mp.ReadStatus(), 1, 1000 * MS).body
    late = ack(fw, mp.ReadStatus(), 2, 3000 * MS).body
    assert isinstance(early, mp.McuStatus) and isinstance(late, mp.McuStatus)
    assert early.battery_v == pytest.approx(6.9, abs=1e-5) and early.faults == mp.Fault.JOINT_STALL
    assert late.faults == mp.Fault.JOINT_STALL | mp.Fault.LOW_BATTERY
    assert late.uptime_s == pytest.approx(3.0) and late.temperature_c == pytest.approx(31.0)


def test_scheduled_spontaneous_reset() -> None:
    clock = Clock()
    fw = SimFirmware(FirmwareSettings(faults=FaultSettings(reset_at=frozenset({2})), boot_time_s=0.05), clock=clock)
    ack(fw, mp.SetLaser(mp.Scanner.REAR, True), 1, 0)
    ack(fw, mp.SetJoint(math.radians(20.0)), 2, 100 * MS)
    boot_before = fw.boot_id
    out = replies(fw, mp.ReadStatus(), 3, 200 * MS)  # command #2: resets instead of answering
    ((send_at, boot),) = out
    assert isinstance(boot, mp.Boot) and boot.reason == mp.BootReason.WATCHDOG
    assert send_at == 250 * MS and boot.boot_id == fw.boot_id != boot_before
    assert not fw.laser_on("rear", 200 * MS)  # power cut at once
    held = fw.joint_rad(200 * MS)
    assert fw.joint_rad(900 * MS) == pytest.approx(held)  # the joint stops where it was
    assert replies(fw, mp.ReadStatus(), 3, 220 * MS) == []  # still booting: ignored
    status = ack(fw, mp.ReadStatus(), 3, 300 * MS).body
    assert isinstance(status, mp.McuStatus)
    assert status.faults & mp.Fault.WATCHDOG_RESET and status.uptime_s == pytest.approx(0.05)


def test_commanded_reset_acks_then_boots() -> None:
    fw = SimFirmware(clock=Clock())
    out = replies(fw, mp.Reset(), 9, 0)
    assert [type(r) for _, r in out] == [mp.Ack, mp.Boot]
    assert out[1][0] == 50 * MS and out[1][1].reason == mp.BootReason.COMMAND


@pytest.mark.parametrize("kind", ["noise", "drop", "truncate", "delay"])
def test_scheduled_reply_faults(kind: str) -> None:
    fw = SimFirmware(FirmwareSettings(faults=FaultSettings(**{f"{kind}_at": frozenset({0})})), clock=Clock())
    clean = SimFirmware(clock=Clock()).receive(mp.encode_command(mp.ReadJoint(), 1), 0)
    out = fw.receive(mp.encode_command(mp.ReadJoint(), 1), 0)
    assert fw.counters.injected[kind] == 1
    if kind == "drop":
        assert out == []
    elif kind == "delay":
        assert out[0].data == clean[0].data and out[0].send_at_ns == 300 * MS
    elif kind == "truncate":
        assert clean[0].data.startswith(out[0].data) and len(out[0].data) < len(clean[0].data)
    else:
        assert len(out[0].data) == len(clean[0].data) + 8
    # the next command is clean
    assert fw.receive(mp.encode_command(mp.ReadJoint(), 2), 0)[0].send_at_ns == 0


def test_fault_rates_are_deterministic_for_a_seed() -> None:
    faults = FaultSettings(noise_rate=0.3, drop_rate=0.2, truncate_rate=0.2, delay_rate=0.1)

    def run(seed: int) -> list[bytes]:
        fw = SimFirmware(FirmwareSettings(seed=seed, faults=faults), clock=Clock())
        return [o.data for k in range(40) for o in fw.receive(mp.encode_command(mp.ReadStatus(), k), k * MS)]

    assert run(1) == run(1)
    assert run(1) != run(2)


def test_odometry_covariance_starts_from_the_initial_uncertainty() -> None:
    # a robot placed to within 4 mm / 0.4 deg says so, and is less sure after driving
    sigma = (0.004, 0.004, math.radians(0.4))
    fw = SimFirmware(FirmwareSettings(initial_sigma=sigma), clock=Clock())
    still = ack(fw, mp.ReadOdometry(), 1, 10 * MS).body
    assert isinstance(still, mp.OdometryPose)
    np.testing.assert_allclose(np.reshape(still.covariance, (3, 3)), np.diag(np.square(sigma)), rtol=1e-6)
    ack(fw, mp.Drive(0.1, 0.2), 2, 20 * MS)
    moved = ack(fw, mp.ReadOdometry(), 3, 2000 * MS).body
    assert isinstance(moved, mp.OdometryPose)
    assert np.all(np.diag(np.reshape(moved.covariance, (3, 3))) > np.square(sigma) * (1 - 1e-6))
    assert np.trace(np.reshape(moved.covariance, (3, 3))) > np.trace(np.diag(np.square(sigma)))


def test_settings_validation() -> None:
    with pytest.raises(ValueError, match=r"expected noise_rate in 0\.\.1, got 1\.5"):
        FaultSettings(noise_rate=1.5)
    with pytest.raises(ValueError, match="expected min_rad < max_rad"):
        JointSettings(min_rad=0.5, max_rad=0.1)
    with pytest.raises(ValueError, match="expected frame_period_s > 0, got 0"):
        FirmwareSettings(frame_period_s=0)
    with pytest.raises(ValueError, match="initial_sigma"):
        FirmwareSettings(initial_sigma=(0.01, -0.01, 0.0))
