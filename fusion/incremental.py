"""Incremental summaries: a region whose evidence did not change keeps its measurement.

A summary runs every ``summary_period_s`` while Profiles arrive, and between two summaries most of
a large map is untouched: each robot's laser line moved a few centimetres. The partition of the
height grid into regions (connected components and the joining of parts: O(cells), a few
milliseconds) runs over the whole grid at every summary; the **measurement** of each raised region
(height, width, length, top depth, kind: :func:`triscan.fusion.steps.measure_raised`, milliseconds
each) is reused when everything it reads is unchanged:

- its voxels: floor coordinates, heights above the floor and point counts (so a new floor plane, a
  new correction of a robot that saw it, or one more point in it makes it new);
- the cells within its reach (``reach_m`` around its voxels), by their place on the floor frame's
  lattice: their state, highest hit and lowest ray passage (the grid's cells lie on that lattice,
  :func:`triscan.fusion.heightgrid.build_grid`, so a map that grows past its lowest x or y moves
  the grid's corner by whole cells and its regions are still reused);
- the settings (a cache serves one :class:`~triscan.fusion.steps.RaisedSettings`).

Those inputs are hashed (BLAKE2b, 128 bits) into the key of the entry; the measurement is a pure
function of them, so a reused entry equals what the measurement would give again — the summaries
are those of a full recompute (``tests/test_summary_incremental.py`` compares them Profile by
Profile on generated arenas). An entry not used by a summary is dropped at its end: the cache holds
at most the regions of the last summary.

Gateways, pits and the verdicts are recomputed at every summary (pairs of regions, cheap); so are
the records (who saw each voxel).
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np

log = logging.getLogger(__name__)


def digest(*parts: Any) -> bytes:
    """A 128-bit BLAKE2b digest of arrays and scalars, in order (each array's dtype and shape included)."""
    h = hashlib.blake2b(digest_size=16)
    for p in parts:
        a = np.ascontiguousarray(p)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.data)
    return h.digest()


@dataclass
class SummaryCache:
    """Measurements of the last summary's regions by the digest of their inputs (see the module docstring).

    Not thread-safe: one summary at a time uses it (the :class:`~triscan.fusion.fuser.Fuser`'s summary).

    Attributes
    ----------
    hits, misses : int
        Regions reused and measured in the last summary.
    total_hits, total_misses : int
        The same since the cache was made.
    """

    hits: int = 0
    misses: int = 0
    total_hits: int = 0
    total_misses: int = 0
    _settings: Any = None
    _entries: dict[bytes, Any] = field(default_factory=dict)
    _used: dict[bytes, Any] = field(default_factory=dict)

    def begin(self, settings: Any) -> None:
        """Start a summary made with ``settings``; entries made with other settings are dropped."""
        if settings != self._settings:
            self._entries.clear()
            self._settings = settings
        self._used = {}
        self.hits = self.misses = 0

    def get(self, key: bytes) -> Any | None:
        """The entry stored under ``key`` (kept for the next summary), or None."""
        value = self._entries.get(key)
        if value is None:
            value = self._used.get(key)
        if value is None:
            self.misses += 1
            self.total_misses += 1
            return None
        self._used[key] = value
        self.hits += 1
        self.total_hits += 1
        return value

    def put(self, key: bytes, value: Any) -> None:
        """Store what was measured for ``key`` (kept for the next summary)."""
        self._used[key] = value

    def end(self) -> None:
        """End the summary: keep only the entries it used or made."""
        self._entries, self._used = self._used, {}
        log.debug("summary reused %d regions, measured %d", self.hits, self.misses)

    def count(self, hits: int, misses: int) -> None:
        """Count a summary that another cache made (a summary worker's) as this one's last."""
        self.hits, self.misses = hits, misses
        self.total_hits += hits
        self.total_misses += misses

    def __len__(self) -> int:
        return len(self._entries)
