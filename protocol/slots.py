"""Laser time slots: robots whose lines could fall in each other's view never light at the same time.

Every robot's laser is 650 nm, so a camera sees its neighbours' lines; the extractor flags two
lines in one column and gives no point there (docs/stripe.md), but a neighbour's line alone in a
column, lit in the ON frame and not in the OFF frame, looks like the robot's own. A schedule
removes it at the source: time is cut into slots of ``slot_frames`` camera frames, numbered from
the epoch of the shared clock (the wall clock: robots and base station keep it within a
millisecond or so, README "Clocks"), and a robot with slot ``s`` of ``slots`` switches its laser
on only at the start of a slot ``k`` with ``k mod slots == s``; its ON frame and the flushed frame
before it lie inside that slot (the laser command takes effect at the next frame boundary, the
ON frame is the second frame lit, the OFF command follows the ON frame at once). Slots of
different robots never overlap, whatever the phase of their cameras' frames.

:func:`assign_slots` gives robots that could see each other's lines different slots (a greedy
colouring of the graph of robots within ``conflict_m`` of each other); robots farther apart share
one. All pure: times in ns, poses ``(x_m, y_m, yaw_rad)`` in ``map``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass


@dataclass(frozen=True)
class SlotPlan:
    """A robot's share of the laser time.

    Attributes
    ----------
    slot : int
        This robot's slot, 0 … ``slots`` − 1.
    slots : int
        Slots in a cycle (1: the laser lights whenever the robot wants, no schedule).
    slot_frames : int
        Camera frames per slot (≥ 3: the flushed frame, the ON frame and the frame during which the
        OFF command takes effect).
    frame_period_s : float
        The cameras' frame period, s.
    """

    slot: int = 0
    slots: int = 1
    slot_frames: int = 4
    frame_period_s: float = 1.0 / 30.0

    def __post_init__(self) -> None:
        if not (isinstance(self.slots, int) and 1 <= self.slots <= 64):
            raise ValueError(f"slots: expected 1 .. 64, got {self.slots!r}")
        if not (isinstance(self.slot, int) and 0 <= self.slot < self.slots):
            raise ValueError(f"slot: expected 0 .. {self.slots - 1}, got {self.slot!r}")
        if not (isinstance(self.slot_frames, int) and 3 <= self.slot_frames <= 100):
            raise ValueError(f"slot_frames: expected 3 .. 100, got {self.slot_frames!r}")
        if not (math.isfinite(self.frame_period_s) and 0 < self.frame_period_s <= 1):
            raise ValueError(f"frame_period_s: expected 0 .. 1 s, got {self.frame_period_s!r}")

    @property
    def scheduled(self) -> bool:
        """Whether the robot shares the time with others (more than one slot)."""
        return self.slots > 1

    @property
    def slot_ns(self) -> int:
        """Length of one slot, ns."""
        return round(self.slot_frames * self.frame_period_s * 1e9)

    def next_start_ns(self, now_ns: int) -> int:
        """The start of this robot's next slot at or after ``now_ns`` (ns of the shared clock)."""
        if not self.scheduled:
            return now_ns
        cycle = self.slot_ns * self.slots
        start = (now_ns // cycle) * cycle + self.slot * self.slot_ns
        return start if start >= now_ns else start + cycle

    def window_ns(self, start_ns: int) -> tuple[int, int]:
        """The slot that starts at ``start_ns``: [start, end) ns."""
        return start_ns, start_ns + self.slot_ns


def assign_slots(poses: Mapping[str, tuple[float, float, float]],
                 conflict_m: float = 2.0) -> dict[str, tuple[int, int]]:
    """Slots for a fleet: robots within ``conflict_m`` of each other get different slots.

    Parameters
    ----------
    poses : dict of str to (x_m, y_m, yaw_rad)
        Where each robot stands (``map``).
    conflict_m : float
        Two robots this close may see each other's lines (a line reaches 0.6–1.5 m in front of its
        scanner, a camera sees as far), m.

    Returns
    -------
    dict of str to (slot, slots)
        Each robot's slot and the number of slots, the same for all (1 when no two conflict).
        Robots are coloured most-conflicted first (Welsh–Powell), ties by id, so the same poses
        always give the same plan.
    """
    if not (math.isfinite(conflict_m) and conflict_m >= 0):
        raise ValueError(f"conflict_m: expected a finite value >= 0, got {conflict_m!r}")
    ids = sorted(poses)
    near = {a: {b for b in ids if b != a and math.dist(poses[a][:2], poses[b][:2]) <= conflict_m} for a in ids}
    colour: dict[str, int] = {}
    for a in sorted(ids, key=lambda r: (-len(near[r]), r)):
        used = {colour[b] for b in near[a] if b in colour}
        colour[a] = next(c for c in range(len(ids) + 1) if c not in used)
    slots = max(colour.values(), default=0) + 1
    return {a: (colour[a], slots) for a in ids}
