"""Checkpoints of a Fuser's state: ``state.json`` plus one generation of per-robot ``.npz`` maps.

Layout of a state directory (version :data:`STATE_VERSION`)::

    state.json                     generation, voxel size, counters; per robot: its map file,
                                   correction (4x4), settled, seen (boot, seq), profiles, points,
                                   sweeps, last pose and its (3, 3) covariance
    robot-<id>-<generation>.npz    that robot's voxel map (VoxelMap.to_npz)
    robot-<id>-<generation>-clear.npz   its free-space evidence (ClearanceGrid.to_npz; optional:
                                   a checkpoint older than the evidence map has none)

Each checkpoint writes its own generation of map files and then replaces ``state.json``, which
names them, atomically (fsync + rename); the previous generation is removed afterwards. A crash at
any point leaves a consistent checkpoint: the old one or the new one.

This module knows the files; :meth:`triscan.fusion.fuser.Fuser.checkpoint` and
:meth:`~triscan.fusion.fuser.Fuser.restore` take the copies under the Fuser's lock and turn them
back into robot tracks.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from triscan.fusion.align import Correction
from triscan.fusion.carving import CarveSettings, ClearanceGrid
from triscan.fusion.resend import SeqTracker
from triscan.fusion.voxelmap import CheckpointError, VoxelMap
from triscan.protocol import Pose
from triscan.protocol.atomic import atomic_write

log = logging.getLogger(__name__)

#: layout version of ``state.json``: 3 adds the ranges waiting for a resend check and the
#: service's reject counters; a version-2 folder is read as version 3 with neither (migrated on
#: its next checkpoint), anything else is refused naming the file
STATE_VERSION = 3
READABLE_VERSIONS = (2, 3)


@dataclass
class SavedRobot:
    """What a checkpoint keeps of one robot (the lasting part of a :class:`~triscan.fusion.fuser.RobotTrack`).

    Attributes
    ----------
    robot_id : str
        The robot.
    index : int
        Its index in the fused map (``Fuser.robot_ids`` order).
    voxmap : VoxelMap
        Its own map, in the frame its odometry gives.
    correction : numpy.ndarray, (4, 4)
        ``odom_map2map``.
    settled : bool
        Whether its last alignment was accepted.
    seqs : SeqTracker
        The (boot, seq) pairs seen.
    profiles, points, sweeps : int
        Profiles and points accepted, sweeps ended.
    last_pose : Pose or None
        Its last reported pose.
    last_pose_cov : numpy.ndarray, (3, 3), or None
        Covariance of x (m), y (m), yaw (rad) it last reported.
    clearance : ClearanceGrid or None
        Its free-space evidence (None in checkpoints written before the evidence map).
    sweep_ids : SeqTracker or None
        The (boot, sweep) pairs seen (None in older checkpoints).
    stops : list of (float, float, float) or None
        The poses it stood at, odometry x m, y m, yaw rad (None or empty in older checkpoints).
    first_pose_cov : numpy.ndarray, (3, 3), or None
        Covariance its first Profile reported (None in older checkpoints).
    last_alignment : Correction or None
        Its last alignment's result (its transform is ``correction``); None before one, and in
        older checkpoints (then a restored robot counts as not aligned by matching until the
        next alignment: the wider registration margin).
    """

    robot_id: str
    index: int
    voxmap: VoxelMap
    correction: npt.NDArray[np.float64]
    settled: bool
    seqs: SeqTracker
    profiles: int
    points: int
    sweeps: int
    last_pose: Pose | None
    last_pose_cov: npt.NDArray[np.float64] | None
    clearance: ClearanceGrid | None = None
    sweep_ids: SeqTracker | None = None
    stops: list[tuple[float, float, float]] | None = None
    first_pose_cov: npt.NDArray[np.float64] | None = None
    last_alignment: Correction | None = None


@dataclass
class SavedState:
    """A Fuser's state as a checkpoint holds it: robots in index order, counters by name."""

    generation: int
    voxel_m: float
    robots: list[SavedRobot] = field(default_factory=list)
    counters: dict[str, int] = field(default_factory=dict)
    #: ranges of sequence numbers still to be checked for missing Profiles (``ResendBook.to_json``)
    resend: list[list[Any]] = field(default_factory=list)
    #: the service's rejects by field (decode, key, limit, roster) up to the checkpoint
    rejects: dict[str, int] = field(default_factory=dict)


def write_checkpoint(state_dir: Path, state: SavedState) -> Path:
    """Write ``state`` to ``state_dir`` (created if needed), atomically; returns ``state.json``'s path.

    The caller serialises checkpoints of one directory (two writers would remove each other's
    generation).
    """
    state_dir = Path(state_dir)
    state_dir.mkdir(parents=True, exist_ok=True)
    gen = state.generation
    meta: dict[str, Any] = {"version": STATE_VERSION, "generation": gen, "voxel_m": state.voxel_m, "robots": []}
    for r in state.robots:
        meta["robots"].append({
            "id": r.robot_id, "index": r.index, "file": f"robot-{r.robot_id}-{gen:06d}.npz",
            "correction": r.correction.tolist(), "settled": r.settled, "seqs": r.seqs.to_json(),
            "sweep_ids": (r.sweep_ids or SeqTracker()).to_json(),
            "profiles": r.profiles, "points": r.points, "sweeps": r.sweeps,
            "last_pose": None if r.last_pose is None else list(r.last_pose.as_tuple()),
            "last_pose_cov": None if r.last_pose_cov is None else r.last_pose_cov.ravel().tolist(),
            "clearance_file": None if r.clearance is None else f"robot-{r.robot_id}-{gen:06d}-clear.npz",
            "stops": [list(p) for p in (r.stops or [])],
            "first_pose_cov": None if r.first_pose_cov is None else r.first_pose_cov.ravel().tolist(),
            "last_alignment": _alignment_json(r.last_alignment),
        })
    meta["counters"] = dict(state.counters)
    meta["resend"] = list(state.resend)
    meta["rejects"] = dict(state.rejects)
    for r, entry in zip(state.robots, meta["robots"], strict=True):
        r.voxmap.to_npz(state_dir / entry["file"])
        if r.clearance is not None:
            r.clearance.to_npz(state_dir / entry["clearance_file"])
    with atomic_write(state_dir / "state.json") as f:
        f.write(json.dumps(meta).encode("utf-8"))
    keep = {e["file"] for e in meta["robots"]} | {e["clearance_file"] for e in meta["robots"]}
    for old in state_dir.glob("robot-*.npz"):
        if old.name not in keep:
            old.unlink(missing_ok=True)
    log.debug("checkpoint %d: %d robots to %s", gen, len(state.robots), state_dir)
    return state_dir / "state.json"


def _cov(value: Any) -> npt.NDArray[np.float64] | None:
    """A (3, 3) covariance from a checkpoint's flat list, or None."""
    return None if value is None else np.asarray(value, dtype=np.float64).reshape(3, 3)


def _alignment_json(c: Correction | None) -> dict[str, Any] | None:
    """A :class:`Correction` for ``state.json``, without its transform (the robot's ``correction``)."""
    if c is None:
        return None
    return {"rmse_m": c.rmse_m, "fitness": c.fitness, "converged": c.converged, "iterations": c.iterations,
            "correspondences": c.correspondences, "reason": c.reason}


def _alignment(value: Any, correction: Any) -> Correction | None:
    """The :class:`Correction` a checkpoint kept, or None (ValueError/KeyError/TypeError if damaged)."""
    if value is None:
        return None
    return Correction(np.asarray(correction, dtype=np.float64).reshape(4, 4), float(value["rmse_m"]),
                      float(value["fitness"]), bool(value["converged"]), int(value["iterations"]),
                      int(value["correspondences"]), str(value["reason"]))


def _stops(rows: Any) -> list[tuple[float, float, float]]:
    """A robot's stops from ``state.json``: finite (x_m, y_m, yaw_rad) triples, or ValueError."""
    out = []
    for p in rows:
        if not isinstance(p, list) or len(p) != 3 or not all(math.isfinite(float(v)) for v in p):
            raise ValueError(f"stops: expected [x_m, y_m, yaw_rad] finite numbers, got {p!r}")
        out.append((float(p[0]), float(p[1]), float(p[2])))
    return out


def read_checkpoint(state_dir: Path, voxel_m: float, carve: CarveSettings | None = None) -> SavedState:
    """The state a checkpoint in ``state_dir`` holds, for a map of ``voxel_m`` (m) voxels.

    Raises
    ------
    CheckpointError
        Naming the file, when ``state.json`` or a map file is missing, damaged, of another
        layout version or voxel size.
    """
    path = Path(state_dir) / "state.json"
    try:
        meta = json.loads(path.read_text())
        if not isinstance(meta, dict):
            raise ValueError(f"expected a JSON object, got {type(meta).__name__}")
        if int(meta.get("version", 0)) not in READABLE_VERSIONS:
            raise CheckpointError(path, f"expected layout version {' or '.join(map(str, READABLE_VERSIONS))}, got "
                                        f"{meta.get('version')!r} (a state folder of another triscan version)")
        if abs(float(meta["voxel_m"]) - voxel_m) > 1e-12:
            raise CheckpointError(path, f"voxel size {meta['voxel_m']} m differs from the settings' {voxel_m} m")
        state = SavedState(int(meta.get("generation", 0)), float(meta["voxel_m"]))
        for r in sorted(meta["robots"], key=lambda r: r["index"]):
            pose = r.get("last_pose")
            cov = r.get("last_pose_cov")  # absent from checkpoints older than the fleet alignment
            clear = r.get("clearance_file")  # absent from checkpoints older than the evidence map
            state.robots.append(SavedRobot(
                str(r["id"]), int(r["index"]), VoxelMap.from_npz(Path(state_dir) / str(r["file"])),
                np.asarray(r["correction"], dtype=np.float64).reshape(4, 4), bool(r["settled"]),
                SeqTracker.from_json(r["seqs"]), int(r["profiles"]), int(r["points"]), int(r["sweeps"]),
                None if pose is None else Pose(*map(float, pose)),
                _cov(cov),
                None if clear is None else ClearanceGrid.from_npz(Path(state_dir) / str(clear), carve),
                SeqTracker.from_json(r["sweep_ids"]) if "sweep_ids" in r else None,
                _stops(r.get("stops", [])),  # absent from checkpoints older than robots that drive
                _cov(r.get("first_pose_cov")),  # absent from checkpoints older than the drift margin
                _alignment(r.get("last_alignment"), r["correction"])))  # absent before the aligned margin
        state.counters = {str(k): int(v) for k, v in meta.get("counters", {}).items()}
        state.resend = [list(r) for r in meta.get("resend", [])]
        state.rejects = {str(k): int(v) for k, v in meta.get("rejects", {}).items()}
    except CheckpointError:
        raise
    except FileNotFoundError as exc:
        raise CheckpointError(exc.filename or path, "no such file") from None
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise CheckpointError(path, f"unreadable ({type(exc).__name__}: {exc})") from None
    return state
