"""How far a robot's clock is from the base station's, estimated from the Profiles it sends.

A Profile's ``capture_time_ns`` is the robot's wall clock (``CLOCK_REALTIME``, ns since the Unix
epoch) when the laser-ON frame arrived; the service stamps each Profile with its own wall clock
when it receives it. Their difference is the clocks' offset plus the Profile's delay (the agent's
processing, the network, and for a spooled or resent Profile the time it waited). Delays only add,
so the minimum difference over a window of arrivals estimates the offset from above, tight where
at least one Profile came straight through (``docs/fusion.md``, "Clocks").

:class:`ClockWatch` keeps that minimum per robot over the last ``window_s`` of arrivals and says
when it leaves ``±tolerance_s``:

- below ``-tolerance_s`` (a Profile arrived before it was captured: the robot's clock is ahead)
  at once, since no delay can cause it;
- above ``+tolerance_s`` (the robot's clock is behind, or every Profile was late) only once the
  robot has been heard for a whole window, so that a spool sent in one go after a reconnection,
  all of it late, is not taken for a clock that is behind: the live Profiles after it bring the
  minimum down within the window.

It says so once per episode and again when the estimate is back within the tolerance. Pure
bookkeeping: the caller passes both times and logs what it returns.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

__all__ = ["ClockWatch", "RobotClock"]


@dataclass
class RobotClock:
    """One robot's window: (receive ns, receive − capture ns) of its recent arrivals."""

    first_receive_ns: int
    window: deque[tuple[int, int]] = field(default_factory=deque)
    #: "ahead", "behind" or None (within the tolerance, or not judged yet)
    state: str | None = None
    #: the window's entries that can still be its minimum, their (receive − capture) increasing: the
    #: minimum is the first, in O(1) per Profile (a scan of the window cost O(window) on the ingest path)
    minima: deque[tuple[int, int]] = field(default_factory=deque)

    def add(self, receive_ns: int, delta_ns: int, since_ns: int) -> None:
        """Take one arrival and forget those received before ``since_ns``."""
        self.window.append((receive_ns, delta_ns))
        while self.minima and self.minima[-1][1] >= delta_ns:
            self.minima.pop()
        self.minima.append((receive_ns, delta_ns))
        while self.window and self.window[0][0] < since_ns:
            self.window.popleft()
        while self.minima and self.minima[0][0] < since_ns:
            self.minima.popleft()

    def offset_ns(self) -> int | None:
        """The estimate: the minimum (receive − capture) in the window, ns (None: empty)."""
        return self.minima[0][1] if self.minima else None


class ClockWatch:
    """Per-robot clock offsets from live Profiles, and the messages when one is off.

    Parameters
    ----------
    tolerance_s : float
        How far a robot's clock may be from this one's, s (``[fusion] clock_tolerance_s``).
    window_s : float
        The arrivals the minimum is taken over: the last ``window_s`` seconds of them, s.
    min_profiles : int
        Arrivals needed in the window before a robot is judged.
    """

    def __init__(self, tolerance_s: float = 0.1, window_s: float = 30.0, min_profiles: int = 5) -> None:
        if not tolerance_s > 0 or not window_s > 0 or min_profiles < 1:
            raise ValueError(f"expected tolerance_s > 0, window_s > 0, min_profiles >= 1, got "
                             f"{tolerance_s!r}, {window_s!r}, {min_profiles!r}")
        self.tolerance_ns = int(tolerance_s * 1e9)
        self.window_ns = int(window_s * 1e9)
        self.min_profiles = int(min_profiles)
        self.robots: dict[str, RobotClock] = {}
        #: messages given (warnings and all-clears), for status and tests
        self.warnings = 0

    def offset_s(self, robot: str) -> float | None:
        """The robot's estimated offset (its clock minus this one, plus the least delay seen), s."""
        clock = self.robots.get(robot)
        offset = None if clock is None else clock.offset_ns()
        return None if offset is None else -offset / 1e9

    def observe(self, robot: str, capture_ns: int, receive_ns: int) -> tuple[bool, str] | None:
        """Take one live Profile's times; returns ``(is_warning, message)`` when the robot's state
        changes (off the tolerance, or back within it), else None."""
        clock = self.robots.get(robot)
        if clock is None:
            clock = self.robots[robot] = RobotClock(first_receive_ns=receive_ns)
        clock.add(receive_ns, receive_ns - capture_ns, receive_ns - self.window_ns)
        if len(clock.window) < self.min_profiles:
            return None
        offset = clock.offset_ns()
        assert offset is not None
        heard_a_window = receive_ns - clock.first_receive_ns >= self.window_ns
        if offset < -self.tolerance_ns:
            state: str | None = "ahead"
        elif offset > self.tolerance_ns and heard_a_window:
            state = "behind"
        elif abs(offset) <= self.tolerance_ns:
            state = None
        else:
            return None  # late so far, but not heard for a whole window yet: no verdict
        if state == clock.state:
            return None
        clock.state = state
        tol_s, off_s = self.tolerance_ns / 1e9, offset / 1e9
        if state == "ahead":
            self.warnings += 1
            return True, (f"robot {robot}'s clock is ahead of this base station's by at least {-off_s:.3f} s "
                          f"(Profiles arrive before their capture time; tolerance {tol_s:g} s): sync it with "
                          "chrony or NTP (docs/fusion.md, 'Clocks')")
        if state == "behind":
            self.warnings += 1
            return True, (f"robot {robot}'s clock is behind this base station's by up to {off_s:.3f} s, or every "
                          f"Profile of the last {self.window_ns / 1e9:g} s took that long to arrive (tolerance "
                          f"{tol_s:g} s): sync it with chrony or NTP (docs/fusion.md, 'Clocks')")
        return False, f"robot {robot}'s clock is within {tol_s:g} s of this base station's again ({-off_s:+.3f} s)"
