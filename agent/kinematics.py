"""Robot body, scanner mountings and the bending joint: transforms between frames.

Frames (REP 103/105): ``map`` (world), ``base_link`` (robot, on the floor under its centre,
x forward, y left, z up), ``joint`` (the rear face's hinge), and each camera's optical frame
(x right, y down, z forward). Transforms are named ``A2B``: a (4, 4) matrix taking points
expressed in A to B, ``P_B = A2B @ P_A``.

Defaults (SCANNER.md): a 100 mm cube; the front camera on the front face (x = +50 mm, looking
+x), the rear camera on the rear face (x = −50 mm, looking −x), both level at the heights their
mounting gives. The rear face (camera and laser together) pitches about a hinge parallel to y,
25 mm inside the rear face at 50 mm height; a positive joint angle raises the rear beam.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from triscan.agent.optics import ScannerGeometry
from triscan.protocol.checks import check_finite, check_transform
from triscan.protocol.messages import pose_matrix


@dataclass(frozen=True)
class RobotBody:
    """Body and bending-joint parameters of one robot module (SI units).

    Parameters
    ----------
    cube_m : float
        Edge of the cube; the faces sit at ±cube_m/2 from base_link.
    hinge_inset_m : float
        Hinge axis distance inside the rear face.
    hinge_height_m : float
        Hinge axis height above the floor.
    joint_min_rad, joint_max_rad : float
        Joint range (+ raises the rear beam).
    joint_speed_rad_s : float
        Joint speed.
    encoder_resolution_rad : float
        Joint encoder step.
    """

    cube_m: float = 0.100
    hinge_inset_m: float = 0.025
    hinge_height_m: float = 0.050
    joint_min_rad: float = math.radians(-30.0)
    joint_max_rad: float = math.radians(30.0)
    joint_speed_rad_s: float = math.radians(60.0)
    encoder_resolution_rad: float = math.radians(0.1)

    def __post_init__(self) -> None:
        for name in ("cube_m", "hinge_inset_m", "hinge_height_m", "joint_speed_rad_s"):
            check_finite(name, getattr(self, name), positive=True)
        if not self.joint_min_rad < self.joint_max_rad:
            raise ValueError(
                f"joint range: expected min < max, got {self.joint_min_rad} .. {self.joint_max_rad} rad"
            )

    @property
    def hinge_base(self) -> np.ndarray:
        """Hinge axis point in base_link, shape (3,), metres."""
        return np.array([-self.cube_m / 2 + self.hinge_inset_m, 0.0, self.hinge_height_m])

    def clip_joint(self, joint_rad: float, tolerance_rad: float = math.radians(0.2)) -> float:
        """A measured joint angle, clipped into the joint's range if it is within ``tolerance_rad``
        of it (an encoder of 0.1° reads a joint parked at its +30° stop as 30.0x°); farther out it
        is an error (``ValueError``, as :meth:`check_joint`)."""
        q = check_finite("joint_rad", joint_rad)
        if self.joint_min_rad - tolerance_rad <= q <= self.joint_max_rad + tolerance_rad:
            return min(max(q, self.joint_min_rad), self.joint_max_rad)
        return self.check_joint(q)

    def check_joint(self, joint_rad: float) -> float:
        """Return ``joint_rad`` if within the joint's range, else raise ``ValueError``."""
        q = check_finite("joint_rad", joint_rad)
        eps = 1e-9
        if not self.joint_min_rad - eps <= q <= self.joint_max_rad + eps:
            raise ValueError(
                f"joint angle: expected {math.degrees(self.joint_min_rad):.1f} .. "
                f"{math.degrees(self.joint_max_rad):.1f} deg, got {math.degrees(q):.3f} deg"
            )
        return q


# Camera optical axes expressed in base_link, as columns (x_opt, y_opt, z_opt).
_OPT2BASE_ROT = {
    "front": np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]),
    "rear": np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]),
}


def rot_y(angle_rad: float) -> np.ndarray:
    """Rotation matrix (3, 3) about +y by ``angle_rad``."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> np.ndarray:
    """Rotation matrix (3, 3) about +z by ``angle_rad``."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """A (4, 4) transform from a rotation (3, 3) and a translation (3,)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def invert_transform(A2B: np.ndarray) -> np.ndarray:
    """``B2A`` from a rigid ``A2B`` (4, 4)."""
    T = check_transform(A2B, "A2B")
    R, t = T[:3, :3], T[:3, 3]
    return make_transform(R.T, -R.T @ t)


def cam2base_level(geometry: ScannerGeometry, body: RobotBody = RobotBody()) -> np.ndarray:
    """Camera optical frame to base_link with the joint at zero (camera level on its face)."""
    x = body.cube_m / 2 if geometry.mount == "front" else -body.cube_m / 2
    return make_transform(_OPT2BASE_ROT[geometry.mount], np.array([x, 0.0, geometry.camera_height_m]))


def joint2base(joint_rad: float, body: RobotBody = RobotBody()) -> np.ndarray:
    """The rear face's joint frame to base_link: a pitch about the hinge by ``joint_rad``.

    The joint frame is base_link-aligned at zero angle with its origin on the hinge axis; a
    positive angle rotates about +y, which raises a beam pointing along −x.
    """
    q = body.check_joint(joint_rad)
    return make_transform(rot_y(q), body.hinge_base)


def cam2joint(geometry: ScannerGeometry, body: RobotBody = RobotBody()) -> np.ndarray:
    """The rear camera's optical frame in the joint frame (fixed by the mounting)."""
    if geometry.mount != "rear":
        raise ValueError(f"cam2joint: expected the rear mounting (the joint moves it), got {geometry.mount!r}")
    T = cam2base_level(geometry, body).copy()
    T[:3, 3] -= body.hinge_base
    return T


def cam2base(geometry: ScannerGeometry, joint_rad: float = 0.0, body: RobotBody = RobotBody()) -> np.ndarray:
    """Camera optical frame to base_link at a bending-joint angle.

    The front scanner has no joint: ``joint_rad`` must then be 0.
    """
    if geometry.mount == "front":
        if check_finite("joint_rad", joint_rad) != 0.0:
            raise ValueError(f"front scanner: expected joint angle 0 (no joint), got {joint_rad} rad")
        return cam2base_level(geometry, body)
    return joint2base(joint_rad, body) @ cam2joint(geometry, body)


def base2map(
    x_m: float, y_m: float, yaw_rad: float, z_m: float = 0.0, pitch_rad: float = 0.0, roll_rad: float = 0.0
) -> np.ndarray:
    """base_link to map from a pose (REP 103 yaw–pitch–roll, Z-Y-X intrinsic); see
    :func:`triscan.protocol.messages.pose_matrix`, which the fusion service uses too."""
    return pose_matrix(x_m, y_m, yaw_rad, z_m, pitch_rad, roll_rad)
