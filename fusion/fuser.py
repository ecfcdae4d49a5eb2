"""The fusion core: every robot's profiles in one map, without Zenoh.

Each robot's profiles are placed in ``map`` with the pose the robot reported (its odometry)
and accumulated in that robot's own sparse :class:`~triscan.fusion.voxelmap.VoxelMap`; memory
follows occupied voxels, not points received. At the end of each sweep the robot's map is
aligned (point-to-plane ICP on the floor plane: x, y, yaw) against the robots already settled
— the first robot to finish is the anchor — so the fused cloud is more accurate than the
robots' odometry where their views overlap. The fused map is the merge of every robot's map
under its correction; obstacles are summarised from it (:mod:`triscan.fusion.obstacles`).

Duplicates (the same robot, boot and sequence number: a spool re-sent after a crash) are
dropped and counted.
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from triscan.fusion.align import Correction, estimate_correction
from triscan.fusion.crossing import CrossingSettings
from triscan.fusion.export import colors_by_label, write_obstacles_json, write_ply, write_topview
from triscan.fusion.obstacles import Obstacle, ObstacleSettings, summarise
from triscan.fusion.voxelmap import CheckpointError, VoxelMap, pack_keys
from triscan.protocol import Pose, Profile, SweepDone

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- maths


def pose2map(pose: Pose) -> npt.NDArray[np.float64]:
    """``base_link`` to ``map`` (4, 4) from a REP 103 pose (yaw, pitch, roll: Z-Y-X)."""
    cy, sy = math.cos(pose.yaw_rad), math.sin(pose.yaw_rad)
    cp, sp = math.cos(pose.pitch_rad), math.sin(pose.pitch_rad)
    cr, sr = math.cos(pose.roll_rad), math.sin(pose.roll_rad)
    T = np.eye(4)
    T[:3, :3] = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    T[:3, 3] = [pose.x_m, pose.y_m, pose.z_m]
    return T


def apply(T: npt.NDArray[np.float64], P: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Apply a (4, 4) transform to points (N, 3)."""
    pts = np.asarray(P, dtype=np.float64)
    return pts @ T[:3, :3].T + T[:3, 3]


def raised_points(points: npt.NDArray[np.float64], min_height_m: float) -> npt.NDArray[np.float64]:
    """The points (K, 3) at least ``min_height_m`` above the floor plane z = 0 (of (N, 3))."""
    return points[points[:, 2] >= min_height_m]


def merge_voxels(
    centroids: list[npt.NDArray[np.float64]],
    counts: list[npt.NDArray[np.uint32]],
    masks: list[npt.NDArray[np.uint64]],
    voxel_m: float,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.uint32], npt.NDArray[np.uint64]]:
    """Merge voxel sets (centroid (M_i, 3), count (M_i,), robot mask (M_i,)) into one voxel grid.

    Centroids are count-weighted means, counts add, masks OR. Returns (M, 3), (M,), (M,).
    """
    if not centroids:
        return np.empty((0, 3)), np.empty(0, np.uint32), np.empty(0, np.uint64)
    c = np.concatenate(centroids)
    n = np.concatenate(counts).astype(np.float64)
    m = np.concatenate(masks).astype(np.uint64)
    if len(c) == 0:
        return np.empty((0, 3)), np.empty(0, np.uint32), np.empty(0, np.uint64)
    keys = pack_keys(np.floor(c / voxel_m).astype(np.int64))
    uniq, inv = np.unique(keys, return_inverse=True)
    k = len(uniq)
    sums = np.zeros((k, 3))
    np.add.at(sums, inv, c * n[:, None])
    tot = np.bincount(inv, weights=n, minlength=k)
    out_m = np.zeros(k, dtype=np.uint64)
    np.bitwise_or.at(out_m, inv, m)
    return sums / tot[:, None], tot.astype(np.uint32), out_m


# ----------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class FusionSettings:
    """Settings of the fusion service (``fusion.toml``: tables ``[fusion]``, ``[obstacles]``,
    ``[crossing]``; lengths in metres as the key names say)."""

    fleet: str = "default"
    voxel_m: float = 0.005
    max_robots: int = 64
    align: bool = True
    align_max_dist_m: float = 0.05
    align_min_height_m: float = 0.010
    align_max_shift_m: float = 0.060
    align_max_yaw_rad: float = math.radians(6.0)
    align_max_rmse_m: float = 0.004
    align_min_fitness: float = 0.5
    min_reference_voxels: int = 300
    summary_period_s: float = 0.1
    checkpoint_period_s: float = 10.0
    obstacles: ObstacleSettings = field(default_factory=ObstacleSettings)

    @classmethod
    def from_toml(cls, path: Path | None, **overrides: Any) -> FusionSettings:
        """Load ``fusion.toml``; unknown tables or keys are errors naming the file and key."""
        data: dict[str, Any] = {}
        if path is not None:
            try:
                data = tomllib.loads(Path(path).read_text())
            except (OSError, tomllib.TOMLDecodeError) as exc:
                raise ValueError(f"{path}: {exc}") from None
        bad = set(data) - {"fusion", "obstacles", "crossing"}
        if bad:
            raise ValueError(f"{path}: unknown table(s) {sorted(bad)}: expected [fusion], [obstacles], [crossing]")
        top = {f.name for f in fields(cls)} - {"obstacles"}
        fus = dict(data.get("fusion", {}))
        if set(fus) - top:
            raise ValueError(f"{path}: unknown key(s) in [fusion]: {sorted(set(fus) - top)}; expected {sorted(top)}")
        obs_names = {f.name for f in fields(ObstacleSettings)} - {"crossing", "floor"}
        obs = dict(data.get("obstacles", {}))
        if set(obs) - obs_names:
            raise ValueError(f"{path}: unknown key(s) in [obstacles]: {sorted(set(obs) - obs_names)}")
        try:
            crossing = CrossingSettings.from_mapping(data.get("crossing", {}))
            fus.update({k: v for k, v in overrides.items() if v is not None})
            voxel = float(fus.get("voxel_m", cls.voxel_m))
            obstacles = ObstacleSettings(crossing=crossing, voxel_m=voxel, **{"cell_m": max(0.010, voxel), **obs})
            return cls(obstacles=obstacles, **fus)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{path or 'settings'}: {exc}") from None


# ----------------------------------------------------------------------------- state


class SeqTracker:
    """Which (boot, seq) of one robot were seen: a contiguous high-water mark plus stragglers."""

    def __init__(self) -> None:
        self.upto: dict[int, int] = {}  # boot -> every seq < upto was seen
        self.extra: dict[int, set[int]] = {}

    def seen(self, boot: int, seq: int) -> bool:
        """Record (boot, seq); True if it had been seen before (a duplicate)."""
        upto = self.upto.get(boot, 0)
        extra = self.extra.setdefault(boot, set())
        if seq < upto or seq in extra:
            return True
        extra.add(seq)
        while upto in extra:
            extra.remove(upto)
            upto += 1
        self.upto[boot] = upto
        return False

    def to_json(self) -> dict[str, Any]:
        return {str(b): [u, sorted(self.extra.get(b, ()))] for b, u in self.upto.items()}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> SeqTracker:
        t = cls()
        for b, (u, extra) in d.items():
            t.upto[int(b)] = int(u)
            t.extra[int(b)] = {int(x) for x in extra}
        return t


@dataclass
class RobotTrack:
    """One robot as the fusion service knows it."""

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
    alive: bool = False


@dataclass
class FusionCounters:
    """What the service counts (FusionStatus)."""

    profiles: int = 0
    points: int = 0
    duplicates: int = 0
    rejected: int = 0
    summaries: int = 0
    alignments: int = 0


class Fuser:
    """Accumulates Profiles from many robots into one map and summarises its obstacles.

    Thread-safe: ``ingest`` may be called from Zenoh callbacks while another thread asks for
    the summary.
    """

    def __init__(self, settings: FusionSettings | None = None) -> None:
        self.settings = settings or FusionSettings()
        self.robots: dict[str, RobotTrack] = {}
        self.counters = FusionCounters()
        self._lock = threading.RLock()
        self._version = 0
        self._merged_version = -1
        self._merged: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._summary_version = -1
        self._summary: list[Obstacle] = []
        self.summary_error: str = ""
        self.align_wanted = False

    # -- ingest

    def _track(self, robot_id: str) -> RobotTrack:
        tr = self.robots.get(robot_id)
        if tr is None:
            if len(self.robots) >= self.settings.max_robots:
                raise ValueError(f"robot {robot_id!r}: expected at most {self.settings.max_robots} robots")
            tr = RobotTrack(robot_id, len(self.robots), VoxelMap(self.settings.voxel_m, 1))
            self.robots[robot_id] = tr
            log.info("new robot %s (index %d)", robot_id, tr.index)
        return tr

    def ingest(self, profile: Profile) -> bool:
        """Add a Profile's points to its robot's map. Returns False for a duplicate."""
        with self._lock:
            tr = self._track(profile.robot_id)
            if tr.seqs.seen(profile.boot_id, profile.seq):
                self.counters.duplicates += 1
                return False
            pts = apply(pose2map(profile.pose), profile.points)
            if len(pts):
                tr.voxmap.insert(pts, 0, profile.intensity)
            tr.profiles += 1
            tr.points += profile.n_points
            tr.last_pose = profile.pose
            self.counters.profiles += 1
            self.counters.points += profile.n_points
            self._version += 1
            return True

    def end_sweep(self, done: SweepDone) -> None:
        """A robot finished a sweep: its view is complete enough to be aligned (see :meth:`realign`)."""
        with self._lock:
            tr = self._track(done.robot_id)
            tr.sweeps += 1
            self.align_wanted = True

    def realign(self) -> None:
        """Estimate every robot's correction against the others' surfaces (x, y, yaw on the floor).

        The anchor is the robot that saw the most raised surface (its odometry defines the map);
        each other robot is aligned, in order of how much it saw, against the raised voxels of
        the robots already placed, twice round. Only raised voxels take part: the floor pins
        height, roll and pitch but says nothing about x, y and yaw, and would swamp the fit.
        """
        with self._lock:
            self.align_wanted = False
            if not self.settings.align:
                for r in self.robots.values():
                    r.settled = True
                return
            views = {r.robot_id: raised_points(r.voxmap.centroids(), self.settings.align_min_height_m)
                     for r in self.robots.values() if len(r.voxmap)}
            corrections = {rid: self.robots[rid].correction.copy() for rid in views}
        if not views:
            return
        order = sorted(views, key=lambda rid: (-len(views[rid]), rid))
        anchor = order[0]
        corrections[anchor] = np.eye(4)
        placed = [anchor]
        results: dict[str, Correction] = {}
        for _round in range(2):
            for rid in order[1:]:
                ref_ids = [o for o in placed if o != rid]
                ref = [apply(corrections[o], views[o]) for o in ref_ids if len(views[o])]
                if not ref or sum(len(r) for r in ref) < self.settings.min_reference_voxels or len(views[rid]) < 50:
                    continue
                corr = estimate_correction(views[rid], np.concatenate(ref), initial=corrections[rid],
                                           max_dist_m=self.settings.align_max_dist_m)
                corr = self._plausible(corr)
                results[rid] = corr
                self.counters.alignments += 1
                if corr.converged:
                    corrections[rid] = corr.transform
                    if rid not in placed:
                        placed.append(rid)
        with self._lock:
            for rid, T in corrections.items():
                tr = self.robots[rid]
                tr.correction = T
                tr.settled = rid in placed
                tr.last_alignment = results.get(rid)
            self._version += 1
        for rid in order:
            c = corrections[rid]
            reason = results[rid].reason if rid in results else "no overlap"
            why = "anchor" if rid == anchor else ("aligned" if rid in placed else f"not aligned ({reason})")
            log.info("robot %s %s: correction x %+.1f mm, y %+.1f mm, yaw %+.2f deg (%d raised voxels)", rid, why,
                     1e3 * c[0, 3], 1e3 * c[1, 3], math.degrees(math.atan2(c[1, 0], c[0, 0])), len(views[rid]))

    def _plausible(self, corr: Correction) -> Correction:
        """Refuse a correction larger than odometry errs, or one that fits poorly."""
        s = self.settings
        T = corr.transform
        why = ""
        if not corr.converged:
            return corr
        if np.hypot(T[0, 3], T[1, 3]) > s.align_max_shift_m:
            why = f"shift {1e3 * np.hypot(T[0, 3], T[1, 3]):.0f} mm > {1e3 * s.align_max_shift_m:.0f} mm"
        elif abs(corr.yaw_rad) > s.align_max_yaw_rad:
            why = f"yaw {math.degrees(corr.yaw_rad):.1f} deg > {math.degrees(s.align_max_yaw_rad):.1f} deg"
        elif corr.rmse_m > s.align_max_rmse_m:
            why = f"rmse {1e3 * corr.rmse_m:.1f} mm > {1e3 * s.align_max_rmse_m:.1f} mm"
        elif corr.fitness < s.align_min_fitness:
            why = f"fitness {corr.fitness:.2f} < {s.align_min_fitness:.2f}"
        return replace(corr, converged=False, reason=f"implausible: {why}") if why else corr

    # -- the fused map

    @property
    def robot_ids(self) -> list[str]:
        """Robot ids in index order (bit r of a mask is robot_ids[r])."""
        return [r.robot_id for r in sorted(self.robots.values(), key=lambda r: r.index)]

    def fused(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.uint32], npt.NDArray[np.uint64]]:
        """The fused map: voxel centroids (M, 3), counts (M,), robot masks (M,), cached."""
        with self._lock:
            if self._merged is not None and self._merged_version == self._version:
                return self._merged
            cs, ns, ms = [], [], []
            for r in self.robots.values():
                if len(r.voxmap):
                    cs.append(apply(r.correction, r.voxmap.centroids()))
                    ns.append(r.voxmap.counts())
                    ms.append(np.full(len(r.voxmap), np.uint64(1) << np.uint64(r.index), dtype=np.uint64))
            version = self._version
        merged = merge_voxels(cs, ns, ms, self.settings.voxel_m)
        with self._lock:
            self._merged, self._merged_version = merged, version
        return merged

    def obstacles(self) -> list[Obstacle]:
        """The obstacle summary of the fused map (recomputed only when the map changed)."""
        with self._lock:
            if self._summary_version == self._version:
                return self._summary
            version = self._version
        c, n, m = self.fused()
        try:
            result = summarise(c, m, n, self.robot_ids, self.settings.obstacles) if len(c) else []
            self.summary_error = ""
        except ValueError as exc:  # e.g. no floor seen yet
            result, self.summary_error = [], str(exc)
        with self._lock:
            self._summary, self._summary_version = result, version
            self.counters.summaries += 1
        return result

    @property
    def version(self) -> int:
        return self._version

    def memory_bytes(self) -> int:
        """Bytes held by the robots' voxel maps."""
        return sum(r.voxmap.nbytes for r in self.robots.values())

    # -- checkpoints

    def checkpoint(self, state_dir: Path) -> Path:
        """Write every robot's map and the bookkeeping to ``state_dir`` (atomic per file)."""
        state_dir = Path(state_dir)
        state_dir.mkdir(parents=True, exist_ok=True)
        with self._lock:
            meta: dict[str, Any] = {"version": 1, "voxel_m": self.settings.voxel_m, "robots": []}
            for r in sorted(self.robots.values(), key=lambda r: r.index):
                r.voxmap.to_npz(state_dir / f"robot-{r.robot_id}.npz")
                meta["robots"].append({
                    "id": r.robot_id, "index": r.index, "correction": r.correction.tolist(),
                    "settled": r.settled, "seqs": r.seqs.to_json(), "profiles": r.profiles,
                    "points": r.points, "sweeps": r.sweeps,
                })
            meta["counters"] = vars(self.counters).copy()
        tmp = state_dir / "state.json.tmp"
        tmp.write_text(json.dumps(meta))
        os.replace(tmp, state_dir / "state.json")
        return state_dir / "state.json"

    @classmethod
    def restore(cls, state_dir: Path, settings: FusionSettings | None = None) -> Fuser:
        """A Fuser from a checkpoint; raises CheckpointError naming the file on damage."""
        fuser = cls(settings)
        path = Path(state_dir) / "state.json"
        try:
            meta = json.loads(path.read_text())
            if abs(float(meta["voxel_m"]) - fuser.settings.voxel_m) > 1e-12:
                raise CheckpointError(f"{path}: voxel size {meta['voxel_m']} m differs from the settings' "
                                      f"{fuser.settings.voxel_m} m")
            for r in sorted(meta["robots"], key=lambda r: r["index"]):
                tr = RobotTrack(str(r["id"]), int(r["index"]),
                                VoxelMap.from_npz(Path(state_dir) / f"robot-{r['id']}.npz"),
                                np.asarray(r["correction"], dtype=np.float64), bool(r["settled"]),
                                None, SeqTracker.from_json(r["seqs"]), int(r["profiles"]), int(r["points"]),
                                int(r["sweeps"]))
                fuser.robots[tr.robot_id] = tr
            for k, v in meta.get("counters", {}).items():
                if hasattr(fuser.counters, k):
                    setattr(fuser.counters, k, int(v))
        except CheckpointError:
            raise
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise CheckpointError(f"{path}: unreadable checkpoint ({exc})") from None
        fuser._version = 1
        log.info("restored %d robots (%d profiles) from %s", len(fuser.robots), fuser.counters.profiles, state_dir)
        return fuser

    # -- export

    def export(self, out_dir: Path, color_by: str = "robot") -> dict[str, Path]:
        """Write ``fused.ply``, ``obstacles.json`` and ``topview.png`` into ``out_dir``."""
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        c, n, m = self.fused()
        obstacles = self.obstacles()
        robot_index = first_robot(m)
        obstacle_id = label_points(c, obstacles)
        if color_by == "obstacle":
            colors = colors_by_label(obstacle_id)
        elif color_by == "robot":
            colors = colors_by_label(robot_index)
        else:
            raise ValueError(f"color_by: expected 'robot' or 'obstacle', got {color_by!r}")
        ids = self.robot_ids
        paths = {
            "ply": write_ply(out_dir / "fused.ply", c, colors, robot_index, ids,
                             extra={"count": n.astype(np.uint32), "obstacle": obstacle_id.astype(np.int32)},
                             comments=[f"triscan fused map, voxel {self.settings.voxel_m * 1e3:g} mm, frame map"]),
            "obstacles": write_obstacles_json(out_dir / "obstacles.json", obstacles),
        }
        positions = [(r.last_pose.x_m, r.last_pose.y_m) for r in self.robots.values() if r.last_pose]
        floor_z = 0.0
        paths["topview"] = write_topview(out_dir / "topview.png", c, None, obstacles, floor_z,
                                         np.array(positions) if positions else None,
                                         [r.robot_id for r in self.robots.values() if r.last_pose])
        log.info("exported %d points, %d obstacles to %s", len(c), len(obstacles), out_dir)
        return paths


def first_robot(masks: npt.NDArray[np.uint64]) -> npt.NDArray[np.int32]:
    """Index of the lowest robot bit of each mask (-1 for none), shape (M,)."""
    out = np.full(len(masks), -1, dtype=np.int32)
    m = masks.copy()
    for bit in range(64):
        hit = (out < 0) & ((m >> np.uint64(bit)) & np.uint64(1)).astype(bool)
        out[hit] = bit
        if (out >= 0).all():
            break
    return out


def label_points(points: npt.NDArray[np.float64], obstacles: list[Obstacle]) -> npt.NDArray[np.int32]:
    """Obstacle id of each point inside an obstacle's footprint rectangle (0 for none), shape (N,)."""
    out = np.zeros(len(points), dtype=np.int32)
    for ob in obstacles:
        if ob.kind == "gateway":
            continue
        c, s = math.cos(ob.heading_rad), math.sin(ob.heading_rad)
        dx, dy = points[:, 0] - ob.x_m, points[:, 1] - ob.y_m
        across = dx * c + dy * s  # along the width direction
        along = -dx * s + dy * c
        inside = (np.abs(across) <= ob.width_mm / 2e3 + 0.005) & (np.abs(along) <= ob.length_mm / 2e3 + 0.005)
        out[inside & (out == 0)] = ob.id
    return out


def wait_until(predicate: Any, timeout_s: float, period_s: float = 0.05) -> bool:
    """Poll ``predicate()`` until true or ``timeout_s`` passes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period_s)
    return bool(predicate())


__all__ = ["Fuser", "FusionSettings", "SeqTracker", "merge_voxels", "pose2map"]
