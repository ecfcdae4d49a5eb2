"""Output files get the user's umask (``0o666 & ~umask``); private keys stay 0600 whatever it is.

Each case sets the process umask, writes through the real writer into tmp_path, and reads the
mode back from the file system.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Iterator
from pathlib import Path

import pytest

from triscan.fusion.wal import WriteAheadLog
from triscan.protocol.atomic import atomic_write
from triscan.protocol.pki import FleetCA


@pytest.fixture(params=[0o022, 0o027, 0o002])
def umask(request: pytest.FixtureRequest) -> Iterator[int]:
    old = os.umask(request.param)
    try:
        yield request.param
    finally:
        os.umask(old)


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_atomic_writes_of_checkpoints_and_exports_get_the_users_umask(umask: int, tmp_path: Path) -> None:
    target = tmp_path / "sub" / "fused.ply"
    with atomic_write(target) as f:
        f.write(b"ply\n")
    assert target.read_bytes() == b"ply\n"
    assert mode(target) == 0o666 & ~umask  # mkstemp alone would leave 0600


def test_the_write_ahead_log_gets_the_users_umask(umask: int, tmp_path: Path) -> None:
    wal = WriteAheadLog(tmp_path / "wal", sync_period_s=0.05)
    try:
        wal.append("triscan/f/robot/r1/profile", b"x")
    finally:
        wal.close()
    segments = list((tmp_path / "wal").iterdir())
    assert segments and all(mode(p) == 0o666 & ~umask for p in segments)


def test_private_keys_stay_0600_under_any_umask(tmp_path: Path) -> None:
    old = os.umask(0o000)  # the most permissive umask
    try:
        ca = FleetCA.init(tmp_path / "ca", "lab")
        folder = ca.issue("r1")
    finally:
        os.umask(old)
    assert mode(folder / "key.pem") == 0o600
    assert mode(folder / "cert.pem") == 0o666  # a certificate is public: the umask's mode
