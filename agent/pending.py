"""What the agent sent and the fusion service has not acknowledged yet, on disk until it has.

Delivery is at-least-once from the agent to the service's durable state: every Profile and
SweepDone that goes out is also kept here, and the service's FusionAck
(``triscan/<fleet>/fusion/ack/<robot>``: every Profile of a boot with ``seq <
profiles_through``, every SweepDone with ``sweep_id <= sweeps_through``, durable) removes what it
covers. What stays unacknowledged for ``reoffer_s`` is offered again (the service drops
duplicates; not while the service's acknowledgements of that boot and kind still advance, see
:mod:`~triscan.agent.outbox`); what is still here when the agent stops is offered first at its next start.

In a site of several regions (``docs/sites.md``) a message goes to the regions its key names and
each regional service acknowledges on ``fusion/ack/<robot>/<region>`` what *it* holds: a message
is forgotten once every region it went to has acknowledged it (an acknowledgement without a
region, from one service for the whole fleet, covers every region).

Layout: ``SPOOL_DIR/<robot>/unacked/<boot:016x>-<p|s>-<seq or sweep:016d>.unacked``, each the
spool's entry format (u16 key length, key, payload), written under a temporary name and renamed
(no fsync: an entry must survive the agent's process, which the page cache does; the spool, not
this, is what survives a power cut). Bounded: past ``max_bytes`` the oldest entries are dropped
and counted.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from collections.abc import Container
from dataclasses import dataclass, field
from pathlib import Path

from triscan.protocol.atomic import write_bytes

log = logging.getLogger(__name__)

SUFFIX = ".unacked"
#: Profile header: sweep_id u32 at 12, boot_id u64 at 16, seq u64 at 24 (docs/protocol.md)
_PROFILE_IDS = struct.Struct("<QQ")


def key_regions(key: str) -> frozenset[str]:
    """The regions a message's key names (empty: none, the whole fleet's service)."""
    from triscan.protocol import keys

    try:
        return frozenset(keys.parse_key(key).regions)
    except keys.KeyExprError:
        return frozenset()


def message_ident(key: str, payload: bytes) -> tuple[int, str, int] | None:
    """``(boot_id, "p", seq)`` of a Profile, ``(boot_id, "s", sweep_id)`` of a SweepDone, else None."""
    from triscan.protocol import keys

    try:
        topic = keys.parse_key(key).topic
    except keys.KeyExprError:
        topic = key.rsplit("/", 1)[-1]
    try:
        if topic == "profile" and len(payload) >= 32:
            boot, seq = _PROFILE_IDS.unpack_from(payload, 16)
            return int(boot), "p", int(seq)
        if topic == "sweep":
            from triscan.protocol import SweepDone, decode

            msg = decode(payload)
            if isinstance(msg, SweepDone):
                return msg.boot_id, "s", msg.sweep_id
    except Exception as exc:  # not ours to judge here: the service will reject it
        log.debug("unacked: cannot identify a message on %s: %s", key, exc)
    return None


def _narrowed(entry: tuple[str, bytes], waiting: set[str]) -> tuple[str, bytes]:
    """The entry with its key naming only the regions still waiting for it (an offer again goes only there)."""
    from triscan.protocol import keys

    key, payload = entry
    if not waiting:
        return entry
    try:
        parts = keys.parse_key(key)
    except keys.KeyExprError:
        return entry
    if parts.robot is None or parts.topic not in keys.REGION_TOPICS or set(parts.regions) <= waiting:
        return entry
    topic = "profile" if parts.topic == "profile" else "sweep"
    return keys.region_key(parts.fleet, parts.robot, topic, waiting & set(parts.regions)), payload


@dataclass
class _Entry:
    boot: int
    kind: str
    number: int
    size: int
    sent_at: float
    #: the regions that have not acknowledged it yet (empty: a message for the whole fleet's service)
    waiting: set[str] = field(default_factory=set)


@dataclass
class PendingStats:
    """Counters of the unacknowledged store."""

    entries: int = 0
    bytes: int = 0
    acked: int = 0
    reoffered: int = 0
    dropped_oldest: int = 0
    write_errors: int = 0


class Pending:
    """The unacknowledged messages (thread-safe).

    Parameters
    ----------
    directory : pathlib.Path
        ``SPOOL_DIR/<robot>/unacked``, created if needed; entries found there are from an
        earlier run (see :meth:`take_all`).
    max_bytes : int
        Bound on the bytes held; the oldest entries go first.
    """

    def __init__(self, directory: Path, max_bytes: int = 64 * 1024 * 1024) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.max_bytes = int(max_bytes)
        self._lock = threading.Lock()
        self._entries: dict[str, _Entry] = {}
        self._bytes = 0
        self.stats = PendingStats()
        for tmp in self.directory.glob("*.tmp"):
            tmp.unlink(missing_ok=True)
        for path in sorted(self.directory.glob("*" + SUFFIX)):
            try:
                boot_s, kind, num_s = path.stem.split("-")
                self._entries[path.name] = _Entry(int(boot_s, 16), kind, int(num_s), path.stat().st_size, 0.0)
                self._bytes += self._entries[path.name].size
            except (ValueError, OSError):
                log.warning("unacked %s: ignoring %s", self.directory, path.name)
        self._count()

    def _count(self) -> None:
        self.stats.entries = len(self._entries)
        self.stats.bytes = self._bytes

    @staticmethod
    def _name(boot: int, kind: str, number: int) -> str:
        return f"{boot:016x}-{kind}-{number:016d}{SUFFIX}"

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)

    def add(self, key: str, payload: bytes, now: float | None = None) -> bool:
        """Keep a message that was just sent; False when it is not one the service acknowledges."""
        from triscan.agent.outbox import pack_entry

        ident = message_ident(key, payload)
        if ident is None:
            return False
        name = self._name(*ident)
        entry = pack_entry(key, payload)
        now = time.monotonic() if now is None else now
        with self._lock:
            if name in self._entries:  # offered again: only the clock restarts
                self._entries[name].sent_at = now
                return True
            try:
                write_bytes(self.directory / name, entry, fsync=False)
            except OSError as exc:
                self.stats.write_errors += 1
                log.warning("unacked %s: cannot keep %s (%s)", self.directory, name, exc.strerror or exc)
                return False
            self._entries[name] = _Entry(*ident, len(entry), now, set(key_regions(key)))
            self._bytes += len(entry)
            while self._bytes > self.max_bytes and len(self._entries) > 1:
                oldest = min(self._entries, key=lambda n: self._entries[n].sent_at)
                self._remove(oldest)
                self.stats.dropped_oldest += 1
            self._count()
        return True

    def _remove(self, name: str) -> None:
        entry = self._entries.pop(name, None)
        if entry is not None:
            self._bytes -= entry.size
        (self.directory / name).unlink(missing_ok=True)

    def _read(self, name: str) -> tuple[str, bytes] | None:
        """The (key, payload) of entry ``name``; None (logged) when it cannot be read back."""
        from triscan.agent.outbox import unpack_entry

        try:
            return unpack_entry((self.directory / name).read_bytes())
        except (OSError, ValueError, UnicodeDecodeError) as exc:
            log.warning("unacked %s: entry %s unreadable (%s): dropped", self.directory, name, exc)
            return None

    def ack(self, boot: int, profiles_through: int, sweeps_through: int, region: str | None = None) -> int:
        """Forget what a FusionAck covers; returns how many entries went.

        ``region``: a regional service's acknowledgement, which covers only that region's share: an
        entry goes once no region it went to is waiting (None: the whole fleet's service, all of it).
        """
        with self._lock:
            covered = [n for n, e in self._entries.items() if e.boot == boot and
                       ((e.kind == "p" and e.number < profiles_through) or
                        (e.kind == "s" and 1 <= e.number <= sweeps_through))]
            gone = []
            for n in covered:
                waiting = self._entries[n].waiting
                if region is not None and waiting:
                    waiting.discard(region)
                    if waiting:
                        continue
                gone.append(n)
            for n in gone:
                self._remove(n)
            self.stats.acked += len(gone)
            self._count()
            return len(gone)

    def due(self, now: float, after_s: float, limit: int = 256,
            hold: Container[tuple[int, str, str | None]] = ()) -> list[tuple[str, bytes]]:
        """Entries sent more than ``after_s`` ago (oldest first, at most ``limit``), as (key, payload);
        their clocks restart (they are about to be offered again). A key that names regions names only
        those that have not acknowledged the entry yet.

        ``hold``: ``(boot, kind, region)`` whose acknowledgements are advancing (kind ``"p"`` Profiles,
        ``"s"`` SweepDones; region None: the whole fleet's service, which holds every region): an
        entry of such a boot and kind is not due — for a regional entry, only if every region it
        waits for is in ``hold``.
        """
        out: list[tuple[str, bytes]] = []
        with self._lock:
            names = sorted((n for n, e in self._entries.items()
                            if now - e.sent_at >= after_s and not self._held(e, hold)),
                           key=lambda n: (self._entries[n].sent_at, n))[:limit]
            for n in names:
                entry = self._read(n)
                if entry is None:
                    self._remove(n)
                    continue
                out.append(_narrowed(entry, self._entries[n].waiting))
                self._entries[n].sent_at = now
            self.stats.reoffered += len(out)
            self._count()
        return out

    @staticmethod
    def _held(e: _Entry, hold: Container[tuple[int, str, str | None]]) -> bool:
        if (e.boot, e.kind, None) in hold:
            return True
        return bool(e.waiting) and all((e.boot, e.kind, r) in hold for r in e.waiting)

    def take_all(self) -> list[tuple[str, bytes]]:
        """Every entry, in (boot, Profiles before SweepDones, number) order, removed from here: an
        earlier run's, to be sent again first (they come back here once sent)."""
        out: list[tuple[str, bytes]] = []
        with self._lock:
            for n in sorted(self._entries, key=lambda n: (self._entries[n].boot, self._entries[n].kind != "p",
                                                          self._entries[n].number)):
                entry = self._read(n)
                if entry is not None:
                    out.append(entry)
                self._remove(n)
            self._count()
        return out
