"""The AVR image itself (build/avr/triscan-fw.elf) on simavr's ATmega328P, its UART on a real pty,
spoken to by the agent's SerialMcuLink: the cross-compiled code, its interrupts (UART, VSYNC),
its watchdog restart and its ADC, not the host build. No mechanics are simulated (the encoders
stand still), so joint travel and odometry are the host build's tests."""

from __future__ import annotations

import math
import os
import subprocess
import time
import tty
from collections.abc import Iterator
from pathlib import Path

import pytest
import serial
from firmware_build import FIRMWARE, needs_host_toolchain
from system_tools import REQUIRED, needs_program

from triscan.agent import mcu_protocol as mp
from triscan.agent.mcu import CommandRejected, SerialMcuLink

pytestmark = [*needs_host_toolchain, needs_program("avr-gcc", "gcc-avr avr-libc"),
              needs_program("simavr", "simavr libsimavr-dev libelf-dev"), needs_program("pkg-config", "pkg-config")]


@pytest.fixture(scope="module")
def build(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("fw-simavr")
    done = subprocess.run(["make", "-C", str(FIRMWARE), f"BUILD={path}", "simavr"], capture_output=True, text=True,
                          timeout=300)
    if done.returncode != 0:
        if "simavr's library not found" in done.stderr and not REQUIRED:
            pytest.skip(done.stderr.strip())
        pytest.fail(f"make simavr failed:\n{done.stdout}\n{done.stderr}")
    return path


class Avr:
    """The AVR image on simavr behind a pty; ``boot`` is the BOOT notice it sent at power-on."""

    def __init__(self, build: Path, state: Path) -> None:
        self.state = state
        self._master, self._slave = os.openpty()
        tty.setraw(self._master)
        tty.setraw(self._slave)
        self.port = os.ttyname(self._slave)
        with serial.Serial(self.port, 115200, timeout=0.05) as raw:  # listen before power-on
            self.proc = subprocess.Popen(
                [str(build / "simavr" / "triscan-fw-simavr"), str(build / "avr" / "triscan-fw.elf"),
                 "--fd", str(self._master), "--state", str(state)],
                pass_fds=(self._master,), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
            reply = read_reply(raw, 5.0)
        assert isinstance(reply, mp.Boot), reply
        self.boot = reply

    def lines(self, kind: str) -> list[list[int]]:
        return [[int(v) for v in line.split()[1:]] for line in self.state.read_text().splitlines()
                if line.startswith(kind + " ")]

    def close(self) -> None:
        self.proc.kill()
        self.proc.wait(5.0)
        if self.proc.stderr:
            self.proc.stderr.close()
        os.close(self._master)
        os.close(self._slave)


def read_reply(port: serial.Serial, timeout_s: float = 2.0) -> mp.Reply:
    p = mp.Packetizer()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        frames = p.feed(port.read(max(1, port.in_waiting)))
        if frames:
            return mp.decode_reply(frames[0])
    raise AssertionError("no reply from the AVR")


@pytest.fixture
def avr(build: Path, tmp_path: Path) -> Iterator[Avr]:
    board = Avr(build, tmp_path / "avr-state.txt")
    yield board
    board.close()


def test_the_avr_image_answers_every_command_of_the_link(avr: Avr) -> None:
    assert avr.boot.reason == mp.BootReason.POWER_ON and avr.boot.firmware_version == 1
    with SerialMcuLink(avr.port, timeout_s=0.2, retries=2) as link:
        status = link.read_status()
        assert status.battery_v == pytest.approx(8.2, abs=0.03)  # 4.1 V on A4 through the 1:2 divider
        assert status.temperature_c == pytest.approx(31.0, abs=2.0)  # the chip's sensor
        assert status.faults == mp.Fault.NONE and 0 < status.uptime_s < 5.0
        assert link.move_joint(0.0, settle_s=0.03) == 0.0  # the encoder stands at 0: on target, settled
        state = link.read_joint_state()
        assert (state.angle_rad, state.target_rad, state.moving) == (0.0, 0.0, False)
        link.set_joint(math.radians(10.0))
        assert link.read_joint_state().moving  # no mechanics: it never gets there
        with pytest.raises(CommandRejected, match="BAD_VALUE"):
            link.set_joint(math.radians(45.0))
        with pytest.raises(CommandRejected, match="BAD_VALUE"):
            link.drive(0.5, 0.0)
        link.drive(0.1, 0.5)
        link.stop()
        pose = link.read_odometry()
        assert (pose.x_m, pose.y_m, pose.yaw_rad) == (0.0, 0.0, 0.0)  # the wheels did not turn
        assert 0 < pose.stamp_s < 5.0
        c = link.counters
        assert c.retries == 0 and c.resyncs == 0 and c.nacks == 2 and c.resets == 0


def test_the_avr_image_switches_the_laser_in_its_vsync_interrupt(avr: Avr) -> None:
    """Each change lands within 3 ms (MCU time) after a VSYNC pulse; one made at the command's
    moment would do so by chance 3 times in 33, all three 3 in 10,000."""
    with SerialMcuLink(avr.port, timeout_s=0.2) as link:
        for k, on in enumerate((True, False, True)):
            link.set_laser("rear", on)
            time.sleep(0.15 + 0.011 * k)  # several frames, and a different phase each time
            changes = [ln for ln in avr.lines("L") if ln[1] == 1][1:]  # the boot's "off" first
            assert [c[2] for c in changes] == [1, 0, 1][: k + 1]
            t_on = changes[-1][0]
            frames = [f[0] for f in avr.lines("F") if f[0] <= t_on]
            assert frames and t_on - frames[-1] < 3_000_000, (t_on, frames[-3:])
        link.reset()
    assert not avr.lines("L")[-1][2]  # the restart turned it off


def test_reset_is_a_watchdog_restart_that_reports_command(avr: Avr) -> None:
    with SerialMcuLink(avr.port, timeout_s=0.2) as link:
        time.sleep(0.2)
        before = link.read_status().uptime_s
        link.reset()
        assert link.last_boot is not None and link.last_boot.reason == mp.BootReason.COMMAND
        assert link.last_boot.boot_id != avr.boot.boot_id  # the EEPROM boot counter moved on
        assert link.read_status().uptime_s < before
        assert link.read_status().faults == mp.Fault.NONE  # COMMAND, not WATCHDOG_RESET
        assert link.counters.resets == 0


def test_a_repeated_frame_is_answered_from_the_cache(avr: Avr) -> None:
    with serial.Serial(avr.port, 115200, timeout=0.5) as port:
        wire = mp.encode_command(mp.ReadStatus(), 9)
        port.write(wire)
        first = read_reply(port)
        time.sleep(0.05)
        port.write(wire)
        again = read_reply(port)
        port.write(mp.encode_command(mp.ReadStatus(), 10))
        fresh = read_reply(port)
    assert isinstance(first, mp.Ack) and isinstance(fresh, mp.Ack)
    assert again == first  # the same uptime: not run again
    assert isinstance(fresh.body, mp.McuStatus) and isinstance(first.body, mp.McuStatus)
    assert fresh.body.uptime_s > first.body.uptime_s  # a new command is run
