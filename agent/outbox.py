"""The agent's outbox: publish while someone listens, spool to disk while nobody does.

Messages go out on Zenoh publishers declared RELIABLE with congestion control BLOCK. While the
profile publisher has no matching subscriber (Zenoh matching status) — or while older entries
still wait in the spool — messages are appended to the bounded on-disk :class:`Spool`; a drain
thread sends the spool in order as soon as a subscriber appears. The fusion service drops
duplicates by (robot, boot, seq), so a message sent twice across a crash is harmless.

The last ``keep`` tagged messages (the Profiles, tagged with their sequence numbers) are kept in
memory after they went out, so that the fusion service can ask for any it did not get
(:meth:`Outbox.resend`): Zenoh's matching status can still report a subscriber that is closing,
and what was put meanwhile reached nobody.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable

from triscan.agent.spool import Spool

log = logging.getLogger(__name__)

_KEY_LEN = struct.Struct("<H")


def pack_entry(key: str, payload: bytes) -> bytes:
    """A spool entry: u16 key length, the key (UTF-8), the payload."""
    k = key.encode()
    return _KEY_LEN.pack(len(k)) + k + payload


def unpack_entry(entry: bytes) -> tuple[str, bytes]:
    """Inverse of :func:`pack_entry`; ``ValueError`` on a damaged entry."""
    if len(entry) < _KEY_LEN.size:
        raise ValueError(f"spool entry: expected at least 2 bytes, got {len(entry)}")
    (n,) = _KEY_LEN.unpack_from(entry)
    if len(entry) < 2 + n:
        raise ValueError(f"spool entry: key of {n} bytes truncated ({len(entry) - 2} present)")
    return entry[2 : 2 + n].decode(), entry[2 + n :]


class Outbox:
    """Ordered, loss-free delivery of encoded messages.

    Parameters
    ----------
    put : callable(key, payload)
        Sends one message (a Zenoh publisher's put for that key).
    listening : callable() -> bool
        True while a subscriber for the data is present.
    spool : Spool
    keep : int
        Tagged messages kept after sending, for :meth:`resend` (0: none).
    """

    def __init__(self, put: Callable[[str, bytes], None], listening: Callable[[], bool], spool: Spool,
                 keep: int = 1024) -> None:
        self._put = put
        self._listening = listening
        self.spool = spool
        self.keep = max(0, int(keep))
        self._recent: OrderedDict[int, tuple[str, bytes]] = OrderedDict()
        self.resent = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._wake = threading.Event()
        self.sent_live = 0
        self._thread = threading.Thread(target=self._drain_loop, name="outbox-drain", daemon=True)
        self._thread.start()

    def send(self, key: str, payload: bytes, tag: int | None = None) -> None:
        """Publish now if a subscriber listens and nothing older waits; else spool.

        A ``tag`` (a Profile's sequence number) keeps the message for :meth:`resend`.
        """
        with self._lock:
            if tag is not None and self.keep:
                self._recent[tag] = (key, payload)
                self._recent.move_to_end(tag)
                while len(self._recent) > self.keep:
                    self._recent.popitem(last=False)
            if len(self.spool) == 0 and self._listening():
                try:
                    self._put(key, payload)
                    self.sent_live += 1
                    return
                except Exception as exc:  # the link went away between the check and the put
                    log.warning("publish on %s failed (%s): spooled", key, exc)
            self.spool.append(pack_entry(key, payload))
        self._wake.set()

    def resend(self, tags: Iterable[int]) -> tuple[list[int], list[int]]:
        """Send the kept messages of ``tags`` again, in tag order; returns (resent, no longer kept)."""
        with self._lock:
            wanted = sorted(set(tags))
            found = [(t, self._recent[t]) for t in wanted if t in self._recent]
        have = {t for t, _ in found}
        missing = [t for t in wanted if t not in have]
        for _, (key, payload) in found:
            self.send(key, payload)
        self.resent += len(found)
        return [t for t, _ in found], missing

    def drain(self, timeout_s: float) -> bool:
        """Wait until the spool is empty (True) or ``timeout_s`` passes (False)."""
        deadline = time.monotonic() + timeout_s
        while len(self.spool):
            if time.monotonic() > deadline:
                return False
            self._wake.set()
            time.sleep(0.02)
        return True

    def _drain_loop(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(0.1)
            self._wake.clear()
            while not self._stop.is_set() and len(self.spool) and self._listening():
                with self._lock:
                    entry = self.spool.peek()
                    if entry is None:
                        break
                    try:
                        key, payload = unpack_entry(entry)
                    except (ValueError, UnicodeDecodeError) as exc:
                        log.error("spool entry damaged (%s): dropped", exc)
                        self.spool.stats.corrupt += 1
                        self.spool.pop()
                        continue
                    try:
                        self._put(key, payload)
                    except Exception as exc:
                        log.warning("sending spooled message on %s failed (%s): will retry", key, exc)
                        break
                    self.spool.pop()

    def close(self) -> None:
        """Stop the drain thread; spooled entries stay on disk (synced) for the next run."""
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=2.0)
        with self._lock:
            self.spool.sync()
