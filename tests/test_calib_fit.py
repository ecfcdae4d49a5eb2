"""Calibration maths on synthetic data from agent.optics: recovery, robustness and refusals."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from triscan.agent.calib_common import CalibrationError
from triscan.agent.calib_intrinsics import (
    CharucoSpec,
    IntrinsicsFit,
    board_object_points,
    board_plane_cam,
    fit_intrinsics,
    inside_polygon,
)
from triscan.agent.calib_joint import JointFitSettings, SweepSample, cam2base_corrected, fit_joint, wall_plane_base
from triscan.agent.calib_laser import (
    PlaneFitSettings,
    TargetView,
    fit_laser_plane,
    fit_plane_ransac,
    fit_two_distance,
    plane_to_baseline_tilt,
    stripe_image_offset,
    stripe_on_target,
)
from triscan.agent.kinematics import RobotBody, cam2base, invert_transform
from triscan.agent.optics import CameraModel, LaserPlane, ScannerGeometry, triangulate

NOISE_PX = 0.2


def perturbed(mount: str, d_mm: float = 1.2, tilt_deg: float = -0.4) -> ScannerGeometry:
    nom = ScannerGeometry.default(mount)
    return replace(nom, baseline_m=nom.baseline_m + d_mm * 1e-3, tilt_rad=nom.tilt_rad + math.radians(tilt_deg))


def target_stripes(geom: ScannerGeometry, distances_m: list[float], rng: np.random.Generator,
                   noise_px: float = NOISE_PX, plane: LaserPlane | None = None) -> list[np.ndarray]:
    plane = geom.laser_plane_cam() if plane is None else plane
    out = []
    for D in distances_m:
        uv = stripe_on_target(geom.camera, plane, LaserPlane(np.array([0.0, 0.0, 1.0]), D))
        uv[:, 1] += rng.normal(0.0, noise_px, len(uv))
        out.append(uv)
    return out


# --- helpers ---------------------------------------------------------------------------------------


def test_stripe_on_target_lies_on_both_planes() -> None:
    geom = ScannerGeometry.default("rear")
    target = LaserPlane(np.array([0.1, 0.0, 1.0]), 0.3)
    uv = stripe_on_target(geom.camera, geom.laser_plane_cam(), target)
    assert len(uv) > 500
    P = triangulate(geom.camera, geom.laser_plane_cam(), uv)
    np.testing.assert_allclose(target.signed_distance(P), 0.0, atol=1e-9)


def test_stripe_on_target_with_distortion() -> None:
    cam = CameraModel(CameraModel.from_sensor().K, np.array([-0.2, 0.05, 0.001, 0.0, 0.0]), 640, 480)
    geom = replace(ScannerGeometry.default("front"), camera=cam)
    target = LaserPlane(np.array([0.0, 0.0, 1.0]), 0.25)
    uv = stripe_on_target(cam, geom.laser_plane_cam(), target)
    P = triangulate(cam, geom.laser_plane_cam(), uv)
    np.testing.assert_allclose(P[:, 2], 0.25, atol=1e-6)


@pytest.mark.parametrize("mount", ["front", "rear"])
def test_plane_to_baseline_tilt_of_default_geometries(mount: str) -> None:
    g = ScannerGeometry.default(mount)
    y, tilt, roll = plane_to_baseline_tilt(g.laser_plane_cam())
    assert y == pytest.approx(g.laser_offset_m, abs=1e-12)
    assert tilt == pytest.approx(g.tilt_rad, abs=1e-12)
    assert roll == pytest.approx(0.0, abs=1e-12)
    # The flipped normal describes the same plane.
    flipped = LaserPlane(-g.laser_plane_cam().normal, -g.laser_plane_cam().offset_m)
    assert plane_to_baseline_tilt(flipped) == pytest.approx((y, tilt, roll))


def test_plane_to_baseline_tilt_rejects_a_plane_containing_y() -> None:
    with pytest.raises(ValueError, match="expected a normal with a y component"):
        plane_to_baseline_tilt(LaserPlane(np.array([1.0, 0.0, 0.0]), 0.1))


def test_cam2base_corrected_matches_kinematics_without_offsets() -> None:
    g = ScannerGeometry.default("rear")
    for q in (-0.4, 0.0, 0.3):
        np.testing.assert_allclose(cam2base_corrected(g, q), cam2base(g, q), atol=1e-12)
    # A hinge offset leaves the camera where it is at zero angle and moves it elsewhere.
    np.testing.assert_allclose(cam2base_corrected(g, 0.0, 0.0, (0.003, -0.002)), cam2base(g, 0.0), atol=1e-12)
    assert not np.allclose(cam2base_corrected(g, 0.3, 0.0, (0.003, -0.002)), cam2base(g, 0.3), atol=1e-4)
    with pytest.raises(ValueError, match=r"expected \(dx, dz\)"):
        cam2base_corrected(g, 0.0, 0.0, (0.0, 0.0, 0.0))


# --- two-distance (paper) ----------------------------------------------------------------------------


@pytest.mark.parametrize("mount", ["front", "rear"])
def test_two_distance_recovers_baseline_and_tilt(mount: str) -> None:
    true = perturbed(mount)
    rng = np.random.default_rng(7)
    Ds = [0.100, 0.400]
    uvs = target_stripes(true, Ds, rng)
    f = true.camera.focal_m
    assert f is not None
    D = np.concatenate([np.full(len(uv), d) for d, uv in zip(Ds, uvs, strict=True)])
    u = np.concatenate([stripe_image_offset(true.camera, uv) * f for uv in uvs])
    fit = fit_two_distance(D, u, f)
    assert abs(fit.baseline_m - true.baseline_m) < 0.5e-3
    assert abs(math.degrees(fit.tilt_rad - true.tilt_rad)) < 0.1
    assert math.copysign(1.0, fit.laser_offset_m) == math.copysign(1.0, true.laser_offset_m)
    # The uncertainties are honest: the errors are within 5 sigma.
    assert abs(fit.baseline_m - true.baseline_m) < 5 * fit.baseline_std_m
    assert abs(fit.tilt_rad - true.tilt_rad) < 5 * fit.tilt_std_rad
    # The fitted plane reproduces equation (4)'s parameters.
    y, tilt, _ = plane_to_baseline_tilt(fit.plane_cam())
    assert y == pytest.approx(fit.laser_offset_m) and tilt == pytest.approx(fit.tilt_rad)


@settings(max_examples=40, deadline=None)
@given(
    d_mm=st.floats(20.0, 80.0), tilt_deg=st.floats(-20.0, 20.0),
    near_mm=st.floats(90.0, 150.0), far_mm=st.floats(350.0, 600.0),
)
def test_two_distance_is_exact_on_noise_free_eq4(d_mm: float, tilt_deg: float, near_mm: float, far_mm: float) -> None:
    f, d, t = 2.56e-3, d_mm * 1e-3, math.radians(tilt_deg)
    D = np.array([near_mm, far_mm]) * 1e-3
    u = f * d / D - f * math.tan(t)  # equation (4) solved for u
    fit = fit_two_distance(D, u, f)
    assert fit.baseline_m == pytest.approx(d, rel=1e-9)
    assert fit.tilt_rad == pytest.approx(t, abs=1e-9)
    assert math.isnan(fit.baseline_std_m)  # two samples leave no residual to estimate it from


def test_two_distance_refuses_close_targets() -> None:
    f = 2.56e-3
    D = np.array([0.10, 0.15])
    with pytest.raises(CalibrationError, match="move the far target farther") as info:
        fit_two_distance(D, f * 0.04 / D, f)
    assert info.value.step == "laser"


def test_two_distance_refuses_a_single_distance() -> None:
    with pytest.raises(CalibrationError, match="two distances"):
        fit_two_distance(np.full(5, 0.2), np.zeros(5), 2.56e-3)


def test_two_distance_validates_shapes() -> None:
    with pytest.raises(ValueError, match="expected equal shapes"):
        fit_two_distance(np.ones(3), np.ones(4), 1.0)


# --- general plane fit -------------------------------------------------------------------------------


@pytest.mark.parametrize("mount", ["front", "rear"])
def test_plane_fit_recovers_the_laser_plane(mount: str) -> None:
    true = perturbed(mount, 1.2, -0.4)
    rng = np.random.default_rng(3)
    Ds = [0.10, 0.15, 0.20, 0.30, 0.40]
    fit = fit_laser_plane(true.camera, [TargetView.facing(d, uv) for d, uv in
                                        zip(Ds, target_stripes(true, Ds, rng), strict=True)])
    assert abs(fit.baseline_m - true.baseline_m) < 0.5e-3
    assert abs(math.degrees(fit.tilt_rad - true.tilt_rad)) < 0.1
    assert abs(math.degrees(fit.roll_rad)) < 0.1
    assert fit.rms_m < 0.3e-3
    assert fit.inlier_fraction > 0.95
    assert abs(fit.baseline_m - true.baseline_m) < 5 * fit.baseline_std_m + 1e-5


def test_plane_fit_recovers_roll_and_ignores_outliers() -> None:
    true = perturbed("rear")
    roll = math.radians(1.5)
    n = true.laser_plane_cam().normal
    n_rolled = np.array([math.sin(roll), math.cos(roll) * n[1], math.cos(roll) * n[2]])
    plane = LaserPlane(n_rolled, n_rolled[1] * true.laser_offset_m)
    rng = np.random.default_rng(11)
    Ds = [0.12, 0.2, 0.3, 0.4]
    uvs = target_stripes(true, Ds, rng, plane=plane)
    for uv in uvs:  # 15 % of the columns see a reflection 30 px away
        bad = rng.random(len(uv)) < 0.15
        uv[bad, 1] += 30.0
    fit = fit_laser_plane(true.camera, [TargetView.facing(d, uv) for d, uv in zip(Ds, uvs, strict=True)])
    assert math.degrees(fit.roll_rad) == pytest.approx(1.5, abs=0.1)
    assert abs(fit.baseline_m - true.baseline_m) < 0.5e-3
    assert abs(math.degrees(fit.tilt_rad - true.tilt_rad)) < 0.1
    assert 0.8 < fit.inlier_fraction < 0.9


def test_plane_fit_refuses_two_distances() -> None:
    true = perturbed("rear")
    uvs = target_stripes(true, [0.1, 0.4], np.random.default_rng(0))
    with pytest.raises(CalibrationError, match=r"need >= 3 target distances spanning >= 150 mm"):
        fit_laser_plane(true.camera, [TargetView.facing(d, uv) for d, uv in zip([0.1, 0.4], uvs, strict=True)])


def test_plane_fit_refuses_a_small_spread() -> None:
    true = perturbed("rear")
    Ds = [0.20, 0.25, 0.30]
    uvs = target_stripes(true, Ds, np.random.default_rng(0))
    with pytest.raises(CalibrationError, match="move the far target farther"):
        fit_laser_plane(true.camera, [TargetView.facing(d, uv) for d, uv in zip(Ds, uvs, strict=True)])


def test_plane_fit_refuses_a_large_residual() -> None:
    true = perturbed("rear")
    Ds = [0.1, 0.2, 0.3, 0.4]
    uvs = target_stripes(true, Ds, np.random.default_rng(0), noise_px=2.0)
    with pytest.raises(CalibrationError, match=r"residual RMS|lie within"):
        fit_laser_plane(true.camera, [TargetView.facing(d, uv) for d, uv in zip(Ds, uvs, strict=True)],
                        PlaneFitSettings(ransac_threshold_m=5e-3))


def test_plane_fit_refuses_when_targets_disagree() -> None:
    """A wrong target distance puts its points off the plane: too few inliers, refused."""
    true = perturbed("rear")
    Ds = [0.1, 0.2, 0.3, 0.4]
    uvs = target_stripes(true, Ds, np.random.default_rng(0))
    wrong = [0.1, 0.23, 0.27, 0.4]
    with pytest.raises(CalibrationError, match="check that the target is flat and its distances are right"):
        fit_laser_plane(true.camera, [TargetView.facing(d, uv) for d, uv in zip(wrong, uvs, strict=True)],
                        PlaneFitSettings(min_inlier_fraction=0.9))


def test_fit_plane_ransac_basic() -> None:
    rng = np.random.default_rng(5)
    xy = rng.uniform(-1, 1, (300, 2))
    P = np.column_stack([xy[:, 0], 0.5 + 0.1 * xy[:, 1], xy[:, 1]])
    P[:30] += rng.normal(0, 0.5, (30, 3))
    plane, inl = fit_plane_ransac(P, 0.01)
    assert inl[30:].all() and inl[:30].mean() < 0.2
    n = np.array([0.0, 1.0, -0.1]) / math.hypot(1.0, 0.1)
    np.testing.assert_allclose(plane.normal, n, atol=1e-3)
    with pytest.raises(ValueError, match=r"expected shape \(N, 3\)"):
        fit_plane_ransac(np.zeros(4), 0.01)


# --- joint -------------------------------------------------------------------------------------------


def sweep(geom: ScannerGeometry, body: RobotBody, walls_m: list[float], e_rad: float,
          hinge_m: tuple[float, float], rng: np.random.Generator, step_deg: float = 2.0) -> list[SweepSample]:
    samples = []
    for w in walls_m:
        wall = wall_plane_base(w, geom, body)
        for qd in np.arange(-29.0, 29.1, step_deg):
            q = math.radians(qd)
            T = cam2base_corrected(geom, q, e_rad, hinge_m, body)
            uv = stripe_on_target(geom.camera, geom.laser_plane_cam(), wall.transformed(invert_transform(T)))
            P = np.zeros((0, 3))
            if len(uv):
                uv[:, 1] += rng.normal(0.0, NOISE_PX, len(uv))
                P = triangulate(geom.camera, geom.laser_plane_cam(), uv)
                P = P[P[:, 2] < 0.6]  # the beam above the wall top or beyond the floor is not on the wall
            samples.append(SweepSample(q, P, wall))
    return samples


def test_joint_fit_recovers_the_offset() -> None:
    g, body = ScannerGeometry.default("rear"), RobotBody()
    e = math.radians(0.7)
    fit = fit_joint(sweep(g, body, [0.25], e, (0.0, 0.0), np.random.default_rng(1)), g, body)
    assert abs(math.degrees(fit.joint_offset_rad - e)) < 0.2
    assert abs(fit.joint_offset_rad - e) < 5 * fit.joint_offset_std_rad + 1e-4
    assert fit.rms_m < fit.rms_before_m
    np.testing.assert_array_equal(fit.hinge_offset_m, [0.0, 0.0])


def test_joint_fit_with_hinge_from_two_walls() -> None:
    g, body = ScannerGeometry.default("rear"), RobotBody()
    e, h = math.radians(-0.5), (0.002, -0.0015)
    fit = fit_joint(sweep(g, body, [0.15, 0.35], e, h, np.random.default_rng(2)), g, body,
                    JointFitSettings(fit_hinge=True))
    assert abs(math.degrees(fit.joint_offset_rad - e)) < 0.2
    np.testing.assert_allclose(fit.hinge_offset_m, h, atol=0.5e-3)


def test_joint_fit_refuses_hinge_with_one_wall() -> None:
    g = ScannerGeometry.default("rear")
    samples = sweep(g, RobotBody(), [0.25], 0.0, (0.0, 0.0), np.random.default_rng(0), step_deg=4.0)
    with pytest.raises(CalibrationError, match="wall at >= 2 distances"):
        fit_joint(samples, g, settings=JointFitSettings(fit_hinge=True))


def test_joint_fit_refuses_a_short_sweep() -> None:
    g = ScannerGeometry.default("rear")
    samples = sweep(g, RobotBody(), [0.25], 0.0, (0.0, 0.0), np.random.default_rng(0), step_deg=4.0)
    short = [s for s in samples if abs(s.joint_rad) < math.radians(5)]
    with pytest.raises(CalibrationError, match="sweep >= 5 angles over >= 15 deg") as info:
        fit_joint(short, g)
    assert info.value.step == "joint"


def test_joint_fit_refuses_the_front_scanner() -> None:
    with pytest.raises(ValueError, match="expected the rear scanner"):
        fit_joint([], ScannerGeometry.default("front"))


# --- intrinsics refusals (the real views are tested in test_calib_cli) ----------------------------------


def test_intrinsics_refuses_views_without_a_board() -> None:
    blank = np.full((120, 160), 128, np.uint8)
    noise = np.random.default_rng(0).integers(0, 255, (120, 160), dtype=np.uint8)
    with pytest.raises(CalibrationError, match=r"board found in 0 of 2 views.*INNER corners"):
        fit_intrinsics([("blank", blank), ("noise", noise)], (11, 6), 0.013)


K_TRUE = np.array([[600.0, 0, 322.0], [0, 600.0, 238.0], [0, 0, 1]])


def rendered_views(board: np.ndarray, n: int = 8, seed: int = 4) -> list[tuple[str, np.ndarray]]:
    """A board texture (1 texel = 1 mm) seen through K_TRUE from random poses, 640 x 480."""
    K = K_TRUE
    h, w = board.shape
    views = []
    rng = np.random.default_rng(seed)
    for i in range(n):
        rvec = rng.uniform(-0.35, 0.35, 3)
        tvec = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 0.55])
        # The board texture spans w x h texels of 1 mm; its centre at the board frame's origin.
        corners = np.array([[-w / 2, -h / 2, 0], [w / 2, -h / 2, 0], [w / 2, h / 2, 0], [-w / 2, h / 2, 0]]) * 1e-3
        img_c, _ = cv2.projectPoints(corners, rvec, tvec, K, None)
        src = np.array([[0, 0], [w, 0], [w, h], [0, h]], dtype=np.float32)
        H = cv2.getPerspectiveTransform(src, img_c.reshape(4, 2).astype(np.float32))
        img = cv2.warpPerspective(board, H, (640, 480), flags=cv2.INTER_AREA, borderValue=200)
        views.append((f"v{i}", cv2.GaussianBlur(img, (3, 3), 0.6)))
    return views


def check_recovered(fit: object) -> None:
    assert isinstance(fit, IntrinsicsFit)
    assert fit.rms_px < 0.5
    assert fit.camera.fx == pytest.approx(600.0, rel=0.02)
    assert fit.camera.fy == pytest.approx(600.0, rel=0.02)
    assert fit.camera.cx == pytest.approx(322.0, abs=8.0)
    assert fit.camera.cy == pytest.approx(238.0, abs=8.0)
    assert len(fit.views_used) >= 6


def test_intrinsics_on_rendered_chessboards_recovers_the_camera() -> None:
    """Boards rendered through a known camera (cv2.projectPoints + warp): fx, fy, cx, cy come back."""
    cols, rows, sq = 9, 6, 40
    board = np.full(((rows + 3) * sq, (cols + 3) * sq), 255, np.uint8)
    for r in range(rows + 1):
        for c in range(cols + 1):
            if (r + c) % 2 == 0:
                board[(r + 1) * sq:(r + 2) * sq, (c + 1) * sq:(c + 2) * sq] = 0
    check_recovered(fit_intrinsics(rendered_views(board), (cols, rows), sq * 1e-3))


def test_intrinsics_on_rendered_charuco_boards_recovers_the_camera() -> None:
    spec = CharucoSpec((7, 5), 0.040, 0.030, "DICT_5X5_100")
    board = spec.board().generateImage((7 * 40 + 40, 5 * 40 + 40), marginSize=20)
    fit = fit_intrinsics(rendered_views(board, seed=8), spec)
    check_recovered(fit)


def test_charuco_spec_validates() -> None:
    with pytest.raises(ValueError, match="expected an OpenCV ArUco dictionary"):
        CharucoSpec((7, 5), 0.04, 0.03, "DICT_NOPE")
    with pytest.raises(ValueError, match="marker_m: expected < square_m"):
        CharucoSpec((7, 5), 0.04, 0.05)


def test_board_plane_from_its_pose() -> None:
    cam = CameraModel(K_TRUE, np.array([-0.1, 0.02, 0.0, 0.0, 0.0]), 640, 480)
    rvec, tvec = np.array([0.3, -0.2, 0.1]), np.array([-0.05, -0.03, 0.35])
    obj = board_object_points((11, 6), 0.013)
    img, _ = cv2.projectPoints(obj, rvec, tvec, cam.K, cam.dist)
    plane, rms = board_plane_cam(cam, img.reshape(-1, 2), (11, 6), 0.013)
    R = cv2.Rodrigues(rvec)[0]
    n = R[:, 2] if R[:, 2] @ tvec > 0 else -R[:, 2]
    np.testing.assert_allclose(plane.normal, n, atol=1e-6)
    assert plane.offset_m == pytest.approx(float(n @ tvec), abs=1e-7)
    assert rms < 1e-3
    with pytest.raises(ValueError, match="expected 66 corners"):
        board_plane_cam(cam, img.reshape(-1, 2)[:10], (11, 6), 0.013)


def test_inside_polygon() -> None:
    square = np.array([[10, 10], [20, 10], [20, 20], [10, 20], [15, 15]])  # an interior point too
    uv = np.array([[15.0, 15.0], [5.0, 15.0], [19.9, 10.1], [25.0, 25.0]])
    np.testing.assert_array_equal(inside_polygon(uv, square), [True, False, True, False])
