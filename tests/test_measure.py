"""2-D measurements from one line: faces, gateways, corridor angles and holes.

The stripes are built exactly from known geometry (points on the laser plane projected into the
camera), so the measurement maths is checked apart from the extractor's noise.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from triscan.agent.kinematics import cam2base
from triscan.agent.measure import measure_profile
from triscan.agent.optics import ScannerGeometry, spot_height_eq6
from triscan.agent.stripe import Stripe
from triscan.protocol.geometry import transform_points


def plane_point(geometry: ScannerGeometry, x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Points (N, 3) of the laser plane at camera-frame lateral x and depth z."""
    plane = geometry.laser_plane_cam()
    n, c = plane.normal, plane.offset_m
    y = (c - n[0] * x - n[2] * z) / n[1]
    return np.column_stack([x, y, z])


def stripe_of(geometry: ScannerGeometry, P_cam: np.ndarray, segment_of: np.ndarray) -> Stripe:
    """The exact stripe of surface points (nearest point per column wins)."""
    cam = geometry.camera
    W, H = cam.width_px, cam.height_px
    uv = cam.project(P_cam)
    centers = np.full(W, np.nan)
    labels = np.full(W, -1, dtype=np.int32)
    depth = np.full(W, np.inf)
    cols = np.round(uv[:, 0]).astype(int)
    ok = (cols >= 0) & (cols < W) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
    for i in np.flatnonzero(ok):
        c = cols[i]
        if P_cam[i, 2] < depth[c]:
            depth[c] = P_cam[i, 2]
            # the row where column c's ray meets the surface (interpolate to the column centre)
            centers[c] = uv[i, 1]
            labels[c] = segment_of[i]
    return Stripe(centers=centers, peak=np.where(labels >= 0, 120.0, 0.0).astype(np.float32),
                  width_px=np.where(labels >= 0, 4.0, np.nan).astype(np.float32), labels=labels,
                  saturated=np.zeros(W, dtype=bool), axis="columns", image_size=(W, H))


def dense_face(geometry: ScannerGeometry, x0: float, x1: float, z: float | np.ndarray) -> np.ndarray:
    x = np.linspace(x0, x1, 4000)
    return plane_point(geometry, x, np.broadcast_to(z, x.shape).astype(float))


def test_two_faces_and_the_gateway_between_them() -> None:
    g = ScannerGeometry.default("front")
    # Camera frame x is right; the robot's left is base y = -x_cam for the front camera.
    a = dense_face(g, -0.060, -0.020, 0.150)  # face A at D = 150 mm
    b = dense_face(g, 0.015, 0.070, 0.250)  # face B at D = 250 mm; gap of 35 mm laterally
    P = np.concatenate([a, b])
    seg = np.concatenate([np.zeros(len(a), int), np.ones(len(b), int)])
    m = measure_profile(stripe_of(g, P, seg), g)
    assert len(m.faces) == 2
    fa, fb = sorted(m.faces, key=lambda f: f.distance_m)
    assert fa.distance_m == pytest.approx(0.150, abs=1e-4)
    assert fb.distance_m == pytest.approx(0.250, abs=1e-4)
    assert fa.width_m == pytest.approx(0.040, abs=0.0015)  # within a pixel's footprint
    assert fb.width_m == pytest.approx(0.055, abs=0.002)
    # Lateral positions in base_link y (+ left): A lies to the camera's left, i.e. +y.
    assert fa.left_m == pytest.approx(0.060, abs=0.0015) and fa.right_m == pytest.approx(0.020, abs=0.0015)
    assert fa.height_m == pytest.approx(float(spot_height_eq6(g.laser_height_m, 0.150, g.tilt_rad)), abs=1e-6)
    assert fa.angle_rad == pytest.approx(math.pi / 2, abs=math.radians(0.5))  # facing the camera
    assert len(m.gateways) == 1
    assert m.gateways[0].width_m == pytest.approx(0.035, abs=0.003)
    d = m.to_json_dict()
    assert set(d["faces"][0]) >= {"distance_mm", "left_mm", "right_mm", "width_mm", "height_mm", "angle_deg"}
    assert d["gateways"][0]["width_mm"] == pytest.approx(35.0, abs=3.0)


@pytest.mark.parametrize("wall_deg", [10.0, 30.0])
def test_corridor_wall_angle_to_the_optical_axis(wall_deg: float) -> None:
    g = ScannerGeometry.default("front")
    t = math.tan(math.radians(wall_deg))
    z = np.linspace(0.12, 0.40, 4000)
    x = 0.03 + (z - 0.12) * t  # the wall recedes to the right at wall_deg to the axis
    P = plane_point(g, x, z)
    m = measure_profile(stripe_of(g, P, np.zeros(len(P), int)), g)
    assert len(m.faces) >= 1
    longest = max(m.faces, key=lambda f: f.n_points)
    assert math.degrees(longest.angle_rad) == pytest.approx(wall_deg, abs=0.5)


def test_rear_scanner_floor_hole_width() -> None:
    g = ScannerGeometry.default("rear")
    # The rear laser meets the floor at 570 mm; in the camera frame the floor is y = camera height.
    plane = g.laser_plane_cam()
    z_floor = (plane.offset_m - plane.normal[1] * g.camera_height_m) / plane.normal[2]
    assert z_floor == pytest.approx(0.070 / math.tan(math.radians(7)), abs=1e-9)
    x = np.linspace(-0.2, 0.2, 6000)
    hole = np.abs(x - 0.01) < 0.030  # a 60 mm pit: the line vanishes into it
    P = np.column_stack([x, np.full_like(x, g.camera_height_m), np.full_like(x, z_floor)])[~hole]
    m = measure_profile(stripe_of(g, P, np.zeros(len(P), int)), g)
    assert m.faces == []
    assert len(m.holes) == 1
    assert m.holes[0].width_m == pytest.approx(0.060, abs=0.008)  # 6.5 mm per pixel at 570 mm
    # Floor points are at height 0 in base_link.
    np.testing.assert_allclose(m.P_base[m.kind == 0][:, 2], 0.0, atol=1e-9)


def test_joint_angle_moves_the_points_into_base_link() -> None:
    g = ScannerGeometry.default("rear")
    face = dense_face(g, -0.03, 0.03, 0.200)
    q = math.radians(12.0)
    m = measure_profile(stripe_of(g, face, np.zeros(len(face), int)), g, joint_rad=q)
    np.testing.assert_allclose(m.P_base, transform_points(cam2base(g, q), m.P_cam), atol=1e-12)
    assert len(m.faces) == 1 and m.faces[0].distance_m == pytest.approx(0.200, abs=1e-4)


def test_no_line_measures_nothing() -> None:
    g = ScannerGeometry.default("front")
    W, H = g.camera.width_px, g.camera.height_px
    empty = Stripe(np.full(W, np.nan), np.zeros(W, np.float32), np.full(W, np.nan, np.float32),
                   np.full(W, -1, np.int32), np.zeros(W, bool), "columns", (W, H))
    m = measure_profile(empty, g)
    assert m.faces == [] and m.gateways == [] and m.holes == [] and m.P_base.shape == (0, 3)


def test_gateway_with_a_farther_object_seen_through_it() -> None:
    """The paper's A and B with C behind them: A-B is a gateway; A-D is not (C stands nearer than D)."""
    g = ScannerGeometry.default("rear")
    # Rear camera: camera x right is base +y (left). Faces as (x0, x1, depth) in the camera frame.
    faces = {"A": (0.0175, 0.045, 0.101), "B": (-0.050, -0.0175, 0.122), "C": (-0.005, 0.030, 0.196),
             "D": (-0.055, -0.015, 0.390)}
    pts = [dense_face(g, x0, x1, z) for (x0, x1, z) in faces.values()]
    seg = np.concatenate([np.full(len(p), i) for i, p in enumerate(pts)])
    m = measure_profile(stripe_of(g, np.concatenate(pts), seg), g)
    widths = sorted(round(1e3 * gw.width_m) for gw in m.gateways)
    assert 35 in widths or 34 in widths or 36 in widths  # A-B, with C seen between them
    assert any(abs(1e3 * gw.width_m - 10.0) <= 1.5 for gw in m.gateways)  # C-D
    assert all(1e3 * gw.width_m < 40 for gw in m.gateways)  # not A-D (C stands nearer than D)
