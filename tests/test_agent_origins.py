"""The agent's ray origins: where each Profile's camera and laser rays start, in base_link."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from triscan.agent.heads import ScanHead, ray_origins
from triscan.agent.kinematics import RobotBody, rot_y
from triscan.agent.optics import LaserPlane, ScannerGeometry


def _head(mount: str, plane: LaserPlane | None = None) -> ScanHead:
    g = ScannerGeometry.default(mount)  # type: ignore[arg-type]
    return ScanHead(mount, None, g, g.camera, g.laser_plane_cam() if plane is None else plane)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("mount", "camera", "laser"),
    [("rear", (-0.050, 0.0, 0.030), (-0.050, 0.0, 0.070)),  # docs/optics.md: h1 70 mm, camera 30 mm
     ("front", (0.050, 0.0, 0.050), (0.050, 0.0, 0.010))],  # h1 10 mm, camera 50 mm
)  # fmt: skip
def test_nominal_origins_at_joint_zero_are_the_mounted_camera_and_laser_exit(
    mount: str, camera: tuple[float, float, float], laser: tuple[float, float, float]
) -> None:
    cam, las = ray_origins(_head(mount), 0.0, RobotBody())
    np.testing.assert_allclose(cam, camera, atol=1e-12)
    np.testing.assert_allclose(las, laser, atol=1e-12)
    assert all(type(v) is float for v in (*cam, *las))


@pytest.mark.parametrize("deg", [-30.0, -12.5, 7.0, 30.0])
def test_rear_origins_pitch_with_the_face_about_the_hinge(deg: float) -> None:
    body = RobotBody()
    q = math.radians(deg)
    cam, las = ray_origins(_head("rear"), q, body)
    hinge = body.hinge_base  # 25 mm inside the rear face, 50 mm high
    R = rot_y(q)
    np.testing.assert_allclose(cam, hinge + R @ (np.array([-0.050, 0.0, 0.030]) - hinge), atol=1e-12)
    np.testing.assert_allclose(las, hinge + R @ (np.array([-0.050, 0.0, 0.070]) - hinge), atol=1e-12)
    assert np.linalg.norm(np.subtract(las, cam)) == pytest.approx(0.040)  # the baseline d
    at_zero = ray_origins(_head("rear"), 0.0, body)
    assert not np.allclose(cam, at_zero[0], atol=1e-4)  # it moved
    if deg > 0:  # a positive angle raises the beam: the laser, above the hinge, swings forward (+x)
        assert las[0] > at_zero[1][0]


def test_origins_use_the_given_transform_and_head_cam2base_by_default() -> None:
    head, body = _head("rear"), RobotBody()
    q = math.radians(20.0)
    T = head.cam2base(q, body)
    assert ray_origins(head, q, body, T) == ray_origins(head, q, body)
    np.testing.assert_array_equal(ray_origins(head, q, body)[0], T[:3, 3])


def test_laser_origin_is_the_closest_point_of_the_plane_the_points_use() -> None:
    """A calibrated plane that misses the nominal exit: the origin moves onto it, along its normal."""
    g = ScannerGeometry.default("rear")
    nominal = g.laser_plane_cam()
    shifted = LaserPlane(nominal.normal, nominal.offset_m + 0.003)  # 3 mm off the nominal exit
    head, body = _head("rear", shifted), RobotBody()
    q = math.radians(-10.0)
    T = head.cam2base(q, body)
    _, las = ray_origins(head, q, body)
    plane_base = shifted.transformed(T)
    assert plane_base.signed_distance(np.array([las]))[0] == pytest.approx(0.0, abs=1e-12)
    _, las_nominal = ray_origins(_head("rear"), q, body)
    moved = np.subtract(las, las_nominal)
    np.testing.assert_allclose(moved, 0.003 * plane_base.normal, atol=1e-12)


def test_origins_of_another_mounting_height() -> None:
    g = replace(ScannerGeometry.default("front"), laser_height_m=0.020)
    head = ScanHead("front", None, g, g.camera, g.laser_plane_cam())  # type: ignore[arg-type]
    cam, las = ray_origins(head, 0.0, RobotBody())
    np.testing.assert_allclose(cam, (0.050, 0.0, 0.060), atol=1e-12)
    np.testing.assert_allclose(las, (0.050, 0.0, 0.020), atol=1e-12)
