"""``triscan-bench fusion``: ingest rate, arrival → summary latency and memory of the fusion service.

Measured in the same run, on a synthetic fleet (:func:`synthetic_fleet`: robots on a floor with
boxes, each sweeping its laser line over the surfaces in front of it, 640 points per Profile):

- **ingest**: encoded Profiles of ``--robots`` robots (default 100) submitted to a
  :class:`~triscan.fusion.service.FusionEngine` (decode, key check, duplicate check, placement,
  voxel insert: everything the service does per message but Zenoh) as fast as it takes them;
  points/s on one core (the engine runs one ingest thread). Baselines on the same points: a naive
  per-point Python ``dict`` accumulation of voxel sums and counts, and Open3D's
  ``voxel_down_sample`` of every point received so far (what a service without a voxel map would
  redo for each summary);
- **latency** from a Profile's arrival (``submit``) to the published summary that includes it,
  p50/p99, with ``--latency-robots`` robots (default 8, 32 and 100, each a run of its own) at 30
  Profiles/s each, paced in real time, the engine's summary loop running as in the service; the
  summary's own cost is reported apart. Each robot count runs twice on the same Profiles:
  incremental summaries (the service's default: a region whose evidence did not change keeps its
  measurement, :mod:`triscan.fusion.incremental`) and, as the baseline, a full recompute at every
  summary. The fleet is the same 3 m × 3 m field of boxes at every count (so 100 robots crowd it:
  the map grows less than the robots);
- **memory**: RSS after each round of a long run in which the robots keep re-scanning the same
  scene (voxels and map bytes grow with the voxels reached, not with the points: once the scene is
  covered, only the new sweeps' noise tail adds a few), and
  the peak resident set size (``ru_maxrss``) through that run (``peak_rss_mb``; it includes the
  synthetic scene and its encoded messages) and after the baselines.

Every re-scan, in the ingest rounds and the latency runs, is a new sweep of the same surfaces
(new points, new noise: :func:`resweep`), as a camera gives them; ``--same-points`` sends each
robot's first sweep again instead (:func:`rescan`, the benchmark before 2026-12-25), which moves
no centroid and adds no voxel.

Goals (issues 6, 10 and 16): >= 1,000,000 points/s on one core **with** the ray carving of the
evidence map (issue 16: 2,000,000 on both cores, 100 robots); p99 < 200 ms with 8 and 32 robots,
< 500 ms with 100; memory flat. ``--json`` prints one object with at least ``points_per_s``,
``carving_share`` (fraction of the ingest time spent carving), ``baseline_no_carving_points_per_s``,
``latency_p50_ms``, ``latency_p99_ms`` (the first robot count), ``latency_p99_ms_by_robots`` (e.g.
``{"8": .., "32": .., "100": ..}``), ``full_latency_p99_ms_by_robots`` (the full recompute) and
``peak_rss_mb``.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from triscan.protocol import Pose, Profile, SweepDone, encode, keys
from triscan.protocol.cli import examples
from triscan.protocol.cli import plain as plain_text

FLEET = "bench"

# ----------------------------------------------------------------------------- synthetic scenes


@dataclass(frozen=True)
class Box:
    """An upright box on the floor: centre ``(x_m, y_m)``, sides ``size_x_m`` × ``size_y_m`` in its
    own frame (rotated ``yaw_rad`` about z), top at ``height_m`` above the floor z = 0."""

    x_m: float
    y_m: float
    size_x_m: float
    size_y_m: float
    height_m: float
    yaw_rad: float = 0.0

    def to_local(self, points_map: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Points (N, 3), m, from ``map`` into the box frame (origin at its floor centre)."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        d = points_map[:, :2] - (self.x_m, self.y_m)
        return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], points_map[:, 2]])

    def to_map(self, points_local: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Inverse of :meth:`to_local`, (N, 3) m."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        p = points_local
        return np.column_stack([c * p[:, 0] - s * p[:, 1] + self.x_m, s * p[:, 0] + c * p[:, 1] + self.y_m, p[:, 2]])

    def distance(self, points_map: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Distance of points (N, 3) to the box's surface (faces and top), m, shape (N,)."""
        q = self.to_local(points_map)
        half = np.array([self.size_x_m / 2, self.size_y_m / 2, self.height_m / 2])
        d = np.abs(q - (0.0, 0.0, self.height_m / 2)) - half
        outside = np.linalg.norm(np.maximum(d, 0.0), axis=1)
        inside = np.minimum(d.max(axis=1), 0.0)
        return np.abs(outside + inside)


@dataclass(frozen=True)
class SyntheticScene:
    """A flat floor (z = 0 in ``map``) with boxes on it."""

    boxes: tuple[Box, ...] = ()

    def distance(self, points_map: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Distance of points (N, 3), m, to the nearest true surface (floor outside boxes, box faces), (N,)."""
        p = np.asarray(points_map, dtype=np.float64)
        d = np.abs(p[:, 2])
        for b in self.boxes:
            q = b.to_local(p)
            under = (np.abs(q[:, 0]) < b.size_x_m / 2) & (np.abs(q[:, 1]) < b.size_y_m / 2)
            d = np.where(under, np.inf, d)  # the floor under a box is not a surface
            d = np.minimum(d, b.distance(p))
        return d

    def surface(self, rng: np.random.Generator, pose_xy_yaw: Sequence[float], near_m: float, far_m: float,
                half_fov_rad: float, density_per_m2: float) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Random points on the surfaces in a robot's field of view, and their outward normals.

        Parameters
        ----------
        pose_xy_yaw : (x_m, y_m, yaw_rad)
            The robot's true pose in ``map``.
        near_m, far_m, half_fov_rad : float
            The view: forward distances (m) and half angle (rad) either side of the heading.
        density_per_m2 : float
            Points per m² of surface.

        Returns
        -------
        points (N, 3) m and unit normals (N, 3), ``map`` frame; floor under boxes left out.
        """
        x0, y0, yaw = pose_xy_yaw
        c, s = math.cos(yaw), math.sin(yaw)
        half_w = far_m * math.tan(half_fov_rad)
        n_floor = int(density_per_m2 * (far_m - near_m) * 2 * half_w)
        f = rng.uniform(near_m, far_m, n_floor)
        lat = rng.uniform(-half_w, half_w, n_floor)
        floor = np.column_stack([x0 + c * f - s * lat, y0 + s * f + c * lat, np.zeros(n_floor)])
        keep = np.ones(n_floor, dtype=bool)
        pts, nrm = [], []
        near = [b for b in self.boxes
                if math.hypot(b.x_m - x0, b.y_m - y0) < far_m + b.size_x_m + b.size_y_m]
        for b in near:
            q = b.to_local(floor)
            keep &= ~((np.abs(q[:, 0]) < b.size_x_m / 2) & (np.abs(q[:, 1]) < b.size_y_m / 2))
        pts.append(floor[keep])
        nrm.append(np.tile([0.0, 0.0, 1.0], (int(keep.sum()), 1)))
        for b in near:
            hx, hy, h = b.size_x_m / 2, b.size_y_m / 2, b.height_m
            faces = [  # (outward normal in the box frame, direction along the face, half length, offset)
                ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), hy, hx), ((-1.0, 0.0, 0.0), (0.0, 1.0, 0.0), hy, hx),
                ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0), hx, hy), ((0.0, -1.0, 0.0), (1.0, 0.0, 0.0), hx, hy),
            ]
            cb, sb = math.cos(b.yaw_rad), math.sin(b.yaw_rad)
            for normal, u, half_u, offset in faces:
                k = max(1, int(density_per_m2 * 2 * half_u * h))
                local = np.outer(rng.uniform(-half_u, half_u, k), u) + np.outer(np.full(k, offset), normal)
                local[:, 2] = rng.uniform(0.0, h, k)
                pts.append(b.to_map(local))
                nx, ny = cb * normal[0] - sb * normal[1], sb * normal[0] + cb * normal[1]
                nrm.append(np.tile([nx, ny, 0.0], (k, 1)))
            k = max(1, int(density_per_m2 * 4 * hx * hy))
            top = np.column_stack([rng.uniform(-hx, hx, k), rng.uniform(-hy, hy, k), np.full(k, h)])
            pts.append(b.to_map(top))
            nrm.append(np.tile([0.0, 0.0, 1.0], (k, 1)))
        return np.concatenate(pts), np.concatenate(nrm)


def arena_scene() -> SyntheticScene:
    """The benchmark's scene: boxes of several sizes and headings in a 3 m × 3 m field."""
    rng = np.random.default_rng(7)
    boxes = []
    for i in range(5):
        for j in range(5):
            boxes.append(Box(-1.2 + 0.6 * i + rng.uniform(-0.1, 0.1), -1.2 + 0.6 * j + rng.uniform(-0.1, 0.1),
                             rng.uniform(0.06, 0.2), rng.uniform(0.06, 0.2), rng.uniform(0.03, 0.15),
                             rng.uniform(0, math.pi)))
    return SyntheticScene(tuple(boxes))


@dataclass(frozen=True)
class SyntheticRobot:
    """A robot of a synthetic fleet: its true pose and the error of the pose it reports.

    ``odom_error`` = ``(dx_m, dy_m, dyaw_rad)`` added to the true pose in what the robot publishes;
    ``odom_sigma`` = the 1-σ uncertainty ``(x_m, y_m, yaw_rad)`` it publishes with it (None: a
    zero covariance, as from a firmware that reports none).
    """

    robot_id: str
    x_m: float
    y_m: float
    yaw_rad: float
    odom_error: tuple[float, float, float] = (0.0, 0.0, 0.0)
    boot_id: int = 1
    odom_sigma: tuple[float, float, float] | None = None

    @property
    def reported_pose(self) -> Pose:
        dx, dy, dyaw = self.odom_error
        return Pose(self.x_m + dx, self.y_m + dy, 0.0, self.yaw_rad + dyaw, 0.0, 0.0)

    @property
    def reported_covariance(self) -> np.ndarray:
        """The (6, 6) pose covariance it publishes (order of :meth:`Pose.as_tuple`)."""
        cov = np.zeros((6, 6))
        if self.odom_sigma is not None:
            cov[[0, 1, 3], [0, 1, 3]] = np.square(self.odom_sigma)
        return cov


#: where the synthetic robots' rays start, base_link (m): a scanner on the front face looking +x
CAMERA_ORIGIN_M = (0.05, 0.0, 0.05)
LASER_ORIGIN_M = (0.05, 0.0, 0.01)


@dataclass(frozen=True)
class ScanSettings:
    """How a synthetic robot sweeps: ``profiles`` laser lines from ``near_m`` to ``far_m`` in front of
    it, each ``points`` points across ±``half_fov_rad``, with ``noise_m`` Gaussian noise (m)."""

    profiles: int = 60
    points: int = 640
    near_m: float = 0.10
    far_m: float = 0.60
    half_fov_rad: float = math.radians(28.0)
    noise_m: float = 0.0003
    density_per_m2: float = 250_000.0


@dataclass
class SweepOf:
    """One robot's sweep: its Profiles in order and the SweepDone that ends it."""

    robot: SyntheticRobot
    profiles: list[Profile] = field(default_factory=list)
    done: SweepDone | None = None


def sweep(scene: SyntheticScene, robot: SyntheticRobot, rng: np.random.Generator,
          scan: ScanSettings | None = None, first_seq: int = 0, sweep_id: int = 0,
          time_ns: int = 1_797_163_200_000_000_000) -> SweepOf:
    """Simulate one sweep of ``robot``: Profiles of the surfaces in front of it, in ``base_link``.

    Each Profile holds the surface points in one band of forward distance (the laser line at one
    joint angle), facing the robot, inside the field of view; occlusion is ignored. The points are
    expressed in ``base_link`` of the TRUE pose; the Profiles carry the REPORTED pose, so fusing
    them with odometry misplaces them by ``odom_error``.
    """
    s = scan or ScanSettings()
    c, si = math.cos(robot.yaw_rad), math.sin(robot.yaw_rad)
    pts, nrm = scene.surface(rng, (robot.x_m, robot.y_m, robot.yaw_rad), s.near_m, s.far_m, s.half_fov_rad,
                             s.density_per_m2)
    d = pts[:, :2] - (robot.x_m, robot.y_m)
    fwd = c * d[:, 0] + si * d[:, 1]
    lat = -si * d[:, 0] + c * d[:, 1]
    facing = (nrm[:, 0] * -d[:, 0] + nrm[:, 1] * -d[:, 1] + nrm[:, 2] * 0.2) > 0
    inside = (fwd > s.near_m) & (fwd < s.far_m) & (np.abs(np.arctan2(lat, fwd)) < s.half_fov_rad) & facing
    pts, fwd, lat = pts[inside], fwd[inside], lat[inside]
    base = np.column_stack([fwd, lat, pts[:, 2]]) + rng.normal(0.0, s.noise_m, (len(pts), 3))
    edges = np.linspace(s.near_m, s.far_m, s.profiles + 1)
    band = np.digitize(fwd, edges) - 1
    out = SweepOf(robot)
    pose, cov = robot.reported_pose, robot.reported_covariance
    n_points = 0
    for k in range(s.profiles):
        idx = np.flatnonzero(band == k)
        if len(idx) > s.points:
            idx = np.sort(rng.choice(idx, s.points, replace=False))
        idx = idx[np.argsort(lat[idx] / fwd[idx])]  # column order along the line, as a camera gives them
        n = len(idx)
        out.profiles.append(Profile(
            robot_id=robot.robot_id, boot_id=robot.boot_id, seq=first_seq + k, sweep_id=sweep_id,
            capture_time_ns=time_ns + k * 33_333_333, joint_rad=0.0, scanner="rear",
            points=base[idx].astype(np.float32), intensity=np.full(n, 200, np.uint8),
            quality=np.full(n, 255, np.uint8), pose=pose, pose_covariance=cov,
            camera_origin_m=CAMERA_ORIGIN_M, laser_origin_m=LASER_ORIGIN_M))
        n_points += n
    out.done = SweepDone(robot_id=robot.robot_id, boot_id=robot.boot_id, sweep_id=sweep_id, scanner="rear",
                         first_seq=first_seq, last_seq=first_seq + s.profiles - 1, profiles=s.profiles,
                         points=n_points, frames_dropped=0, start_time_ns=time_ns,
                         duration_s=s.profiles / 30.0)
    return out


def fleet_robots(n: int, rng: np.random.Generator, extent_m: float = 1.4) -> list[SyntheticRobot]:
    """``n`` robots at random poses in ±``extent_m``, seeded."""
    return [SyntheticRobot(f"r{i + 1}", float(rng.uniform(-extent_m, extent_m)),
                           float(rng.uniform(-extent_m, extent_m)), float(rng.uniform(-math.pi, math.pi)))
            for i in range(n)]


def encoded(sweeps: Sequence[SweepOf], fleet: str = FLEET, interleave: bool = True) -> list[tuple[str, bytes]]:
    """The sweeps as (key, payload) messages, robots interleaved profile by profile, SweepDones last."""
    msgs: list[tuple[str, bytes]] = []
    longest = max((len(sw.profiles) for sw in sweeps), default=0)
    order: Iterator[tuple[int, int]] = ((k, i) for k in range(longest) for i in range(len(sweeps))) if interleave \
        else ((k, i) for i in range(len(sweeps)) for k in range(len(sweeps[i].profiles)))
    for k, i in order:
        sw = sweeps[i]
        if k < len(sw.profiles):
            msgs.append((keys.profile_key(fleet, sw.robot.robot_id), encode(sw.profiles[k])))
    for sw in sweeps:
        if sw.done is not None:
            msgs.append((keys.sweep_key(fleet, sw.robot.robot_id), encode(sw.done)))
    return msgs


# ----------------------------------------------------------------------------- measurements


def rss_mb() -> float:
    """Resident set size of this process now, MB (``VmRSS``)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, MB (``ru_maxrss``, KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


#: how a robot's sweep is taken again ``k`` sweeps later (``k`` = 0: the sweep itself)
Again = Callable[[SweepOf, int], SweepOf]


def rescan(sw: SweepOf, k: int) -> SweepOf:
    """The same sweep sent again ``k`` sweeps later: new sequence numbers and sweep id, the same
    points (:func:`resweep` takes it again, as a camera would)."""
    from dataclasses import replace

    n = len(sw.profiles)
    out = SweepOf(sw.robot, [replace(p, seq=p.seq + k * n, sweep_id=p.sweep_id + k) for p in sw.profiles])
    if sw.done is not None:
        out.done = replace(sw.done, sweep_id=sw.done.sweep_id + k, first_seq=sw.done.first_seq + k * n,
                           last_seq=sw.done.last_seq + k * n)
    return out


def resweep(scene: SyntheticScene, scan: ScanSettings, rng: np.random.Generator) -> Again:
    """Sweeps taken again as a camera takes them: the same robot, pose and surfaces, new points (the
    surfaces sampled again) and new noise, new sequence numbers and sweep id; ``k`` = 0 the sweep
    itself. A camera never sends the same points twice: re-sent ones (:func:`rescan`) leave every
    voxel's centroid where it was and add no voxel, which no live map sees (measured 2026-12-25:
    over 20 such rounds of 32 robots the map still grew from 346,204 to 395,893 voxels)."""

    def again(sw: SweepOf, k: int) -> SweepOf:
        if k == 0:
            return sw
        first = sw.profiles[0]
        return sweep(scene, sw.robot, rng, scan, first_seq=first.seq + k * len(sw.profiles),
                     sweep_id=first.sweep_id + k, time_ns=first.capture_time_ns)

    return again


def _one_core() -> set[int] | None:
    """Pin this process to one CPU (Linux); returns the previous affinity to restore."""
    import os

    if not hasattr(os, "sched_setaffinity"):
        return None
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {max(before)})
    return before


def _restore_cores(before: set[int] | None) -> None:
    import os

    if before is not None:
        os.sched_setaffinity(0, before)


def ingest_rounds(sweeps: Sequence[SweepOf], rounds: int, carve: bool = True,
                  wal_dir: Path | None = None, again: Again = rescan) -> dict[str, object]:
    """Ingest the sweeps ``rounds`` times through one engine (round 1 fills a new map, later rounds
    re-scan it, each sweep taken ``again``): points/s per round on one core, voxels, map bytes and
    RSS after each, and the share of the ingest time spent carving the rays (``carve`` False: hits
    only, the baseline). With ``wal_dir``, every accepted message is written to a write-ahead log
    there first, as the service does with ``--state``."""
    from triscan.fusion.fuser import Fuser
    from triscan.fusion.service import FusionEngine
    from triscan.fusion.settings import FusionSettings
    from triscan.fusion.wal import WriteAheadLog

    fuser = Fuser(FusionSettings(fleet=FLEET, align=False, carve_rays=carve))
    wal = WriteAheadLog(wal_dir) if wal_dir is not None else None
    engine = FusionEngine(fuser, align_in_background=False, wal=wal)
    rates, voxels, map_mb, rss, carving = [], [], [], [], []
    try:
        for k in range(rounds):
            msgs = encoded([again(sw, k) for sw in sweeps])
            points = fuser.counters.points
            before = _one_core()
            carved = fuser.carve_seconds
            try:
                t0 = time.perf_counter()
                for key, payload in msgs:
                    engine.submit(key, payload)
                engine.wait_idle(600.0)
                for r in fuser.robots.values():  # rays still queued are part of the ingest
                    t1 = time.perf_counter()
                    r.clearance.flush()
                    fuser.carve_seconds += time.perf_counter() - t1
                dt = time.perf_counter() - t0
            finally:
                _restore_cores(before)
            rates.append((fuser.counters.points - points) / dt)
            carving.append((fuser.carve_seconds - carved) / dt)
            voxels.append(len(fuser.fused()[0]))
            map_mb.append(fuser.memory_bytes() / 1e6)
            rss.append(rss_mb())
    finally:
        engine.close()
        if wal is not None:
            wal.close()
    return {"fuser": fuser, "rates": rates, "voxels": voxels, "map_mb": map_mb, "rss_mb": rss,
            "points": fuser.counters.points, "carving_share": carving}


def worst_message_cost(repeats: int = 5) -> dict[str, float]:
    """What the largest messages the service admits cost (protocol/limits.py): a 4,096-point Profile
    with its points spread round the robot at 0.5, 1.5 and 2.9 m (its rays carved), and a SweepDone
    of 10,000 sequence numbers with its gap check; beside a typical 640-point Profile (the baseline).
    Best of ``repeats`` each, ms, and the peak memory traced while ingesting the worst, MB."""
    import dataclasses
    import tracemalloc

    from triscan.fusion.fuser import Fuser
    from triscan.fusion.service import FusionEngine
    from triscan.fusion.settings import FusionSettings
    from triscan.protocol import SweepDone, encode, keys
    from triscan.protocol.limits import MAX_PROFILE_POINTS, MAX_SWEEP_SEQS
    from triscan.protocol.samples import random_profile

    rng = np.random.default_rng(0)
    fuser = Fuser(FusionSettings(fleet=FLEET, align=False))
    engine = FusionEngine(fuser, align_in_background=False)
    key = keys.profile_key(FLEET, "r1")
    seq = iter(range(10**9))

    def ingest(payload: bytes, k: str = key) -> float:
        t0 = time.perf_counter()
        engine.submit(k, payload)
        engine.wait_idle(60.0)
        for r in fuser.robots.values():
            r.clearance.flush()
        return (time.perf_counter() - t0) * 1e3

    def spread(radius_m: float) -> bytes:
        base = random_profile(rng, MAX_PROFILE_POINTS, boot_id=1, seq=next(seq))
        ang = rng.uniform(-np.pi, np.pi, MAX_PROFILE_POINTS)
        pts = np.stack([radius_m * np.cos(ang), radius_m * np.sin(ang), rng.uniform(0, 0.3, MAX_PROFILE_POINTS)], 1)
        return encode(dataclasses.replace(base, points=pts.astype(np.float32)))

    out: dict[str, float] = {}
    try:
        ingest(encode(random_profile(rng, 640, boot_id=1, seq=next(seq))))  # warm
        out["typical_profile_ms"] = min(ingest(encode(random_profile(rng, 640, boot_id=1, seq=next(seq))))
                                        for _ in range(repeats))
        worst = 0.0
        for radius in (0.5, 1.5, 2.9):
            worst = max(worst, min(ingest(spread(radius)) for _ in range(repeats)))
        out["worst_profile_ms"] = worst
        tracemalloc.start()
        ingest(spread(1.5))
        out["worst_profile_peak_mb"] = tracemalloc.get_traced_memory()[1] / 1e6
        tracemalloc.stop()
        done = SweepDone(robot_id="r1", boot_id=1, sweep_id=9, scanner="rear", first_seq=10**6,
                         last_seq=10**6 + MAX_SWEEP_SEQS - 1, profiles=MAX_SWEEP_SEQS, points=0, frames_dropped=0,
                         start_time_ns=1, duration_s=1.0, joint_start_rad=0.0, joint_end_rad=0.0)
        t0 = time.perf_counter()
        ingest(encode(done), keys.sweep_key(FLEET, "r1"))
        fuser.missing_profiles(now=time.monotonic() + 1e6)
        out["worst_sweep_done_ms"] = (time.perf_counter() - t0) * 1e3
    finally:
        engine.close()
    out["worst_vs_typical"] = out["worst_profile_ms"] / out["typical_profile_ms"]
    return out


def baseline_dict(sweeps: Sequence[SweepOf], voxel_m: float, max_points: int = 100_000) -> float:
    """Naive per-point Python ``dict`` accumulation (voxel key -> [sum x, y, z, count]); points/s."""
    from triscan.protocol import decode
    from triscan.protocol.geometry import transform_points

    msgs = [payload for _k, payload in encoded(sweeps) if _k.endswith("/profile")]
    grid: dict[tuple[int, int, int], list[float]] = {}
    n = 0
    t0 = time.perf_counter()
    for payload in msgs:
        p = decode(payload)
        assert isinstance(p, Profile)
        for x, y, z in transform_points(p.pose.to_matrix(), p.points).tolist():
            key = (math.floor(x / voxel_m), math.floor(y / voxel_m), math.floor(z / voxel_m))
            acc = grid.get(key)
            if acc is None:
                grid[key] = [x, y, z, 1.0]
            else:
                acc[0] += x
                acc[1] += y
                acc[2] += z
                acc[3] += 1.0
        n += p.n_points
        if n >= max_points:
            break
    return n / (time.perf_counter() - t0)


def baseline_open3d(sweeps: Sequence[SweepOf], voxel_m: float) -> tuple[float, int]:
    """Open3D ``voxel_down_sample`` of every point received (placed in ``map``): seconds per call, voxels."""
    import open3d as o3d

    from triscan.protocol.geometry import transform_points

    pts = np.concatenate([transform_points(p.pose.to_matrix(), p.points) for sw in sweeps for p in sw.profiles])
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        down = pcd.voxel_down_sample(voxel_m)
        best = min(best, time.perf_counter() - t0)
    return best, len(down.points)


def latency_schedule(sweeps: Sequence[SweepOf], rate_hz: float, seconds: float,
                     again: Again = rescan) -> list[tuple[float, str, bytes]]:
    """Every robot's Profiles (its sweep, then the sweep taken ``again`` and again) at ``rate_hz``
    each for ``seconds``, the robots spread over one period, with each sweep's SweepDone: (time
    from the start s, key, payload), in time order."""
    per_robot = max(1, int(rate_hz * seconds))
    n_sweep = len(sweeps[0].profiles)
    schedule: list[tuple[float, str, bytes]] = []
    for i, sw in enumerate(sweeps):
        offset = i / (rate_hz * len(sweeps))  # robots spread over one period
        rid = sw.robot.robot_id
        for k in range(math.ceil(per_robot / n_sweep)):
            taken = again(sw, k)
            for m, prof in enumerate(taken.profiles):
                j = k * n_sweep + m
                if j >= per_robot:
                    break
                schedule.append((offset + j / rate_hz, keys.profile_key(FLEET, rid), encode(prof)))
                if m == n_sweep - 1 and taken.done is not None:
                    schedule.append((offset + j / rate_hz + 1e-4, keys.sweep_key(FLEET, rid), encode(taken.done)))
    schedule.sort(key=lambda e: e[0])
    return schedule


def latency_run(sweeps: Sequence[SweepOf], rate_hz: float, seconds: float, view: bool = False,
                incremental: bool = True, schedule: list[tuple[float, str, bytes]] | None = None,
                ) -> dict[str, object]:
    """Profiles of every robot at ``rate_hz`` each, paced in real time, through an engine with its
    summary and align threads, as in the service; latencies from arrival to summary.

    With ``view``, the live view runs too, as ``triscan-fusion --view`` runs it (summaries handed to
    it, its thread logging to its relay on 127.0.0.1), and a viewer streams from the relay all along
    (the Rerun CLI saving what it gets into a temporary folder: the relay serves it as it serves a
    browser). ``incremental``: the service's default, regions whose evidence did not change keep
    their measurement (:mod:`triscan.fusion.incremental`); False: every summary is a full recompute.
    ``schedule``: the messages to send (:func:`latency_schedule`; by default of ``sweeps`` sent again).
    """
    from triscan.fusion.fuser import Fuser
    from triscan.fusion.service import FusionEngine
    from triscan.fusion.settings import FusionSettings

    if schedule is None:
        schedule = latency_schedule(sweeps, rate_hz, seconds)
    summary_ms: list[float] = []
    merge_ms: list[float] = []
    handover_ms: list[float] = []
    fuser = Fuser(FusionSettings(fleet=FLEET, incremental_summaries=incremental))
    live: Any = None
    viewer: Any = None
    if view:
        live, viewer = _start_view(fuser)

    def on_summary(obstacles: Any) -> None:
        if live is not None:
            live.update(obstacles)
        summary_ms.append(1e3 * fuser.summary_seconds)
        merge_ms.append(1e3 * fuser.merge_seconds)
        handover_ms.append(1e3 * fuser.handover_seconds)

    engine = FusionEngine(fuser, on_summary=on_summary)
    engine.wait_ready(60.0)  # the service runs before its robots do: its summary worker has started
    t0 = time.monotonic()
    late = 0.0
    try:
        for at, key, payload in schedule:
            delay = t0 + at - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                late = max(late, -delay)
            engine.submit(key, payload)
        engine.wait_idle(60.0)
        # the last summaries: every Profile applied is in one (a loaded machine may take seconds)
        give_up = time.monotonic() + 60.0
        while len(engine.latency.samples) < fuser.counters.profiles and time.monotonic() < give_up:
            time.sleep(0.05)
    finally:
        engine.close()
        frames = _stop_view(live, viewer)
    return {**frames, "p50_ms": engine.latency.percentile_ms(50), "p99_ms": engine.latency.percentile_ms(99),
            "max_ms": engine.latency.percentile_ms(100), "samples": len(engine.latency.samples),
            "profiles": fuser.counters.profiles, "summaries": len(summary_ms),
            "summary_p50_ms": float(np.median(summary_ms)) if summary_ms else math.nan,
            "summary_p99_ms": float(np.percentile(summary_ms, 99)) if summary_ms else math.nan,
            "merge_p50_ms": float(np.median(merge_ms)) if merge_ms else math.nan,
            "handover_p50_ms": float(np.median(handover_ms)) if handover_ms else math.nan,
            "voxels": len(fuser.fused()[0]), "alignments": fuser.counters.alignments,
            "regions_reused": fuser.summary_cache.total_hits if fuser.summary_cache is not None else 0,
            "regions_measured": fuser.summary_cache.total_misses if fuser.summary_cache is not None else 0,
            "feeder_late_ms": 1e3 * late, "fuser": fuser}


def _start_view(fuser: Any) -> tuple[Any, Any]:
    """A started live view on free 127.0.0.1 ports, and a viewer process streaming from its relay."""
    import os
    import subprocess

    import rerun_cli

    from triscan.fusion.liveview import LiveView, ViewSettings

    live = LiveView(fuser, ViewSettings(port=0), application_id="triscan bench").start()
    folder = tempfile.mkdtemp(prefix="triscan-bench-view-")
    env = dict(os.environ, HOME=folder, XDG_CONFIG_HOME=folder, XDG_DATA_HOME=folder, XDG_CACHE_HOME=folder)
    cli = Path(rerun_cli.__file__).parent / "rerun"
    viewer = subprocess.Popen([str(cli), "download", live.relay_url, "-o", folder],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, cwd=folder)
    return live, (viewer, folder)


def _stop_view(live: Any, viewer: Any) -> dict[str, object]:
    """Stop what :func:`_start_view` started; the view's frame counts and what the viewer received."""
    import shutil
    import signal

    if live is None:
        return {}
    live.close()
    proc, folder = viewer
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(20)
    except Exception:
        proc.kill()
        proc.wait()
    received = sum(f.stat().st_size for f in Path(folder).glob("*.rrd"))
    shutil.rmtree(folder, ignore_errors=True)
    return {"view_frames": live.frames_logged, "view_frames_dropped": live.frames_dropped,
            "view_draw_ms": 1e3 * live.draw_seconds / max(1, live.frames_logged),
            "view_draw_cpu_ms": 1e3 * live.draw_cpu_seconds / max(1, live.frames_logged),
            "view_errors": live.errors, "viewer_received_mb": received / 1e6}


def view_latency(scene: SyntheticScene, rng: np.random.Generator, scan: ScanSettings, robots: int, rate_hz: float,
                 seconds: float, pairs: int = 3) -> dict[str, object]:
    """p99 arrival → summary latency without and with the live view: ``pairs`` pairs of latency
    runs of the same Profiles on the same schedule (:func:`latency_run`), without then with, in
    turns, so the machine's drift falls on both; ``view_latency_ratio`` = the median p99 with / the
    median without (goal <= 1.1).

    The runs are whole, not the view toggled within one run: a run's p99 is its few worst
    summaries, those after an alignment, which come on the sweeps' fixed schedule; turns within a
    run put them all in one kind of turn (measured: p99 ×3.5 "with" a view that drew nothing).
    """
    sweeps = [sweep(scene, r, rng, scan) for r in fleet_robots(robots, rng)]
    off: list[float] = []
    on: list[float] = []
    last: dict[str, object] = {}
    for _ in range(pairs):
        off.append(float(latency_run(sweeps, rate_hz, seconds)["p99_ms"]))  # type: ignore[arg-type]
        last = latency_run(sweeps, rate_hz, seconds, view=True)
        on.append(float(last["p99_ms"]))  # type: ignore[arg-type]
    keys_out = ("view_frames", "view_frames_dropped", "view_errors", "viewer_received_mb", "view_draw_ms",
                "view_draw_cpu_ms")
    return {"view_latency_ratio": float(np.median(on) / np.median(off)), "latency_view_p99_ms": on,
            "latency_no_view_p99_ms": off, **{k: last[k] for k in keys_out}}


def summarise_cost(fuser: object) -> dict[str, float]:
    """What the obstacle module costs on a fuser's merged map: the floor fit and the segmentation, ms."""
    from triscan.fusion.floor import fit_floor
    from triscan.fusion.fuser import Fuser
    from triscan.fusion.obstacles import summarise

    assert isinstance(fuser, Fuser)
    c, n, m = fuser.fused()
    s = fuser.settings.obstacles

    def best(fn: Callable[[], object]) -> float:
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return 1e3 * min(times)

    floor = fit_floor(c, n, s.floor)
    clear = fuser.clearance()
    return {"voxels": float(len(c)), "clearance_cells": float(len(clear[0])),
            "merge_ms": best(lambda: _merge_again(fuser)),
            "floor_fit_ms": best(lambda: fit_floor(c, n, s.floor)),
            "segment_ms": best(lambda: summarise(c, m, n, fuser.robot_ids, s, floor=floor, clearance=clear)),
            "summarise_with_fit_ms": best(lambda: summarise(c, m, n, fuser.robot_ids, s, clearance=clear))}


def _merge_again(fuser: object) -> object:
    """Merge the robots' maps once more (as after a change), without the cache."""
    from triscan.fusion.fuser import Fuser, merge_voxels

    assert isinstance(fuser, Fuser)
    robots = [r for r in fuser.robots.values() if len(r.voxmap)]
    parts = [r.placed_voxels() for r in robots]
    return merge_voxels([p[0] for p in parts], [p[1] for p in parts], [r.index for r in robots], fuser.settings.voxel_m)


def _counts(text: str) -> tuple[int, ...]:
    """``8,32,100`` → (8, 32, 100): robot counts, each >= 1."""
    try:
        out = tuple(int(t) for t in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated robot counts e.g. 8,32,100, got {text!r}") from None
    if not out or min(out) < 1:
        raise argparse.ArgumentTypeError(f"expected robot counts >= 1, got {text!r}")
    return out


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``triscan-bench fusion``."""
    p = argparse.ArgumentParser(prog="triscan-bench fusion", description=plain_text(__doc__.split("\n\n")[0]))
    p.add_argument("--robots", type=int, default=100, help="robots in the ingest and memory runs (default 100)")
    p.add_argument("--profiles", type=int, default=60, help="profiles per sweep (default 60)")
    p.add_argument("--points", type=int, default=640, help="points per profile (default 640)")
    p.add_argument("--rounds", type=int, default=8,
                   help="ingest rounds: 1 fills the map, the rest re-scan it (memory; default 8)")
    p.add_argument("--latency-robots", type=_counts, default=(8, 32, 100),
                   help="robots in the latency runs, comma-separated (default 8,32,100); the first is also the "
                   "fleet of --view and of latency_p50_ms / latency_p99_ms")
    p.add_argument("--rate-hz", type=float, default=30.0, help="profiles/s per robot in the latency run (default 30)")
    p.add_argument("--latency-s", type=float, default=20.0, help="length of the latency run, s (default 20)")
    p.add_argument("--view", action="store_true",
                   help="also latency runs with the live view (the 'view' extra) against without, in turns: "
                   "view_latency_ratio, p99 with / without (goal <= 1.1)")
    p.add_argument("--view-pairs", type=int, default=3, help="with --view: pairs of runs without/with (default 3)")
    p.add_argument("--same-points", action="store_true",
                   help="re-scans send each robot's first sweep again, the same points (the benchmark before "
                   "2026-12-25; default: each re-scan a new sweep of the same surfaces, new points and noise, "
                   "as a camera gives them)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    examples(p, "triscan-bench fusion --json")
    args = p.parse_args(argv)
    import logging

    logging.basicConfig(level=logging.WARNING)
    rng = np.random.default_rng(args.seed)
    scene = arena_scene()
    scan = ScanSettings(profiles=args.profiles, points=args.points)
    robots = fleet_robots(args.robots, rng)
    sweeps = [sweep(scene, r, rng, scan) for r in robots]
    # re-scans from a generator of their own: the fleets drawn below stay those of the same seed
    again = rescan if args.same_points else resweep(scene, scan, np.random.default_rng(args.seed + 1_000_003))
    say = (lambda *a: None) if args.json else print
    say(f"fusion benchmark: {args.robots} robots x {args.profiles} profiles x <= {args.points} points, "
        f"{args.rounds} rounds; latency {', '.join(map(str, args.latency_robots))} robots x {args.rate_hz:g} "
        f"profiles/s for "
        f"{args.latency_s:g} s; re-scans {'send the same points again' if args.same_points else 'are new sweeps'}")

    ing = ingest_rounds(sweeps, args.rounds, again=again)
    peak_service = peak_rss_mb()  # the scene, its messages and the engine: before the baselines' own memory
    hits_only = ingest_rounds(sweeps, 1, carve=False)["rates"][0]  # type: ignore[index]
    with tempfile.TemporaryDirectory(prefix="triscan-bench-wal-") as tmp:
        with_wal = ingest_rounds(sweeps, 1, wal_dir=Path(tmp))["rates"][0]  # type: ignore[index]
        plain = ingest_rounds(sweeps, 1)["rates"][0]  # type: ignore[index]  # the same run, just before or after
    rates: list[float] = ing["rates"]  # type: ignore[assignment]
    voxel_m = 0.005
    dict_rate = baseline_dict(sweeps, voxel_m)
    o3d_s, o3d_voxels = baseline_open3d(sweeps, voxel_m)
    first_points = sum(pr.n_points for sw in sweeps for pr in sw.profiles)
    cost50 = summarise_cost(ing["fuser"])
    worst = worst_message_cost()

    by_robots: dict[int, dict[str, object]] = {}
    full_by_robots: dict[int, dict[str, object]] = {}
    for n in args.latency_robots:
        fleet = [sweep(scene, r, rng, scan) for r in fleet_robots(n, rng)]
        say(f"latency runs: {n} robots x {args.rate_hz:g} profiles/s for {args.latency_s:g} s, incremental "
            f"summaries, then full recomputes ...")
        schedule = latency_schedule(fleet, args.rate_hz, args.latency_s, again)  # the same messages for both
        by_robots[n] = latency_run(fleet, args.rate_hz, args.latency_s, schedule=schedule)
        full_by_robots[n] = latency_run(fleet, args.rate_hz, args.latency_s, incremental=False, schedule=schedule)
        del schedule
    first = args.latency_robots[0]
    lat = by_robots[first]
    cost8 = summarise_cost(lat["fuser"])
    viewed = view_latency(scene, rng, scan, first, args.rate_hz, args.latency_s,
                          args.view_pairs) if args.view else {}

    rss: list[float] = ing["rss_mb"]  # type: ignore[assignment]
    carving: list[float] = ing["carving_share"]  # type: ignore[assignment]
    result = {
        "rescans": "same points" if args.same_points else "new sweeps",
        "points_per_s": rates[0],
        "carving_share": carving[0],
        "carving_share_covered": float(np.median(carving[1:])) if len(carving) > 1 else carving[0],
        "baseline_no_carving_points_per_s": hits_only,
        "wal_points_per_s": with_wal, "no_wal_points_per_s": plain, "ratio_wal_vs_no_wal": with_wal / plain,
        "ratio_vs_no_carving": rates[0] / hits_only,
        "points_per_s_covered": float(np.median(rates[1:])) if len(rates) > 1 else rates[0],
        "baseline_dict_points_per_s": dict_rate,
        "ratio_vs_dict": rates[0] / dict_rate,
        "baseline_open3d_downsample_s": o3d_s,
        "baseline_open3d_points_per_s": first_points / o3d_s,
        "baseline_open3d_voxels": o3d_voxels,
        "latency_p50_ms": lat["p50_ms"], "latency_p99_ms": lat["p99_ms"], "latency_max_ms": lat["max_ms"],
        "latency_samples": lat["samples"], "latency_summaries": lat["summaries"],
        "latency_voxels": lat["voxels"], "latency_alignments": lat["alignments"],
        "summary_p50_ms": lat["summary_p50_ms"], "summary_p99_ms": lat["summary_p99_ms"],
        "feeder_late_ms": lat["feeder_late_ms"],
        "latency_robots": first,
        **{f"latency_{q}_ms_by_robots": {str(n): r[f"{q}_ms"] for n, r in by_robots.items()}
           for q in ("p50", "p99", "max")},
        **{f"summary_{q}_ms_by_robots": {str(n): r[f"summary_{q}_ms"] for n, r in by_robots.items()}
           for q in ("p50", "p99")},
        "summaries_by_robots": {str(n): r["summaries"] for n, r in by_robots.items()},
        **{f"full_latency_{q}_ms_by_robots": {str(n): r[f"{q}_ms"] for n, r in full_by_robots.items()}
           for q in ("p50", "p99")},
        "full_summary_p50_ms_by_robots": {str(n): r["summary_p50_ms"] for n, r in full_by_robots.items()},
        "regions_reused_fraction_by_robots": {
            str(n): r["regions_reused"] / max(1, r["regions_reused"] + r["regions_measured"])  # type: ignore[operator]
            for n, r in by_robots.items()},
        "voxels_by_robots": {str(n): r["voxels"] for n, r in by_robots.items()},
        "feeder_late_ms_by_robots": {str(n): r["feeder_late_ms"] for n, r in by_robots.items()},
        "profiles_by_robots": {str(n): r["profiles"] for n, r in by_robots.items()},
        "obstacles_cost_8_robots": cost8, "obstacles_cost_ingest_map": cost50,
        "worst_message": worst,
        "rss_mb_by_round": rss, "voxels_by_round": ing["voxels"], "map_mb_by_round": ing["map_mb"],
        "points_by_round": [first_points * (k + 1) for k in range(args.rounds)],
        "rss_growth_after_round_2_mb": rss[-1] - rss[1] if len(rss) > 2 else 0.0,
        "peak_rss_mb": peak_service,
        "peak_rss_mb_with_baselines": peak_rss_mb(),
        **viewed,
    }
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"ingest (one core, decode + check + place + voxel insert + ray carving), new map: "
          f"{rates[0] / 1e6:.2f} M points/s; covered map: {result['points_per_s_covered'] / 1e6:.2f} M points/s; "
          f"carving {100 * carving[0]:.0f} % of it")
    print(f"  baseline hits only (no carving): {hits_only / 1e6:.2f} M points/s -> with carving "
          f"{rates[0] / hits_only:.2f}x of it")
    print(f"  with the write-ahead log (--state): {with_wal / 1e6:.2f} M points/s vs {plain / 1e6:.2f} without, "
          f"in the same run: x{with_wal / plain:.2f}")
    print(f"largest admitted messages: a 4,096-point Profile {worst['worst_profile_ms']:.1f} ms "
          f"(x{worst['worst_vs_typical']:.1f} a 640-point one, {worst['typical_profile_ms']:.1f} ms), peak "
          f"{worst['worst_profile_peak_mb']:.1f} MB traced; a 10,000-seq SweepDone "
          f"{worst['worst_sweep_done_ms']:.1f} ms (goal <= 50 ms and 32 MB each)")
    print(f"  baseline per-point Python dict: {dict_rate / 1e6:.3f} M points/s  -> engine {rates[0] / dict_rate:.1f}x")
    print(f"  baseline Open3D voxel_down_sample of all {first_points:,} points: {1e3 * o3d_s:.0f} ms per call "
          f"({first_points / o3d_s / 1e6:.2f} M points/s, redone at every summary)")
    goals = {8: 200.0, 32: 200.0, 100: 500.0}
    for n, r in by_robots.items():
        goal = f" (goal < {goals[n]:.0f} ms)" if n in goals else ""
        print(f"latency arrival -> summary, {n} robots x {args.rate_hz:g}/s: p50 {r['p50_ms']:.0f} ms, "
              f"p99 {r['p99_ms']:.0f} ms{goal}, max {r['max_ms']:.0f} ms ({r['samples']} profiles, "
              f"{r['summaries']} summaries, {r['voxels']:,} voxels, {r['alignments']} alignments; the feeder "
              f"fell up to {r['feeder_late_ms']:.0f} ms behind its schedule)")
        print(f"  summary cost in that run: p50 {r['summary_p50_ms']:.0f} ms, p99 {r['summary_p99_ms']:.0f} ms; "
              f"regions reused {result['regions_reused_fraction_by_robots'][str(n)]:.0%}")
        fr = full_by_robots[n]
        print(f"  baseline, every summary a full recompute, the same Profiles: p50 {fr['p50_ms']:.0f} ms, "
              f"p99 {fr['p99_ms']:.0f} ms (incremental x{r['p99_ms'] / fr['p99_ms']:.2f} of it); summary cost "  # type: ignore[operator]
              f"p50 {fr['summary_p50_ms']:.0f} ms")
    if viewed:
        with_view: list[float] = viewed["latency_view_p99_ms"]  # type: ignore[assignment]
        without: list[float] = viewed["latency_no_view_p99_ms"]  # type: ignore[assignment]
        print(f"  with the live view (a viewer streaming from its relay), the same Profiles in turns: p99 "
              f"{', '.join(f'{v:.0f}' for v in with_view)} ms vs {', '.join(f'{v:.0f}' for v in without)} ms "
              f"without: x{viewed['view_latency_ratio']:.2f} (goal <= 1.1); {viewed['view_frames']} frames drawn "
              f"({viewed['view_draw_ms']:.0f} ms each, {viewed['view_draw_cpu_ms']:.0f} ms of CPU in the view's "
              f"thread), {viewed['view_frames_dropped']} replaced by newer ones; the viewer got "
              f"{viewed['viewer_received_mb']:.0f} MB")
    for name, cost in (("8-robot map", cost8), (f"{args.robots}-robot map", cost50)):
        print(f"  obstacles module on the {name} ({cost['voxels']:,.0f} voxels): "
              f"floor fit {cost['floor_fit_ms']:.0f} ms, segmentation {cost['segment_ms']:.0f} ms "
              f"(summarise with its own fit "
              f"{cost['summarise_with_fit_ms']:.0f} ms); merge of the robots' maps {cost['merge_ms']:.0f} ms")
    print("memory over the rounds (round 1 fills the map, later rounds re-scan it):")
    for k in range(args.rounds):
        print(f"  round {k + 1}: {result['points_by_round'][k]:>10,} points  {ing['voxels'][k]:>8,} voxels  "  # type: ignore[index]
              f"map {ing['map_mb'][k]:6.1f} MB  RSS {rss[k]:7.1f} MB")  # type: ignore[index]
    print(f"peak RSS through the ingest and memory runs {result['peak_rss_mb']:.0f} MB "
          f"(with the synthetic scene and its "
          f"encoded messages); {result['peak_rss_mb_with_baselines']:.0f} MB after the baselines and the latency run")
    return 0


if __name__ == "__main__":
    sys.exit(main())
