"""The in-process fleet scan: Profiles as the agent builds them (wire round trip, reported poses off
by the drawn odometry error, points on the true surfaces), the scanner origins, and what the light
showed (faces facing a robot lit, faces turned away not)."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from triscan.agent.heads import make_heads, ray_origins
from triscan.agent.kinematics import RobotBody, base2map
from triscan.agent.optics import ScannerGeometry
from triscan.agent.stripe import StripeConfig, split_segments
from triscan.agent.sweep import SweepPlan
from triscan.fusion.crossing import CrossingSettings
from triscan.protocol import Profile, SweepDone, decode, encode
from triscan.sim_scenes.scene import ObjectSpec, RobotSpec, Scene
from triscan.sim_scenes.world import World
from triscan.tools import fleetscan
from triscan.tools.arena_gen import generate_scene
from triscan.tools.fleetscan import (
    FleetScan,
    deciding_observed,
    observed_surfaces,
    scan_scene,
    surface_classes,
)
from triscan.tools.truth import PIT_LIT_BELOW_M, cloud_distance_m, expected_obstacles, infeasible_height_m

COARSE = SweepPlan.parse("-30:30:3")


@pytest.fixture(scope="module")
def generated() -> FleetScan:
    return scan_scene(generate_scene(2, robots=2), seed=5, sweep=COARSE)


def robot(rid: str, x: float, y: float, yaw_deg: float) -> RobotSpec:
    return RobotSpec(rid, x, y, yaw_deg, "rear", ("rear",))


@pytest.fixture(scope="module")
def handmade() -> FleetScan:
    """A box seen from +x (r1) and -x (r3), a pit and a ramp each from +x, a cylinder from +x."""
    objects = (
        ObjectSpec("box", 0.05, 0.3, 0.0, (0.06, 0.10, 0.05), 0.6, "A"),
        ObjectSpec("hole", 0.10, -0.3, 0.0, (0.06, 0.15, 0.04), 0.0, "H"),
        ObjectSpec("ramp", 0.05, -0.8, 0.0, (0.20, 0.12, 0.03), 0.6, "R"),
        ObjectSpec("cylinder", 0.05, 0.8, 0.0, (0.08, 0.08, 0.06), 0.6, "C"),
    )
    robots = (robot("r1", 0.35, 0.3, 0.0), robot("r2", 0.35, -0.3, 0.0), robot("r3", -0.25, 0.3, 180.0),
              robot("r4", 0.35, -0.8, 0.0), robot("r5", 0.35, 0.8, 0.0))
    return scan_scene(Scene("handmade", 60.0, 0.5, robots, objects), seed=1, sweep=COARSE)


def test_profiles_round_trip_the_wire_and_sweeps_are_complete(generated: FleetScan) -> None:
    n = len(COARSE.angles_rad())
    ids = [r.id for r in generated.scene.robots]
    assert len(generated.profiles) == n * len(ids) and generated.pairs == n * len(ids)
    assert [s.robot_id for s in generated.sweeps] == ids
    for rid, done in zip(ids, generated.sweeps, strict=True):
        mine = [p for p in generated.profiles if p.robot_id == rid]
        assert [p.seq for p in mine] == list(range(n)) and {p.sweep_id for p in mine} == {1}
        assert len({p.boot_id for p in mine}) == 1 and done.boot_id == mine[0].boot_id
        assert (done.first_seq, done.last_seq, done.profiles) == (0, n - 1, n)
        assert done.points == sum(p.n_points for p in mine) > 0
        assert done.joint_start_rad == pytest.approx(math.radians(-30)) and done.joint_end_rad == pytest.approx(
            math.radians(30))
        assert all(b.capture_time_ns > a.capture_time_ns for a, b in itertools.pairwise(mine))
        assert isinstance(decode(encode(done)), SweepDone)
    for p in generated.profiles[:: max(1, n // 4)]:
        back = decode(encode(p))
        assert isinstance(back, Profile)
        for f in dataclasses.fields(Profile):
            a, b = getattr(p, f.name), getattr(back, f.name)
            if isinstance(a, np.ndarray):
                assert np.array_equal(a, b), f.name
            else:
                assert a == b, f.name
        assert p.scanner == "rear" and p.calibration_id == "nominal"
        assert p.joint_rad == pytest.approx(round(p.joint_rad / math.radians(0.1)) * math.radians(0.1), abs=1e-12)


def test_poses_are_off_by_the_drawn_error_with_its_covariance(generated: FleetScan) -> None:
    sigma, sigma_yaw = 0.004, math.radians(0.4)
    errors = []
    for p in generated.profiles:
        r = generated.scene.robot(p.robot_id)
        ex, ey, eyaw = generated.odometry_error[p.robot_id]
        assert p.pose.x_m == pytest.approx(r.x_m + ex, abs=1e-12)
        assert p.pose.y_m == pytest.approx(r.y_m + ey, abs=1e-12)
        assert math.remainder(p.pose.yaw_rad - r.yaw_rad - eyaw, 2 * math.pi) == pytest.approx(0.0, abs=1e-12)
        assert np.allclose(np.diag(p.pose_covariance), [sigma**2, sigma**2, 0, sigma_yaw**2, 0, 0])
        assert generated.reported_poses[p.robot_id] == pytest.approx((p.pose.x_m, p.pose.y_m, p.pose.yaw_rad))
        errors.append((ex, ey, eyaw))
    e = np.array(sorted(set(errors)))
    assert len(e) == len(generated.scene.robots)  # drawn once per robot
    assert (np.abs(e[:, :2]) < 5 * sigma).all() and (np.abs(e[:, :2]) > 0).all()
    # another seed, another error; the same seed, the same profiles
    a = scan_scene(generated.scene, seed=5, sweep=SweepPlan.parse("0:0:0"), robots=["r1"])
    b = scan_scene(generated.scene, seed=6, sweep=SweepPlan.parse("0:0:0"), robots=["r1"])
    assert a.odometry_error["r1"] == generated.odometry_error["r1"] != b.odometry_error["r1"]
    assert np.array_equal(a.profiles[0].points, scan_scene(generated.scene, seed=5, sweep=SweepPlan.parse("0:0:0"),
                                                           robots=["r1"]).profiles[0].points)


def test_points_lie_on_the_true_surfaces(generated: FleetScan) -> None:
    pts = []
    for p in generated.profiles:
        T = base2map(*generated.true_poses[p.robot_id])
        pts.append(p.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3])
    d = cloud_distance_m(generated.scene, np.concatenate(pts))
    assert len(d) > 1000
    assert np.median(d) < 0.001 and np.percentile(d, 95) < 0.003
    # the lit truth lies on them exactly
    lit = generated.lit_points()
    assert len(lit) > len(d) / 2
    assert np.percentile(cloud_distance_m(generated.scene, lit.points_map), 99) < 1e-4


def test_profiles_carry_the_agents_ray_origins(generated: FleetScan) -> None:
    scan = scan_scene(generated.scene, sweep=SweepPlan.parse("12:12:0"), robots=["r1"])
    (p,) = scan.profiles
    head = make_heads(("rear",), {"rear": fleetscan._NoCamera()}, {"rear": ScannerGeometry.default("rear")},
                      None)["rear"]
    assert (p.camera_origin_m, p.laser_origin_m) == ray_origins(head, p.joint_rad, RobotBody())
    assert p.camera_origin_m[2] == pytest.approx(0.03, abs=0.02)


def test_the_raycast_scan_reports_what_it_lit(generated: FleetScan) -> None:
    fast = fleetscan.raycast_scene(generated.scene, seed=3)
    assert {p.robot_id for p in fast.profiles} == {p.robot_id for p in generated.profiles}
    assert [m.robot_id for m in fast.messages if isinstance(m, SweepDone)] == [r.id for r in generated.scene.robots]
    lit = fast.lit_points()
    assert len(lit) > 100 and set(lit.label) <= set(World(generated.scene).labels)
    assert np.percentile(cloud_distance_m(generated.scene, lit.points_map), 99) < 1e-4


def test_what_decides_a_pit_and_a_wall_too_high_to_climb() -> None:
    """A pit's far wall lit 20 mm deep with both rims decides it; a face lit above the highest climb decides alone."""
    objects = (ObjectSpec("hole", 0.10, -0.3, 0.0, (0.10, 0.20, 0.06), 0.0, "H"),
               ObjectSpec("box", -0.05, 0.3, 0.0, (0.05, 0.30, 0.25), 0.6, "W"))
    scan = scan_scene(Scene("decide", 60.0, 0.5, (robot("r2", 0.28, -0.3, 0.0), robot("r1", 0.30, 0.3, 0.0)),
                            objects), seed=1, sweep=COARSE)
    true = {t.name: t for t in expected_obstacles(scan.scene)}
    lit = scan.lit_points()
    assert lit.points_map[lit.label == "H", 2].min() < -2 * PIT_LIT_BELOW_M
    assert {"rim+x", "rim-x", "wall-x"} <= observed_surfaces(scan, true["H"], extractable_only=True)
    assert deciding_observed(scan, true["H"], extractable_only=True)
    w = true["W"]
    assert w.face_above_m == pytest.approx(infeasible_height_m(CrossingSettings()))
    seen = observed_surfaces(scan, w, extractable_only=True)
    assert "top" not in seen and "face above" in seen  # 250 mm: no camera sees its top
    assert lit.points_map[lit.label == "W", 2].max() > w.face_above_m
    assert deciding_observed(scan, w, extractable_only=True)


def test_surface_classes_of_the_world(handmade: FleetScan) -> None:
    world = World(handmade.scene)
    classes = surface_classes(world)
    by = {label: set(classes[world.object_index == k]) for k, label in enumerate(world.labels)}
    assert by["floor"] == {"floor"}
    assert by["A"] == {"top", "bottom", "+x", "-x", "+y", "-y"}
    assert by["H"] == {"bottom", "wall+x", "wall-x", "wall+y", "wall-y"}
    assert by["R"] == {"top", "bottom", "+x", "+y", "-y"}  # a wedge: its slope is its top
    assert by["C"] == {"top", "bottom", "side"}
    assert by["robot:r1"] == {"top", "bottom", "+x", "-x", "+y", "-y"}


def test_lit_faces_facing_a_robot_and_not_those_turned_away(handmade: FleetScan) -> None:
    true = {t.name: t for t in expected_obstacles(handmade.scene) if t.kind != "gateway"}
    a = true["A"]
    east, west = observed_surfaces(handmade, a, robots=["r1"]), observed_surfaces(handmade, a, robots=["r3"])
    assert "+x" in east and "-x" not in east and "top" not in east  # 50 mm high: above a 30 mm camera
    assert "-x" in west and "+x" not in west
    # its 60 mm depth is bounded only when both faces were seen (and its height at a face's top edge)
    assert not deciding_observed(handmade, a, robots=["r1"]) and not deciding_observed(handmade, a, robots=["r3"])
    assert deciding_observed(handmade, a)
    pit = observed_surfaces(handmade, true["H"])
    assert {"rim+x", "rim-x"} <= pit and "wall+x" not in pit  # the near wall is never seen
    # its side walls were lit only in their top 5 mm, where a pit looks like floor to any scanner
    lit_h = handmade.lit_points()
    on_h = lit_h.label == "H"
    assert on_h.sum() >= 3 and lit_h.points_map[on_h, 2].min() > -PIT_LIT_BELOW_M
    assert not pit & {"wall+y", "wall-y", "wall-x", "bottom"}
    assert not deciding_observed(handmade, true["H"])
    ramp = observed_surfaces(handmade, true["R"])
    assert "+x" in ramp and "top" not in ramp  # its slope faces away from r4
    assert not deciding_observed(handmade, true["R"])  # its low end is out of sight
    cyl = observed_surfaces(handmade, true["C"])
    assert "side+x" in cyl and "side-x" not in cyl and "opposite sides" not in cyl
    # nothing of an object another robot's view did not reach
    assert observed_surfaces(handmade, a, robots=["r2"]) == set()
    lit = handmade.lit["r1"]
    assert len(lit) > 0 and set(np.unique(lit.label)) <= {"A", "floor", "robot:r3", "C", "H", "robot:r5", "robot:r2"}
    assert np.allclose(np.linalg.norm(lit.normals_map, axis=1), 1.0)


def test_segment_columns_chain_as_the_extractor_does() -> None:
    cfg = StripeConfig()
    rows = np.full(40, np.nan)
    rows[2:12] = 100.0 + 0.5 * np.arange(10)  # 10 columns of one line
    rows[12:19] = 150.0  # 7 columns after a jump: a short piece (a post's top)
    rows[25:35] = 60.0
    rows[29] = np.nan  # a one-column gap inside a segment does not split it
    seen = np.ones(40, dtype=bool)
    seen[33:35] = False  # too dim: not part of what the extractor chains
    got = fleetscan.segment_columns(rows, seen, cfg)
    assert np.all(got[2:12] == 10) and np.all(got[12:19] == 7)
    assert np.all(got[[25, 26, 27, 28, 30, 31, 32]] == 7) and got[29] == 0 and np.all(got[33:] == 0)
    assert np.all(got[:2] == 0) and np.all(got[19:25] == 0)
    # and the extractor itself keeps the long piece, drops the short one
    labels = split_segments(rows, cfg.max_jump_px, cfg.max_gap_px, cfg.min_segment_px)
    assert np.all(labels[2:12] >= 0) and np.all(labels[12:19] == -1)


def test_extractable_points_are_bright_inside_the_image_and_on_long_segments(generated: FleetScan) -> None:
    lit = generated.lit_points()
    ok = lit.extractable()
    assert 0 < ok.sum() < len(lit)
    assert np.all(lit.segment_px[ok] >= StripeConfig().min_segment_px)
    assert np.all(lit.amplitude_dn[ok] >= fleetscan.VISIBLE_CONTRAST * lit.threshold_dn[ok])
    assert fleetscan.raycast_scene(generated.scene, seed=3).lit_points().extractable().all()
