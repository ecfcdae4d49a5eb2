"""The service's write-ahead log: every accepted message, on disk before it changes the map.

A checkpoint is taken every ``checkpoint_period_s`` (10 s); before this log, whatever arrived
since the last one vanished with a kill -9 (122 Profiles accepted, 70 after the restart, the
SweepDones gone, no warning). Now the service writes each accepted message here first, so a
restart is the last checkpoint plus a replay of the log after it:

    STATE/wal/<segment>.log     segments, numbered from 1, each a sequence of records
    record                      b"TW" | u16 key length | u32 payload length | u32 CRC-32 of
                                key + payload | key (UTF-8) | payload  (little-endian)

A record is written with one ``write`` call on an unbuffered descriptor: once it returns, the
record is in the kernel's page cache and survives the process (kill -9, a crash); it reaches the
disk at the next ``fsync`` (every ``sync_period_s``, at every rotation and on close), so a power
cut loses at most that period. A checkpoint rotates the log first (the closed segments hold only
messages already applied), writes the map, then deletes the closed segments; replaying a message
the checkpoint also holds is harmless (duplicates are dropped by robot, boot and seq). A torn
record at the end of a segment (a crash in mid-write) ends the replay of that segment with a
warning naming the offset.
"""

from __future__ import annotations

import logging
import os
import struct
import threading
import zlib
from collections.abc import Iterator
from pathlib import Path

log = logging.getLogger(__name__)

MAGIC = b"TW"
_HEAD = struct.Struct("<2sHII")
SUFFIX = ".log"


class WriteAheadLog:
    """Append-only segments in ``directory``; a new segment after the highest one found.

    Parameters
    ----------
    directory : pathlib.Path
        ``STATE/wal``, created if needed.
    sync_period_s : float
        ``fsync`` the open segment at most this long after a write (a background thread).
    """

    def __init__(self, directory: Path, sync_period_s: float = 1.0) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.sync_period_s = sync_period_s
        self._lock = threading.Lock()
        existing = segment_numbers(self.directory)
        self.segment = (existing[-1] if existing else 0) + 1
        self._fd = self._open(self.segment)
        self._dirty = False
        self.records = 0
        self.bytes = 0
        self._stop = threading.Event()
        self._syncer = threading.Thread(target=self._sync_loop, name="fusion-wal-sync", daemon=True)
        self._syncer.start()

    def _open(self, segment: int) -> int:
        # 0o666: the kernel applies the user's umask
        return os.open(self.directory / f"{segment:08d}{SUFFIX}", os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o666)

    def append(self, key: str, payload: bytes) -> None:
        """Write one record (raises OSError when the disk refuses it: the caller must not apply the message)."""
        k = key.encode("utf-8")
        record = _HEAD.pack(MAGIC, len(k), len(payload), zlib.crc32(payload, zlib.crc32(k))) + k + payload
        with self._lock:
            n = os.write(self._fd, record)
            if n != len(record):  # a short write: the disk is full; the torn tail is ignored on replay
                raise OSError(28, f"short write to the write-ahead log ({n} of {len(record)} bytes)")
            self._dirty = True
            self.records += 1
            self.bytes += n

    def sync(self) -> None:
        """``fsync`` the open segment."""
        with self._lock:
            if self._dirty:
                os.fsync(self._fd)
                self._dirty = False

    def rotate(self) -> int:
        """Close (and fsync) the open segment, open the next; returns the closed segment's number."""
        with self._lock:
            os.fsync(self._fd)
            fd = self._open(self.segment + 1)  # first: if the disk refuses it, the open segment goes on
            os.close(self._fd)
            closed = self.segment
            self.segment += 1
            self._fd = fd
            self._dirty = False
            return closed

    def drop_through(self, segment: int) -> int:
        """Delete the segments numbered ≤ ``segment`` (they are in a checkpoint now); returns how many."""
        gone = 0
        for n in segment_numbers(self.directory):
            if n <= segment and n != self.segment:
                (self.directory / f"{n:08d}{SUFFIX}").unlink(missing_ok=True)
                gone += 1
        return gone

    def _sync_loop(self) -> None:
        while not self._stop.wait(self.sync_period_s):
            try:
                self.sync()
            except OSError as exc:
                log.error("write-ahead log %s: fsync failed: %s", self.directory, exc)

    def close(self) -> None:
        self._stop.set()
        self._syncer.join(timeout=5)
        with self._lock:
            if self._fd >= 0:
                try:
                    os.fsync(self._fd)
                finally:
                    os.close(self._fd)
                self._fd = -1


def segment_numbers(directory: Path) -> list[int]:
    """The segment numbers in ``directory``, ascending."""
    out = []
    for p in Path(directory).glob("*" + SUFFIX):
        try:
            out.append(int(p.stem))
        except ValueError:
            log.warning("write-ahead log %s: ignoring %s", directory, p.name)
    return sorted(out)


def read_segments(directory: Path) -> Iterator[tuple[str, bytes]]:
    """Every record of every segment in ``directory``, in order; a torn or damaged record ends
    its segment (logged with the file and offset)."""
    for n in segment_numbers(directory):
        path = Path(directory) / f"{n:08d}{SUFFIX}"
        data = path.read_bytes()
        off = 0
        while off < len(data):
            if len(data) - off < _HEAD.size:
                log.warning("%s: a torn record at byte %d (a crash in mid-write): the rest is skipped", path, off)
                break
            magic, klen, plen, crc = _HEAD.unpack_from(data, off)
            end = off + _HEAD.size + klen + plen
            if magic != MAGIC or end > len(data):
                log.warning("%s: a torn or damaged record at byte %d: the rest is skipped", path, off)
                break
            k = data[off + _HEAD.size: off + _HEAD.size + klen]
            payload = data[off + _HEAD.size + klen: end]
            if zlib.crc32(payload, zlib.crc32(k)) != crc:
                log.warning("%s: a record with a bad CRC at byte %d: the rest is skipped", path, off)
                break
            yield k.decode("utf-8", errors="replace"), payload
            off = end
