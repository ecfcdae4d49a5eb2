"""One owner per state folder, and a state folder that can be written, checked before the service starts.

Two services on one ``--state`` used to delete each other's checkpoint files (each removes the
generation before its own), and after a kill -9 of both nothing was left. :class:`StateLock`
takes an exclusive ``flock`` on ``STATE/lock`` for the life of the process (the kernel drops it
when the process dies, however it dies) and writes who holds it there, so a second service can
say whom it found. :func:`check_writable` writes, fsyncs and removes a probe file, so a read-only
or full state folder is refused at start rather than failing at the first checkpoint.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from pathlib import Path
from types import TracebackType

from triscan.protocol.errors import TriscanError

LOCK_NAME = "lock"


class StateError(TriscanError):
    """A state folder that is held by another service, or cannot be written (the message says which)."""


class StateLock:
    """An exclusive lock on ``state_dir`` (context manager; released on :meth:`release` or exit)."""

    def __init__(self, state_dir: Path) -> None:
        self.state_dir = Path(state_dir)
        self.path = self.state_dir / LOCK_NAME
        self._fd: int | None = None

    def acquire(self) -> StateLock:
        """Take the lock, or raise :class:`StateError` naming its holder."""
        try:
            self.state_dir.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)  # the umask applies
        except OSError as exc:
            raise StateError(f"{self.state_dir}: cannot use as the state folder ({exc.strerror or exc})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = self.holder()
            os.close(fd)
            who = (f"pid {holder.get('pid')} on {holder.get('host')} since {holder.get('since')}" if holder
                   else "another process")
            raise StateError(f"{self.state_dir} is held by {who}: one fusion service per state folder") from None
        info = json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                           "since": time.strftime("%Y-%m-%dT%H:%M:%S%z")}).encode()
        os.ftruncate(fd, 0)
        os.pwrite(fd, info, 0)
        self._fd = fd
        return self

    def holder(self) -> dict[str, object]:
        """What the lock file says of its holder ({} when unreadable)."""
        try:
            data = json.loads(self.path.read_text() or "{}")
        except (OSError, ValueError):
            return {}
        return data if isinstance(data, dict) else {}

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing drops the flock
            self._fd = None

    def __enter__(self) -> StateLock:
        return self.acquire()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.release()


def check_writable(directory: Path, probe_bytes: int = 1 << 20) -> None:
    """Raise :class:`StateError` unless ``probe_bytes`` can be written and synced in ``directory``.

    A read-only folder fails at once; a full disk fails on the write or the fsync.
    """
    directory = Path(directory)
    probe = directory / f".probe-{os.getpid()}"
    try:
        directory.mkdir(parents=True, exist_ok=True)
        with probe.open("wb") as f:
            f.write(b"\0" * probe_bytes)
            f.flush()
            os.fsync(f.fileno())
    except OSError as exc:
        raise StateError(f"{directory}: cannot write there ({exc.strerror or exc}): the checkpoints and the "
                         f"export would be lost") from None
    finally:
        try:
            probe.unlink()
        except OSError:
            pass
