"""The renderer: what a robot's camera sees with its laser ON and OFF, and the ground truth.

Physics (numbers and why in ``docs/sim.md``):

- **Camera**: the agent's :class:`~triscan.agent.optics.CameraModel` (intrinsics, distortion)
  at ``base2map(robot pose) @ cam2base(geometry, joint)``; the robot's own cube is left out.
- **Ambient** (the OFF image, also under the ON image): one ray per pixel, Lambertian shading
  of a diffuse light ``ambient · ρ · shade(n)``, normalised so a white surface facing the camera
  shows the scene's ambient grey level; cached per camera pose (it is the expensive part).
- **Laser**: a fan of ``fan_deg`` from the mounted laser exit, cast as ``n_rays`` rays (not one
  per pixel); a Gaussian beam across the sheet, thinnest at its focus (1/e² full width
  ``thickness_m`` at ``focus_m``) widening with Rayleigh length ``rayleigh_m``; irradiance
  ``P / (fan · r) · √(2/π) / w(r) · cos i``, radiance ``ρ E / π``, grey level
  ``dn_per_radiance · L``. The first surface a fan ray hits is lit (the laser's shadow
  follows); a second ray from the camera checks that the camera sees the lit point. Each fan
  sample is splatted into the image as an anisotropic Gaussian (across the line: the beam's
  width projected through the surface's slant; along it: the sample spacing), blurred by the
  lens PSF and pixel area.
- **Other lasers**: any other robot's laser (all are 650 nm), a :class:`LaserSource` from its pose,
  joint and power, lights the scene and is seen by this camera through the same code path
  (:meth:`Renderer.lasers_dn`); its fan is cast without its own robot's cube, the camera's check
  without this robot's. The frame's :class:`Truth` stays the own line's; ``Truth.others`` says
  where the others' lines fell.
- **Sensor**: :func:`triscan.sim_scenes.sensor.expose` (shot + read noise, 8 bit, saturation).
- **Motion**: with ``speed_m_s`` the OFF frame is taken one frame period later, the robot
  having driven along its x axis (its heading).
"""

from __future__ import annotations

import logging
import math
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np

from triscan.agent.kinematics import RobotBody, base2map, cam2base, invert_transform
from triscan.agent.optics import CameraModel, ScannerGeometry
from triscan.sim_scenes.scene import RobotSpec, Scene
from triscan.sim_scenes.sensor import SensorConfig, expose
from triscan.sim_scenes.world import World

log = logging.getLogger(__name__)

FRAME_PERIOD_S = 1.0 / 30.0
BACKGROUND_FRACTION = 0.2
"""Where no surface is hit (beyond the floor) the camera sees a far room at this fraction of the ambient level."""


@dataclass(frozen=True)
class LaserConfig:
    """The line laser (a ``[laser]`` table of a scene overrides any of them).

    Attributes
    ----------
    power_mw : float
        Optical power, mW (1 mW: the paper's class-2 module).
    fan_deg : float
        Full fan angle, degrees.
    focus_m : float
        Distance of the beam waist from the laser exit, metres.
    thickness_m : float
        1/e² full width of the line at the focus, metres (the paper's ≈ 4 mm at 200 mm).
    rayleigh_m : float
        Rayleigh length of the (multimode, M² ≈ 100) beam across the sheet, metres.
    n_rays : float
        Rays cast along the fan (≈ 3 per image column).
    dn_per_radiance : float
        Grey levels at exposure 1 per W m⁻² sr⁻¹ of surface radiance (sensor responsivity at
        650 nm times exposure time, tuned: ``docs/sim.md``).
    """

    power_mw: float = 1.0
    fan_deg: float = 58.0
    focus_m: float = 0.200
    thickness_m: float = 0.004
    rayleigh_m: float = 0.150
    n_rays: float = 2048
    dn_per_radiance: float = 360.0

    def __post_init__(self) -> None:
        for name in ("fan_deg", "focus_m", "thickness_m", "rayleigh_m", "n_rays", "dn_per_radiance"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a number > 0, got {v!r}")
        if not (isinstance(self.power_mw, int | float) and 0 <= self.power_mw <= 5):
            raise ValueError(f"power_mw: expected 0 .. 5 mW, got {self.power_mw!r}")
        if not 1 <= self.fan_deg < 180:
            raise ValueError(f"fan_deg: expected 1 .. 180 deg, got {self.fan_deg}")
        if not 16 <= self.n_rays <= 65536:
            raise ValueError(f"n_rays: expected 16 .. 65536, got {self.n_rays}")

    def beam_radius_m(self, r_m: np.ndarray) -> np.ndarray:
        """1/e² half width of the line at distance ``r_m`` (N,) from the laser exit, metres."""
        w0 = self.thickness_m / 2.0
        return w0 * np.sqrt(1.0 + ((np.asarray(r_m) - self.focus_m) / self.rayleigh_m) ** 2)


def laser_config(scene: Scene, robot: RobotSpec, scanner: str) -> LaserConfig:
    """The laser of ``robot``'s ``scanner``: the scene's ``[laser]`` table, with the robot's
    ``laser_power_mw`` override on its default scanner."""
    laser = LaserConfig(**scene.laser)
    if robot.laser_power_mw is not None and scanner == robot.scanner:
        laser = replace(laser, power_mw=robot.laser_power_mw)
    return laser


@dataclass(frozen=True, eq=False)
class LaserSource:
    """A line laser at one instant, in the map frame: where its fan starts, how it opens, its beam.

    Any robot's laser (:meth:`Renderer.laser_source`, :func:`laser_source`); a renderer lights the
    scene with it and shows what its own camera sees (:meth:`Renderer.lasers_dn`).

    Attributes
    ----------
    origin_map : ndarray, shape (3,)
        The laser exit, map frame, metres.
    direction_map : ndarray, shape (3,)
        Unit direction of the fan's central ray, map frame.
    spread_map : ndarray, shape (3,)
        Unit vector in the fan's plane, perpendicular to ``direction_map``: the fan opens along it
        (±``fan_deg``/2); map frame.
    laser : LaserConfig
        Power, fan, beam and ``n_rays`` of this laser. Its ``dn_per_radiance`` is not used: how
        bright a lit surface looks is the *viewing* camera's responsivity.
    robot_id : str or None
        The robot carrying the laser: its cube is left out of the fan's rays (the laser exit sits
        on its face, which the bending joint moves into the static cube). None: nothing left out.
    name : str
        A label, ``"<robot>/<scanner>"`` for a robot's laser (the :class:`Truth` of its line says it).
    power_mw : float or None
        Optical power now, mW (on/off timing, modulation); None: ``laser.power_mw``.
    """

    origin_map: np.ndarray
    direction_map: np.ndarray
    spread_map: np.ndarray
    laser: LaserConfig = LaserConfig()
    robot_id: str | None = None
    name: str = ""
    power_mw: float | None = None

    def __post_init__(self) -> None:
        for fname in ("origin_map", "direction_map", "spread_map"):
            v = np.asarray(getattr(self, fname), dtype=np.float64)
            if v.shape != (3,) or not np.isfinite(v).all():
                raise ValueError(f"{fname}: expected a finite array of shape (3,), got {v!r}")
            object.__setattr__(self, fname, v)
        d, e = self.direction_map, self.spread_map
        if abs(float(np.linalg.norm(d)) - 1.0) > 1e-6 or abs(float(np.linalg.norm(e)) - 1.0) > 1e-6:
            raise ValueError("direction_map, spread_map: expected unit vectors")
        if abs(float(d @ e)) > 1e-6:
            raise ValueError(f"spread_map: expected perpendicular to direction_map, got d·e = {float(d @ e):.3g}")
        if self.power_mw is not None and not (math.isfinite(self.power_mw) and 0 <= self.power_mw <= 5):
            raise ValueError(f"power_mw: expected 0 .. 5 mW, got {self.power_mw!r}")

    @property
    def normal_map(self) -> np.ndarray:
        """(3,) unit normal of the laser plane, map frame (``direction × spread``)."""
        return np.cross(self.direction_map, self.spread_map)

    @property
    def power_w(self) -> float:
        """Optical power now, W."""
        return (self.laser.power_mw if self.power_mw is None else self.power_mw) * 1e-3

    def with_power(self, power_mw: float | None) -> LaserSource:
        """The same laser at another power (0: off)."""
        return replace(self, power_mw=power_mw)


def laser_source(geometry: ScannerGeometry, cam2map: np.ndarray, laser: LaserConfig, *,
                 robot_id: str | None = None, name: str = "", power_mw: float | None = None) -> LaserSource:
    """The laser of a scanner whose camera optical frame is at ``cam2map`` (4, 4).

    The fan's central ray is ``geometry.laser_direction_cam`` and it opens along the camera's x
    axis (the laser plane contains it), from ``geometry.laser_origin_cam``.
    """
    R, t = cam2map[:3, :3], cam2map[:3, 3]
    return LaserSource(R @ geometry.laser_origin_cam + t, R @ geometry.laser_direction_cam, R[:, 0].copy(),
                       laser, robot_id, name, power_mw)


@dataclass(frozen=True, eq=False)
class Truth:
    """Ground truth of one laser-ON frame (one entry per image column).

    Attributes
    ----------
    rows_px : ndarray, shape (W,)
        True sub-pixel row of the line's centre in each column; NaN where no line is seen.
    points_cam, points_base, points_map : ndarray, shape (W, 3)
        The true 3-D point of the line in each column: camera optical frame, base_link, map;
        metres; NaN where no line.
    object_id : ndarray, shape (W,)
        Index into ``labels`` of the object hit in each column, -1 where no line.
    triangle : ndarray, shape (W,)
        World-mesh triangle (the face) hit in each column, -1 where no line.
    amplitude_dn : ndarray, shape (W,)
        Expected peak of the line above ambient, grey levels before noise and clipping.
    labels : tuple of str
        Object names (``World.labels``).
    cam2base, base2map : ndarray, shape (4, 4)
        The camera pose of the frame.
    joint_rad : float
    samples_map : ndarray, shape (M, 3)
        Every lit point the camera sees (fan samples), map frame, metres.
    laser : str
        The laser whose line this is (:attr:`LaserSource.name`, ``"<robot>/<scanner>"``).
    others : tuple of Truth
        In the truth of a frame: where the other lasers' lines fell in it (one per
        :class:`LaserSource` given, same layout, their ``laser`` names them); empty otherwise.
    """

    rows_px: np.ndarray
    points_cam: np.ndarray
    points_base: np.ndarray
    points_map: np.ndarray
    object_id: np.ndarray
    triangle: np.ndarray
    amplitude_dn: np.ndarray
    labels: tuple[str, ...]
    cam2base: np.ndarray
    base2map: np.ndarray
    joint_rad: float
    samples_map: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    laser: str = ""
    others: tuple[Truth, ...] = ()

    @property
    def valid(self) -> np.ndarray:
        """(W,) bool, columns with a line."""
        return np.isfinite(self.rows_px)

    def to_json_dict(self) -> dict[str, Any]:
        """JSON form: mm and px, ``null`` where no line."""

        def col(a: np.ndarray, scale: float, nd: int) -> list[Any]:
            return [None if not math.isfinite(x) else round(float(x) * scale, nd) for x in a]

        return {
            "rows_px": col(self.rows_px, 1.0, 4),
            "points_cam_mm": [col(self.points_cam[:, i], 1000.0, 3) for i in range(3)],
            "points_base_mm": [col(self.points_base[:, i], 1000.0, 3) for i in range(3)],
            "object": [self.labels[i] if i >= 0 else None for i in self.object_id.tolist()],
            "triangle": self.triangle.tolist(),
            "amplitude_dn": col(self.amplitude_dn, 1.0, 2),
            "cam2base": np.round(self.cam2base, 6).tolist(),
            "base2map": np.round(self.base2map, 6).tolist(),
            "joint_deg": round(math.degrees(self.joint_rad), 4),
        } | ({"others": [{"laser": o.laser, "rows_px": col(o.rows_px, 1.0, 4)} for o in self.others]}
             if self.others else {})


@dataclass(frozen=True, eq=False)
class FramePair:
    """A laser-ON and a laser-OFF frame and the truth of the ON frame.

    ``on`` and ``off`` are uint8 (H, W) grey (the red channel the agent uses) or (H, W, 3) BGR.
    ``truth.others`` says where other lasers' lines fell in the ON frame, ``others_off`` in the
    OFF frame.
    """

    on: np.ndarray
    off: np.ndarray
    truth: Truth
    others_off: tuple[Truth, ...] = ()


def _empty_truth(W: int, labels: tuple[str, ...], c2b: np.ndarray, b2m: np.ndarray, q: float,
                 laser: str = "") -> Truth:
    nan3 = np.full((W, 3), np.nan)
    return Truth(np.full(W, np.nan), nan3, nan3.copy(), nan3.copy(), np.full(W, -1), np.full(W, -1),
                 np.zeros(W), labels, c2b, b2m, q, laser=laser)


class Renderer:
    """Renders one robot's scanner in a scene.

    Parameters
    ----------
    scene : Scene
    robot_id : str
    scanner : "front", "rear" or None
        None: the robot's default scanner.
    seed : int
        Seeds the sensor noise: the same seed and calls give the same frames.
    camera : CameraModel, optional
        Replace the default OV7670 model (e.g. a calibrated one with distortion).
    sensor, laser : settings, optional
        Replace the scene's ``[sensor]`` / ``[laser]`` settings.
    world : World, optional
        Share one world between renderers of the same scene.
    ambient_step : int
        The ambient (OFF) image is ray cast on a grid of every ``ambient_step`` pixels and
        interpolated (2: a quarter of the rays; the ambient is smooth and cancels in ON − OFF).
    """

    def __init__(
        self, scene: Scene, robot_id: str, scanner: str | None = None, seed: int = 0, *,
        camera: CameraModel | None = None, sensor: SensorConfig | None = None,
        laser: LaserConfig | None = None, world: World | None = None, body: RobotBody = RobotBody(),
        cache_size: int = 8, ambient_step: int = 2,
    ) -> None:
        self.scene = scene
        self.robot = scene.robot(robot_id)
        self.scanner = self.robot.scanner if scanner is None else scanner
        if self.scanner not in self.robot.scanners:
            raise ValueError(f"robot {robot_id}: expected a scanner in {list(self.robot.scanners)}, got {scanner!r}")
        geometry = self.robot.geometry(self.scanner)
        self.geometry: ScannerGeometry = geometry if camera is None else replace(geometry, camera=camera)
        self.body = body
        self.sensor = sensor if sensor is not None else SensorConfig(**scene.sensor)
        self.laser = laser if laser is not None else laser_config(scene, self.robot, self.scanner)
        self.world = world if world is not None else World(scene, body)
        self._caster = self.world.caster(exclude_robot=self.robot.id)
        self._own_label = self.world.label_id(f"robot:{self.robot.id}")
        self.rng = np.random.default_rng(seed)
        cam = self.geometry.camera
        self.width_px, self.height_px = cam.width_px, cam.height_px
        if ambient_step not in (1, 2, 4) or cam.width_px % ambient_step or cam.height_px % ambient_step:
            raise ValueError(f"ambient_step: expected 1, 2 or 4 dividing the image size, got {ambient_step}")
        self._amb_step = ambient_step
        k = ambient_step
        vv, uu = np.mgrid[0 : cam.height_px // k, 0 : cam.width_px // k]
        uv = np.column_stack([uu.ravel(), vv.ravel()]).astype(np.float64) * k + (k - 1) / 2.0
        rays = cam.pixels_to_rays(uv)
        self._pixel_rays_cam = (rays / np.linalg.norm(rays, axis=1, keepdims=True)).astype(np.float32)
        self._ambient_cache: OrderedDict[tuple[float, ...], np.ndarray] = OrderedDict()
        self._cache_size = cache_size
        self._fans: dict[tuple[float, float], tuple[np.ndarray, np.ndarray]] = {}

    # --- poses -----------------------------------------------------------------------------

    def base2map(self, pose: tuple[float, float, float] | None = None) -> np.ndarray:
        """base_link to map at ``pose = (x_m, y_m, yaw_rad)``; None: the scene's pose."""
        if pose is None:
            pose = (self.robot.x_m, self.robot.y_m, self.robot.yaw_rad)
        return base2map(*pose)

    def cam2base(self, joint_rad: float = 0.0) -> np.ndarray:
        return cam2base(self.geometry, joint_rad if self.geometry.mount == "rear" else 0.0, self.body)

    # --- ambient ---------------------------------------------------------------------------

    def ambient_dn(self, cam2map: np.ndarray) -> np.ndarray:
        """Expected ambient image (H, W) float32 in grey levels at ``cam2map`` (cached per pose)."""
        key = tuple(np.round(cam2map[:3, :].ravel(), 9).tolist())
        img = self._ambient_cache.get(key)
        if img is not None:
            self._ambient_cache.move_to_end(key)
            return img
        R, t = cam2map[:3, :3].astype(np.float32), cam2map[:3, 3]
        rc = self._pixel_rays_cam
        # three broadcasts beat BLAS on (N, 3) @ (3, 3) by 10x (and keep BLAS threads out)
        dirs = rc[:, 0:1] * R[:, 0] + rc[:, 1:2] * R[:, 1] + rc[:, 2:3] * R[:, 2]
        hit, refl, up, cos_view = self._caster.cast_shading(t, dirs)
        shade = (np.float32(1.0 / 3.0) * (1.0 + up) + np.float32(2.0 / 3.0) * np.minimum(cos_view, 1.0))
        level = np.float32(self.scene.ambient)
        img = np.where(hit, level * refl * shade, level * np.float32(BACKGROUND_FRACTION))
        k = self._amb_step
        img = img.reshape(self.height_px // k, self.width_px // k).astype(np.float32)
        if k > 1:
            img = cv2.resize(img, (self.width_px, self.height_px), interpolation=cv2.INTER_LINEAR)
        if self.sensor.psf_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.sensor.psf_sigma_px)
        self._ambient_cache[key] = img
        if len(self._ambient_cache) > self._cache_size:
            self._ambient_cache.popitem(last=False)
        return img

    # --- lasers ----------------------------------------------------------------------------

    def _fan(self, laser: LaserConfig) -> tuple[np.ndarray, np.ndarray]:
        """Fan angles (N,) rad and their (cos, sin) (N, 2) of a laser's ``n_rays`` (cached)."""
        key = (float(laser.n_rays), float(laser.fan_deg))
        fan = self._fans.get(key)
        if fan is None:
            half = math.radians(laser.fan_deg) / 2.0
            phi = np.linspace(-half, half, int(laser.n_rays))
            fan = self._fans[key] = (phi, np.column_stack([np.cos(phi), np.sin(phi)]))
        return fan

    def laser_source(self, joint_rad: float = 0.0, pose: tuple[float, float, float] | None = None,
                     power_mw: float | None = None) -> LaserSource:
        """This renderer's own laser at a joint angle (rad) and pose (None: the scene's), as a
        :class:`LaserSource` another robot's renderer can be lit by."""
        return self._own_source(self.cam2map(joint_rad, pose), power_mw)

    def _own_source(self, cam2map: np.ndarray, power_mw: float | None) -> LaserSource:
        return laser_source(self.geometry, cam2map, self.laser, robot_id=self.robot.id,
                            name=f"{self.robot.id}/{self.scanner}", power_mw=power_mw)

    def laser_dn(
        self, cam2map: np.ndarray, power_mw: float | None = None, c2b: np.ndarray | None = None,
        b2m: np.ndarray | None = None, joint_rad: float = 0.0,
    ) -> tuple[np.ndarray, Truth]:
        """Expected image (H, W) float32 of the own laser in grey levels above ambient, and its truth."""
        c2b = np.eye(4) if c2b is None else c2b
        b2m = cam2map if b2m is None else b2m
        return self._light(self._own_source(cam2map, power_mw), cam2map, c2b, b2m, joint_rad)

    def lasers_dn(
        self, cam2map: np.ndarray, sources: Sequence[LaserSource], c2b: np.ndarray | None = None,
        b2m: np.ndarray | None = None, joint_rad: float = 0.0,
    ) -> tuple[np.ndarray, tuple[Truth, ...]]:
        """Expected image (H, W) float32 of other lasers lighting the scene as this camera sees them.

        Parameters
        ----------
        cam2map : ndarray, shape (4, 4)
            This camera's optical frame in map.
        sources : sequence of LaserSource
            The lasers, each at its power now (0: off, nothing is cast).
        c2b, b2m : ndarray, shape (4, 4), optional
            This camera's pose split into camera→base_link and base_link→map (for the truths).
        joint_rad : float
            This camera's joint angle (recorded in the truths).

        Returns
        -------
        image : ndarray, shape (H, W), float32
            Their light summed, grey levels above ambient at exposure 1.
        truths : tuple of Truth
            Per source, where its line fell in this image (``laser`` = its name).
        """
        W, H = self.width_px, self.height_px
        c2b = np.eye(4) if c2b is None else c2b
        b2m = cam2map if b2m is None else b2m
        img = np.zeros((H, W), dtype=np.float32)
        truths: list[Truth] = []
        for src in sources:
            part, tr = self._light(src, cam2map, c2b, b2m, joint_rad)
            img += part
            truths.append(tr)
        return img, tuple(truths)

    def _light(self, source: LaserSource, cam2map: np.ndarray, c2b: np.ndarray, b2m: np.ndarray,
               joint_rad: float) -> tuple[np.ndarray, Truth]:
        """One laser lights the scene and this camera sees it: the image (H, W) float32 in grey
        levels above ambient, and the truth of its line in this camera.

        The fan is cast without the laser's robot's cube; the camera's check (the lit point is the
        first thing on its ray) and the projection are this camera's, without this robot's cube. The
        surface radiance becomes grey levels by this camera's ``dn_per_radiance``.
        """
        W, H = self.width_px, self.height_px
        power_w = source.power_w
        img = np.zeros(H * W, dtype=np.float32)
        truth = _empty_truth(W, tuple(self.world.labels), c2b, b2m, joint_rad, source.name)
        if power_w <= 0:
            return img.reshape(H, W), truth
        R, t = cam2map[:3, :3], cam2map[:3, 3]
        origin = source.origin_map
        fan_phi, cos_sin = self._fan(source.laser)
        dirs = cos_sin @ np.stack([source.direction_map, source.spread_map])
        own = source.robot_id == self.robot.id
        fan_caster = self._caster if own else self.world.caster(exclude_robot=source.robot_id)
        hits = fan_caster.cast(origin, dirs)
        if not own:  # this camera never sees its own robot's cube (its casts leave it out)
            hits.triangle[hits.object_id == self._own_label] = -1
        P = origin + np.where(hits.hit, hits.t_m, 1.0)[:, None] * dirs
        # camera visibility: the lit point must be the first thing on the camera's ray
        v = P - t
        dist = np.linalg.norm(v, axis=1)
        ok = hits.hit & (dist > 1e-4)
        u_dirs = np.where(ok[:, None], v / np.where(ok, dist, 1.0)[:, None], dirs)
        seen = self._caster.cast(t, u_dirs)
        ok &= seen.t_m >= dist - 5e-4
        P_cam = (P - t) @ R
        ok &= P_cam[:, 2] > 1e-4
        cam = self.geometry.camera
        uv = np.full((len(P), 2), np.nan)
        if ok.any():
            uv[ok] = cam.project(P_cam[ok])
        ok &= np.isfinite(uv[:, 0]) & (uv[:, 0] > -3) & (uv[:, 0] < W + 2) & (uv[:, 1] > -20) & (uv[:, 1] < H + 19)
        # physics of the lit spot
        r = hits.t_m
        beam = source.laser
        w = beam.beam_radius_m(np.where(ok, r, beam.focus_m))
        cos_i = np.clip(-np.einsum("ij,ij->i", hits.normal, dirs), 0.0, 1.0)
        fan = math.radians(beam.fan_deg)
        with np.errstate(divide="ignore", invalid="ignore"):
            E = power_w / (fan * r) * math.sqrt(2.0 / math.pi) / w * cos_i
        amp = np.where(ok, self.laser.dn_per_radiance * hits.reflectivity * E / math.pi, 0.0)
        ok &= amp > 1e-3
        # across the line: the beam's sigma (w/2) on the slanted surface, projected
        nL = source.normal_map
        ndot = hits.normal @ nL
        tang = nL[None, :] - ndot[:, None] * hits.normal
        tnorm = np.maximum(np.linalg.norm(tang, axis=1), 0.05)
        sig_surf = (w / 2.0) / tnorm
        P2_cam = ((P + tang / tnorm[:, None] * sig_surf[:, None]) - t) @ R
        e = np.full_like(uv, np.nan)
        if ok.any():
            e[ok] = cam.project(P2_cam[ok]) - uv[ok]
        ok &= np.isfinite(e[:, 0])
        idx = np.flatnonzero(ok)
        if idx.size == 0:
            return img.reshape(H, W), truth
        # segments: neighbouring fan samples on the same surface
        Pk, nk = P[idx], hits.normal[idx]
        step = np.linalg.norm(np.diff(Pk, axis=0), axis=1)
        dphi = float(fan_phi[1] - fan_phi[0]) if len(fan_phi) > 1 else 1.0
        same = (
            (np.diff(idx) == 1)
            & (hits.object_id[idx][1:] == hits.object_id[idx][:-1])
            & (np.einsum("ij,ij->i", nk[1:], nk[:-1]) > 0.995)
            & (step < np.maximum(3e-3, 6.0 * r[idx][1:] * dphi))
        )
        seg = np.concatenate([[0], np.cumsum(~same)])
        uvk = uv[idx]
        prev_same = np.concatenate([[False], same])
        next_same = np.concatenate([same, [False]])
        i_prev = np.where(prev_same, np.arange(len(idx)) - 1, np.arange(len(idx)))
        i_next = np.where(next_same, np.arange(len(idx)) + 1, np.arange(len(idx)))
        chord = uvk[i_next] - uvk[i_prev]
        span = np.maximum(i_next - i_prev, 1)
        ds = np.linalg.norm(chord, axis=1) / span
        alone = (i_next == i_prev)
        ds = np.where(alone, 1.0, ds)
        a = np.where(alone[:, None], np.array([1.0, 0.0]),
                     chord / np.maximum(np.linalg.norm(chord, axis=1), 1e-12)[:, None])
        b = np.column_stack([-a[:, 1], a[:, 0]])
        ek = e[idx]
        sig_perp = np.maximum(np.abs(ek[:, 0] * a[:, 1] - ek[:, 1] * a[:, 0]), 0.05)
        blur2 = self.sensor.psf_sigma_px**2 + 1.0 / 12.0
        sp = np.sqrt(sig_perp**2 + blur2)
        sa = np.sqrt(np.maximum(ds, 0.3) ** 2 + blur2)
        peak = amp[idx] * sig_perp / sp  # the blur spreads the same energy wider
        steep = self._columns(img, seg, uvk, a, sp, peak)
        if steep.any():  # near-vertical pieces of line and lone samples: 2-D splats
            weight = peak * ds / (math.sqrt(2.0 * math.pi) * sa)
            k = np.flatnonzero(steep)
            self._splat(img, uvk[k], a[k], b[k], sp[k], sa[k], weight[k])
        self._fill_truth(truth, idx, seg, uvk, P_cam, P, hits, peak, c2b)
        object.__setattr__(truth, "samples_map", P[idx])
        return img.reshape(H, W), truth

    def _columns(self, img: np.ndarray, seg: np.ndarray, uvk: np.ndarray, a: np.ndarray,
                 sp: np.ndarray, peak: np.ndarray) -> np.ndarray:
        """Add the line column by column where it is not steep; return the samples left to splat.

        Between neighbouring samples of a segment, each image column crossed gets a vertical
        Gaussian (sigma ``sp / |a_x|``, the ridge's cross-section seen along the column).
        """
        W, H = self.width_px, self.height_px
        n = len(uvk)
        pair = np.flatnonzero(seg[1:] == seg[:-1])
        chord = uvk[pair + 1] - uvk[pair]
        lat = np.abs(chord[:, 0]) / np.maximum(np.linalg.norm(chord, axis=1), 1e-12)
        flat_pair = lat >= 0.3
        covered = np.zeros(n, dtype=bool)
        covered[pair[flat_pair]] = True
        covered[pair[flat_pair] + 1] = True
        pair = pair[flat_pair]
        if pair.size:
            ua, ub = uvk[pair, 0], uvk[pair + 1, 0]
            lo = np.maximum(np.ceil(np.minimum(ua, ub)).astype(np.int64), 0)
            hi = np.minimum(np.floor(np.maximum(ua, ub) - 1e-9).astype(np.int64), W - 1)
            cnt = np.maximum(hi - lo + 1, 0)
            rep = np.repeat(np.arange(pair.size), cnt)
            if rep.size:
                cols = lo[rep] + (np.arange(rep.size) - np.repeat(np.cumsum(cnt) - cnt, cnt))
                i0, i1 = pair[rep], pair[rep] + 1
                s = (cols - ua[rep]) / (ub[rep] - ua[rep])
                v = uvk[i0, 1] + s * (uvk[i1, 1] - uvk[i0, 1])
                ax = np.maximum(np.abs(a[i0, 0] + s * (a[i1, 0] - a[i0, 0])), 0.3)
                sv = (sp[i0] + s * (sp[i1] - sp[i0])) / ax
                pk = peak[i0] + s * (peak[i1] - peak[i0])
                rv = int(min(math.ceil(3.5 * float(sv.max())), 80))
                dv = np.arange(-rv, rv + 1)
                rows = np.rint(v).astype(np.int64)[:, None] + dv[None, :]
                g = np.exp(-0.5 * ((rows - v[:, None]) / sv[:, None]) ** 2) * pk[:, None]
                inside = (rows >= 0) & (rows < H)
                img += np.bincount((rows * W + cols[:, None])[inside], weights=g[inside],
                                   minlength=H * W).astype(np.float32)
        return ~covered

    def _splat(self, img: np.ndarray, uv: np.ndarray, a: np.ndarray, b: np.ndarray,
               sp: np.ndarray, sa: np.ndarray, weight: np.ndarray) -> None:
        """Add anisotropic Gaussians (centres uv (N, 2), along a / across b) into img (H*W,)."""
        W, H = self.width_px, self.height_px
        ext_v = 3.5 * np.sqrt((sp * b[:, 1]) ** 2 + (sa * a[:, 1]) ** 2)
        ext_u = 3.5 * np.sqrt((sp * b[:, 0]) ** 2 + (sa * a[:, 0]) ** 2)
        rv = int(min(math.ceil(float(ext_v.max())), 60))
        ru = int(min(math.ceil(float(ext_u.max())), 60))
        u0 = np.rint(uv[:, 0]).astype(np.int64)
        v0 = np.rint(uv[:, 1]).astype(np.int64)
        dv, du = np.mgrid[-rv : rv + 1, -ru : ru + 1]
        dv = dv.ravel().astype(np.float32)
        du = du.ravel().astype(np.float32)
        chunk = max(1, 600_000 // dv.size)
        for s in range(0, len(uv), chunk):
            sl = slice(s, s + chunk)
            cu = (u0[sl, None] + du[None, :].astype(np.int64))
            cv = (v0[sl, None] + dv[None, :].astype(np.int64))
            xu = cu - uv[sl, 0:1]
            xv = cv - uv[sl, 1:2]
            along = xu * a[sl, 0:1] + xv * a[sl, 1:2]
            across = xu * b[sl, 0:1] + xv * b[sl, 1:2]
            g = np.exp(-0.5 * ((along / sa[sl, None]) ** 2 + (across / sp[sl, None]) ** 2)) * weight[sl, None]
            inside = (cu >= 0) & (cu < W) & (cv >= 0) & (cv < H) & (g > 1e-4)
            img += np.bincount((cv * W + cu)[inside], weights=g[inside], minlength=H * W).astype(np.float32)

    def _fill_truth(self, truth: Truth, idx: np.ndarray, seg: np.ndarray, uvk: np.ndarray,
                    P_cam: np.ndarray, P_map: np.ndarray, hits: Any, peak: np.ndarray, c2b: np.ndarray) -> None:
        """Per column: interpolate the brightest segment crossing it (fan samples ~3 per column)."""
        W = self.width_px
        pair = np.flatnonzero(seg[1:] == seg[:-1])
        best = np.full(W, -np.inf)
        if pair.size:
            i0, i1 = pair, pair + 1
            ua, ub = uvk[i0, 0], uvk[i1, 0]
            lo = np.ceil(np.minimum(ua, ub)).astype(np.int64)
            hi = np.floor(np.maximum(ua, ub) - 1e-9).astype(np.int64)
            # a column exactly on a sample belongs to the pair starting there
            lo = np.maximum(lo, 0)
            hi = np.minimum(hi, W - 1)
            n = np.maximum(hi - lo + 1, 0)
            rep = np.repeat(np.arange(pair.size), n)
            if rep.size:
                cols = lo[rep] + (np.arange(rep.size) - np.repeat(np.cumsum(n) - n, n))
                du = ub[rep] - ua[rep]
                s = np.where(np.abs(du) > 1e-12, (cols - ua[rep]) / np.where(np.abs(du) > 1e-12, du, 1.0), 0.0)
                g0, g1 = idx[i0[rep]], idx[i1[rep]]
                Pc = P_cam[g0] + s[:, None] * (P_cam[g1] - P_cam[g0])
                Pm = P_map[g0] + s[:, None] * (P_map[g1] - P_map[g0])
                amp = peak[i0[rep]] + s * (peak[i1[rep]] - peak[i0[rep]])
                order = np.argsort(amp, kind="stable")  # brightest written last wins
                cols, Pc, Pm, amp, g0 = cols[order], Pc[order], Pm[order], amp[order], g0[order]
                truth.points_cam[cols] = Pc
                truth.points_map[cols] = Pm
                truth.amplitude_dn[cols] = amp
                truth.object_id[cols] = hits.object_id[g0]
                truth.triangle[cols] = hits.triangle[g0]
                best[cols] = amp
        v = np.isfinite(truth.points_cam[:, 0])
        if v.any():
            uv = self.geometry.camera.project(truth.points_cam[v])
            rows = uv[:, 1]
            inside = (rows >= -0.5) & (rows <= self.height_px - 0.5)
            cols_v = np.flatnonzero(v)
            truth.rows_px[cols_v[inside]] = rows[inside]
            out = cols_v[~inside]
            truth.points_cam[out] = np.nan
            truth.points_map[out] = np.nan
            truth.object_id[out] = -1
            truth.triangle[out] = -1
            truth.amplitude_dn[out] = 0.0
            vv = np.isfinite(truth.points_cam[:, 0])
            truth.points_base[vv] = truth.points_cam[vv] @ c2b[:3, :3].T + c2b[:3, 3]

    # --- frames ----------------------------------------------------------------------------

    def expected_dn(
        self, joint_rad: float = 0.0, laser_on: bool = True, *, pose: tuple[float, float, float] | None = None,
        power_mw: float | None = None, others: Sequence[LaserSource] = (),
    ) -> tuple[np.ndarray, np.ndarray, Truth]:
        """Noise-free ambient and laser images (H, W) float32 in grey levels, and the truth.

        ``others``: other lasers lighting the scene now (:class:`LaserSource`); their light is in
        the laser image and ``truth.others`` says where their lines fell; the truth is the own line's.
        """
        c2b = self.cam2base(joint_rad)
        b2m = self.base2map(pose)
        c2m = b2m @ c2b
        amb = self.ambient_dn(c2m)
        if laser_on:
            las, truth = self.laser_dn(c2m, power_mw, c2b, b2m, joint_rad)
        else:
            las = np.zeros_like(amb)
            truth = _empty_truth(self.width_px, tuple(self.world.labels), c2b, b2m, joint_rad,
                                 f"{self.robot.id}/{self.scanner}")
        if others:
            other_img, other_truths = self.lasers_dn(c2m, others, c2b, b2m, joint_rad)
            las = las + other_img
            object.__setattr__(truth, "others", other_truths)
        return amb, las, truth

    def sensor_at(self, exposure: float | None = None, gain: float | None = None) -> SensorConfig:
        """The sensor settings with ``exposure`` (relative to nominal) and ``gain`` replaced where given."""
        if exposure is None and gain is None:
            return self.sensor
        return replace(self.sensor, exposure=self.sensor.exposure if exposure is None else float(exposure),
                       gain=self.sensor.gain if gain is None else float(gain))

    def _expose(self, amb: np.ndarray, las: np.ndarray, color: str, sensor: SensorConfig | None = None) -> np.ndarray:
        sensor = self.sensor if sensor is None else sensor
        if color == "grey":
            return expose(amb + las, self.rng, sensor)
        stack = np.stack([amb, amb, amb + las], axis=-1)  # BGR: the 650 nm line is red only
        return expose(stack, self.rng, sensor)

    def render_frame(
        self, joint_rad: float = 0.0, laser_on: bool = True, *, pose: tuple[float, float, float] | None = None,
        power_mw: float | None = None, color: str = "grey", others: Sequence[LaserSource] = (),
        exposure: float | None = None, gain: float | None = None,
    ) -> tuple[np.ndarray, Truth]:
        """One exposed frame, uint8 (H, W) grey or (H, W, 3) BGR, and its truth.

        ``others``: other lasers lighting the scene now (see :meth:`expected_dn`). ``exposure``
        (relative to nominal, 1 = 1/30 s) and ``gain`` replace the sensor's for this frame
        (None: the sensor's).
        """
        _check_color(color)
        amb, las, truth = self.expected_dn(joint_rad, laser_on, pose=pose, power_mw=power_mw, others=others)
        return self._expose(amb, las, color, self.sensor_at(exposure, gain)), truth

    def render_pair(
        self, joint_rad: float = 0.0, laser_on: bool = True, *, pose: tuple[float, float, float] | None = None,
        speed_m_s: float = 0.0, frame_dt_s: float = FRAME_PERIOD_S, power_mw: float | None = None,
        color: str = "grey", others: Sequence[LaserSource] = (), others_off: Sequence[LaserSource] | None = None,
        exposure: float | None = None, gain: float | None = None,
    ) -> FramePair:
        """A laser-ON frame then a laser-OFF frame (``laser_on=False``: both OFF).

        Parameters
        ----------
        joint_rad : float
            Bending-joint angle (rear scanner), radians.
        pose : (x_m, y_m, yaw_rad), optional
            Robot pose in map; None: the scene's.
        speed_m_s : float
            Robot speed along its heading; the OFF frame is ``frame_dt_s`` later.
        color : "grey" or "bgr"
        others : sequence of LaserSource
            Other robots' lasers lighting the scene during the ON frame (each at its power then).
        others_off : sequence of LaserSource, optional
            ... during the OFF frame; None: the same as ``others`` (a laser on in both frames
            cancels in ON − OFF, as far as the noise lets it).
        exposure, gain : float, optional
            Both frames' exposure (relative to nominal) and gain, replacing the sensor's.
        """
        _check_color(color)
        sensor = self.sensor_at(exposure, gain)
        if pose is None:
            pose = (self.robot.x_m, self.robot.y_m, self.robot.yaw_rad)
        amb, las, truth = self.expected_dn(joint_rad, laser_on, pose=pose, power_mw=power_mw)
        c2b, b2m = truth.cam2base, truth.base2map
        others_img = np.zeros_like(amb)
        if others:
            others_img, truths_on = self.lasers_dn(b2m @ c2b, others, c2b, b2m, joint_rad)
            las = las + others_img
            object.__setattr__(truth, "others", truths_on)
        on = self._expose(amb, las, color, sensor)
        b2m_off, moved = b2m, speed_m_s != 0.0
        if moved:
            x, y, yaw = pose
            step = speed_m_s * frame_dt_s
            b2m_off = self.base2map((x + step * math.cos(yaw), y + step * math.sin(yaw), yaw))
            amb_off = self.ambient_dn(b2m_off @ c2b)
        else:
            amb_off = amb
        if others_off is None and not moved:  # the same light in the OFF frame, from the same place
            las_off, truths_off = others_img, truth.others
        else:
            off_sources = others if others_off is None else others_off
            las_off, truths_off = self.lasers_dn(b2m_off @ c2b, off_sources, c2b, b2m_off, joint_rad)
        off = self._expose(amb_off, las_off, color, sensor)
        return FramePair(on, off, truth, truths_off)

    def cam2map(self, joint_rad: float = 0.0, pose: tuple[float, float, float] | None = None) -> np.ndarray:
        """Camera optical frame to map."""
        return self.base2map(pose) @ self.cam2base(joint_rad)

    def map2cam(self, joint_rad: float = 0.0, pose: tuple[float, float, float] | None = None) -> np.ndarray:
        return invert_transform(self.cam2map(joint_rad, pose))


def _check_color(color: str) -> None:
    if color not in ("grey", "bgr"):
        raise ValueError(f"color: expected 'grey' or 'bgr', got {color!r}")
