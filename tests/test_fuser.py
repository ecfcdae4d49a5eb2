"""The fusion core without Zenoh: per-robot corrections, duplicates, bounded memory, checkpoints, settings."""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from triscan.fusion.export import read_ply
from triscan.fusion.fuser import Fuser, merge_voxels
from triscan.fusion.resend import SeqTracker
from triscan.fusion.settings import FusionSettings
from triscan.fusion.voxelmap import CheckpointError, pack_keys
from triscan.protocol import Pose
from triscan.tools.bench_fusion import Box, ScanSettings, SweepOf, SyntheticRobot, SyntheticScene, sweep

SCENE = SyntheticScene((Box(0.35, 0.05, 0.08, 0.12, 0.08, 0.3), Box(0.45, -0.15, 0.10, 0.06, 0.12, -0.5),
                        Box(0.22, -0.06, 0.07, 0.07, 0.06, 0.9), Box(0.55, 0.10, 0.12, 0.05, 0.10, 0.1)))
#: robot "b" is off by 15 mm / 1.5 deg and sees a little less than "a"
ERROR = (0.012, -0.009, math.radians(1.5))
#: "a" knows where it is (it reports 0.3 mm / 0.03 deg), "b" does not (10 mm / 1 deg)
SURE, UNSURE = (0.0003, 0.0003, math.radians(0.03)), (0.01, 0.01, math.radians(1.0))


def _sweeps(error: tuple[float, float, float] = ERROR, seed: int = 3, error_a: tuple[float, float, float] = (0, 0, 0),
            sigma_a: tuple[float, float, float] | None = SURE,
            sigma_b: tuple[float, float, float] | None = UNSURE) -> list[SweepOf]:
    rng = np.random.default_rng(seed)
    a = SyntheticRobot("a", 0.0, 0.0, 0.0, odom_error=error_a, boot_id=1, odom_sigma=sigma_a)
    b = SyntheticRobot("b", 0.03, 0.10, -0.2, odom_error=error, boot_id=2, odom_sigma=sigma_b)
    return [sweep(SCENE, a, rng), sweep(SCENE, b, rng, ScanSettings(half_fov_rad=math.radians(22)))]


def _true_correction(robot: SyntheticRobot) -> np.ndarray:
    """The ``odom_map2map`` that undoes the robot's odometry error."""
    return Pose(robot.x_m, robot.y_m, 0.0, robot.yaw_rad).to_matrix() @ np.linalg.inv(robot.reported_pose.to_matrix())


def _close_to(got: np.ndarray, expected: np.ndarray, tol_m: float, tol_rad: float) -> bool:
    dyaw = math.atan2(got[1, 0], got[0, 0]) - math.atan2(expected[1, 0], expected[0, 0])
    return bool(np.allclose(got[:2, 3], expected[:2, 3], atol=tol_m)) and abs(dyaw) < tol_rad


@pytest.fixture(scope="module")
def sweeps() -> list[SweepOf]:
    return _sweeps()


def _fuse(sweeps: list[SweepOf], **settings: Any) -> Fuser:
    f = Fuser(FusionSettings(**settings))
    for sw in sweeps:
        for p in sw.profiles:
            assert f.ingest(p)
        assert sw.done is not None
        f.end_sweep(sw.done)
    f.realign()
    return f


def _rms_mm(f: Fuser, raised_only: bool = False) -> float:
    c = f.fused()[0]
    if raised_only:
        c = c[c[:, 2] > 0.01]
    return 1e3 * float(np.sqrt(np.mean(SCENE.distance(c) ** 2)))


def test_alignment_lowers_the_rms_distance_to_the_true_surfaces(sweeps: list[SweepOf]) -> None:
    off, on = _fuse(sweeps, align=False), _fuse(sweeps)
    assert on.robots["a"].settled and on.robots["b"].settled
    # raised surfaces: 15 mm / 1.5 deg of odometry error shows; the correction removes it
    assert _rms_mm(off, True) > 3.0
    assert _rms_mm(on, True) < 0.5 * _rms_mm(off, True)
    assert _rms_mm(on) < _rms_mm(off)
    # each robot is held by the covariance it reported: a, sure of itself, stays; b's correction
    # is the inverse of its odometry error
    b = next(sw.robot for sw in sweeps if sw.robot.robot_id == "b")
    assert _close_to(on.robots["b"].correction, _true_correction(b), 0.002, math.radians(0.1))
    assert _close_to(on.robots["a"].correction, np.eye(4), 0.0005, math.radians(0.03))


def test_result_does_not_depend_on_arrival_order(sweeps: list[SweepOf]) -> None:
    forward, backward = _fuse(sweeps), _fuse(sweeps[::-1])
    for rid in ("a", "b"):
        assert np.allclose(forward.robots[rid].correction, backward.robots[rid].correction, atol=1e-9)


def test_equally_unsure_robots_meet_at_the_consensus_of_their_odometries() -> None:
    # a and b err by opposite amounts and say they are equally unsure: no robot is the anchor,
    # the consensus of the two is the truth, and both are corrected (an anchored fit would
    # have left a's whole error in the map and doubled b's correction)
    half = (0.006, -0.004, math.radians(0.6))
    sws = _sweeps(error=tuple(-e for e in half), error_a=half, sigma_a=UNSURE)  # type: ignore[arg-type]
    off, on = _fuse(sws, align=False), _fuse(sws)
    a, b = (sw.robot for sw in sws)
    assert on.robots["a"].settled and on.robots["b"].settled
    for r in (a, b):
        assert _close_to(on.robots[r.robot_id].correction, _true_correction(r), 0.003, math.radians(0.2))
    assert _rms_mm(on, True) < 0.5 * _rms_mm(off, True)


def test_robots_without_a_covariance_get_the_settings_prior() -> None:
    # a firmware that reports a zero covariance: both get align_prior_*; a far tighter prior
    # on both (they "know" their poses) leaves the odometry nearly as it is
    sws = _sweeps(sigma_a=None, sigma_b=None)
    loose = _fuse(sws)
    tight = _fuse(sws, align_prior_xy_m=1e-5, align_prior_yaw_rad=1e-6)
    assert np.abs(loose.robots["b"].correction[:2, 3]).max() > 0.003
    assert all(np.abs(r.correction[:2, 3]).max() < 2e-4 for r in tight.robots.values())


def test_implausible_correction_is_refused() -> None:
    # 55 mm off but only 20 mm allowed: the fit may find it, the gate refuses it
    f = _fuse(_sweeps((0.045, -0.03, math.radians(1.0))), align_max_shift_m=0.020)
    b = f.robots["b"]
    assert not b.settled
    assert b.last_alignment is not None and "implausible" in b.last_alignment.reason
    assert np.array_equal(b.correction, np.eye(4))


def test_only_floor_is_degenerate_and_keeps_odometry() -> None:
    flat = SyntheticScene(())
    rng = np.random.default_rng(5)
    sws = [sweep(flat, SyntheticRobot("a", 0, 0, 0), rng),
           sweep(flat, SyntheticRobot("b", 0.05, 0.0, 0.0, ERROR, boot_id=2), rng)]
    f = _fuse(sws)
    assert all(np.array_equal(r.correction, np.eye(4)) for r in f.robots.values())
    assert len(f.fused()[0]) > 1000


def test_duplicates_are_dropped_and_rescans_grow_counts_not_voxels(sweeps: list[SweepOf]) -> None:
    f = Fuser(FusionSettings(align=False))
    for p in sweeps[0].profiles:
        f.ingest(p)
    voxels, nbytes, points = len(f.fused()[0]), f.memory_bytes(), f.counters.points
    for p in sweeps[0].profiles[:10]:
        assert not f.ingest(p)
    assert f.counters.duplicates == 10 and f.counters.points == points
    # the robot keeps scanning the same surfaces (new sequence numbers): points grow, voxels barely
    rng = np.random.default_rng(9)
    for k in range(1, 5):
        again = sweep(SCENE, sweeps[0].robot, rng, first_seq=1000 * k)
        for p in again.profiles:
            assert f.ingest(p)
    assert f.counters.points > 4.5 * points
    assert len(f.fused()[0]) < 1.3 * voxels
    assert f.memory_bytes() < 1.4 * nbytes


def test_unplaceable_profiles_are_rejected(sweeps: list[SweepOf]) -> None:
    f = Fuser(FusionSettings(max_robots=1))
    assert f.ingest(sweeps[0].profiles[0])
    assert not f.ingest(sweeps[1].profiles[0])  # a second robot beyond max_robots
    far = replace(sweeps[0].profiles[1], pose=Pose(1e4, 0.0, 0.0, 0.0, 0.0, 0.0))
    assert not f.ingest(far)  # beyond the map's key range
    assert f.counters.rejected == 2 and f.counters.profiles == 1


def test_seq_tracker_handles_reordering_and_stays_bounded() -> None:
    t = SeqTracker(max_stragglers=8)
    assert [t.seen(1, s) for s in (0, 2, 1, 2, 0)] == [False, False, False, True, True]
    assert t.upto[1] == 3 and not t.extra[1]
    assert not t.seen(2, 0)  # another boot has its own numbers
    for s in range(100, 120):  # a gap: at most 8 stragglers kept
        t.seen(1, s)
    assert len(t.extra[1]) <= 8
    assert t.seen(1, 50)  # older than the window: treated as seen
    restored = SeqTracker.from_json(t.to_json())
    assert restored.upto == t.upto and restored.extra == t.extra


def test_checkpoint_roundtrip_keeps_voxels_corrections_and_seqs(sweeps: list[SweepOf], tmp_path: Path) -> None:
    f = _fuse(sweeps)
    f.checkpoint(tmp_path)
    f.checkpoint(tmp_path)  # a second generation replaces the first
    assert len(list(tmp_path.glob("robot-*-[0-9][0-9][0-9][0-9][0-9][0-9].npz"))) == 2  # one map per robot
    assert len(list(tmp_path.glob("robot-*-clear.npz"))) == 2  # and its free-space cells
    g = Fuser.restore(tmp_path, FusionSettings())
    c1, n1, m1 = f.fused()
    c2, n2, m2 = g.fused()
    assert np.allclose(c1, c2) and np.array_equal(n1, n2) and np.array_equal(m1, m2)
    (k1, v1), (k2, v2) = f.clearance(), g.clearance()
    assert len(k1) > 0 and np.array_equal(k1, k2) and all(np.array_equal(v1[k], v2[k]) for k in v1)
    assert np.array_equal(g.robots["b"].correction, f.robots["b"].correction)
    assert not g.ingest(sweeps[1].profiles[3])
    assert g.counters.duplicates == 1
    assert g.robot_positions()[1] == ["a", "b"]
    # robots aligned by matching stay so after a restart (their registration margin is the smaller one)
    assert f.aligned_ids() and g.aligned_ids() == f.aligned_ids()
    # and only those matched closely: 3 x their matched points' RMS within the 5 mm margin
    from triscan.fusion.obstacles import DRIFT_SIGMAS

    tol = f.settings.obstacles.raised.aligned_registration_m / DRIFT_SIGMAS
    for rid in f.aligned_ids():
        a = f.robots[rid].last_alignment
        assert a is not None and a.rmse_m <= tol
        f.robots[rid].last_alignment = dataclasses.replace(a, rmse_m=tol * 1.01)
        assert rid not in f.aligned_ids()
        f.robots[rid].last_alignment = a
    for rid, r in f.robots.items():
        a, b = r.last_alignment, g.robots[rid].last_alignment
        assert (a is None) == (b is None)
        if a is not None and b is not None:
            assert (b.converged, b.correspondences, b.reason) == (a.converged, a.correspondences, a.reason)
            assert b.rmse_m == a.rmse_m and np.array_equal(b.transform, r.correction)


def test_restore_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match=r"state\.json"):
        Fuser.restore(tmp_path)
    (tmp_path / "state.json").write_text("[1, 2]")
    with pytest.raises(CheckpointError, match=r"state\.json.*JSON object"):
        Fuser.restore(tmp_path)
    (tmp_path / "state.json").write_text('{"version": 1, "voxel_m": 0.005, "robots": []}')
    with pytest.raises(CheckpointError, match="layout version 2 or 3, got 1"):
        Fuser.restore(tmp_path)


def test_settings_from_toml(tmp_path: Path) -> None:
    cfg = tmp_path / "fusion.toml"
    cfg.write_text('[fusion]\nfleet = "lab"\nvoxel_m = 0.01\nalign = false\n[obstacles]\nraised_min_m = 0.02\n'
                   "[crossing]\n")
    s = FusionSettings.from_toml(cfg)
    assert (s.fleet, s.voxel_m, s.align, s.obstacles.raised_min_m, s.obstacles.voxel_m) == ("lab", 0.01, False,
                                                                                           0.02, 0.01)
    assert FusionSettings.from_toml(cfg, fleet="x").fleet == "x"
    cfg.write_text("[fusion]\nvoxel = 1\n")
    with pytest.raises(ValueError, match=r"fusion.toml: unknown key\(s\) in \[fusion\]: \['voxel'\]"):
        FusionSettings.from_toml(cfg)
    cfg.write_text("[fuse]\n")
    with pytest.raises(ValueError, match="unknown table"):
        FusionSettings.from_toml(cfg)


def test_merge_voxels_weights_centroids_by_count() -> None:
    # the first set is robot 0's, the second robot 1's (what were the bit masks 1 and 2)
    c, n, m = merge_voxels([np.array([[0.001, 0.001, 0.001]]), np.array([[0.004, 0.001, 0.001], [0.02, 0, 0]])],
                           [np.array([1], np.uint32), np.array([3, 1], np.uint32)], [0, 1], 0.005)
    assert len(c) == 2
    assert np.allclose(c[0], [0.00325, 0.001, 0.001]) and n[0] == 4 and m.of(0).tolist() == [0, 1]  # mask 3
    assert n[1] == 1 and m.of(1).tolist() == [1]  # mask 2


def test_missing_profiles_of_a_finished_sweep_are_asked_for_then_counted_lost(sweeps: list[SweepOf]) -> None:
    f = Fuser(FusionSettings(align=False, resend_after_s=1.0, resend_attempts=2))
    sw = sweeps[0]
    lost = {5, 6, 20}
    for p in sw.profiles:
        if p.seq not in lost:
            f.ingest(p)
    assert sw.done is not None
    f.end_sweep(sw.done)
    t0 = time.monotonic()
    assert f.missing_profiles(t0 + 0.5) == []  # its last profiles may still be on the way
    rid, boot = sw.robot.robot_id, sw.robot.boot_id
    assert f.missing_profiles(t0 + 1.1) == [(rid, boot, [5, 6, 20])]
    assert f.missing_profiles(t0 + 1.5) == []  # not asked again before another resend_after_s
    f.ingest(next(p for p in sw.profiles if p.seq == 5))  # one comes back
    assert f.missing_profiles(t0 + 2.1) == [(rid, boot, [6, 20])]
    assert f.counters.profiles_missed == 3 and f.counters.resend_requests == 2
    assert f.missing_profiles(t0 + 3.1) == [] and f.counters.profiles_lost == 2  # after 2 requests: lost
    assert f.missing_profiles(t0 + 10.0) == []  # and forgotten


def test_a_complete_sweep_is_not_asked_for(sweeps: list[SweepOf]) -> None:
    f = _fuse(sweeps, align=False)
    assert f.missing_profiles(time.monotonic() + 100.0) == []
    assert f.counters.profiles_missed == f.counters.resend_requests == 0


def test_a_jump_in_sequence_numbers_is_asked_for_too(sweeps: list[SweepOf]) -> None:
    # a service restarted from an older checkpoint sees the robot's next Profile skip ahead
    f = Fuser(FusionSettings(align=False, resend_after_s=1.0))
    profiles = sweeps[0].profiles
    for p in profiles[:5]:
        f.ingest(p)
    f.ingest(profiles[9])
    t0 = time.monotonic()
    rid, boot = sweeps[0].robot.robot_id, sweeps[0].robot.boot_id
    assert f.missing_profiles(t0 + 1.1) == [(rid, boot, [5, 6, 7, 8])]
    for p in profiles[5:9]:  # the robot resent them
        f.ingest(p)
    assert f.missing_profiles(t0 + 10.0) == [] and f.counters.profiles_lost == 0


def test_130_robots_each_show_up_in_observed_by_and_the_ply(tmp_path: Path) -> None:
    # more robots than a 64-bit mask holds: five around one box (three of them beyond index 64),
    # the rest alone, some of them before a box of their own
    ring = (2, 65, 127, 128, 129)
    robots, boxes, owner = [], [Box(0.0, 0.0, 0.08, 0.08, 0.06)], [tuple(f"r{i:03d}" for i in ring)]
    slots = iter((0.5 * (k % 13) - 3.0, 1.0 + 0.5 * (k // 13)) for k in range(130))
    for i in range(130):
        rid = f"r{i:03d}"
        if i in ring:
            a = 2 * math.pi * ring.index(i) / len(ring)
            robots.append(SyntheticRobot(rid, 0.25 * math.cos(a), 0.25 * math.sin(a),
                                         math.remainder(a + math.pi, 2 * math.pi), boot_id=i + 1))
            continue
        x, y = next(slots)
        robots.append(SyntheticRobot(rid, x, y, 0.0, boot_id=i + 1))
        if i % 9 == 0 or i in (63, 64, 126):
            boxes.append(Box(x + 0.25, y, 0.08, 0.08, 0.06))
            owner.append((rid,))
    scene = SyntheticScene(tuple(boxes))
    scan = ScanSettings(profiles=12, points=200, near_m=0.15, far_m=0.32, half_fov_rad=math.radians(12),
                        density_per_m2=60_000)
    rng = np.random.default_rng(11)
    f = Fuser(FusionSettings(align=False))
    for r in robots:
        for p in sweep(scene, r, rng, scan).profiles:
            assert f.ingest(p)
    assert f.robot_ids == [r.robot_id for r in robots] and f.counters.rejected == 0

    obstacles = [o for o in f.obstacles() if o.kind != "gateway"]
    for box, seen in zip(boxes, owner, strict=True):
        at = [o for o in obstacles if math.hypot(o.x_m - box.x_m, o.y_m - box.y_m) < 0.05]
        assert [o.observed_by for o in at] == [seen], (box, at)

    # each vertex's robot is the lowest index of the robots whose own map holds that voxel
    lowest: dict[int, int] = {}
    for tr in f.robots.values():
        for key in pack_keys(np.floor(tr.placed_voxels()[0] / f.settings.voxel_m).astype(np.int64)).tolist():
            lowest[key] = min(lowest.get(key, tr.index), tr.index)
    c = f.fused()[0]
    expected = [lowest[k] for k in pack_keys(np.floor(c / f.settings.voxel_m).astype(np.int64)).tolist()]
    ply = read_ply(f.export(tmp_path)["ply"])
    assert ply.robot_ids == f.robot_ids
    assert ply.robot_index is not None and ply.robot_index.tolist() == expected
    assert {127, 128, 129} <= set(expected)
