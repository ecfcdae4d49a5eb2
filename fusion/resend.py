"""Which Profiles of each robot arrived, and which to ask the robots for again.

:class:`SeqTracker` remembers the (boot, seq) pairs of one robot that were seen, in bounded
memory, so re-sent Profiles are recognised as duplicates. :class:`ResendBook` keeps the ranges
of sequence numbers that should be complete — a finished sweep (its SweepDone names them) or a
jump in a robot's sequence numbers — and says, when each is due, which of their Profiles are
missing and should be asked for again (``cmd/resend``), and which are lost for good.

Neither class is thread-safe: the :class:`~triscan.fusion.fuser.Fuser` holds its lock around
them. The counts they report go into the Fuser's ``counters``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from triscan.protocol import keys

log = logging.getLogger(__name__)

#: ranges of sequence numbers (finished sweeps, jumps) waiting to be checked for missing Profiles, at most
MAX_SWEEP_CHECKS = 1000


class SeqTracker:
    """Which (boot, seq) of one robot were seen: a contiguous high-water mark plus stragglers.

    Memory is bounded: at most ``max_stragglers`` out-of-order sequence numbers are kept per
    boot; beyond that the high-water mark jumps to the oldest straggler, and anything older that
    arrives later counts as seen (a gap of that many profiles is a loss, not a reordering).
    """

    def __init__(self, max_stragglers: int = 4096) -> None:
        self.upto: dict[int, int] = {}  # boot -> every seq < upto was seen
        self.extra: dict[int, set[int]] = {}
        self.max_stragglers = max_stragglers

    def seen(self, boot: int, seq: int) -> bool:
        """Record (boot, seq); True if it had been seen before (a duplicate)."""
        upto = self.upto.get(boot, 0)
        extra = self.extra.setdefault(boot, set())
        if seq < upto or seq in extra:
            return True
        extra.add(seq)
        if len(extra) > self.max_stragglers:
            upto = min(extra)
        while upto in extra:
            extra.remove(upto)
            upto += 1
        self.upto[boot] = upto
        return False

    def highest(self, boot: int) -> int | None:
        """The highest sequence number of ``boot`` seen, or None for a boot not seen yet."""
        if boot not in self.upto and not self.extra.get(boot):
            return None
        extra = self.extra.get(boot)
        return max(self.upto.get(boot, 0) - 1, max(extra) if extra else -1)

    def missing(self, boot: int, first: int, last: int) -> list[int]:
        """The sequence numbers in ``first..last`` of ``boot`` not seen (without recording any)."""
        upto = self.upto.get(boot, 0)
        extra = self.extra.get(boot, set())
        return [s for s in range(max(first, upto), last + 1) if s not in extra]

    def to_json(self) -> dict[str, Any]:
        """``{boot: [upto, sorted stragglers]}`` with boots as strings (JSON object keys)."""
        return {str(b): [u, sorted(self.extra.get(b, ()))] for b, u in self.upto.items()}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> SeqTracker:
        """The tracker :meth:`to_json` described."""
        t = cls()
        for b, (u, extra) in d.items():
            t.upto[int(b)] = int(u)
            t.extra[int(b)] = {int(x) for x in extra}
        return t


@dataclass
class SweepCheck:
    """A range ``first_seq..last_seq`` of one robot's boot that should be complete.

    ``since`` is the ``time.monotonic()`` time it became known (its SweepDone arrived, or the
    jump was seen); ``attempts`` the requests for its missing Profiles made so far.
    """

    robot_id: str
    boot_id: int
    first_seq: int
    last_seq: int
    since: float
    attempts: int = 0


#: ``missing(robot_id, boot_id, first_seq, last_seq)``: the sequence numbers of that range not seen
MissingSeqs = Callable[[str, int, int, int], list[int]]


@dataclass
class ResendRound:
    """What one :meth:`ResendBook.due` pass found.

    Attributes
    ----------
    requests : list of (robot id, boot id, seqs)
        Profiles to ask the robots for again, one entry per range due.
    missed : int
        Profiles found missing at their range's first check.
    lost : int
        Profiles still missing after the last request (their ranges are forgotten).
    """

    requests: list[tuple[str, int, list[int]]] = field(default_factory=list)
    missed: int = 0
    lost: int = 0


class ResendBook:
    """The ranges of sequence numbers waiting to be checked for missing Profiles.

    A range is checked ``resend_after_s`` after it became known (its last Profiles may still be
    on the way) and then every ``resend_after_s``; what is missing is asked for again, at most
    ``attempts`` times, and what is still missing after that is lost and logged. Complete ranges
    are forgotten. At most ``max_checks`` ranges are kept (the oldest go first).

    Parameters
    ----------
    resend_after_s : float
        Delay before the first check and between two requests, s.
    attempts : int
        Requests for a range's missing Profiles before they count as lost.
    max_checks : int
        Ranges kept at most.
    """

    def __init__(self, resend_after_s: float, attempts: int, max_checks: int = MAX_SWEEP_CHECKS) -> None:
        self.resend_after_s = resend_after_s
        self.attempts = attempts
        self.max_checks = max_checks
        self._checks: list[SweepCheck] = []

    def __len__(self) -> int:
        return len(self._checks)

    def add(self, robot_id: str, boot_id: int, first: int, last: int, now: float | None = None) -> None:
        """Schedule ``first..last`` of a robot's boot for a check, merged with the ranges it overlaps or touches.

        ``now`` is ``time.monotonic()`` by default.
        """
        now = time.monotonic() if now is None else now
        new = SweepCheck(robot_id, boot_id, first, last, now)
        keep: list[SweepCheck] = []
        for chk in self._checks:
            if (chk.robot_id, chk.boot_id) == (robot_id, boot_id) and chk.first_seq <= new.last_seq + 1 \
                    and new.first_seq <= chk.last_seq + 1:
                # a range that grows holds sequence numbers never asked about: its requests start again
                # (a regional service's jump check had used its attempts on one Profile when the
                # SweepDone came; merged with them, the sweep's other Profiles — most of them gone to
                # other regions — were declared lost without asking, and its acknowledgements stuck)
                inside = chk.first_seq <= new.first_seq and new.last_seq <= chk.last_seq
                new = SweepCheck(robot_id, boot_id, min(chk.first_seq, new.first_seq),
                                 max(chk.last_seq, new.last_seq), min(chk.since, new.since),
                                 chk.attempts if inside else min(chk.attempts, new.attempts))
            else:
                keep.append(chk)
        keep.append(new)
        self._checks = keep[-self.max_checks:]

    def to_json(self) -> list[list[Any]]:
        """The ranges waiting, for a checkpoint: ``[robot, boot, first, last, attempts]`` each."""
        return [[c.robot_id, c.boot_id, c.first_seq, c.last_seq, c.attempts] for c in self._checks]

    def load_json(self, rows: list[list[Any]], now: float | None = None) -> None:
        """Take back ranges saved by :meth:`to_json` (each is checked ``resend_after_s`` from ``now``)."""
        now = time.monotonic() if now is None else now
        for robot, boot, first, last, attempts in rows:
            self._checks.append(SweepCheck(str(robot), int(boot), int(first), int(last), now, int(attempts)))
        self._checks = self._checks[-self.max_checks:]

    def due(self, now: float, missing: MissingSeqs) -> ResendRound:
        """Check the ranges that are due at ``now`` (``time.monotonic()`` clock).

        ``missing(robot_id, boot_id, first_seq, last_seq)`` says which sequence numbers of a
        range were not seen (``[]`` for a robot no longer known).
        """
        out = ResendRound()
        keep: list[SweepCheck] = []
        for chk in self._checks:
            if now - chk.since < self.resend_after_s * (chk.attempts + 1):
                keep.append(chk)
                continue
            gone = missing(chk.robot_id, chk.boot_id, chk.first_seq, chk.last_seq)
            if not gone:
                continue
            if chk.attempts == 0:
                out.missed += len(gone)
            if chk.attempts >= self.attempts:
                out.lost += len(gone)
                log.error("robot %s boot %x: %d profiles never arrived (seqs %s)",
                          chk.robot_id, chk.boot_id, len(gone), keys.format_seqs(gone))
                continue
            chk.attempts += 1
            out.requests.append((chk.robot_id, chk.boot_id, gone))
            keep.append(chk)
        self._checks = keep[-self.max_checks:]
        return out
