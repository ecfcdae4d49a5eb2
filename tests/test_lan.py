"""A LAN set-up that says what is wrong: ``triscan-agent --check``, and the agent's warning when
no subscriber matches its Profiles. Real parts: the fusion service as a process (its own router on
127.0.0.1), the simulated robot's firmware on a pty, Zenoh sessions, multicast off."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from triscan.agent.heads import make_heads
from triscan.agent.mcu import SerialMcuLink
from triscan.agent.node import Agent
from triscan.agent.settings import AgentSettings
from triscan.protocol import keys
from triscan.protocol.session import client_config, free_tcp_port, local_endpoint, open_session
from triscan.sim_scenes.plugin import SimRobot

FLEET = "lan"


def wait_until(cond: Callable[[], bool], timeout_s: float, step_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step_s)
    return cond()


@pytest.fixture(scope="module")
def service() -> Iterator[str]:
    """``triscan-fusion serve`` of fleet FLEET on a free 127.0.0.1 port; yields its endpoint."""
    ep = local_endpoint()
    proc = subprocess.Popen([sys.executable, "-m", "triscan.fusion.service", "serve", "--listen", ep,
                             "--no-multicast", "--insecure", "--fleet", FLEET, "--log-level", "WARNING"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        assert proc.stdout is not None and "listening on" in proc.stdout.readline()
        yield ep
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()


def check(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "triscan.agent.node", "--robot", "r1", "--check", "--no-multicast",
                           "--insecure", "--log-level", "ERROR", *args], capture_output=True, text=True, timeout=90)


# ----------------------------------------------------------------------------- --check


def test_check_with_a_simulated_robot_and_a_running_service_passes(service: str) -> None:
    proc = check("--sim", "paper_table1", "--connect", service, "--fleet", FLEET)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    lines = proc.stdout.splitlines()
    for name in ("settings", "camera rear", "MCU", "zenoh", "fusion service"):
        assert any(line.startswith(f"ok   {name}: ") for line in lines), (name, proc.stdout)
    assert "a 640x480 frame" in proc.stdout and f"via {service}: 1 router(s)" in proc.stdout
    assert lines[-1] == "5 of 5 checks passed"


def test_check_of_another_fleet_fails_and_says_the_service_of_that_fleet_is_missing(service: str) -> None:
    proc = check("--sim", "paper_table1", "--connect", service, "--fleet", "elsewhere", "--connect-timeout-s", "2")
    assert proc.returncode == 1
    assert "ok   zenoh" in proc.stdout
    assert f"FAIL fusion service: no fusion service of fleet 'elsewhere' alive via {service}" in proc.stdout
    assert proc.stdout.splitlines()[-1] == "4 of 5 checks passed; failed: fusion service"


def test_check_with_a_wrong_endpoint_fails_and_names_it() -> None:
    nobody = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc = check("--sim", "paper_table1", "--connect", nobody, "--fleet", FLEET, "--connect-timeout-s", "1")
    assert proc.returncode == 1
    assert f"FAIL zenoh: no router reachable via {nobody}" in proc.stdout
    assert "FAIL fusion service: not tried: no Zenoh session" in proc.stdout
    assert "ok   MCU" in proc.stdout and "ok   camera rear" in proc.stdout  # the rest still checked


def test_check_with_bad_settings_says_so_and_what_it_could_not_try() -> None:
    nobody = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc = check("--scene", "no_such_scene", "--connect", nobody, "--connect-timeout-s", "1")
    assert proc.returncode == 1
    assert "FAIL settings: no_such_scene" in proc.stdout and "got 'no_such_scene'" in proc.stdout
    assert "FAIL camera: not tried: the settings failed" in proc.stdout
    assert proc.stdout.splitlines()[-1].startswith("0 of 5 checks passed")


def test_check_of_missing_hardware_names_the_device_and_the_port(tmp_path: Path, service: str) -> None:
    port, camera = str(tmp_path / "no-tty"), str(tmp_path / "no-camera.avi")
    proc = check("--serial", port, "--camera", camera, "--connect", service, "--fleet", FLEET)
    assert proc.returncode == 1
    assert f"FAIL camera rear: camera {camera}" in proc.stdout and f"FAIL MCU: {port}" in proc.stdout
    assert "ok   fusion service" in proc.stdout
    assert proc.stdout.splitlines()[-1] == "3 of 5 checks passed; failed: camera rear, MCU"


def test_check_of_a_secured_fleet_passes_with_the_robots_key_folder(tmp_path: Path) -> None:
    """As on a real LAN: mutual TLS, the router's access control from the roster, the fleet from the keys."""
    from triscan.protocol.pki import FleetCA

    ca = FleetCA.init(tmp_path / "ca", "securelan")
    ca.issue("base", "base", ("127.0.0.1",))
    ca.issue("r1")
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "triscan.fusion.service", "serve", "--keys", str(ca.dir / "base"),
                             "--listen", ep, "--log-level", "WARNING"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        assert proc.stdout is not None and "listening on" in proc.stdout.readline()
        run = subprocess.run([sys.executable, "-m", "triscan.agent.node", "--robot", "r1", "--check",
                              "--keys", str(ca.dir / "r1"), "--connect", ep, "--scene", "paper_table1",
                              "--log-level", "ERROR"], capture_output=True, text=True, timeout=90)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
    assert run.returncode == 0, run.stdout + run.stderr
    assert "fleet 'securelan'" in run.stdout and "ok   fusion service: fleet 'securelan' alive" in run.stdout


# ----------------------------------------------------------------------------- nobody listening


def test_an_agent_whose_profiles_nobody_matches_warns_with_its_fleet_and_endpoint(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    ep = local_endpoint()
    from triscan.protocol.session import router_config

    sim = SimRobot("paper_table1", "r1", seed=3)
    mcu = SerialMcuLink(sim.serial_port)
    heads = make_heads(("rear",), {"rear": sim.camera("rear")}, {"rear": sim.geometry("rear")}, None)
    settings = AgentSettings(robot_id="r1", fleet=FLEET, spool_dir=tmp_path / "spool", status_period_s=60.0,
                             unmatched_warn_s=1.0, ack_wait_s=0.0)
    caplog.set_level(logging.INFO, logger="triscan.agent.node")
    try:
        with open_session(router_config([ep])), open_session(client_config([ep])) as other, \
                open_session(client_config([ep])) as session:
            wrong = other.declare_subscriber(keys.profile_key("otherfleet", "r1"), lambda _s: None)
            agent = Agent(settings, session, mcu, heads, endpoint=ep)
            try:
                assert wait_until(lambda: agent.unmatched_warnings == 1, 15)
                warning = next(r for r in caplog.records if r.levelno == logging.WARNING
                               and "no subscriber has matched" in r.getMessage())
                text = warning.getMessage()
                assert f"fleet '{FLEET}'" in text and ep in text and keys.profile_key(FLEET, "r1") in text
                right = other.declare_subscriber(keys.profile_key(FLEET, "r1"), lambda _s: None)
                assert wait_until(lambda: any("matches the Profiles" in r.getMessage() and "again" in r.getMessage()
                                              for r in caplog.records), 10)
                time.sleep(1.5)  # matched: no second warning
                assert agent.unmatched_warnings == 1
                right.undeclare()
                assert wait_until(lambda: agent.unmatched_warnings == 2, 15)  # a new episode warns again
            finally:
                agent.close(drain_s=0.0)
                wrong.undeclare()
    finally:
        mcu.close()
        sim.close()
