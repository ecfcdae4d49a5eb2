"""``triscan-sim mcu`` as a real process: port on stdout, pose from the scene, clean stop on signals."""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from triscan.agent.mcu import SerialMcuLink
from triscan.tools import sim_mcu

SCENE = """
[scene]
name = "mcu-cli-test"

[[robots]]
id = "r1"
x_m = 0.0
y_m = 0.0

[[robots]]
id = "r2"
x_m = 0.4
y_m = -0.1
yaw_deg = 90.0
"""


def _first_line(proc: subprocess.Popen[str], timeout_s: float = 20.0) -> str:
    """The process's first stdout line (a thread, so a hung child cannot hang the test)."""
    line: list[str] = []
    reader = threading.Thread(target=lambda: line.append(proc.stdout.readline() if proc.stdout else ""))
    reader.start()
    reader.join(timeout_s)
    assert line and line[0].strip(), f"no port printed; stderr: {proc.stderr.read() if proc.stderr else ''}"
    return line[0].strip()


@pytest.fixture
def run_sim() -> Iterator[list[subprocess.Popen[str]]]:
    procs: list[subprocess.Popen[str]] = []
    yield procs
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait()


def _start(procs: list[subprocess.Popen[str]], *args: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "triscan.tools.sim_cli", "mcu", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    procs.append(proc)
    return proc


def test_serves_the_scene_pose_until_sigint(tmp_path: Path, run_sim: list[subprocess.Popen[str]]) -> None:
    scene = tmp_path / "scene.toml"
    scene.write_text(SCENE, encoding="utf-8")
    proc = _start(run_sim, "--scene", str(scene), "--robot", "r2", "--seed", "1")
    port = _first_line(proc)
    assert port.startswith("/dev/")
    with SerialMcuLink(port, timeout_s=0.5) as link:
        pose = link.read_odometry()
        link.move_joint(math.radians(-4.0), settle_s=0.0)
    assert (pose.x_m, pose.y_m, pose.yaw_rad) == pytest.approx((0.4, -0.1, math.pi / 2), abs=1e-6)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=10) == 0


def test_explicit_pose_and_faults_without_a_scene(tmp_path: Path, run_sim: list[subprocess.Popen[str]]) -> None:
    link_path = tmp_path / "mcu0"
    proc = _start(run_sim, "--x-m", "1.5", "--yaw-deg", "-90", "--fault-drop", "0.3",
                  "--seed", "2", "--link", str(link_path))  # fmt: skip
    port = _first_line(proc)
    assert link_path.is_symlink() and str(link_path.resolve()) == str(Path(port).resolve())
    with SerialMcuLink(str(link_path), timeout_s=0.05, retries=8) as link:
        poses = [link.read_odometry() for _ in range(10)]
        assert link.counters.timeouts > 0  # the dropped replies were retried
    assert all((p.x_m, p.y_m, p.yaw_rad) == pytest.approx((1.5, 0.0, -math.pi / 2), abs=1e-6) for p in poses)
    proc.terminate()  # SIGTERM
    assert proc.wait(timeout=10) == 0
    assert not link_path.exists()


def test_bad_arguments_exit_2(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    scene = tmp_path / "scene.toml"
    scene.write_text(SCENE, encoding="utf-8")
    assert sim_mcu.main(["--scene", str(scene)]) == 2
    assert "expected --robot ID with --scene" in capsys.readouterr().err
    assert sim_mcu.main(["--scene", str(scene), "--robot", "r9"]) == 2
    assert "no robot 'r9'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:
        sim_mcu.main(["--fault-noise", "2"])
    assert info.value.code == 2
    assert "expected a rate in 0..1, got 2" in capsys.readouterr().err
