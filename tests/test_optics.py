"""Optics: camera model, laser plane, triangulation and the paper's equations."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from triscan.agent.kinematics import RobotBody, base2map, cam2base, invert_transform
from triscan.agent.optics import (
    CameraModel,
    LaserPlane,
    ScannerGeometry,
    depth_resolution_eq8,
    distance_eq4,
    floor_intercept,
    lateral_width_eq5,
    min_distance,
    min_height,
    spot_height_eq6,
    triangulate,
    visible_range,
)
from triscan.protocol.geometry import transform_points

PAPER = ScannerGeometry.default("front")


def test_paper_figures_corrected_equations_7_and_9() -> None:
    assert min_distance(PAPER) * 1e3 == pytest.approx(85.4, abs=0.05)
    assert min_height(PAPER) * 1e3 == pytest.approx(20.5, abs=0.05)
    # The same numbers from SCANNER.md's closed forms with γ/2 from 240 px x 3.6875 µm / 2.56 mm.
    t_half = 240 * 3.6875e-6 / 2.56e-3
    d_min = 0.040 / (math.tan(math.radians(7)) + t_half)
    assert min_distance(PAPER) == pytest.approx(d_min, rel=1e-12)
    assert min_height(PAPER) == pytest.approx(0.010 + d_min * math.tan(math.radians(7)), rel=1e-12)


def test_paper_resolution_eq8() -> None:
    cam = PAPER.camera
    r = depth_resolution_eq8(np.array([min_distance(PAPER), 0.600]), cam.focal_m, 0.040, cam.pixel_pitch_m)
    assert r[0] * 1e3 == pytest.approx(0.26, abs=0.01)
    assert r[1] * 1e3 == pytest.approx(13.0, abs=0.1)


def test_rear_floor_intercept() -> None:
    rear = ScannerGeometry.default("rear")
    assert rear.camera_height_m == pytest.approx(0.030)
    assert floor_intercept(rear) == pytest.approx(0.070 / math.tan(math.radians(7)))
    assert floor_intercept(PAPER) is None
    assert visible_range(rear)[0] == pytest.approx(min_distance(PAPER))


def test_triangulation_reduces_to_equation_4() -> None:
    """For the paper's geometry, ray-plane intersection and equation (4) give the same D."""
    for geometry in (PAPER, ScannerGeometry.default("rear")):
        cam = geometry.camera
        rows = np.linspace(0.0, cam.height_px - 1.0, 97)
        uv = np.column_stack([np.full_like(rows, 100.0), rows])
        P = triangulate(cam, geometry.laser_plane_cam(), uv)
        u_m = (rows - cam.cy) * cam.pixel_pitch_m
        D4 = distance_eq4(u_m, cam.focal_m, geometry.laser_offset_m, geometry.tilt_rad)
        ok = np.isfinite(P[:, 2])
        assert ok.sum() > 40
        np.testing.assert_allclose(P[ok, 2], D4[ok], rtol=1e-12)
        # Beyond the vanishing row, equation (4) gives D <= 0: the ray never meets the laser.
        assert np.all(~(D4[~ok] > 0))
        # Equation (6) is the height of the triangulated point above the floor.
        np.testing.assert_allclose(
            geometry.height_above_floor(P[ok]),
            spot_height_eq6(geometry.laser_height_m, P[ok, 2], geometry.tilt_rad),
            atol=1e-12,
        )


def test_equation_5_is_the_lateral_distance() -> None:
    cam = PAPER.camera
    plane = PAPER.laser_plane_cam()
    uv = np.array([[100.3, 300.0], [540.7, 260.0]])
    P = triangulate(cam, plane, uv)
    v_m = (uv[:, 0] - cam.cx) * cam.pixel_pitch_m
    w = lateral_width_eq5(v_m[0], P[0, 2], v_m[1], P[1, 2], cam.focal_m)
    assert w == pytest.approx(abs(P[0, 0] - P[1, 0]), rel=1e-12)


@settings(max_examples=300, deadline=None)
@given(
    baseline_mm=st.floats(5, 120),
    tilt_deg=st.floats(-15, 40),
    mount=st.sampled_from(["front", "rear"]),
    x=st.floats(-0.3, 0.3),
    z=st.floats(0.05, 3.0),
    k1=st.floats(-0.3, 0.3),
    p1=st.floats(-0.01, 0.01),
)
def test_property_plane_point_to_pixel_and_back(
    baseline_mm: float, tilt_deg: float, mount: str, x: float, z: float, k1: float, p1: float
) -> None:
    """A point on the laser plane projects to a pixel that triangulates back within 1e-9 m."""
    tilt = math.radians(tilt_deg if mount == "front" else -tilt_deg)
    K = np.array([[600.0, 0, 321.3], [0, 610.0, 238.7], [0, 0, 1]])
    cam = CameraModel.from_matrix(K, np.array([k1, 0.0, p1, 0.0, 0.0]), 640, 480)
    try:
        g = ScannerGeometry(baseline_mm * 1e-3, tilt, 0.07, mount, cam)  # type: ignore[arg-type]
    except ValueError:
        return  # a tilt whose plane never enters the view is rejected: tested below
    plane = g.laser_plane_cam()
    # The point of the plane at lateral x and depth z: solve n·(x, y, z) = c for y.
    y = (plane.offset_m - plane.normal[0] * x - plane.normal[2] * z) / plane.normal[1]
    P = np.array([[x, y, z]])
    if abs(x / z) > 0.55 or abs(y / z) > 0.42:
        return  # outside the camera's view: the distortion polynomial folds over there
    uv = cam.project(P)
    back = triangulate(cam, plane, uv)
    np.testing.assert_allclose(back, P, atol=1e-9)


def test_pixels_to_rays_inverts_project_with_distortion() -> None:
    rng = np.random.default_rng(3)
    K = np.array([[1450.0, 0, 480.0], [0, 1450.0, 640.0], [0, 0, 1]])
    cam = CameraModel.from_matrix(K, np.array([0.12, -0.25, 0.001, -0.002, 0.1]), 960, 1280)
    P = np.column_stack([rng.uniform(-0.1, 0.1, 50), rng.uniform(-0.15, 0.15, 50), rng.uniform(0.3, 1.0, 50)])
    rays = cam.pixels_to_rays(cam.project(P))
    np.testing.assert_allclose(rays[:, :2], P[:, :2] / P[:, 2:], atol=1e-9)


def test_plane_transform_keeps_points_on_it() -> None:
    plane = PAPER.laser_plane_cam()
    T = cam2base(PAPER)
    pts_cam = np.array([[0.0, 0.04 - 0.3 * math.tan(math.radians(7)), 0.3], [0.05, 0.04, 0.0]])
    np.testing.assert_allclose(plane.signed_distance(pts_cam), 0, atol=1e-15)
    plane_base = plane.transformed(T)
    np.testing.assert_allclose(plane_base.signed_distance(transform_points(T, pts_cam)), 0, atol=1e-15)


def test_mountings_and_joint() -> None:
    body = RobotBody()
    front, rear = ScannerGeometry.default("front"), ScannerGeometry.default("rear")
    Tf = cam2base(front)
    np.testing.assert_allclose(Tf[:3, 3], [0.05, 0, 0.05])
    np.testing.assert_allclose(Tf[:3, 2], [1, 0, 0])  # optical axis along +x
    Tr = cam2base(rear)
    np.testing.assert_allclose(Tr[:3, 3], [-0.05, 0, 0.03])
    np.testing.assert_allclose(Tr[:3, 2], [-1, 0, 0])
    up = cam2base(rear, math.radians(20))
    assert up[2, 2] == pytest.approx(math.sin(math.radians(20)))  # + raises the rear beam
    # The hinge point does not move with the joint.
    hinge = body.hinge_base
    for q in (-0.5, 0.0, 0.5):
        T = cam2base(rear, q) @ invert_transform(cam2base(rear, 0.0))
        np.testing.assert_allclose(transform_points(T, hinge[None]), hinge[None], atol=1e-12)
    with pytest.raises(ValueError, match="joint angle"):
        cam2base(rear, math.radians(45))
    with pytest.raises(ValueError, match="no joint"):
        cam2base(front, 0.1)
    T = base2map(1.0, 2.0, math.pi / 2)
    np.testing.assert_allclose(transform_points(T, np.array([[1.0, 0, 0]])), [[1.0, 3.0, 0.0]], atol=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"baseline_m": float("nan")}, "baseline_m: expected a finite number"),
        ({"baseline_m": -0.01}, "baseline_m: expected a number > 0"),
        ({"tilt_rad": math.radians(95)}, "expected |tilt| < 90 deg"),
        ({"tilt_rad": math.radians(-30)}, "never does"),
        ({"mount": "side"}, "expected 'front' or 'rear'"),
        ({"laser_height_m": float("inf")}, "laser_height_m"),
    ],
)
def test_bad_geometry_is_a_clear_value_error(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ScannerGeometry(**{"baseline_m": 0.04, "tilt_rad": math.radians(7), "laser_height_m": 0.01, **kwargs})


def test_bad_arrays_are_clear_value_errors() -> None:
    cam = CameraModel.from_sensor()
    with pytest.raises(ValueError, match=r"expected shape \(N, 2\), got \(4,\)"):
        cam.pixels_to_rays(np.zeros(4))
    with pytest.raises(ValueError, match=r"expected shape \(N, 3\), got \(2, 2\)"):
        cam.project(np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"expected shape \(3, 3\)"):
        CameraModel.from_matrix(np.eye(2), None, 640, 480)
    with pytest.raises(ValueError, match="finite"):
        CameraModel.from_matrix(np.diag([np.nan, 1, 1]), None, 640, 480)
    with pytest.raises(ValueError, match="non-zero"):
        LaserPlane(np.zeros(3), 0.0)
    with pytest.raises(ValueError, match="focal_m"):
        CameraModel.from_sensor(focal_m=0.0)
