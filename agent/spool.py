"""A bounded on-disk spool: what the agent scanned while nobody listened, kept in order.

Each entry is one encoded message in its own file, named by a monotonically increasing
number, written to a temporary name, flushed to the device (``fsync``) and renamed (a crash or
a power cut never leaves half an entry under a real name); :meth:`Spool.sync` makes the
directory's renames durable too (the agent calls it when it stops). When the spool exceeds
``max_bytes`` the oldest entries are dropped and counted; when the disk is full (or any write
fails) before that, the oldest entries are dropped one by one to make room and counted the same
way (for ``ENOSPC``/``EDQUOT`` only: another error would not be cured by deleting data), and a
message that still cannot be written is counted as ``dropped_unwritable``: the spool never raises
on a full or failing disk and never leaves a ``.tmp`` behind.
Entries survive a restart of the agent and are sent first, in order, when a subscriber appears.
"""

from __future__ import annotations

import errno
import logging
import os
import threading
from dataclasses import dataclass
from pathlib import Path

from triscan.protocol.atomic import write_bytes

log = logging.getLogger(__name__)

_SUFFIX = ".msg"


def default_spool_dir() -> Path:
    """Where an agent spools when nobody says (``--spool-dir``, ``[agent] spool_dir``): the user's
    state folder of the XDG base directory specification, never the current directory.

    Returns
    -------
    Path
        ``$XDG_STATE_HOME/triscan/spool`` when ``XDG_STATE_HOME`` is set to an absolute path (the
        specification ignores a relative one), else ``~/.local/state/triscan/spool``. The systemd
        unit in ``examples/`` sets ``XDG_STATE_HOME=/var/lib`` (its ``StateDirectory``).
    """
    state = os.environ.get("XDG_STATE_HOME", "")
    base = Path(state) if state and Path(state).is_absolute() else Path.home() / ".local" / "state"
    return base / "triscan" / "spool"


@dataclass
class SpoolStats:
    """Counters of a spool."""

    entries: int = 0
    bytes: int = 0
    spooled: int = 0
    sent: int = 0
    dropped_oldest: int = 0
    dropped_unwritable: int = 0
    corrupt: int = 0
    write_errors: int = 0


class Spool:
    """A directory of pending messages, oldest first.

    Parameters
    ----------
    directory : Path
        Created if missing; entries already there (from an earlier run) are kept.
    max_bytes : int
        Bound on the payload bytes held; the oldest entries go first.
    fsync : bool
        Flush every entry to the device before it counts as written (a robot's battery can
        die at any moment); False trades that for speed.
    """

    def __init__(self, directory: Path, max_bytes: int = 64 * 1024 * 1024, *, fsync: bool = True) -> None:
        if max_bytes <= 0:
            raise ValueError(f"spool size: expected > 0 bytes, got {max_bytes}")
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.max_bytes = int(max_bytes)
        self.fsync = bool(fsync)
        self._lock = threading.Lock()
        self._entries: list[tuple[int, int]] = []  # (number, size), oldest first
        for tmp in self.directory.glob("*.tmp"):
            tmp.unlink(missing_ok=True)  # a write interrupted by a crash
        for path in sorted(self.directory.glob("*" + _SUFFIX)):
            try:
                self._entries.append((int(path.stem), path.stat().st_size))
            except ValueError:
                log.warning("spool %s: ignoring a file that is not an entry: %s", self.directory, path.name)
        self._entries.sort()
        self._next = self._entries[-1][0] + 1 if self._entries else 0
        self.stats = SpoolStats(entries=len(self._entries), bytes=sum(s for _, s in self._entries))
        if self._entries:
            log.info("spool %s: %d entries (%d bytes) from an earlier run", self.directory,
                     len(self._entries), self.stats.bytes)

    def _path(self, number: int) -> Path:
        return self.directory / f"{number:016d}{_SUFFIX}"

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)

    def append(self, payload: bytes) -> bool:
        """Keep ``payload`` (one encoded message) after the entries already held.

        Returns whether it was kept: ``False`` only when it could not be written even with every
        older entry dropped (a full or failing disk; counted in ``dropped_unwritable``).
        """
        with self._lock:
            number = self._next
            self._next += 1
            while True:
                try:
                    self._write(number, payload)
                    break
                except OSError as exc:
                    self.stats.write_errors += 1
                    if exc.errno not in (errno.ENOSPC, errno.EDQUOT) or not self._entries:  # no room to make
                        self.stats.dropped_unwritable += 1
                        log.error("spool %s: cannot write a message (%s); dropped it (%d so far)", self.directory,
                                  exc.strerror or exc, self.stats.dropped_unwritable)
                        return False
                    self._drop_oldest(f"no room to write ({exc.strerror or exc})")
            self._entries.append((number, len(payload)))
            self.stats.bytes += len(payload)
            self.stats.spooled += 1
            while self.stats.bytes > self.max_bytes and len(self._entries) > 1:
                self._drop_oldest(f"full ({self.max_bytes} bytes)")
            self.stats.entries = len(self._entries)
            return True

    def _write(self, number: int, payload: bytes) -> None:
        write_bytes(self._path(number), payload, fsync=self.fsync, temporary=f"{number:016d}.tmp")

    def _drop_oldest(self, why: str) -> None:
        old, size = self._entries.pop(0)
        self._path(old).unlink(missing_ok=True)
        self.stats.bytes -= size
        self.stats.dropped_oldest += 1
        self.stats.entries = len(self._entries)
        n = self.stats.dropped_oldest
        if n <= 10 or n % 1000 == 0:
            log.warning("spool %s %s: dropped the oldest entry (%d dropped so far)", self.directory, why, n)

    def sync(self) -> None:
        """Make the directory's entries (their names) durable: fsync the directory."""
        try:
            fd = os.open(self.directory, os.O_RDONLY)
        except OSError as exc:
            log.warning("spool %s: cannot sync (%s)", self.directory, exc)
            return
        try:
            os.fsync(fd)
        except OSError as exc:  # some file systems refuse fsync on a directory
            log.debug("spool %s: directory fsync: %s", self.directory, exc)
        finally:
            os.close(fd)

    def peek(self) -> bytes | None:
        """The oldest entry's payload, or None when empty (unreadable entries are skipped)."""
        while True:
            with self._lock:
                if not self._entries:
                    return None
                number, _ = self._entries[0]
            try:
                return self._path(number).read_bytes()
            except OSError as exc:
                log.error("spool %s: entry %d unreadable (%s): skipped", self.directory, number, exc)
                with self._lock:
                    self.stats.corrupt += 1
                    self._drop_first()

    def pop(self) -> None:
        """Remove the oldest entry (after it was sent)."""
        with self._lock:
            if self._entries:
                self._drop_first()
                self.stats.sent += 1

    def _drop_first(self) -> None:
        number, size = self._entries.pop(0)
        self._path(number).unlink(missing_ok=True)
        self.stats.bytes -= size
        self.stats.entries = len(self._entries)
