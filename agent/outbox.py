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

With a :class:`~triscan.agent.pending.Pending` store, every Profile and SweepDone sent is also
kept on disk until the fusion service acknowledges it durable (:meth:`Outbox.on_ack`); once the
service is known to acknowledge, what stays unacknowledged for ``reoffer_s`` is offered again —
unless acknowledgements of its kind (Profiles, or SweepDones) of its boot advanced in the last
``reoffer_s``: a service that is behind but catching up holds those messages in its queue, and
copies of them would only slow it down more (``triscan-bench soak``, 32 robots on 2 loaded cores:
re-offering everything 5 s old made 84,000 duplicates in 5 minutes while the service took in a
tenth of the load) — and what an earlier run left unacknowledged is sent first.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable

from triscan.agent.pending import Pending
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
    pending : Pending, optional
        The unacknowledged store (None: no end-to-end acknowledgement).
    reoffer_s : float
        Offer a message again when no acknowledgement covered it this long after it was sent, s.
    """

    def __init__(self, put: Callable[[str, bytes], None], listening: Callable[[], bool], spool: Spool,
                 keep: int = 1024, pending: Pending | None = None, reoffer_s: float = 5.0) -> None:
        self._put = put
        self._listening = listening
        self.spool = spool
        self.pending = pending
        self.reoffer_s = float(reoffer_s)
        #: whether an acknowledgement arrived in this run, or a fusion service's liveliness token was
        #: seen (either way a service that acknowledges is there: worth waiting for)
        self.acks_seen = False
        self.service_seen = False
        self._last_reoffer = 0.0
        #: per (boot, region), the highest (profiles_through, sweeps_through) acknowledged; per (boot,
        #: kind, region), when an acknowledgement last covered more of that kind ("p" Profiles, "s"
        #: SweepDones; region None: the whole fleet's service)
        self._marks: dict[tuple[int, str | None], tuple[int, int]] = {}
        self._advanced: dict[tuple[int, str, str | None], float] = {}
        if pending is not None:
            earlier = pending.take_all()
            for key, payload in earlier:  # an earlier run's unacknowledged messages go out first
                spool.append(pack_entry(key, payload))
            if earlier:
                log.info("%d messages not acknowledged in an earlier run: offered again first", len(earlier))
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
                    if self.pending is not None:
                        self.pending.add(key, payload)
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
                    if self.pending is not None:
                        self.pending.add(key, payload)
            self._reoffer()

    def _reoffer(self) -> None:
        """Offer again what no acknowledgement covered within ``reoffer_s`` (once the service is
        known to acknowledge, while it listens and nothing waits in the spool), except the messages
        of a boot and kind whose acknowledgements advanced within ``reoffer_s`` (the service is
        catching up on them)."""
        now = time.monotonic()
        if self.pending is None or not self.acks_expected or now - self._last_reoffer < min(1.0, self.reoffer_s):
            return
        self._last_reoffer = now
        if len(self.spool) or not self._listening():
            return
        catching_up = {k for k, t in list(self._advanced.items()) if now - t < self.reoffer_s}
        due = self.pending.due(now, self.reoffer_s, hold=catching_up)
        if due:
            log.info("%d messages not acknowledged after %.0f s: offered again", len(due), self.reoffer_s)
        for key, payload in due:
            with self._lock:
                try:
                    self._put(key, payload)
                except Exception as exc:
                    log.warning("offering %s again failed (%s): will retry", key, exc)
                    return

    @property
    def acks_expected(self) -> bool:
        """Whether a service that acknowledges was seen in this run."""
        return self.acks_seen or self.service_seen

    def on_ack(self, boot_id: int, profiles_through: int, sweeps_through: int, region: str | None = None) -> int:
        """A FusionAck arrived: forget what it covers (a regional service's: once every region a message
        went to has acknowledged it); returns how many messages went."""
        self.acks_seen = True
        now = time.monotonic()
        before = self._marks.get((boot_id, region), (0, 0))
        if profiles_through > before[0]:
            self._advanced[(boot_id, "p", region)] = now
        if sweeps_through > before[1]:
            self._advanced[(boot_id, "s", region)] = now
        self._marks[(boot_id, region)] = (max(before[0], profiles_through), max(before[1], sweeps_through))
        return 0 if self.pending is None else self.pending.ack(boot_id, profiles_through, sweeps_through, region)

    def wait_acked(self, timeout_s: float) -> bool:
        """Wait until nothing is unacknowledged (True) or ``timeout_s`` passes (False); without a
        service that acknowledges (none seen in this run) at once (False if anything is pending)."""
        if self.pending is None:
            return True
        deadline = time.monotonic() + timeout_s
        while len(self.pending):
            if not self.acks_expected or time.monotonic() > deadline:
                return False
            self._wake.set()
            time.sleep(0.05)
        return True

    def close(self) -> None:
        """Stop the drain thread; spooled entries stay on disk (synced) for the next run."""
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=2.0)
        with self._lock:
            self.spool.sync()
