"""Files that appear whole or not at all, for every triscan package (standard library only).

:func:`atomic_write` opens a new temporary file beside the target and, when the block succeeds,
flushes it (and by default ``fsync``\\ s it) and renames it onto the target: a reader, or a
restart after a crash, finds the previous file or the new one, never half of one. When the block
raises, the temporary file is removed and the target is left as it was. :func:`write_bytes` and
:func:`write_text` do the same for data already in memory.

Permissions: by default a new file gets ``0o666`` less the process's umask, as :func:`open`
gives; ``mode=0o600`` (private keys) sets exactly that mode whatever the umask.

The temporary file is named ``.<target name>.<random>.tmp`` in the target's folder (or a name the
caller gives, when it is the folder's only writer), so a folder scanned for ``*.tmp`` at start-up
(the agent's spool) finds what a crash left behind.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

__all__ = ["PRIVATE_MODE", "atomic_write", "write_bytes", "write_text"]

#: the mode of a file only its owner may read: private keys
PRIVATE_MODE = 0o600


def _open_temporary(path: Path, mode: int | None, temporary: str | None) -> tuple[int, Path]:
    """Create a new, empty temporary file beside ``path``; returns its descriptor and name."""
    if temporary is not None:  # the caller's own name: opened as open(..., "wb") would
        tmp = path.with_name(temporary)
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_CLOEXEC", 0),
                     0o666 if mode is None else mode & 0o777)
        return _set_mode(fd, tmp, mode), tmp
    for _ in range(100):
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0),
                         0o666 if mode is None else mode & 0o777)
        except FileExistsError:
            continue
        return _set_mode(fd, tmp, mode), tmp
    raise FileExistsError(f"{path.parent}: no free temporary name for {path.name} after 100 tries")


def _set_mode(fd: int, tmp: Path, mode: int | None) -> int:
    """Give the open file exactly ``mode`` (the umask may have removed bits from it)."""
    if mode is not None:
        try:
            os.fchmod(fd, mode)
        except BaseException:
            os.close(fd)
            tmp.unlink(missing_ok=True)
            raise
    return fd


@contextmanager
def atomic_write(path: str | os.PathLike[str], *, mode: int | None = None, fsync: bool = True,
                 temporary: str | None = None) -> Iterator[IO[bytes]]:
    """Open a temporary file beside ``path`` (binary); rename it onto ``path`` if the block succeeds.

    Parameters
    ----------
    path : str or os.PathLike
        The file to write; its folder is created if missing.
    mode : int, optional
        Permission bits of the new file, set exactly (``0o600`` for a private key). ``None``
        (default): ``0o666`` less the umask, as :func:`open` does.
    fsync : bool
        Flush the file to the device before the rename (default), so it survives a power cut and
        not only a crash of the process. ``False`` for files that only need to survive the process.
    temporary : str, optional
        Name of the temporary file in the target's folder, for a caller that is the folder's only
        writer (the spool: ``<number>.tmp``); it is truncated if it exists. Default: a new random
        name ``.<target name>.<random>.tmp``.

    Yields
    ------
    IO[bytes]
        The temporary file, open for writing.

    Raises
    ------
    OSError
        When the folder cannot be made or the file cannot be written, synced or renamed; the
        temporary file is removed and the target is untouched.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _open_temporary(target, mode, temporary)
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            if fsync:
                os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes(path: str | os.PathLike[str], data: bytes | bytearray | memoryview, *,
                mode: int | None = None, fsync: bool = True, temporary: str | None = None) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_write`); returns the path."""
    with atomic_write(path, mode=mode, fsync=fsync, temporary=temporary) as f:
        f.write(data)
    return Path(path)


def write_text(path: str | os.PathLike[str], text: str, *, encoding: str = "utf-8",
               mode: int | None = None, fsync: bool = True) -> Path:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_write`); returns the path."""
    return write_bytes(path, text.encode(encoding), mode=mode, fsync=fsync)
