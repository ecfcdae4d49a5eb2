"""The fusion core: every robot's profiles in one map, without Zenoh.

Each robot's profiles are placed in ``map`` with the pose the robot reported (its odometry)
and accumulated in that robot's own sparse :class:`~triscan.fusion.voxelmap.VoxelMap`; memory
follows occupied voxels, not points received. After sweeps end, :meth:`Fuser.realign` estimates
a correction per robot (x, y, yaw in the floor plane) for the whole fleet at once: point-to-plane
matches between the raised, near-vertical surfaces of every pair of robots whose views overlap,
each robot held to its odometry by the covariance it reported — so where views overlap, the
robots' independent odometry errors average out and the fused cloud is more accurate than any
robot's odometry. The fused map is the merge of every robot's map under its correction (cached per robot:
only robots whose map or correction changed are re-placed); obstacles are summarised from it
(:mod:`triscan.fusion.obstacles`) with a floor plane that is refitted only when the map grew or
moved.

Duplicates (the same robot, boot and sequence number: a spool re-sent after a crash) are
dropped and counted; Profiles that cannot be placed (too many robots, points beyond the map's
range) are rejected and counted.

Here: ingest, the per-robot maps, the fused map, the floor cache and the summaries. Beside it,
one concern per module: :mod:`~triscan.fusion.settings` (``FusionSettings``),
:mod:`~triscan.fusion.resend` (seen sequence numbers, missing Profiles to ask for),
:mod:`~triscan.fusion.fleet_align` (what takes part in an alignment, which corrections are kept),
:mod:`~triscan.fusion.checkpoint` (the state directory) and :mod:`~triscan.fusion.exporter`
(``fused.ply``, ``obstacles.json``, ``topview.png``).
"""

from __future__ import annotations

import copy
import logging
import math
import threading
import time
from collections.abc import Sequence
from concurrent.futures import Executor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from triscan.fusion.align import Correction
from triscan.fusion.carving import CLEARANCE_FIELDS, ClearanceGrid, merge_clearance
from triscan.fusion.checkpoint import SavedRobot, SavedState, read_checkpoint, write_checkpoint
from triscan.fusion.exporter import export_fused
from triscan.fusion.fleet_align import (
    ORIGIN_HEIGHT_M,
    AlignResult,
    align_views,
    odometry_covariance,
    off_robot_bodies,
    plausible,
    raised_points,
    vertical_surfaces,
)
from triscan.fusion.floor import FloorFit, FloorPlane
from triscan.fusion.heightgrid import HeightGrid
from triscan.fusion.incremental import SummaryCache
from triscan.fusion.merge import Merged, merge_voxels
from triscan.fusion.obstacles import DRIFT_SIGMAS
from triscan.fusion.resend import ResendBook, SeqTracker
from triscan.fusion.settings import FusionSettings
from triscan.fusion.sharedarrays import Layout, SharedBlock
from triscan.fusion.summaryworker import (
    SummaryContext,
    SummaryResult,
    merged_bytes,
    merged_from,
    summarise_shared,
    summary_of,
)
from triscan.fusion.voxelmap import VoxelMap
from triscan.protocol import Obstacle, Pose, Profile, SweepDone
from triscan.protocol.geometry import transform_points
from triscan.protocol.messages import pose_matrix

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- state


#: a robot's pose farther than this (m) or turned more (rad) from its last recorded stop is a new stop
STOP_MOVE_M, STOP_TURN_RAD = 0.010, math.radians(5.0)
#: stops kept per robot (the body exclusion's cost grows with them)
MAX_STOPS = 256


@dataclass
class RobotTrack:
    """One robot as the fusion service knows it.

    ``correction`` (4, 4) is ``odom_map2map``: it maps the robot's points as its odometry placed
    them onto the fused map.
    """

    robot_id: str
    index: int
    voxmap: VoxelMap
    correction: npt.NDArray[np.float64] = field(default_factory=lambda: np.eye(4))
    settled: bool = False
    last_alignment: Correction | None = None
    seqs: SeqTracker = field(default_factory=SeqTracker)
    profiles: int = 0
    points: int = 0
    sweeps: int = 0
    last_pose: Pose | None = None
    last_pose_cov: npt.NDArray[np.float64] | None = None  # (3, 3): x m, y m, yaw rad
    #: the covariance its first Profile reported (where it was placed); None after a restart (then its
    #: drift is taken as all of its last covariance: the larger margin)
    first_pose_cov: npt.NDArray[np.float64] | None = None
    alive: bool = False
    map_version: int = 0
    placed: tuple[Any, ...] | None = None  # cache: (map_version, correction bytes, centroids, counts)
    raw: tuple[Any, ...] | None = None  # cache: (map_version, centroids, counts) before the correction
    clearance: ClearanceGrid = field(default_factory=ClearanceGrid)
    placed_clear: tuple[Any, ...] | None = None  # cache: (map_version, correction bytes, cells, fields)
    #: SweepDones seen, by (boot, sweep_id - 1): duplicates are dropped, and ``upto`` is what an
    #: acknowledgement covers (every sweep 1..upto of the boot)
    sweep_ids: SeqTracker = field(default_factory=SeqTracker)
    #: the poses it stood at (odometry, x m, y m, yaw rad), oldest first, one per place: hits on its
    #: body where it no longer stands are not obstacles either (a robot that drove was seen there)
    stops: list[tuple[float, float, float]] = field(default_factory=list)

    def note_stop(self, pose: Pose) -> None:
        """Record ``pose`` as a place the robot stood, unless within :data:`STOP_MOVE_M` and
        :data:`STOP_TURN_RAD` of the last one (at most :data:`MAX_STOPS`: the oldest go first)."""
        p = (float(pose.x_m), float(pose.y_m), float(pose.yaw_rad))
        if self.stops:
            x, y, a = self.stops[-1]
            turn = abs(math.atan2(math.sin(p[2] - a), math.cos(p[2] - a)))
            if math.hypot(p[0] - x, p[1] - y) <= STOP_MOVE_M and turn <= STOP_TURN_RAD:
                return
        self.stops.append(p)
        del self.stops[:-MAX_STOPS]

    def saved(self) -> SavedRobot:
        """What a checkpoint keeps of this robot; copies, so they can be written outside the Fuser's lock."""
        self.clearance.flush()
        return SavedRobot(self.robot_id, self.index, copy.deepcopy(self.voxmap), self.correction.copy(), self.settled,
                          copy.deepcopy(self.seqs), self.profiles, self.points, self.sweeps, self.last_pose,
                          None if self.last_pose_cov is None else self.last_pose_cov.copy(),
                          copy.deepcopy(self.clearance), copy.deepcopy(self.sweep_ids), list(self.stops),
                          None if self.first_pose_cov is None else self.first_pose_cov.copy(),
                          self.last_alignment)

    @classmethod
    def from_saved(cls, saved: SavedRobot, carve: Any = None) -> RobotTrack:
        """The track of a robot a checkpoint kept (its last alignment as it was; not alive until it says so)."""
        return cls(saved.robot_id, saved.index, saved.voxmap, saved.correction, saved.settled,
                   saved.last_alignment, saved.seqs,
                   saved.profiles, saved.points, saved.sweeps, saved.last_pose, saved.last_pose_cov,
                   clearance=saved.clearance if saved.clearance is not None else ClearanceGrid(carve),
                   sweep_ids=saved.sweep_ids if saved.sweep_ids is not None else SeqTracker(),
                   stops=list(saved.stops) if saved.stops else (
                       [(saved.last_pose.x_m, saved.last_pose.y_m, saved.last_pose.yaw_rad)]
                       if saved.last_pose is not None else []),
                   first_pose_cov=saved.first_pose_cov)

    def placed_clearance(self) -> tuple[npt.NDArray[np.float64], dict[str, npt.NDArray]]:
        """The robot's free-space cells under its correction (:meth:`ClearanceGrid.placed`); cached."""
        tag = (self.map_version, self.correction.tobytes())
        if self.placed_clear is None or self.placed_clear[:2] != tag:
            self.placed_clear = (*tag, *self.clearance.placed(self.correction))
        return self.placed_clear[2], self.placed_clear[3]

    def placed_voxels(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.uint32]]:
        """The robot's voxels under its correction: centroids (M, 3) m and counts (M,); cached."""
        tag = (self.map_version, self.correction.tobytes())
        if self.placed is None or self.placed[:2] != tag:
            c, n = self.raw_voxels()
            self.placed = (*tag, transform_points(self.correction, c), n)
        return self.placed[2], self.placed[3]

    def raw_voxels(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.uint32]]:
        """The robot's voxels as its odometry placed them: centroids (M, 3) m and counts (M,); cached."""
        if self.raw is None or self.raw[0] != self.map_version:
            self.raw = (self.map_version, self.voxmap.centroids(), self.voxmap.counts())
        return self.raw[1], self.raw[2]


@dataclass
class FusionCounters:
    """What the service counts (FusionStatus)."""

    profiles: int = 0
    points: int = 0
    duplicates: int = 0
    rejected: int = 0
    summaries: int = 0
    alignments: int = 0
    resend_requests: int = 0
    profiles_missed: int = 0  # missing from a finished sweep when first checked
    profiles_lost: int = 0  # still missing after every resend request


class Fuser:
    """Accumulates Profiles from many robots into one map and summarises its obstacles.

    Thread-safe: ``ingest`` may be called from one thread while others ask for the fused map,
    the summary, an alignment or a checkpoint.
    """

    def __init__(self, settings: FusionSettings | None = None) -> None:
        self.settings = settings or FusionSettings()
        self.robots: dict[str, RobotTrack] = {}
        self.counters = FusionCounters()
        self._lock = threading.RLock()
        self._checkpoint_lock = threading.Lock()
        self._align_lock = threading.Lock()
        self._aligned_tag: tuple[int, ...] = ()
        self._swept = False
        self._resend = ResendBook(self.settings.resend_after_s, self.settings.resend_attempts)
        #: the service's rejects by field as the restored checkpoint counted them (0 for a new map)
        self.restored_rejects: dict[str, int] = {}
        self._version = 0
        self._corrections_version = 0
        self._merged_version = -1
        self._merged: Merged | None = None
        self._summary_version = -1
        self._summary: list[Obstacle] = []
        self._floor = FloorFit()  # the last summary's floor and what it was fitted to
        self._generation = 0
        self.summary_error: str = ""
        self.align_wanted = False
        #: runs :func:`~triscan.fusion.fleet_align.align_views` when set (a one-worker process pool: see there why)
        self.align_executor: Executor | None = None
        #: odometry edges between views (robot ids) that are stops of one robot, to the covariance of
        #: the odometry between them: the alignment becomes a pose graph over the stops
        #: (:func:`~triscan.fusion.align.align_fleet`, ``links``); empty: one correction per robot
        self.view_links: dict[tuple[str, str], npt.NDArray[np.float64]] = {}
        #: runs the obstacle summaries when set (a one-worker process pool: the summary on a core of its
        #: own, ingest not sharing the interpreter with it; :mod:`~triscan.fusion.summaryworker`)
        self.summary_executor: Executor | None = None
        self.summary_seconds = 0.0  # cost of the last obstacle segmentation, s
        self.merge_seconds = 0.0  # cost of the last merge of the robots' maps, s
        #: of ``summary_seconds``, the part a summary worker's hand-over took (the arrays through shared
        #: memory, the rest pickled both ways, the wait for the worker's core), s
        self.handover_seconds = 0.0
        self.carve_seconds = 0.0  # ingest time spent carving rays, s (all Profiles)
        self._clear_merged: tuple[int, tuple[npt.NDArray[np.float64], dict[str, npt.NDArray]]] | None = None
        self._grid: HeightGrid | None = None
        #: the last summary's region measurements, reused where their evidence did not change
        #: (:mod:`triscan.fusion.incremental`); None: every summary measures every region
        self._summary_lock = threading.Lock()
        #: the summary worker's shared blocks: the robots' voxels to it, the merged map back
        self._rows_block = SharedBlock()
        self._merged_block = SharedBlock()
        self.summary_cache: SummaryCache | None = SummaryCache() if self.settings.incremental_summaries else None

    # -- ingest

    def _track(self, robot_id: str) -> RobotTrack:
        tr = self.robots.get(robot_id)
        if tr is None:
            if len(self.robots) >= self.settings.max_robots:
                raise ValueError(f"robot {robot_id!r}: expected at most {self.settings.max_robots} robots, "
                                 f"got a new one")
            tr = RobotTrack(robot_id, len(self.robots), VoxelMap(self.settings.voxel_m, 1),
                            clearance=ClearanceGrid(self.settings.carve))
            self.robots[robot_id] = tr
            log.info("new robot %s (index %d)", robot_id, tr.index)
        return tr

    def _reject(self, what: str, exc: Exception) -> None:
        self.counters.rejected += 1
        n = self.counters.rejected
        if n <= 10 or n % 1000 == 0:
            log.warning("rejected %s: %s (%d rejected so far)", what, exc, n)

    def ingest(self, profile: Profile) -> bool:
        """Add a Profile's points to its robot's map.

        Returns
        -------
        bool
            True if accepted; False for a duplicate (counted in ``counters.duplicates``) or a
            Profile that cannot be placed (counted in ``counters.rejected`` and logged).
        """
        with self._lock:
            try:
                tr = self._track(profile.robot_id)
            except ValueError as exc:
                self._reject(f"profile {profile.robot_id}/{profile.seq}", exc)
                return False
            top = tr.seqs.highest(profile.boot_id)
            if tr.seqs.seen(profile.boot_id, profile.seq):
                self.counters.duplicates += 1
                return False
            if top is not None and profile.seq > top + 1:
                # a robot's Profiles arrive in order: a jump is a loss (or a restart of this
                # service from a checkpoint older than what the robot sent): ask for the gap
                self._resend.add(profile.robot_id, profile.boot_id, top + 1, profile.seq - 1)
            T = profile.pose.to_matrix()
            R, t = T[:3, :3], T[:3, 3]
            # a Profile's points are (N, 3) and finite by construction
            pts = profile.points.astype(np.float64) @ R.T + t
            if len(pts):
                try:
                    tr.voxmap.insert(pts, 0, profile.intensity)
                except ValueError as exc:
                    self._reject(f"profile {profile.robot_id}/{profile.seq}", exc)
                    return False
                if profile.camera_origin_m is not None and self.settings.carve_rays:
                    # the camera ray and the laser ray of every point crossed free space
                    t0 = time.perf_counter()
                    origins = np.array([profile.camera_origin_m, profile.laser_origin_m])
                    tr.clearance.carve(origins @ R.T + t, pts, gaps=self.settings.floor_gaps)
                    self.carve_seconds += time.perf_counter() - t0
                tr.map_version += 1
            tr.profiles += 1
            tr.points += profile.n_points
            tr.last_pose = profile.pose
            tr.note_stop(profile.pose)
            tr.last_pose_cov = odometry_covariance(profile.pose_covariance)
            if tr.first_pose_cov is None and tr.profiles == 1:
                tr.first_pose_cov = tr.last_pose_cov
            self.counters.profiles += 1
            self.counters.points += profile.n_points
            self._version += 1
            return True

    def end_sweep(self, done: SweepDone) -> None:
        """A robot finished a sweep: its view is complete enough to be aligned (see :meth:`realign`)."""
        with self._lock:
            try:
                tr = self._track(done.robot_id)
            except ValueError as exc:
                self._reject(f"sweep end of {done.robot_id}", exc)
                return
            if done.sweep_id >= 1 and tr.sweep_ids.seen(done.boot_id, done.sweep_id - 1):
                self.counters.duplicates += 1  # offered again: its Profiles were checked the first time
                return
            tr.sweeps += 1
            self.align_wanted = True
            self._swept = True
            if done.profiles > 0:
                self._resend.add(done.robot_id, done.boot_id, done.first_seq, done.last_seq)

    def ack_marks(self) -> list[tuple[str, int, int, int]]:
        """What the map holds of each robot's boots: ``(robot, boot, profiles_through,
        sweeps_through)`` — every Profile with ``seq < profiles_through`` and every SweepDone with
        ``sweep_id <= sweeps_through`` of that boot was applied (and, with a write-ahead log,
        written to it before)."""
        with self._lock:
            out = []
            for rid, tr in self.robots.items():
                for boot in sorted(set(tr.seqs.upto) | set(tr.sweep_ids.upto)):
                    out.append((rid, boot, tr.seqs.upto.get(boot, 0), tr.sweep_ids.upto.get(boot, 0)))
            return out

    def missing_profiles(self, now: float | None = None) -> list[tuple[str, int, list[int]]]:
        """Profiles known to be missing: (robot, boot, seqs) to ask the robots for again.

        Known from a SweepDone (its sweep's range of sequence numbers) and from a jump in a
        robot's sequence numbers (they arrive in order). A range is checked ``resend_after_s``
        after it became known (its last Profiles may still be on the way) and then every
        ``resend_after_s``, at most ``resend_attempts`` times;
        what is still missing after that is counted in ``counters.profiles_lost`` and logged.
        Complete sweeps are forgotten. ``now`` is ``time.monotonic()`` by default. The
        bookkeeping is :class:`~triscan.fusion.resend.ResendBook`'s.
        """
        now = time.monotonic() if now is None else now
        with self._lock:
            found = self._resend.due(now, self._missing_seqs)
            self.counters.profiles_missed += found.missed
            self.counters.profiles_lost += found.lost
            self.counters.resend_requests += len(found.requests)
        return found.requests

    def skip_seqs(self, robot_id: str, boot_id: int, seqs: Sequence[int]) -> int:
        """Count Profiles ``seqs`` of a robot's boot as seen without their points: in a site, the robot
        sent them only to other regions (``docs/sites.md``), so they are neither missing nor due an
        acknowledgement here. Returns how many were new."""
        with self._lock:
            tr = self.robots.get(robot_id)
            if tr is None:
                return 0
            return sum(not tr.seqs.seen(boot_id, int(s)) for s in seqs)

    def _missing_seqs(self, robot_id: str, boot_id: int, first: int, last: int) -> list[int]:
        tr = self.robots.get(robot_id)
        return tr.seqs.missing(boot_id, first, last) if tr is not None else []

    def set_alive(self, robot_id: str, alive: bool) -> None:
        """Record a robot's presence (liveliness); unknown robots are remembered when they publish."""
        with self._lock:
            tr = self.robots.get(robot_id)
            if tr is not None:
                tr.alive = alive

    # -- alignment

    def realign(self) -> None:
        """Estimate every robot's correction from the overlaps of all views (x, y, yaw on the floor).

        One problem for the whole fleet (:func:`~triscan.fusion.fleet_align.align_views`): no
        robot is the anchor; each is held to its odometry by the pose covariance it last reported
        (or the ``align_prior_*`` settings), so robots tied by overlaps come out at the consensus
        of their odometries. Only raised voxels on near-vertical surfaces take part
        (:func:`~triscan.fusion.fleet_align.vertical_surfaces`): the floor and box tops pin
        height, roll and pitch but say nothing about x, y and yaw, and would swamp the fit. The
        solve runs coarse (``align_max_dist_m``) then fine (``align_refine_dist_m``); a robot
        whose correction fails :func:`~triscan.fusion.fleet_align.plausible` is left at odometry.
        Every solve starts from odometry (the corrections are a function of the maps alone, so a
        replay of a recording gives the live service's map). The work runs in
        ``align_executor`` when one is set.
        """
        with self._align_lock:
            self._realign()

    def _bodies_odom(self) -> npt.NDArray[np.float64]:
        """Every place a robot stood (:attr:`RobotTrack.stops`, its last pose among them) as its
        odometry has them, (S, 3) x_m, y_m, yaw_rad: the frame the alignment's views are in
        (:meth:`robot_stops` gives them under the corrections). Caller holds the lock."""
        rows = [stop for r in self.robots.values() for stop in r.stops]
        return np.array(rows, dtype=np.float64).reshape(-1, 3)

    def alignment_stale(self) -> bool:
        """Whether a sweep ended, or a map changed after a sweep ended, since the last alignment."""
        with self._lock:
            return self.align_wanted or (self._swept and self._maps_tag() != self._aligned_tag)

    def _maps_tag(self) -> tuple[int, ...]:
        return tuple(r.map_version for r in sorted(self.robots.values(), key=lambda r: r.index))

    def _realign(self) -> None:
        s = self.settings
        with self._lock:
            self.align_wanted = False
            self._aligned_tag = self._maps_tag()
            if not s.align:
                for r in self.robots.values():
                    r.settled = True
                return
            raised = {r.robot_id: raised_points(r.voxmap.centroids(), s.align_min_height_m)
                      for r in self.robots.values() if len(r.voxmap)}
            raised = off_robot_bodies(raised, self._bodies_odom(), s.obstacles)
            # each robot looked from about its last pose, its camera a few cm up
            origins = {r.robot_id: (r.last_pose.x_m, r.last_pose.y_m, r.last_pose.z_m + ORIGIN_HEIGHT_M)
                       for r in self.robots.values() if r.robot_id in raised and r.last_pose is not None}
            priors = {r.robot_id: r.last_pose_cov for r in self.robots.values()
                      if r.robot_id in raised and r.last_pose_cov is not None}
            links = {pair: c for pair, c in self.view_links.items() if pair[0] in raised and pair[1] in raised}
        if not raised:
            return
        result = None
        executor = self.align_executor
        if executor is not None:
            try:
                result = executor.submit(align_views, raised, s, origins, priors, links).result()
            except (RuntimeError, OSError) as exc:  # BrokenProcessPool is a RuntimeError
                log.warning("alignment worker unavailable (%s); aligning in this process from now on", exc)
                self.align_executor = None
        if result is None:
            result = align_views(raised, s, origins, priors, links)
        with self._lock:
            self.counters.alignments += result.attempts
            changed = False
            for rid, T in result.corrections.items():
                tr = self.robots[rid]
                changed |= not np.array_equal(tr.correction, T)
                tr.correction = T
                tr.settled = rid in result.placed
                tr.last_alignment = result.results.get(rid)
            if changed:
                self._corrections_version += 1
                self._version += 1
        for rid, c in result.corrections.items():
            res = result.results[rid]
            if rid in result.placed:
                free = sorted({"x", "y", "yaw"} - set(result.constrained.get(rid, ())))
                why = "aligned" + (f" ({', '.join(free)} from odometry)" if free else "")
            else:
                why = f"not aligned ({res.reason})"
            log.info("robot %s %s: correction x %+.1f mm, y %+.1f mm, yaw %+.2f deg (%d raised, %d vertical voxels, "
                     "%d matched, rms %.2f mm)", rid, why, 1e3 * c[0, 3], 1e3 * c[1, 3],
                     math.degrees(math.atan2(c[1, 0], c[0, 0])), len(raised[rid]), result.vertical[rid],
                     res.correspondences, 1e3 * res.rmse_m)

    # -- the fused map

    @property
    def robot_ids(self) -> list[str]:
        """Robot ids in index order (robot index r of the fused map is ``robot_ids[r]``)."""
        with self._lock:
            return [r.robot_id for r in sorted(self.robots.values(), key=lambda r: r.index)]

    def fused(self) -> Merged:
        """The fused map: voxel centroids (M, 3) m in ``map``, counts (M,), the robots that saw each voxel; cached.

        Only robots whose map or correction changed since the last call are re-placed; the
        merge of all robots is one sort (:func:`merge_voxels`).
        """
        with self._lock:
            if self._merged is not None and self._merged_version == self._version:
                return self._merged
            t0 = time.perf_counter()
            indices, placed, version = self._placed()
        merged = merge_voxels([p[0] for p in placed], [p[1] for p in placed], indices, self.settings.voxel_m)
        with self._lock:
            if version >= self._merged_version:
                self._merged, self._merged_version = merged, version
            self.merge_seconds = time.perf_counter() - t0
        return merged

    def _placed(self) -> tuple[list[int], list[tuple[npt.NDArray[np.float64], npt.NDArray[np.uint32]]], int]:
        """The robots that have voxels, in index order: their indices, their voxels under their corrections
        (:meth:`RobotTrack.placed_voxels`, cached) and the map version they are of."""
        with self._lock:
            tracks = self._voxel_tracks()
            return [r.index for r in tracks], [r.placed_voxels() for r in tracks], self._version

    def _voxel_tracks(self) -> list[RobotTrack]:
        """The robots that have voxels, in index order (the caller holds the lock)."""
        return sorted((r for r in self.robots.values() if len(r.voxmap)), key=lambda r: r.index)

    def last_fused(self) -> Merged | None:
        """The fused map as last merged (by a summary, an export or :meth:`fused`), without merging again:
        possibly older than the newest Profiles; None before the first merge. For readers that must not
        cost the service a merge (the live view)."""
        with self._lock:
            return self._merged

    def last_summary(self) -> list[Obstacle]:
        """The obstacles of the last summary, without summarising again (empty before the first)."""
        with self._lock:
            return self._summary

    def clearance(self) -> tuple[npt.NDArray[np.float64], dict[str, npt.NDArray]]:
        """The fused free-space evidence: every robot's carved cells under its correction, merged
        (:func:`~triscan.fusion.carving.merge_clearance`); cached."""
        with self._lock:
            if self._clear_merged is not None and self._clear_merged[0] == self._version:
                return self._clear_merged[1]
            parts = [r.placed_clearance() for r in self.robots.values()]
            version = self._version
        merged = merge_clearance(parts, self.settings.carve.cell_m)  # none: no cells
        with self._lock:
            self._clear_merged = (version, merged)
        return merged

    def floor(self) -> FloorPlane | None:
        """The floor plane the last summary used (None before one was found)."""
        return self._floor.plane

    def grid(self) -> HeightGrid | None:
        """The height grid of the last summary (cell states, the floor occupancy), None before one."""
        return self._grid

    def obstacles(self) -> list[Obstacle]:
        """The obstacle summary of the fused map (recomputed only when the map changed).

        Made in ``summary_executor`` when set (:mod:`~triscan.fusion.summaryworker`: the merge too,
        the arrays through shared memory), else here; the same answer either way.
        """
        with self._lock:
            if self._summary_version == self._version:
                return self._summary
        with self._summary_lock:  # one summary at a time uses the cache and the shared blocks
            t0 = time.perf_counter()
            done = self._summarise_elsewhere() if self.summary_executor is not None else None
            if done is None:
                with self._lock:
                    version = self._version
                merged = self.fused()
                t0 = time.perf_counter()  # the summary's time, without the merge's
                done = summary_of(merged, self.clearance(), self._summary_context(), self.summary_cache)
            else:
                version, done = done
            self._floor = done.floor
            if done.grid is not None:
                self._grid = done.grid
        self.summary_error = done.error
        with self._lock:
            self.summary_seconds = time.perf_counter() - t0 - done.merge_s
            self.handover_seconds = max(0.0, self.summary_seconds - done.summary_s) if done.merged else 0.0
            if version >= self._summary_version:
                self._summary, self._summary_version = done.obstacles, version
            self.counters.summaries += 1
        return done.obstacles

    def close_summary_blocks(self) -> None:
        """Unlink the shared blocks of the summary worker (made again if a worker is set later)."""
        with self._summary_lock:
            self._close_blocks()

    def _close_blocks(self) -> None:
        self._rows_block.close()
        self._merged_block.close()

    def _summary_context(self) -> SummaryContext:
        poses = self.robot_stops()
        with self._lock:
            return SummaryContext(tuple(self.robot_ids), self.settings.obstacles, self._floor,
                                  self._corrections_version, self.settings.floor_refit_growth,
                                  self.settings.floor_fit_voxels, poses if len(poses) else None, self.aligned_ids(),
                                  self.drift_m(), self.settings.voxel_m, self.settings.carve.cell_m)

    def aligned_ids(self) -> tuple[str, ...]:
        """Ids of the robots placed by matching their views to the others' (a converged correction with
        matched points) to within the smaller registration margin: ``DRIFT_SIGMAS`` times the RMS
        distance of the matched points at most ``aligned_registration_m``. Not those placed by odometry
        alone, left unaligned, or matched loosely (generated arena 30: two robots matched 9.5 % and
        18 % of their points at 3.5 mm RMS, and their views of a box lay 12 mm wider than it)."""
        tol = self.settings.obstacles.raised.aligned_registration_m / DRIFT_SIGMAS
        with self._lock:
            return tuple(r.robot_id for r in self.robots.values()
                         if r.settled and r.last_alignment is not None and r.last_alignment.converged
                         and r.last_alignment.correspondences > 0 and r.last_alignment.rmse_m <= tol)

    def drift_m(self) -> dict[str, float]:
        """How far each robot's odometry may have drifted since it was placed, by id, m (1 σ).

        The growth of the position variance its Profiles report (the larger of x and y) between its
        first Profile and its last: its points of one stop and of another may lie this far apart
        more than the object's. 0 for a robot that never moved (its covariance did not grow).
        """
        out: dict[str, float] = {}
        with self._lock:
            for r in self.robots.values():
                last = r.last_pose_cov
                if last is None:
                    continue
                first = r.first_pose_cov
                var = max(float(last[0, 0]), float(last[1, 1]))
                var0 = 0.0 if first is None else max(float(first[0, 0]), float(first[1, 1]))
                out[r.robot_id] = math.sqrt(max(var - var0, 0.0))
        return out

    def _summarise_elsewhere(self) -> tuple[int, SummaryResult] | None:
        """The summary made in ``summary_executor`` (:func:`~triscan.fusion.summaryworker.summarise_shared`,
        its own cache there), and the map version it summarised; None without a worker.

        The robots' placed voxels and the free-space cells go to it through a shared block, the
        merged map comes back through another (kept as :meth:`last_fused`). A worker that broke
        (killed, out of memory), or shared memory too small for the blocks (a container's /dev/shm),
        and the summaries run here from then on.
        """
        executor = self.summary_executor
        if executor is None:
            return None
        with self._lock:  # the robots' own evidence: the worker places it by their corrections
            tracks = self._voxel_tracks()
            indices = [r.index for r in tracks]
            raw = [r.raw_voxels() for r in tracks]
            corrections = [r.correction.copy() for r in tracks]
            clear = []
            for r in self.robots.values():
                keys, fields = r.clearance.raw()
                clear.append((keys, fields, r.correction.copy()))
            version = self._version
        ctx = self._summary_context()
        try:
            rows, out = self._hand_over(raw, indices, corrections, clear)
            done: SummaryResult = executor.submit(summarise_shared, rows, out, ctx,
                                                  incremental=self.summary_cache is not None).result()
        except (RuntimeError, OSError) as exc:  # BrokenProcessPool is a RuntimeError; OSError: no shared memory
            log.warning("summary worker unavailable (%s); summarising in this process from now on", exc)
            self.summary_executor = None
            self._close_blocks()
            return None
        if self.summary_cache is not None:  # the worker's cache did the work: count it here
            self.summary_cache.count(done.hits, done.misses)
        assert done.merged is not None
        merged = merged_from(self._merged_block.read(done.merged))
        with self._lock:
            if version >= self._merged_version:
                self._merged, self._merged_version = merged, version
            self.merge_seconds = done.merge_s
        return version, done

    def _hand_over(self, raw: list[tuple[npt.NDArray[np.float64], npt.NDArray[np.uint32]]], indices: list[int],
                   corrections: list[npt.NDArray[np.float64]],
                   clear: list[tuple[npt.NDArray[np.int64], dict[str, npt.NDArray], npt.NDArray[np.float64]]],
                   ) -> tuple[Layout, str]:
        """Copy the robots' voxels (their robot indices ``indices``, their ``corrections``) and their
        free-space cells (keys, fields, correction) into the rows block as their odometry placed them,
        and reserve the merged map's; returns the rows' layout and the merged block's name.

        The worker places and merges them (:func:`~triscan.fusion.summaryworker.summarise_shared`):
        in this process, which ingests, the placing and the merge of the cells cost 90 ms a summary at
        32 robots, three times what they cost alone.

        Raises
        ------
        OSError
            When there is no shared memory for them.
        """
        rows = self._rows_block.write_parts(
            {"c": [p[0] for p in raw], "n": [p[1] for p in raw], "clear_keys": [q[0] for q in clear],
             **{f"clear_{k}": [q[1][k] for q in clear] for k in CLEARANCE_FIELDS}},
            {"c": np.float64, "n": np.uint32, "clear_keys": np.int64,
             **{f"clear_{k}": f.dtype for k, f in CLEARANCE_FIELDS.items()}},
            {"lengths": np.array([len(p[0]) for p in raw], np.int64), "robots": np.array(indices, np.int64),
             "corrections": np.array(corrections, np.float64).reshape(-1, 4, 4),
             "clear_lengths": np.array([len(q[0]) for q in clear], np.int64),
             "clear_corrections": np.array([q[2] for q in clear], np.float64).reshape(-1, 4, 4)})
        return rows, self._merged_block.reserve(merged_bytes(sum(len(p[0]) for p in raw)))

    @property
    def version(self) -> int:
        """Increases whenever the fused map changes (a Profile added, a correction changed)."""
        return self._version

    def memory_bytes(self) -> int:
        """Bytes held by the robots' evidence: voxel maps and free-space cells (rays still queued are carved first)."""
        with self._lock:
            for r in self.robots.values():
                r.clearance.flush()
            return sum(r.voxmap.nbytes + r.clearance.nbytes for r in self.robots.values())

    # -- checkpoints

    def checkpoint(self, state_dir: Path, rejects: dict[str, int] | None = None) -> Path:
        """Write every robot's map and the bookkeeping to ``state_dir``; returns ``state.json``'s path.

        The maps are copied under the lock and written outside it, so ingest waits only for the
        copy. Each checkpoint writes its own generation of map files (``robot-<id>-<gen>.npz``)
        and then replaces ``state.json``, which names them, atomically; the previous generation is
        removed afterwards. A crash at any point leaves a consistent checkpoint: the old one or
        the new one. The files are :mod:`triscan.fusion.checkpoint`'s.
        """
        with self._checkpoint_lock:
            with self._lock:
                self._generation += 1
                state = SavedState(self._generation, self.settings.voxel_m,
                                   [r.saved() for r in sorted(self.robots.values(), key=lambda r: r.index)],
                                   vars(self.counters).copy(), self._resend.to_json(), dict(rejects or {}))
            return write_checkpoint(Path(state_dir), state)

    @classmethod
    def restore(cls, state_dir: Path, settings: FusionSettings | None = None) -> Fuser:
        """A Fuser from a checkpoint (:func:`~triscan.fusion.checkpoint.read_checkpoint`).

        Raises
        ------
        CheckpointError
            Naming the file, when ``state.json`` or a map file is missing, damaged, of another
            layout version or voxel size.
        """
        fuser = cls(settings)
        state = read_checkpoint(Path(state_dir), fuser.settings.voxel_m, fuser.settings.carve)
        for saved in state.robots:
            fuser.robots[saved.robot_id] = RobotTrack.from_saved(saved, fuser.settings.carve)
        for k, v in state.counters.items():
            if hasattr(fuser.counters, k):
                setattr(fuser.counters, k, v)
        fuser._generation = state.generation
        fuser._resend.load_json(state.resend)
        fuser.restored_rejects = dict(state.rejects)
        fuser._swept = any(r.sweeps for r in fuser.robots.values())
        fuser._version = 1
        # merged once now: the status, the live view and the published cloud read the last merge, and a
        # summary worker's first merge comes back only with its first summary (a second or more later)
        fuser.fused()
        log.info("restored %d robots (%d profiles) from %s", len(fuser.robots), fuser.counters.profiles, state_dir)
        return fuser

    # -- the robots' poses

    def robot_poses(self) -> tuple[npt.NDArray[np.float64], list[str]]:
        """Last known robot poses in ``map`` under their corrections, (R, 3): x_m, y_m, yaw_rad; and their ids."""
        with self._lock:
            rows = []
            for r in sorted(self.robots.values(), key=lambda r: r.index):
                if r.last_pose is None:
                    continue
                T = r.correction @ r.last_pose.to_matrix()
                rows.append((r.robot_id, (T[0, 3], T[1, 3], math.atan2(T[1, 0], T[0, 0]))))
        return np.array([p for _, p in rows], dtype=np.float64).reshape(-1, 3), [rid for rid, _ in rows]

    def robot_stops(self) -> npt.NDArray[np.float64]:
        """Every place a robot stood (:attr:`RobotTrack.stops`) in ``map`` under its correction, (S, 3):
        x_m, y_m, yaw_rad."""
        tracks = list(self.robot_tracks().values())
        return np.concatenate(tracks) if tracks else np.zeros((0, 3))

    def robot_tracks(self) -> dict[str, npt.NDArray[np.float64]]:
        """Each robot's stops in the order it stood there, in ``map`` under its correction: robot id →
        (S, 3) x_m, y_m, yaw_rad (the path it drove, stop to stop; robots in index order)."""
        with self._lock:
            out = {}
            for r in sorted(self.robots.values(), key=lambda r: r.index):
                rows = []
                for x, y, a in r.stops:
                    T = r.correction @ pose_matrix(x, y, a)
                    rows.append((T[0, 3], T[1, 3], math.atan2(T[1, 0], T[0, 0])))
                out[r.robot_id] = np.array(rows, dtype=np.float64).reshape(-1, 3)
        return out

    def robot_positions(self) -> tuple[npt.NDArray[np.float64], list[str]]:
        """Last known (corrected) robot positions (R, 2) m in ``map`` and their ids."""
        poses, ids = self.robot_poses()
        return poses[:, :2], ids

    # -- export

    def export(self, out_dir: Path, color_by: str = "robot") -> dict[str, Path]:
        """Write ``fused.ply``, ``obstacles.json`` and ``topview.png`` into ``out_dir``
        (:func:`~triscan.fusion.exporter.export_fused`).

        Returns the paths by kind (``ply``, ``obstacles``, ``topview``).
        """
        return export_fused(self, out_dir, color_by)


#: ``apply(T, points)``: the points transform, documented here; it is
#: :func:`triscan.protocol.geometry.transform_points`, the one every package uses.
apply = transform_points

#: AlignResult, FusionSettings, SeqTracker, align_views, plausible and vertical_surfaces moved to
#: fleet_align, settings and resend; they stay importable from here, where they were documented.
__all__ = ["AlignResult", "Fuser", "FusionCounters", "FusionSettings", "RobotTrack", "SeqTracker", "align_views",
           "apply", "merge_voxels", "plausible", "vertical_surfaces"]
