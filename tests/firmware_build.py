"""Building the C reference firmware (``firmware/``) into a test's temporary folder."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
from system_tools import needs_program

FIRMWARE = Path(__file__).resolve().parents[1] / "firmware"

#: a test that builds the host firmware needs make and a C compiler
needs_host_toolchain = [needs_program("make", "make"), needs_program("cc", "gcc")]


def make(build: Path, *targets: str) -> subprocess.CompletedProcess[str]:
    """``make -C firmware BUILD=build targets``; fails the test with make's output if it fails."""
    done = subprocess.run(["make", "-C", str(FIRMWARE), f"BUILD={build}", *targets],
                          capture_output=True, text=True, timeout=300)
    if done.returncode != 0:
        pytest.fail(f"make {' '.join(targets)} failed ({done.returncode}):\n{done.stdout}\n{done.stderr}")
    return done


def host_binary(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Build the host firmware once per module; returns ``triscan-fw-host``."""
    build = tmp_path_factory.mktemp("fw-build")
    make(build, "host")
    return build / "host" / "triscan-fw-host"
