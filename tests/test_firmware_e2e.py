"""The agent end to end on the C reference firmware: SimRobot(firmware="c") runs the host build
behind a real pty, the rendered camera reads its side channel for the laser and the joint, a real
Zenoh router on 127.0.0.1 carries the profiles (as tests/test_agent_e2e.py does with the Python
simulated firmware)."""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh
from firmware_build import host_binary, needs_host_toolchain
from test_agent_e2e import CAMERA_X_M, FACES, ROBOT, Rig, check_sweep, distances_to_truth_m, face_points_x_mm, subscribe
from waiting import wait_until

from triscan.protocol.session import client_config, open_session
from triscan.sim_scenes.c_firmware import HostFirmware
from triscan.sim_scenes.plugin import FIRMWARE_ENV, SimRobot, open_sim

pytestmark = needs_host_toolchain


@pytest.fixture(scope="module")
def binary(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return host_binary(tmp_path_factory)


@pytest.fixture
def client(endpoint: str) -> Iterator[zenoh.Session]:
    with open_session(client_config([endpoint])) as session:
        yield session


@pytest.fixture
def c_rig(endpoint: str, tmp_path: Path, binary: Path) -> Iterator[Rig]:
    sim = SimRobot("paper_table1", ROBOT, seed=3, firmware="c", firmware_binary=str(binary),
                   firmware_args=("--watchdog-ms", "60"), firmware_state_dir=tmp_path)
    rig = Rig(endpoint, tmp_path / "spool", sweep="-10:5:5", sim=sim)
    yield rig
    if not rig.session.is_closed():
        rig.close()


def test_a_sweep_on_the_c_firmware_finds_the_faces(c_rig: Rig, client: zenoh.Session) -> None:
    rig = c_rig
    assert isinstance(rig.sim.firmware, HostFirmware)
    c, _ = subscribe(client)
    assert wait_until(rig.agent._listening, 5)
    done = rig.agent.run_sweep("rear")
    assert wait_until(lambda: len(c.profiles) == 4 and len(c.sweeps) == 1)
    check_sweep(c, 4, rig.agent.boot_id)
    assert done.profiles == 4 and done.points > 400
    np.testing.assert_allclose(np.degrees([p.joint_rad for p in c.profiles]), [-10, -5, 0, 5], atol=0.1)
    d = distances_to_truth_m(rig.sim, c.profiles)
    assert np.median(d) < 0.001 and np.percentile(d, 95) < 0.004
    for name, (D_mm, y_range) in FACES.items():
        face_x = CAMERA_X_M * 1e3 - D_mm
        x_mm = face_points_x_mm(c.profiles, y_range, face_x)
        assert len(x_mm) >= 10, name
        assert np.median(x_mm) == pytest.approx(face_x, abs=1.0 if D_mm < 300 else 2.0), name
    ex, ey, _ = rig.sim.odometry_offset  # the C firmware's odometry starts at the scene pose + the error
    assert c.profiles[0].pose.x_m == pytest.approx(ex, abs=1e-6) and c.profiles[0].pose.y_m == pytest.approx(ey)
    fw = rig.sim.firmware
    assert not fw.laser_on("rear", fw.now_ns())
    ons = [ch for ch in fw.laser_history("rear") if ch.on]
    assert len(ons) == 4  # one lit frame pair per profile, switched at frame boundaries
    assert all((ch.effective_ns - fw.frame_epoch_ns) % fw.frame_period_ns == 0 for ch in ons)


def test_the_agent_recovers_when_the_c_firmware_loses_power(c_rig: Rig) -> None:
    rig = c_rig
    fw = rig.sim.firmware
    assert isinstance(fw, HostFirmware)
    head = rig.agent.heads["rear"]
    before = rig.agent.capture_profile(head, 0.0, 0)
    assert before.n_points > 150
    fw.kill()
    fw.restart()  # power on: a BOOT notice on the same pty
    profile = rig.agent.capture_profile(head, 0.0, 0)
    assert profile.n_points > 150 and rig.mcu.counters.resets == 1
    assert np.percentile(distances_to_truth_m(rig.sim, [profile]), 95) < 0.004


def test_a_hung_c_firmware_mid_sweep_is_restarted_by_its_watchdog(endpoint: str, tmp_path: Path, binary: Path,
                                                                   client: zenoh.Session) -> None:
    sim = SimRobot("paper_table1", ROBOT, seed=3, firmware="c", firmware_binary=str(binary),
                   firmware_args=("--watchdog-ms", "60"), faults={"reset_at": {3, 40}}, firmware_state_dir=tmp_path)
    rig = Rig(endpoint, tmp_path / "spool", sweep="-10:10:5", sim=sim)
    try:
        c, _ = subscribe(client)
        assert wait_until(rig.agent._listening, 5)
        done = rig.agent.run_sweep("rear")
        assert wait_until(lambda: len(c.profiles) == 5 and len(c.sweeps) == 1)
        check_sweep(c, 5, rig.agent.boot_id)
        assert done.profiles == 5 and rig.mcu.counters.resets == 2 and rig.agent.counters.mcu_resets == 2
        assert [b[2] for b in sim.firmware.boots] == [0, 2, 2]  # power-on, then two watchdog restarts
        np.testing.assert_allclose(np.degrees([p.joint_rad for p in c.profiles]), [-10, -5, 0, 5, 10], atol=0.1)
        assert np.percentile(distances_to_truth_m(rig.sim, c.profiles), 95) < 0.004
        assert math.isfinite(c.profiles[-1].pose.x_m)
    finally:
        rig.close()


def test_triscan_agent_sim_takes_the_c_firmware_from_the_environment(binary: Path, tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """`TRISCAN_SIM_FIRMWARE=PATH triscan-agent --sim ...` reaches the plug-in as this call does."""
    monkeypatch.setenv(FIRMWARE_ENV, str(binary))
    sim = open_sim("paper_table1", ROBOT, seed=3, firmware_state_dir=tmp_path)
    try:
        assert isinstance(sim.firmware, HostFirmware) and sim.firmware.binary == binary
        assert sim.firmware.state_path.parent == tmp_path
        from triscan.agent.mcu import SerialMcuLink

        with SerialMcuLink(sim.serial_port) as link:
            assert link.read_odometry().x_m == pytest.approx(sim.odometry_offset[0], abs=1e-6)
    finally:
        sim.close()
    monkeypatch.setenv(FIRMWARE_ENV, "python")
    sim = open_sim("paper_table1", ROBOT, seed=3)
    try:
        assert not isinstance(sim.firmware, HostFirmware)
    finally:
        sim.close()
