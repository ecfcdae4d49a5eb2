"""The one atomic file write every package uses: whole or nothing, modes, umask, failures."""

from __future__ import annotations

import os
import stat
from collections.abc import Iterator
from pathlib import Path

import pytest

from triscan.protocol.atomic import PRIVATE_MODE, atomic_write, write_bytes, write_text


@pytest.fixture
def umask() -> Iterator[None]:
    """Restore the process's umask after a test that sets it."""
    old = os.umask(0o022)
    os.umask(old)
    try:
        yield
    finally:
        os.umask(old)


def mode_of(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_writes_and_replaces_and_leaves_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "sub" / "dir" / "out.bin"  # folders made on the way
    assert write_bytes(target, b"first") == target
    assert target.read_bytes() == b"first"
    with atomic_write(target) as f:
        f.write(b"second, ")
        f.write(b"longer")
    assert target.read_bytes() == b"second, longer"
    write_text(target, "drei – ü\n")
    assert target.read_text(encoding="utf-8") == "drei – ü\n"
    assert sorted(p.name for p in target.parent.iterdir()) == ["out.bin"]


def test_a_failing_block_leaves_the_old_file(tmp_path: Path) -> None:
    target = tmp_path / "state.json"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError, match="half way"), atomic_write(target) as f:
        f.write(b"new, half")
        raise RuntimeError("half way")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["state.json"]


def test_the_temporary_is_beside_the_target_and_named_tmp(tmp_path: Path) -> None:
    """A folder scanned for ``*.tmp`` at start-up (the spool) finds what a crash would leave."""
    target = tmp_path / "0000000000000001.msg"
    with atomic_write(target, fsync=False) as f:
        f.write(b"x")
        during = sorted(tmp_path.glob("*.tmp"))
        assert len(during) == 1 and during[0].name.startswith(".0000000000000001.msg.")
        assert not target.exists()
    assert not list(tmp_path.glob("*.tmp"))
    assert target.read_bytes() == b"x"


@pytest.mark.parametrize(("mask", "expected"), [(0o022, 0o644), (0o027, 0o640), (0o002, 0o664), (0o077, 0o600)])
def test_new_files_honour_the_umask(tmp_path: Path, umask: None, mask: int, expected: int) -> None:
    os.umask(mask)
    path = write_bytes(tmp_path / "cloud.ply", b"ply\n")
    assert mode_of(path) == expected


@pytest.mark.parametrize("mask", [0o000, 0o022, 0o277])
def test_private_files_are_0600_whatever_the_umask(tmp_path: Path, umask: None, mask: int) -> None:
    os.umask(mask)
    path = write_bytes(tmp_path / "key.pem", b"secret", mode=PRIVATE_MODE)
    assert mode_of(path) == 0o600
    assert path.read_bytes() == b"secret"
    # replacing a file another program left world-readable makes it private again
    path.chmod(0o644)
    write_bytes(path, b"secret 2", mode=PRIVATE_MODE)
    assert mode_of(path) == 0o600


def test_an_unwritable_place_raises_and_leaves_nothing(tmp_path: Path) -> None:
    blocker = tmp_path / "not-a-folder"
    blocker.write_bytes(b"a file where a folder should be")
    with pytest.raises(OSError):
        write_bytes(blocker / "out.bin", b"data")
    assert blocker.read_bytes() == b"a file where a folder should be"
    # a target that is a folder: the rename fails, the temporary is removed
    (tmp_path / "adir").mkdir()
    with pytest.raises(OSError):
        write_bytes(tmp_path / "adir", b"data")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adir", "not-a-folder"]
    assert not list((tmp_path / "adir").iterdir())


def test_a_named_temporary_and_a_full_disk(tmp_path: Path) -> None:
    """The caller's temporary name is used (truncated if left over); the kernel's ENOSPC is raised
    with the target untouched and the temporary gone."""
    target = tmp_path / "7.msg"
    (tmp_path / "7.tmp").write_bytes(b"left over by a crash, longer than the new data")
    write_bytes(target, b"new", temporary="7.tmp")
    assert target.read_bytes() == b"new" and not (tmp_path / "7.tmp").exists()
    if not Path("/dev/full").exists():
        return
    (tmp_path / "7.tmp").symlink_to("/dev/full")  # a device that is always full
    with pytest.raises(OSError) as info:
        write_bytes(target, b"x" * 100_000, temporary="7.tmp")
    assert info.value.errno == 28  # ENOSPC
    assert target.read_bytes() == b"new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["7.msg"]
