"""An ideal scanner by ray casting: the Profiles a fleet would publish, without rendering images.

For each robot of a scene and each joint angle of its sweep, the rear scanner's laser fan is cast
into the world (Open3D over the simulator's own mesh, the robot's own cube left out); a lit point
is measured where the camera sees it (an unobstructed ray back to the optical centre, inside the
camera's view, within range) and the laser meets the surface no more grazing than
``min_cos_incidence`` (the faint grazing floor line the renderer and the stripe extractor lose).
Points get Gaussian noise along the camera ray. The Profile carries the points in ``base_link``
(measured from the robot's true pose), the pose the robot *reports* (true pose plus a seeded
odometry error drawn once per robot, and its covariance), and where its rays started.

This is the fast stand-in of the image pipeline for tests of the fusion on many generated scenes
(milliseconds per Profile, not the renderer's tens); ``triscan.tools.fleetscan`` runs the real
renderer and stripe extractor.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from triscan.agent.kinematics import RobotBody, cam2base
from triscan.protocol import Pose, Profile, SweepDone
from triscan.protocol.messages import pose_matrix
from triscan.sim_scenes.scene import RobotSpec, Scene
from triscan.sim_scenes.world import World


@dataclass(frozen=True)
class RaycastSettings:
    """The ideal scanner. Lengths in metres, angles in degrees.

    Attributes
    ----------
    joint_deg : tuple of float
        The sweep: joint angles, in order.
    columns : int
        Laser fan rays across the camera's horizontal view (one per image column or so).
    range_m : float
        Farthest camera-to-point distance measured.
    noise_m : float
        1-σ noise along the camera ray.
    min_cos_incidence : float
        Points where the laser meets the surface more grazing than this are not seen.
    odometry_sigma_m, odometry_sigma_rad : float
        1-σ of the pose error each robot reports (drawn once per robot).
    """

    joint_deg: tuple[float, ...] = tuple(float(a) for a in np.arange(-30.0, 30.01, 1.0))
    columns: int = 320
    range_m: float = 0.6
    noise_m: float = 0.0005
    min_cos_incidence: float = 0.2
    odometry_sigma_m: float = 0.0
    odometry_sigma_rad: float = 0.0


def sweep_profiles(scene: Scene, settings: RaycastSettings | None = None, seed: int = 0,
                   robots: Sequence[str] | None = None, body: RobotBody = RobotBody(),
                   boot_id: int = 1, lit: Lit | None = None) -> list[Profile | SweepDone]:
    """Every robot's sweep of its rear scanner as Profiles, each robot's followed by its SweepDone.

    ``lit``, when given, collects what the lasers lit in the cameras' view (the ground truth of every
    measured point: where, on which object, on which face).
    """
    s = settings or RaycastSettings()
    world = World(scene, body)
    rng = np.random.default_rng(seed)
    out: list[Profile | SweepDone] = []
    for spec in scene.robots:
        if robots is not None and spec.id not in robots:
            continue
        err = rng.normal(0.0, 1.0, 3) * [s.odometry_sigma_m, s.odometry_sigma_m, s.odometry_sigma_rad]
        out += robot_sweep(world, spec, s, rng, err, body, boot_id, lit)
    if lit is not None:
        lit.labels = list(world.labels)
    return out


@dataclass
class Lit:
    """What the lasers lit in view, one entry per Profile: points (K, 3) m in ``map``, the world label
    index (K,), the surface normal facing the ray (K, 3) and the world triangle (K,) of each; the joint
    angle and the robot."""

    points: list[NDArray[np.float64]] = field(default_factory=list)
    label: list[NDArray[np.int64]] = field(default_factory=list)
    normal: list[NDArray[np.float64]] = field(default_factory=list)
    triangle: list[NDArray[np.int64]] = field(default_factory=list)
    joint_rad: list[float] = field(default_factory=list)
    robot: list[str] = field(default_factory=list)
    labels: list[str] = field(default_factory=list)

    def arrays(self) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]:
        """Points (K, 3), labels (K,), normals (K, 3)."""
        if not self.points:
            return np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros((0, 3))
        return np.concatenate(self.points), np.concatenate(self.label), np.concatenate(self.normal)


def robot_sweep(world: World, spec: RobotSpec, s: RaycastSettings, rng: np.random.Generator,
                odometry_error: NDArray[np.float64], body: RobotBody, boot_id: int,
                lit: Lit | None = None) -> list[Profile | SweepDone]:
    """One robot's sweep (see :func:`sweep_profiles`)."""
    geom = spec.geometry("rear")
    caster = world.caster(exclude_robot=spec.id)
    base2map = pose_matrix(spec.x_m, spec.y_m, spec.yaw_rad)
    map2base = np.linalg.inv(base2map)
    half = geom.camera.horizontal_fov_rad() / 2
    tan_v = math.tan(geom.camera.vertical_fov_rad() / 2)
    alpha = np.linspace(-half, half, s.columns)
    ld = geom.laser_direction_cam
    fan_cam = np.stack([np.sin(alpha), ld[1] * np.cos(alpha), ld[2] * np.cos(alpha)], axis=1)
    x, y, yaw = spec.x_m + odometry_error[0], spec.y_m + odometry_error[1], spec.yaw_rad + odometry_error[2]
    yaw = math.atan2(math.sin(yaw), math.cos(yaw))
    cov = np.zeros((6, 6))
    cov[0, 0] = cov[1, 1] = max(s.odometry_sigma_m, 1e-4) ** 2
    cov[3, 3] = max(s.odometry_sigma_rad, 1e-4) ** 2
    out: list[Profile | SweepDone] = []
    t0 = time.time_ns()
    points_total = 0
    for k, joint_deg in enumerate(s.joint_deg):
        joint = math.radians(joint_deg)
        c2b = cam2base(geom, joint, body)
        c2m = base2map @ c2b
        r, t = c2m[:3, :3], c2m[:3, 3]
        laser = r @ geom.laser_origin_cam + t
        d = fan_cam @ r.T
        hits = caster.cast(np.broadcast_to(laser, d.shape).copy(), d)
        ok = hits.hit
        p = laser + d[ok] * hits.t_m[ok, None]
        normal = hits.normal[ok]
        view = p - t
        dist = np.linalg.norm(view, axis=1)
        back = caster.cast(np.broadcast_to(t, view.shape).copy(), view / np.maximum(dist, 1e-9)[:, None])
        seen = (back.t_m >= dist - 1e-3) & (dist <= s.range_m)
        p_cam = (p - t) @ r
        seen &= (p_cam[:, 2] > 0) & (np.abs(p_cam[:, 1]) < tan_v * p_cam[:, 2])
        seen &= np.abs(np.einsum("ij,ij->i", normal, d[ok])) >= s.min_cos_incidence
        if lit is not None:
            lit.points.append(p[seen].copy())
            lit.label.append(hits.object_id[ok][seen].astype(np.int64))
            lit.normal.append(normal[seen].astype(np.float64))
            lit.triangle.append(hits.triangle[ok][seen].astype(np.int64))
            lit.joint_rad.append(joint)
            lit.robot.append(spec.id)
        p, v = p[seen], view[seen] / dist[seen, None]
        p = p + v * rng.normal(0.0, s.noise_m, (len(p), 1))
        p_base = (p @ map2base[:3, :3].T + map2base[:3, 3]).astype(np.float32)
        laser_base = c2b[:3, :3] @ geom.laser_origin_cam + c2b[:3, 3]
        n = len(p_base)
        points_total += n
        out.append(Profile(
            robot_id=spec.id, boot_id=boot_id, seq=k, sweep_id=0, capture_time_ns=t0 + k * 66_666_667,
            joint_rad=joint, scanner="rear", points=p_base, intensity=np.full(n, 200, np.uint8),
            quality=np.full(n, 255, np.uint8), pose=Pose(x_m=x, y_m=y, yaw_rad=yaw), pose_covariance=cov,
            calibration_id="raycast", camera_origin_m=tuple(float(c) for c in c2b[:3, 3]),
            laser_origin_m=tuple(float(c) for c in laser_base),
        ))
    out.append(SweepDone(robot_id=spec.id, boot_id=boot_id, sweep_id=0, scanner="rear", first_seq=0,
                         last_seq=len(s.joint_deg) - 1, profiles=len(s.joint_deg), points=points_total,
                         frames_dropped=0, start_time_ns=t0, duration_s=len(s.joint_deg) / 15.0,
                         joint_start_rad=math.radians(s.joint_deg[0]), joint_end_rad=math.radians(s.joint_deg[-1])))
    return out
