"""Which regions' fusion services a robot's messages go to, and which went where.

In a site of several regions (:mod:`triscan.protocol.site`, ``docs/sites.md``) the agent writes
into each Profile's key the regions that need it — those within the site's margin of the box around
its points and its rays' origins in ``map`` — after the per-robot prefix
(``triscan/<fleet>/robot/<robot>/profile/<region>/...``), so the routers of the mesh deliver it
only to those regions' services. SweepDones go to every region: each service learns a sweep's
range of sequence numbers, asks the robot about the ones it did not get (``cmd/resend?region=``),
and the robot says which went elsewhere (:meth:`RegionRouter.elsewhere`) — so every service's
acknowledgements stay contiguous, and it asks again for what was really lost.

Without a site every key is the single service's (no regions), as before.
"""

from __future__ import annotations

import bisect
import logging
import threading
from dataclasses import dataclass, field

import numpy as np

from triscan.protocol import Profile, keys
from triscan.protocol.geometry import transform_points
from triscan.protocol.site import Site

log = logging.getLogger(__name__)

#: runs of sequence numbers with the same regions remembered per boot, at most (a robot crossing a
#: boundary starts a new run; older runs are forgotten first)
MAX_RUNS = 100_000


@dataclass
class _Runs:
    """One boot's Profiles as runs: ``firsts[i]..lasts[i]`` went to ``regions[i]`` (sorted by first)."""

    firsts: list[int] = field(default_factory=list)
    lasts: list[int] = field(default_factory=list)
    regions: list[frozenset[str]] = field(default_factory=list)

    def add(self, seq: int, regions: frozenset[str]) -> None:
        i = bisect.bisect_right(self.firsts, seq) - 1
        if i >= 0 and self.firsts[i] <= seq <= self.lasts[i]:
            return  # offered again: a Profile's regions follow from its contents, they do not change
        if i >= 0 and self.lasts[i] == seq - 1 and self.regions[i] == regions:
            self.lasts[i] = seq
            return
        self.firsts.insert(i + 1, seq)
        self.lasts.insert(i + 1, seq)
        self.regions.insert(i + 1, regions)
        if len(self.firsts) > MAX_RUNS:
            del self.firsts[0], self.lasts[0], self.regions[0]

    def regions_of(self, seq: int) -> frozenset[str] | None:
        i = bisect.bisect_right(self.firsts, seq) - 1
        if i >= 0 and seq <= self.lasts[i]:
            return self.regions[i]
        return None


class RegionRouter:
    """The keys of one robot's Profiles and SweepDones, and the memory of which regions each went to.

    Parameters
    ----------
    fleet, robot : str
        The key's names.
    site : Site or None
        The site's regions; None: one service for the fleet (keys without regions).
    """

    def __init__(self, fleet: str, robot: str, site: Site | None = None) -> None:
        self.fleet, self.robot, self.site = fleet, robot, site
        self._runs: dict[int, _Runs] = {}
        self._lock = threading.Lock()

    @property
    def listen_key(self) -> str:
        """The key expression whose matching subscribers mean someone takes the Profiles."""
        base = keys.profile_key(self.fleet, self.robot)
        return base if self.site is None else base + "/**"

    def regions_of_profile(self, profile: Profile) -> tuple[str, ...]:
        """The regions that need ``profile``: near the box around its points and ray origins in ``map``."""
        if self.site is None:
            return ()
        T = profile.pose.to_matrix()
        parts = [np.zeros((1, 3)) if not profile.n_points else np.asarray(profile.points, dtype=np.float64)]
        for origin in (profile.camera_origin_m, profile.laser_origin_m):
            if origin is not None:
                parts.append(np.asarray(origin, dtype=np.float64).reshape(1, 3))
        parts.append(np.zeros((1, 3)))  # the robot itself (base_link's origin)
        return self.site.regions_for(transform_points(T, np.vstack(parts), "points"))

    def profile_key(self, profile: Profile) -> str:
        """The key ``profile`` goes out on: with its regions in a site, else the fleet's."""
        if self.site is None:
            return keys.profile_key(self.fleet, self.robot)
        return keys.region_key(self.fleet, self.robot, "profile", self.regions_of_profile(profile))

    def sweep_key(self) -> str:
        """The key of a SweepDone: every region of the site (each accounts for the sweep's sequence numbers)."""
        if self.site is None:
            return keys.sweep_key(self.fleet, self.robot)
        return keys.region_key(self.fleet, self.robot, "sweep", self.site.names)

    def note(self, key: str, boot_id: int, seq: int) -> None:
        """Remember that Profile ``(boot_id, seq)`` went out on ``key`` (to the regions it names)."""
        if self.site is None:
            return
        try:
            regions = frozenset(keys.parse_key(key).regions)
        except keys.KeyExprError:
            return
        with self._lock:
            self._runs.setdefault(boot_id, _Runs()).add(seq, regions)

    def elsewhere(self, region: str, boot_id: int, seqs: list[int]) -> tuple[list[int], list[int]]:
        """Split ``seqs`` of ``boot_id`` into (sent to other regions only, not known to have gone elsewhere).

        A service of ``region`` asks about sequence numbers it never got: those that went only to
        other regions it may count as seen; the others it should get again (or they are lost).
        """
        with self._lock:
            runs = self._runs.get(boot_id)
            if runs is None:
                return [], list(seqs)
            away: list[int] = []
            ours: list[int] = []
            for s in seqs:
                r = runs.regions_of(s)
                (away if r is not None and region not in r else ours).append(s)
            return away, ours
