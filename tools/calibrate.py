"""``triscan-calibrate``: from chessboard views and flat targets to the calibration file agents use.

Subcommands (each logs its progress to stderr and can draw a residual plot, PNG):

``intrinsics IMAGES... (--board COLSxROWS | --charuco COLSxROWS --marker-mm M) --square-mm S``
    Camera matrix and distortion from chessboard or ChArUco views (OpenCV, sub-pixel corners);
    the RMS reprojection error and the views rejected and why.
``laser [--method two-distance|plane] (--sim SCENE --robot ID | IMAGES... --distances-mm D...)``
    The laser plane: the paper's two-distance fit of equation (4), or the general RANSAC plane
    fit over >= 3 target distances. IMAGES are laser ON / OFF pairs, one pair per distance.
``joint (--sim SCENE --robot ID | IMAGES... --joint-deg Q... --wall-mm D)``
    The bending joint's encoder zero (and hinge offset) from a sweep against a flat wall.

With ``--sim`` the robot's true scanner is perturbed from its nominal geometry (baseline,
tilt, joint offset, hinge; fixed defaults or ``--random-perturbation``) and the calibration,
which only knows the nominal one, is compared with the truth. ``--out CAL.toml`` writes the
calibration (``--calibration IN.toml`` starts from an earlier step's file).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from triscan.agent.calib_common import CalibrationError
from triscan.agent.calib_intrinsics import (
    CharucoSpec,
    IntrinsicsFit,
    board_plane_cam,
    find_board_in_color,
    fit_intrinsics,
    inside_polygon,
)
from triscan.agent.calib_joint import JointFit, JointFitSettings, SweepSample, fit_joint, wall_plane_base
from triscan.agent.calib_laser import (
    PlaneFit,
    PlaneFitSettings,
    TargetView,
    TwoDistanceFit,
    fit_laser_plane,
    fit_two_distance,
    stripe_image_offset,
)
from triscan.agent.calibration import Calibration, CalibrationFileError, load_calibration, save_calibration
from triscan.agent.kinematics import RobotBody, base2map, invert_transform
from triscan.agent.optics import CameraModel, LaserPlane, ScannerGeometry, triangulate
from triscan.agent.stripe import StripeConfig, extract_stripe
from triscan.protocol.cli import examples, log_level
from triscan.protocol.geometry import transform_points

log = logging.getLogger("triscan.tools.calibrate")

DEFAULT_TWO_DISTANCES_MM = (100.0, 400.0)
DEFAULT_PLANE_DISTANCES_MM = (100.0, 150.0, 200.0, 300.0, 400.0)
DEFAULT_WALL_MM = 250.0
#: Stripe settings for calibration targets: the only light is the stripe on a flat target, which
#: near the camera (100 mm, far from the laser's focus) is wider than the scanning default allows.
CALIBRATION_STRIPE = StripeConfig(max_width_px=64.0)


# --- the simulated rig ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Perturbation:
    """How the simulated robot's true scanner differs from its nominal geometry (SI units).

    Attributes
    ----------
    baseline_m, tilt_rad : float
        Added to the nominal baseline d and tilt θ.
    joint_offset_rad : float
        The encoder's zero error: it reads the true angle plus this.
    hinge_offset_m : tuple of float
        (Δx, Δz) of the true hinge axis in base_link.
    """

    baseline_m: float = 1.2e-3
    tilt_rad: float = math.radians(-0.4)
    joint_offset_rad: float = math.radians(0.7)
    hinge_offset_m: tuple[float, float] = (0.0, 0.0)

    @classmethod
    def random(cls, seed: int) -> Perturbation:
        """Draw a perturbation: baseline ±1.5 mm, tilt ±0.5°, joint ±1° (hinge unchanged)."""
        rng = np.random.default_rng(seed)
        return cls(float(rng.uniform(-1.5e-3, 1.5e-3)), math.radians(float(rng.uniform(-0.5, 0.5))),
                   math.radians(float(rng.uniform(-1.0, 1.0))))


class SimRig:
    """A robot of a scene, its true scanner perturbed, in front of a flat wall at chosen distances.

    The scene's other robots and objects are removed; the wall (a white box 1.2 m wide and 0.5 m
    tall) faces the scanner's face. The camera's mounting is the nominal one; the laser exit
    moves with the perturbed baseline (the camera is where the drawing says, the laser is what
    is uncertain).

    Parameters
    ----------
    scene : Scene
        The loaded scene (``triscan.sim_scenes.scene.load_scene``).
    robot_id : str
    perturbation : Perturbation
    seed : int
        Seeds the sensor noise.
    scanner : "front", "rear" or None
        None: the robot's default scanner.
    body : RobotBody
        The nominal body (the hinge perturbation moves the true one's).
    camera : CameraModel, optional
        Render through this camera (e.g. a calibrated one with distortion) instead of the
        ideal OV7670; the calibration is then given the same camera.
    """

    def __init__(self, scene: Any, robot_id: str, perturbation: Perturbation = Perturbation(), seed: int = 0,
                 scanner: str | None = None, body: RobotBody = RobotBody(), camera: CameraModel | None = None) -> None:
        spec = scene.robot(robot_id)
        mount = spec.scanner if scanner is None else scanner
        self.scene = scene
        self.camera = camera
        self.nominal: ScannerGeometry = spec.geometry(mount)
        if camera is not None:
            self.nominal = replace(self.nominal, camera=camera)
        self.perturbation = p = perturbation if mount == "rear" else replace(
            perturbation, joint_offset_rad=0.0, hinge_offset_m=(0.0, 0.0))
        nom = self.nominal
        y_true = math.copysign(nom.baseline_m + p.baseline_m, nom.laser_offset_m)
        self.true_spec = replace(
            spec, scanner=mount, scanners=(mount,),
            baseline_mm=abs(y_true) * 1e3,
            tilt_deg=math.degrees(nom.tilt_rad + p.tilt_rad),
            laser_height_mm=(nom.camera_height_m - y_true) * 1e3,
        )
        self.truth: ScannerGeometry = self.true_spec.geometry(mount)
        if camera is not None:
            self.truth = replace(self.truth, camera=camera)
        self.body = body
        dx, dz = p.hinge_offset_m
        self.true_body = replace(body, hinge_inset_m=body.hinge_inset_m + dx, hinge_height_m=body.hinge_height_m + dz)
        self.seed = seed
        self._renderers: dict[float, Any] = {}

    @property
    def mount(self) -> str:
        return self.nominal.mount

    def _renderer(self, distance_m: float) -> Any:
        from triscan.sim_scenes.render import Renderer
        from triscan.sim_scenes.scene import ObjectSpec

        key = round(distance_m, 6)
        if key not in self._renderers:
            sign = -1.0 if self.mount == "rear" else 1.0
            thick = 0.02
            x_base = sign * (self.body.cube_m / 2 + distance_m + thick / 2)
            spec = self.true_spec
            c = transform_points(base2map(spec.x_m, spec.y_m, spec.yaw_rad), np.array([[x_base, 0.0, 0.0]]))[0]
            wall = ObjectSpec("wall", float(c[0]), float(c[1]), spec.yaw_deg, (thick, 1.2, 0.5), 0.8, "target")
            scene = replace(self.scene, robots=(spec,), objects=(wall,))
            self._renderers[key] = Renderer(scene, spec.id, scanner=self.mount, seed=self.seed + len(self._renderers),
                                            body=self.true_body, camera=self.camera)
        return self._renderers[key]

    def target_pair(self, distance_m: float) -> Any:
        """ON/OFF pair of the wall at ``distance_m`` from the face, the encoder reading zero.

        The joint then sits at minus its (unknown) offset, so the target does not quite face the
        camera, as on a real robot; the laser step assumes it does (docs/calibration.md measures
        what that costs).
        """
        return self.sweep_pair(distance_m, 0.0)

    def fixture_pair(self, distance_m: float) -> Any:
        """ON/OFF pair of the wall at ``distance_m`` with the joint at its TRUE zero (for measuring)."""
        return self._renderer(distance_m).render_pair(0.0)

    def sweep_pair(self, distance_m: float, encoder_rad: float) -> Any:
        """ON/OFF pair at an encoder reading (the true angle is the reading − the joint offset)."""
        return self._renderer(distance_m).render_pair(encoder_rad - self.perturbation.joint_offset_rad)

    def sweep_readings_rad(self, step_deg: float) -> np.ndarray:
        """Encoder readings of a sweep that keeps the true angle inside the joint's range."""
        e = abs(self.perturbation.joint_offset_rad)
        lo, hi = self.body.joint_min_rad + e, self.body.joint_max_rad - e
        return np.arange(lo, hi + 1e-9, math.radians(step_deg))


def stripe_uv(on: np.ndarray, off: np.ndarray, config: StripeConfig = CALIBRATION_STRIPE) -> np.ndarray:
    """Stripe pixels (N, 2) ``(column, row)`` of a frame pair."""
    return extract_stripe(on, off, config).points()


# --- the steps (shared by images and simulation) --------------------------------------------------


@dataclass(frozen=True, eq=False)
class LaserResult:
    """A laser-plane calibration: the fit and the calibration it produced."""

    method: str
    fit: TwoDistanceFit | PlaneFit
    calibration: Calibration


def laser_step(base: Calibration, method: str, distances_m: Sequence[float], uvs: Sequence[np.ndarray],
               settings: PlaneFitSettings = PlaneFitSettings(), source: str = "") -> LaserResult:
    """Fit the laser plane from stripe pixels on flat targets facing the camera.

    Parameters
    ----------
    base : Calibration
        Supplies the camera (and what is kept: joint, nominal).
    method : "two-distance" or "plane"
    distances_m : sequence of float
        Target distance of each view, metres.
    uvs : sequence of ndarray, shape (N, 2)
        Stripe pixels of each view.
    """
    cam = base.camera
    if len(distances_m) != len(uvs):
        raise ValueError(f"expected one distance per view, got {len(distances_m)} for {len(uvs)} views")
    if method == "two-distance":
        if base.mount == "rear" and base.joint_offset_rad != 0.0:
            log.warning("two-distance assumes targets facing the camera, but the joint offset %+.3f deg tilts them "
                        "at the encoder's zero: --method plane takes the tilt into account",
                        math.degrees(base.joint_offset_rad))
        focal = cam.focal_m if cam.focal_m is not None else 1.0
        D = np.concatenate([np.full(len(uv), d) for d, uv in zip(distances_m, uvs, strict=True)])
        u = np.concatenate([stripe_image_offset(cam, uv) * focal for uv in uvs]) if uvs else np.zeros(0)
        tf = fit_two_distance(D, u, focal)
        unc = replace(base.uncertainty, baseline_m=tf.baseline_std_m, tilt_rad=tf.tilt_std_rad,
                      plane_offset_m=tf.baseline_std_m * math.cos(tf.tilt_rad))
        rms = float(np.sqrt(np.mean(tf.residual_m**2))) / focal * float(np.mean(distances_m))
        cal = base.updated(plane_cam=tf.plane_cam(), laser_method="two-distance", laser_rms_m=rms,
                           uncertainty=unc, source=source or base.source)
        _check_mount(cal)
        return LaserResult(method, tf, cal)
    if method == "plane":
        views = [TargetView(target_plane_cam(base, d), uv) for d, uv in zip(distances_m, uvs, strict=True)]
        return laser_plane_step(base, views, settings, source)
    raise ValueError(f"method: expected 'two-distance' or 'plane', got {method!r}")


def target_plane_cam(base: Calibration, distance_m: float, body: RobotBody = RobotBody()) -> LaserPlane:
    """A flat target ``distance_m`` in front of the scanner's face, in the camera frame at encoder zero.

    With the joint at its true zero (or the front scanner) this is ``z = distance_m``; a rear
    calibration that knows its joint offset tilts it by that offset (the encoder's zero is not
    the true one), which is how a second laser pass after the joint step removes the bias.
    """
    wall = wall_plane_base(distance_m, base.to_geometry(), body)
    return wall.transformed(invert_transform(base.cam2base(0.0, body)))


def laser_plane_step(base: Calibration, views: Sequence[TargetView],
                     settings: PlaneFitSettings = PlaneFitSettings(), source: str = "") -> LaserResult:
    """The plane method on target views of any known plane (facing targets, boards from their pose)."""
    pf = fit_laser_plane(base.camera, views, settings)
    unc = replace(base.uncertainty, baseline_m=pf.baseline_std_m, tilt_rad=pf.tilt_std_rad,
                  plane_offset_m=pf.offset_std_m)
    cal = base.updated(plane_cam=pf.plane_cam, laser_method="plane", laser_rms_m=pf.rms_m, uncertainty=unc,
                       source=source or base.source)
    _check_mount(cal)
    return LaserResult("plane", pf, cal)


def _check_mount(cal: Calibration) -> None:
    """Refuse a laser found on the wrong side of the camera for the calibration's mounting."""
    side = "below" if cal.laser_offset_m > 0 else "above"
    if (cal.laser_offset_m > 0) != (cal.mount == "front"):
        other = "front" if cal.mount == "rear" else "rear"
        raise CalibrationError(
            "laser", f"the fitted laser exit is {abs(cal.laser_offset_m) * 1e3:.1f} mm {side} the camera, "
            f"which is the {other} mounting, but the calibration is for the {cal.mount} scanner",
            f"pass --mount {other} (or a --calibration of that scanner), or check the distances' order",
        )


def board_target_view(camera: Any, on: np.ndarray, off: np.ndarray, board: tuple[int, int], square_m: float,
                      config: StripeConfig = CALIBRATION_STRIPE) -> tuple[TargetView, str]:
    """A target view from a laser ON / OFF pair of a chessboard: its plane from its pose, the stripe on it.

    The board is looked for in the OFF frame (then the ON frame); only stripe pixels inside the
    board's corners are kept.

    Returns
    -------
    view : TargetView
    note : str
        Where the board was found, its distance and pose RMS (for the log).
    """
    corners, how = find_board_in_color(off, board)
    if corners is None:
        corners, how = find_board_in_color(on, board)
    if corners is None:
        raise CalibrationError("laser", how, "make the board visible in the laser-OFF frame (more light or "
                               "exposure), or check --target-board counts INNER corners")
    plane, rms_px = board_plane_cam(camera, corners, board, square_m)
    uv = stripe_uv(on, off, config)
    uv = uv[inside_polygon(uv, corners)] if len(uv) else uv
    return TargetView(plane, uv), f"board ({how}) at {plane.offset_m * 1e3:.1f} mm, pose RMS {rms_px:.2f} px"


def joint_step(base: Calibration, readings_rad: Sequence[float], uvs: Sequence[np.ndarray],
               walls_m: Sequence[float], settings: JointFitSettings = JointFitSettings(),
               body: RobotBody = RobotBody(), source: str = "") -> tuple[JointFit, Calibration]:
    """Fit the joint from stripe pixels of a sweep against walls at known distances (metres)."""
    geometry = base.to_geometry()
    samples = [
        SweepSample(float(q), triangulate(base.camera, base.plane_cam, uv) if len(uv) else np.zeros((0, 3)),
                    wall_plane_base(w, geometry, body))
        for q, uv, w in zip(readings_rad, uvs, walls_m, strict=True)
    ]
    jf = fit_joint(samples, geometry, body, settings)
    unc = replace(base.uncertainty, joint_offset_rad=jf.joint_offset_std_rad,
                  hinge_offset_m=(float(jf.hinge_offset_std_m[0]), float(jf.hinge_offset_std_m[1])))
    cal = base.updated(joint_offset_rad=jf.joint_offset_rad, hinge_offset_m=jf.hinge_offset_m,
                       joint_method="sweep", joint_rms_m=jf.rms_m, uncertainty=unc, source=source or base.source)
    return jf, cal


def sim_laser(rig: SimRig, base: Calibration, method: str, distances_m: Sequence[float],
              settings: PlaneFitSettings = PlaneFitSettings()) -> LaserResult:
    """Render the wall at each distance, extract the stripe and run :func:`laser_step`."""
    uvs = []
    for d in distances_m:
        fp = rig.target_pair(d)
        uvs.append(stripe_uv(fp.on, fp.off))
        log.info("rendered the target at %.0f mm: stripe in %d columns", d * 1e3, len(uvs[-1]))
    return laser_step(base, method, distances_m, uvs, settings, source=_sim_source(rig))


def _sim_sweeps(rig: SimRig, walls_m: Sequence[float],
                step_deg: float) -> tuple[list[float], list[np.ndarray], list[float]]:
    """The joint swept against the wall at each distance: joint readings (rad), stripe pixels, walls (m)."""
    qs: list[float] = []
    uvs: list[np.ndarray] = []
    ws: list[float] = []
    for w in walls_m:
        for q in rig.sweep_readings_rad(step_deg):
            fp = rig.sweep_pair(w, float(q))
            qs.append(float(q))
            uvs.append(stripe_uv(fp.on, fp.off))
            ws.append(w)
        log.info("swept the joint against the wall at %.0f mm: %d steps", w * 1e3, len(qs))
    return qs, uvs, ws


def sim_joint(rig: SimRig, base: Calibration, walls_m: Sequence[float], step_deg: float,
              settings: JointFitSettings = JointFitSettings()) -> tuple[JointFit, Calibration]:
    """Sweep the joint against the wall at each distance and run :func:`joint_step`."""
    qs, uvs, ws = _sim_sweeps(rig, walls_m, step_deg)
    return joint_step(base, qs, uvs, ws, settings, rig.body, source=_sim_source(rig))


def sim_laser_and_joint(rig: SimRig, base: Calibration, distances_m: Sequence[float], walls_m: Sequence[float],
                        step_deg: float, settings: JointFitSettings = JointFitSettings(),
                        rounds: int = 3) -> tuple[LaserResult, JointFit, Calibration]:
    """The rear scanner's laser plane and joint, alternated ``rounds`` times on the same frames.

    The laser targets are placed with the joint offset of the previous round (none at first),
    the joint is fitted with the laser plane of this round; the rounds remove the bias a joint
    offset leaves in a laser plane fitted as if the target faced the camera (each round shrinks
    it about eightfold).
    """
    target_uvs = []
    for d in distances_m:
        fp = rig.target_pair(d)
        target_uvs.append(stripe_uv(fp.on, fp.off))
        log.info("rendered the target at %.0f mm: stripe in %d columns", d * 1e3, len(target_uvs[-1]))
    qs, sweep_uvs, ws = _sim_sweeps(rig, walls_m, step_deg)
    cal = base
    for k in range(max(1, rounds)):
        laser = laser_step(cal, "plane", distances_m, target_uvs, source=_sim_source(rig))
        jf, cal = joint_step(laser.calibration, qs, sweep_uvs, ws, settings, rig.body, source=_sim_source(rig))
        log.info("round %d: d %.3f mm, tilt %+.4f deg, joint offset %+.4f deg", k + 1, cal.baseline_m * 1e3,
                 math.degrees(cal.tilt_rad), math.degrees(cal.joint_offset_rad))
    return LaserResult("plane", laser.fit, cal), jf, cal


def _sim_source(rig: SimRig) -> str:
    return f"sim {rig.scene.name} robot {rig.true_spec.id} ({rig.mount})"


# --- plots -------------------------------------------------------------------------------------------


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_intrinsics(fit: IntrinsicsFit, path: str | Path) -> None:
    """Reprojection residuals of every corner and the RMS of each view (PNG)."""
    plt = _pyplot()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.5))
    for name, r in fit.residuals_px.items():
        a1.scatter(r[:, 0], r[:, 1], s=4, label=name)
    a1.set_xlabel("residual x (px)")
    a1.set_ylabel("residual y (px)")
    a1.set_title(f"reprojection residuals, RMS {fit.rms_px:.3f} px")
    a1.set_aspect("equal")
    a1.grid(True, alpha=0.3)
    names = list(fit.per_view_rms_px) + [n for n, _ in fit.rejected]
    vals = list(fit.per_view_rms_px.values()) + [0.0] * len(fit.rejected)
    colors = ["tab:blue"] * len(fit.per_view_rms_px) + ["tab:red"] * len(fit.rejected)
    a2.bar(range(len(names)), vals, color=colors)
    a2.set_xticks(range(len(names)), names, rotation=70, fontsize=7)
    a2.set_ylabel("view RMS (px)")
    a2.set_title(f"{len(fit.views_used)} views used, {len(fit.rejected)} rejected (red)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_laser(result: LaserResult, path: str | Path) -> None:
    """Residuals of the laser fit against distance (PNG)."""
    plt = _pyplot()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.5))
    fit = result.fit
    if isinstance(fit, TwoDistanceFit):
        D = fit.distances_m
        a1.scatter(1.0 / D, fit.u_m * 1e3 if fit.focal_m != 1.0 else fit.u_m, s=3)
        x = np.linspace((1.0 / D).min(), (1.0 / D).max(), 50)
        a1.plot(x, (fit.f_d_m2 * x - fit.f_tan_m) * (1e3 if fit.focal_m != 1.0 else 1.0), "k-", lw=1)
        a1.set_xlabel("1 / D (1/m)")
        a1.set_ylabel("u (mm on the sensor)" if fit.focal_m != 1.0 else "u / f")
        a1.set_title(f"equation (4): d {fit.baseline_m * 1e3:.3f} mm, θ {math.degrees(fit.tilt_rad):+.3f}°")
        a2.scatter(D * 1e3, fit.residual_m * (1e6 if fit.focal_m != 1.0 else 1.0), s=3)
        a2.set_ylabel("u residual (µm on the sensor)" if fit.focal_m != 1.0 else "u/f residual")
    else:
        colors = np.where(fit.inliers, "tab:blue", "tab:red")
        a1.scatter(fit.points_cam[:, 2] * 1e3, -fit.points_cam[:, 1] * 1e3, s=2, c=colors)
        a1.set_xlabel("z, along the optical axis (mm)")
        a1.set_ylabel("−y, up (mm)")
        a1.set_title(f"plane: d {fit.baseline_m * 1e3:.3f} mm, θ {math.degrees(fit.tilt_rad):+.3f}°")
        a2.scatter(fit.distance_m * 1e3, fit.residual_m * 1e3, s=2, c=colors)
        a2.set_ylabel("distance from the plane (mm)")
        a2.set_title(f"RMS {fit.rms_m * 1e3:.3f} mm, {fit.inlier_fraction:.1%} inliers (outliers red)")
    a2.set_xlabel("target distance (mm)")
    for a in (a1, a2):
        a.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_joint(fit: JointFit, path: str | Path) -> None:
    """Wall residuals over the sweep before and after the joint fit (PNG)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    q = np.degrees(fit.joint_rad)
    ax.scatter(q, fit.residual_before_m[: len(q)] * 1e3, s=2, color="tab:red", label="nominal joint")
    ax.scatter(q, fit.residual_m * 1e3, s=2, color="tab:blue", label="calibrated joint")
    ax.set_xlabel("encoder reading (deg)")
    ax.set_ylabel("distance from the wall (mm)")
    ax.set_title(f"joint offset {math.degrees(fit.joint_offset_rad):+.3f}°, RMS {fit.rms_before_m * 1e3:.2f} → "
                 f"{fit.rms_m * 1e3:.3f} mm")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --- command line --------------------------------------------------------------------------------------


def _parse_board(text: str) -> tuple[int, int]:
    try:
        c, r = text.lower().split("x")
        return int(c), int(r)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected COLSxROWS of inner corners like 11x6, got {text!r}") from None


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--out", metavar="CAL.toml", help="write the calibration file")
    p.add_argument("--plot", metavar="FILE.png", help="write the residual plot (PNG)")
    p.add_argument("--calibration", metavar="IN.toml", help="start from this calibration (e.g. the intrinsics)")
    p.add_argument("--mount", choices=("front", "rear"), default=None,
                   help="scanner mounting when no --calibration or --sim gives it (default rear)")
    p.add_argument("--log-level", type=log_level, default=None, metavar="LEVEL",
                   help="logging: DEBUG, INFO, WARNING, ERROR (default INFO)")
    p.add_argument("-q", "--quiet", action="store_true", help="log warnings only (--log-level WARNING)")


def _sim_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("simulation")
    g.add_argument("--scene", "--sim", dest="sim", metavar="SCENE",
                   help="scene name or file: calibrate a simulated robot (--sim: the same)")
    g.add_argument("--robot", metavar="ID", help="robot id in the scene")
    g.add_argument("--scanner", choices=("front", "rear"), help="scanner of the robot (default: its default)")
    g.add_argument("--seed", type=int, default=0, help="sensor-noise seed (and perturbation seed)")
    g.add_argument("--random-perturbation", action="store_true",
                   help="draw the true geometry's error from --seed instead of the fixed defaults")
    g.add_argument("--perturb-baseline-mm", type=float, default=1.2, help="true baseline − nominal, mm")
    g.add_argument("--perturb-tilt-deg", type=float, default=-0.4, help="true tilt − nominal, degrees")
    g.add_argument("--perturb-joint-deg", type=float, default=0.7,
                   help="encoder zero error (reading − true angle), degrees")
    g.add_argument("--perturb-hinge-mm", type=float, nargs=2, default=(0.0, 0.0), metavar=("DX", "DZ"),
                   help="true hinge axis − nominal in base_link, mm")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="triscan-calibrate",
        description="Calibrate a triscan scanner: camera intrinsics, laser plane, bending joint. "
                    "Lengths in mm, angles in degrees, pixels in px.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    examples(parser, "triscan-calibrate intrinsics shots/*.jpg --board 11x6 --square-mm 13 --out cal.toml",
             "triscan-calibrate laser --scene paper_table1 --robot r1")

    p = sub.add_parser("intrinsics", help="camera matrix and distortion from chessboard or ChArUco views")
    examples(p, "triscan-calibrate intrinsics shots/*.jpg --board 11x6 --square-mm 13 --out cal.toml")
    p.add_argument("images", nargs="+", metavar="IMAGE", help="board views (any OpenCV format)")
    kind = p.add_mutually_exclusive_group(required=True)
    kind.add_argument("--board", type=_parse_board, metavar="COLSxROWS",
                      help="chessboard inner corners, columns x rows (e.g. 11x6)")
    kind.add_argument("--charuco", type=_parse_board, metavar="COLSxROWS",
                      help="ChArUco board squares, columns x rows (e.g. 7x5)")
    p.add_argument("--square-mm", type=float, required=True, help="square edge, mm")
    p.add_argument("--marker-mm", type=float, help="ChArUco marker edge, mm (default 0.75 x square)")
    p.add_argument("--dictionary", default="DICT_5X5_100", help="ChArUco ArUco dictionary (default DICT_5X5_100)")
    p.add_argument("--pixel-pitch-um", type=float, help="sensor pixel pitch, µm (gives the focal length in mm)")
    _common(p)

    p = sub.add_parser("laser", help="laser plane: two-distance (paper eq. 4) or RANSAC plane over >= 3 distances")
    examples(p, "triscan-calibrate laser near_on.png near_off.png mid_on.png mid_off.png far_on.png far_off.png "
             "--distances-mm 150 250 400 --calibration cal.toml --out cal.toml",
             "triscan-calibrate laser --scene paper_table1 --robot r1")
    p.add_argument("images", nargs="*", metavar="IMAGE", help="laser ON / OFF image pairs, one pair per distance")
    p.add_argument("--method", choices=("two-distance", "plane"), default="plane",
                   help="two-distance: the paper's fit of eq. (4); plane: RANSAC plane (default)")
    p.add_argument("--target-board", type=_parse_board, metavar="COLSxROWS",
                   help="the target is a chessboard (inner corners): its plane comes from its pose in each pair, "
                        "no distances needed (needs --square-mm and calibrated intrinsics)")
    p.add_argument("--square-mm", type=float, help="--target-board square edge, mm")
    p.add_argument("--vertical", action="store_true", help="the laser line runs vertically in the images")
    p.add_argument("--distances-mm", type=float, nargs="+", metavar="MM",
                   help="target distance of each pair along the optical axis, mm "
                        f"(sim defaults: {DEFAULT_TWO_DISTANCES_MM} / {DEFAULT_PLANE_DISTANCES_MM})")
    p.add_argument("--channel", default="red", help="stripe colour channel of colour images (red, green, blue, grey)")
    _sim_args(p)
    _common(p)

    p = sub.add_parser("joint", help="bending-joint zero (and hinge offset) from a sweep against a flat wall")
    examples(p, "triscan-calibrate joint --scene paper_table1 --robot r1 --out cal.toml")
    p.add_argument("images", nargs="*", metavar="IMAGE", help="laser ON / OFF image pairs, one pair per joint angle")
    p.add_argument("--joint-deg", type=float, nargs="+", metavar="DEG", help="encoder reading of each pair, degrees")
    p.add_argument("--vertical", action="store_true", help="the laser line runs vertically in the images")
    p.add_argument("--wall-mm", type=float, nargs="+", metavar="MM",
                   help=f"wall distance(s) from the scanner face, mm: one, or one per pair (sim default "
                        f"{DEFAULT_WALL_MM:.0f}; sim sweeps each)")
    p.add_argument("--fit-hinge", action="store_true", help="also fit the hinge offset (needs >= 2 wall distances)")
    p.add_argument("--step-deg", type=float, default=2.0, help="sim sweep step, degrees")
    p.add_argument("--channel", default="red", help="stripe colour channel of colour images")
    _sim_args(p)
    _common(p)
    return parser


def _setup_logging(level: str) -> None:
    root = logging.getLogger()
    if not any(isinstance(h, _StderrHandler) for h in root.handlers):
        h = _StderrHandler()
        h.setFormatter(logging.Formatter("triscan-calibrate: %(message)s"))
        root.addHandler(h)
    root.setLevel(getattr(logging, level))


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is now (``main`` may run many times in one process)."""

    def emit(self, record: logging.LogRecord) -> None:
        self.stream = sys.stderr
        super().emit(record)


def _rig(args: argparse.Namespace, camera: CameraModel | None = None) -> SimRig:
    from triscan.sim_scenes.scene import load_scene

    if not args.robot:
        raise SystemExit("triscan-calibrate: --sim needs --robot ID")
    scene = load_scene(args.sim)
    if args.random_perturbation:
        pert = Perturbation.random(args.seed)
    else:
        pert = Perturbation(args.perturb_baseline_mm * 1e-3, math.radians(args.perturb_tilt_deg),
                            math.radians(args.perturb_joint_deg),
                            (args.perturb_hinge_mm[0] * 1e-3, args.perturb_hinge_mm[1] * 1e-3))
    rig = SimRig(scene, args.robot, pert, args.seed, args.scanner, camera=camera)
    log.info("sim %s robot %s (%s): true baseline %.3f mm, tilt %+.3f deg, joint offset %+.3f deg "
             "(the calibration knows only the nominal %.3f mm, %+.3f deg)", scene.name, args.robot, rig.mount,
             rig.truth.baseline_m * 1e3, math.degrees(rig.truth.tilt_rad),
             math.degrees(rig.perturbation.joint_offset_rad), rig.nominal.baseline_m * 1e3,
             math.degrees(rig.nominal.tilt_rad))
    return rig


def _rig_and_base(args: argparse.Namespace) -> tuple[SimRig | None, Calibration]:
    """The simulated rig (with ``--sim``) and the calibration to start from.

    With ``--sim`` and ``--calibration``, the rig renders through the file's camera.
    """
    start = load_calibration(args.calibration) if args.calibration else None
    if start is not None:
        log.info("starting from %s (%s)", args.calibration, start.id)
    rig = _rig(args, start.camera if start is not None else None) if getattr(args, "sim", None) else None
    return rig, start if start is not None else _base(args, rig)


def _base(args: argparse.Namespace, rig: SimRig | None) -> Calibration:
    if rig is not None:
        return Calibration.from_geometry(rig.nominal, source=_sim_source(rig))
    return Calibration.from_geometry(ScannerGeometry.default(args.mount or "rear"))


def _load_pairs(paths: Sequence[str], what: str) -> list[tuple[np.ndarray, np.ndarray]]:
    if len(paths) % 2:
        raise SystemExit(f"triscan-calibrate: expected laser ON / OFF image pairs for {what}, got {len(paths)} images")
    out = []
    for on_p, off_p in zip(paths[0::2], paths[1::2], strict=True):
        images = []
        for p in (on_p, off_p):
            im = cv2.imread(p, cv2.IMREAD_UNCHANGED)
            if im is None:
                raise SystemExit(f"triscan-calibrate: cannot read image {p}")
            images.append(np.asarray(im))
        out.append((images[0], images[1]))
    return out


def _write(cal: Calibration, args: argparse.Namespace) -> None:
    if args.out:
        save_calibration(cal, args.out)
        log.info("wrote %s (id %s)", args.out, cal.id)


def _save_and_plot(args: argparse.Namespace, step: str, cal: Calibration, draw: Callable[[str], None]) -> None:
    """Write the calibration (``--out``) and the step's residual plot (``--plot``, or beside ``--out``)."""
    _write(cal, args)
    plot = _plot_path(args, step)
    if plot:
        draw(plot)
        log.info("residual plot %s", plot)


def _plot_path(args: argparse.Namespace, step: str) -> str | None:
    if args.plot:
        return str(args.plot)
    if args.out:
        return str(Path(args.out).with_suffix("")) + f"_{step}.png"
    return None


def json_safe(obj: Any) -> Any:
    """``obj`` with NaN and infinities replaced by None (strict JSON has no NaN)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj


def _compare(fit: float, truth: float | None, nominal: float | None, std: float) -> dict[str, float | None]:
    return {"fit": fit, "std": std, "truth": truth, "nominal": nominal,
            "error": None if truth is None else fit - truth}


def _laser_report(res: LaserResult, rig: SimRig | None, base: Calibration) -> dict[str, Any]:
    cal = res.calibration
    nom = base.nominal
    truth = rig.truth if rig else None
    return {
        "step": "laser", "method": res.method, "id": cal.id,
        "baseline_mm": _compare(cal.baseline_m * 1e3, truth.baseline_m * 1e3 if truth else None,
                                nom.baseline_m * 1e3 if nom else None, cal.uncertainty.baseline_m * 1e3),
        "tilt_deg": _compare(math.degrees(cal.tilt_rad), math.degrees(truth.tilt_rad) if truth else None,
                             math.degrees(nom.tilt_rad) if nom else None, math.degrees(cal.uncertainty.tilt_rad)),
        "roll_deg": math.degrees(cal.roll_rad),
        "rms_mm": cal.laser_rms_m * 1e3,
        "normal": [float(x) for x in cal.plane_cam.normal], "offset_mm": cal.plane_cam.offset_m * 1e3,
    }


def _joint_report(jf: JointFit, cal: Calibration, rig: SimRig | None) -> dict[str, Any]:
    p = rig.perturbation if rig else None
    return {
        "step": "joint", "id": cal.id,
        "joint_offset_deg": _compare(math.degrees(jf.joint_offset_rad),
                                     math.degrees(p.joint_offset_rad) if p else None, 0.0,
                                     math.degrees(jf.joint_offset_std_rad)),
        "hinge_offset_mm": {"fit": [float(x) * 1e3 for x in jf.hinge_offset_m],
                            "std": [float(x) * 1e3 for x in jf.hinge_offset_std_m],
                            "truth": [x * 1e3 for x in p.hinge_offset_m] if p else None},
        "rms_mm": jf.rms_m * 1e3, "rms_before_mm": jf.rms_before_m * 1e3,
        "baseline_mm": cal.baseline_m * 1e3, "tilt_deg": math.degrees(cal.tilt_rad),
    }


def _print_table(report: dict[str, Any]) -> None:
    print(f"{report['step']} calibration {report['id']}")
    print(f"  {'parameter':<18} {'fit':>12} {'± std':>10} {'truth':>10} {'nominal':>10} {'error':>10}")
    for k, v in report.items():
        if isinstance(v, dict) and "fit" in v and not isinstance(v["fit"], list):
            def f(x: float | None, w: int = 10) -> str:
                return f"{x:>{w}.4f}" if isinstance(x, float) and math.isfinite(x) else f"{'-':>{w}}"
            print(f"  {k:<18} {f(v['fit'], 12)} {f(v['std'])} {f(v['truth'])} {f(v['nominal'])} {f(v['error'])}")
    for k in ("rms_mm", "rms_before_mm", "roll_deg"):
        if k in report:
            print(f"  {k:<18} {report[k]:>12.4f}")


def _run_intrinsics(args: argparse.Namespace) -> int:
    views = []
    for path in args.images:
        img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
        if img is None:
            log.warning("cannot read %s: skipped", path)
            continue
        views.append((Path(path).name, img))
    pitch = args.pixel_pitch_um * 1e-6 if args.pixel_pitch_um else None
    board: tuple[int, int] | CharucoSpec = args.board
    if args.charuco:
        marker_mm = args.marker_mm if args.marker_mm else 0.75 * args.square_mm
        board = CharucoSpec(args.charuco, args.square_mm * 1e-3, marker_mm * 1e-3, args.dictionary)
    fit = fit_intrinsics(views, board, args.square_mm * 1e-3, pixel_pitch_m=pitch)
    for name, reason in fit.rejected:
        log.info("rejected %s: %s", name, reason)
        if not args.json:
            print(f"rejected {name}: {reason}")
    summary = fit.summary()
    _, base = _rig_and_base(args)
    unc = replace(base.uncertainty, fx_px=fit.std_px["fx"], fy_px=fit.std_px["fy"], cx_px=fit.std_px["cx"],
                  cy_px=fit.std_px["cy"])
    cal = base.updated(camera=fit.camera, intrinsics_method="charuco" if args.charuco else "chessboard",
                       intrinsics_rms_px=fit.rms_px,
                       uncertainty=unc, source=base.source or str(Path(args.images[0]).parent))
    _save_and_plot(args, "intrinsics", cal, lambda path: plot_intrinsics(fit, path))
    summary["id"] = cal.id
    if args.json:
        print(json.dumps(json_safe(summary)))
    else:
        print(f"fx {fit.camera.fx:.2f} ± {fit.std_px['fx']:.2f} px, fy {fit.camera.fy:.2f} ± {fit.std_px['fy']:.2f} px")
        print(f"cx {fit.camera.cx:.2f} ± {fit.std_px['cx']:.2f} px, cy {fit.camera.cy:.2f} ± {fit.std_px['cy']:.2f} px")
        print("dist " + " ".join(f"{x:+.5f}" for x in fit.camera.dist))
        print(f"RMS reprojection error {fit.rms_px:.3f} px over {len(fit.views_used)} views "
              f"({len(fit.rejected)} rejected)")
    return 0


def _run_laser(args: argparse.Namespace) -> int:
    rig, base = _rig_and_base(args)
    cfg = replace(CALIBRATION_STRIPE, channel=args.channel, vertical=args.vertical)
    if rig is not None:
        default = DEFAULT_TWO_DISTANCES_MM if args.method == "two-distance" else DEFAULT_PLANE_DISTANCES_MM
        dist = [d * 1e-3 for d in (args.distances_mm or default)]
        res = sim_laser(rig, base, args.method, dist)
    elif args.target_board:
        if args.method != "plane":
            raise SystemExit("triscan-calibrate laser: --target-board needs --method plane (a board at a pose "
                             "does not face the camera as equation (4) assumes)")
        if args.square_mm is None:
            raise SystemExit("triscan-calibrate laser: --target-board needs --square-mm")
        pairs = _load_pairs(args.images, "laser")
        views = []
        for i, (on, off) in enumerate(pairs):
            view, note = board_target_view(base.camera, on, off, args.target_board, args.square_mm * 1e-3, cfg)
            log.info("pair %d: %s, %d stripe pixels on it", i + 1, note, len(view.uv))
            views.append(view)
        res = laser_plane_step(base, views, source=str(Path(args.images[0]).parent))
    else:
        if not args.images or not args.distances_mm:
            raise SystemExit("triscan-calibrate laser: give --sim SCENE --robot ID, or IMAGES with --distances-mm")
        if len(args.images) != 2 * len(args.distances_mm):
            raise SystemExit(f"triscan-calibrate laser: expected one --distances-mm per image pair "
                             f"({len(args.images) / 2:g} pairs), got {len(args.distances_mm)}")
        pairs = _load_pairs(args.images, "laser")
        uvs = []
        for (on, off), d in zip(pairs, args.distances_mm, strict=True):
            uvs.append(stripe_uv(on, off, cfg))
            log.info("target at %.0f mm: stripe in %d columns", d, len(uvs[-1]))
        res = laser_step(base, args.method, [d * 1e-3 for d in args.distances_mm], uvs,
                         source=str(Path(args.images[0]).parent))
    _save_and_plot(args, "laser", res.calibration, lambda path: plot_laser(res, path))
    report = _laser_report(res, rig, base)
    if args.json:
        print(json.dumps(json_safe(report)))
    else:
        _print_table(report)
    return 0


def _run_joint(args: argparse.Namespace) -> int:
    rig, base = _rig_and_base(args)
    if base.mount != "rear":
        raise SystemExit("triscan-calibrate joint: only the rear scanner has a bending joint")
    settings = JointFitSettings(fit_hinge=args.fit_hinge)
    if rig is not None:
        walls = [w * 1e-3 for w in (args.wall_mm or [DEFAULT_WALL_MM])]
        if not args.calibration:
            log.info("no --calibration: calibrating the laser plane and the joint in turn (plane method, 3 rounds)")
            _, jf, cal = sim_laser_and_joint(rig, base, [d * 1e-3 for d in DEFAULT_PLANE_DISTANCES_MM], walls,
                                             args.step_deg, settings)
        else:
            jf, cal = sim_joint(rig, base, walls, args.step_deg, settings)
    else:
        if not args.images or not args.joint_deg or not args.wall_mm:
            raise SystemExit("triscan-calibrate joint: give --sim SCENE --robot ID, or IMAGES with --joint-deg "
                             "and --wall-mm")
        if len(args.images) != 2 * len(args.joint_deg):
            raise SystemExit(f"triscan-calibrate joint: expected one --joint-deg per image pair "
                             f"({len(args.images) / 2:g} pairs), got {len(args.joint_deg)}")
        pairs = _load_pairs(args.images, "joint")
        walls_mm = args.wall_mm * len(pairs) if len(args.wall_mm) == 1 else args.wall_mm
        if len(walls_mm) != len(pairs):
            raise SystemExit("triscan-calibrate joint: expected one --wall-mm, or one per image pair")
        cfg = replace(CALIBRATION_STRIPE, channel=args.channel, vertical=args.vertical)
        uvs = [stripe_uv(on, off, cfg) for on, off in pairs]
        jf, cal = joint_step(base, [math.radians(q) for q in args.joint_deg], uvs, [w * 1e-3 for w in walls_mm],
                             settings, source=str(Path(args.images[0]).parent))
    _save_and_plot(args, "joint", cal, lambda path: plot_joint(jf, path))
    report = _joint_report(jf, cal, rig)
    if args.json:
        print(json.dumps(json_safe(report)))
    else:
        _print_table(report)
        h = report["hinge_offset_mm"]
        print(f"  {'hinge_offset_mm':<18} {h['fit'][0]:>+8.3f} {h['fit'][1]:>+8.3f}  (truth {h['truth']})")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run ``triscan-calibrate`` with ``argv`` (default ``sys.argv[1:]``); returns the exit code."""
    args = build_parser().parse_args(argv)
    _setup_logging(args.log_level or ("WARNING" if args.quiet else "INFO"))
    run = {"intrinsics": _run_intrinsics, "laser": _run_laser, "joint": _run_joint}[args.command]
    try:
        return run(args)
    except CalibrationError as exc:
        print(f"triscan-calibrate: {exc}", file=sys.stderr)
        return 3
    except CalibrationFileError as exc:
        print(f"triscan-calibrate: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

