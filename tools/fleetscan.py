"""An in-process fleet scan of a scene: the Profiles its robots would publish, and what the light showed.

:func:`scan_scene` sweeps every robot's rear scanner as ``triscan-agent --sim`` would, without
Zenoh, pseudo-terminals or processes — for benchmarks and tests that need many arenas quickly:

- the simulator's :class:`~triscan.sim_scenes.render.Renderer` renders the laser ON/OFF pair at
  each joint angle of the sweep, at the robot's *true* pose (the same physics, noise and seeds
  as the simulated camera);
- the agent's own pure code turns each pair into points:
  :func:`~triscan.agent.stripe.extract_stripe` with the agent's default
  :class:`~triscan.agent.stripe.StripeConfig`, then :func:`triscan.agent.heads.profile_arrays`
  with the nominal scan head :func:`~triscan.agent.heads.make_heads` builds;
- a :class:`~triscan.protocol.Profile` is built as ``Agent.capture_profile`` builds it, with the
  pose the robot would *report*: its true pose plus an odometry error drawn once per robot (σ
  as given, as the simulated firmware draws it at power-on) and that covariance
  (:func:`~triscan.agent.odometry.covariance6`); the joint angle is the encoder's reading (0.1°
  steps); then a :class:`~triscan.protocol.SweepDone` per sweep.

The service's ingest path is exercised by feeding these Profiles, encoded and decoded
(:func:`~triscan.protocol.encode` / :func:`~triscan.protocol.decode`), to the fusion core.

From the renderer's per-column :class:`~triscan.sim_scenes.render.Truth` of every frame the scan
also keeps what light showed: the lit points the camera saw (map frame), the object each lies on
and its surface class (:func:`surface_classes`), per robot (:class:`LitSurfaces`).
:func:`observed_surfaces` and :func:`deciding_observed` compare them with the surfaces that
decide a true obstacle's verdict (:mod:`triscan.tools.truth`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from triscan.agent.camera import NOMINAL_EXPOSURE_US, CameraError, Exposure, Frame
from triscan.agent.exposure import ExposureController, ExposureSettings, pair_levels
from triscan.agent.heads import make_heads, profile_arrays, ray_origins
from triscan.agent.kinematics import RobotBody
from triscan.agent.odometry import covariance6, wrap_angle
from triscan.agent.stripe import StripeConfig, extract_stripe, split_segments
from triscan.agent.sweep import SweepPlan
from triscan.protocol import Pose, Profile, SweepDone
from triscan.sim_scenes.mcu_sim import JointSettings
from triscan.sim_scenes.render import FRAME_PERIOD_S, Renderer
from triscan.sim_scenes.scene import Scene
from triscan.sim_scenes.world import FLOOR_LABEL, World
from triscan.tools.truth import EDGE_BAND_M, PIT_LIT_BELOW_M, TrueObstacle, object_shape

log = logging.getLogger(__name__)

#: how often the scan logs its progress, s
PROGRESS_PERIOD_S = 2.0
#: the epoch of the simulated clock when none is given (2024-01-01 UTC), ns
DEFAULT_START_NS = 1_704_067_200 * 1_000_000_000


#: a lit point is extractable when its line's expected peak is this many times the extractor's threshold
#: (the extractor smooths the line before thresholding: a peak just at the threshold is lost about half the time)
VISIBLE_CONTRAST = 1.5
#: ... and its line lies at least this far inside the image's top and bottom rows, px (a line centred on
#: the edge row is half outside the image: the extractor cannot centre it)
VISIBLE_BORDER_PX = 3.0


@dataclass(frozen=True, eq=False)
class LitSurfaces:
    """The lit points one robot's camera saw over a scan (one per image column with a line).

    Attributes
    ----------
    points_map : ndarray, shape (K, 3)
        True 3-D points, map frame, m.
    normals_map : ndarray, shape (K, 3)
        The hit triangle's unit normal as the world mesh has it: out of a solid, up from the
        floor, into the pit for a pit's walls and bottom.
    label : ndarray of str, shape (K,)
        The object hit: its name, ``"floor"`` or ``"robot:<id>"``.
    surface : ndarray of str, shape (K,)
        Its surface class (:func:`surface_classes`).
    amplitude_dn : ndarray, shape (K,)
        Expected peak of the line above ambient, grey levels (before noise and clipping).
    joint_rad : ndarray, shape (K,)
        The joint angle of the frame, rad.
    threshold_dn : ndarray, shape (K,)
        The peak threshold the agent's stripe extractor applied to that frame, grey levels: a line
        dimmer than it cannot have been seen (0 for the ray-cast scanner, which sees every lit point).
    border_px : ndarray, shape (K,)
        How far the line's true row lies from the image's top or bottom edge, px (a line centred on
        the edge is half outside the image; inf for the ray-cast scanner, which has no image).
    segment_px : ndarray, shape (K,)
        Columns in the segment of the line this column belongs to, chained over the columns whose
        expected peak reaches the extractor's threshold as the extractor chains its centres
        (:func:`~triscan.agent.stripe.split_segments`): the extractor drops segments shorter than its
        ``min_segment_px`` (inf for the ray-cast scanner).
    """

    points_map: np.ndarray
    normals_map: np.ndarray
    label: np.ndarray
    surface: np.ndarray
    amplitude_dn: np.ndarray
    joint_rad: np.ndarray
    threshold_dn: np.ndarray
    border_px: np.ndarray
    segment_px: np.ndarray

    def __len__(self) -> int:
        return len(self.points_map)

    def extractable(self, min_segment_px: int = StripeConfig.min_segment_px) -> np.ndarray:
        """(K,) bool: the lit points the agent's stripe extractor can have found.

        Its line's expected peak is at least :data:`VISIBLE_CONTRAST` (1.5) times the threshold the
        extractor applied to the frame, its row at least :data:`VISIBLE_BORDER_PX` (3 px) inside the
        image's top and bottom edges, and it lies on a segment of at least ``min_segment_px`` columns
        (the extractor drops shorter ones as specks: the lit top of a post 7 columns wide is lost).
        Every point of the ray-cast scanner is.
        """
        return ((self.amplitude_dn >= VISIBLE_CONTRAST * self.threshold_dn) & (self.border_px >= VISIBLE_BORDER_PX)
                & (self.segment_px >= min_segment_px))

    @classmethod
    def concat(cls, parts: list[LitSurfaces]) -> LitSurfaces:
        """All of ``parts`` as one."""
        if not parts:
            e = np.zeros((0, 3))
            return cls(e, e.copy(), np.zeros(0, dtype=str), np.zeros(0, dtype=str), np.zeros(0), np.zeros(0),
                       np.zeros(0), np.zeros(0), np.zeros(0))
        return cls(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(cls)))


def segment_columns(rows_px: np.ndarray, seen: np.ndarray, config: StripeConfig) -> np.ndarray:
    """Columns (W,) in the line segment each image column's true line belongs to (0 where none).

    Parameters
    ----------
    rows_px : ndarray, shape (W,)
        The line's true row in each column, px, NaN where none.
    seen : ndarray of bool, shape (W,)
        Columns bright enough for the extractor.
    config : StripeConfig
        The extractor's chaining: ``max_jump_px``, ``max_gap_px`` (segments are not dropped here).
    """
    rows = np.where(seen & np.isfinite(rows_px), rows_px, np.nan)
    labels = split_segments(rows, config.max_jump_px, config.max_gap_px, 1)
    size = np.bincount(labels[labels >= 0], minlength=1)
    return np.where(labels >= 0, size[np.maximum(labels, 0)], 0).astype(np.float64)


@dataclass(frozen=True, eq=False)
class FleetScan:
    """Everything one :func:`scan_scene` produced.

    Attributes
    ----------
    scene : Scene
    profiles : tuple of Profile
        In capture order, robot by robot.
    sweeps : tuple of SweepDone
        One per robot.
    true_poses, reported_poses : dict
        Robot id → (x_m, y_m, yaw_rad) in map: where it stands, and what its odometry says.
    odometry_error : dict
        Robot id → (dx_m, dy_m, dyaw_rad), reported minus true.
    lit : dict
        Robot id → :class:`LitSurfaces`.
    pairs : int
        Frame pairs rendered.
    elapsed_s : float
        Wall time of the scan, s.
    """

    scene: Scene
    profiles: tuple[Profile, ...]
    sweeps: tuple[SweepDone, ...]
    true_poses: dict[str, tuple[float, float, float]]
    reported_poses: dict[str, tuple[float, float, float]]
    odometry_error: dict[str, tuple[float, float, float]]
    lit: dict[str, LitSurfaces] = field(default_factory=dict)
    pairs: int = 0
    elapsed_s: float = 0.0

    @property
    def pairs_per_s(self) -> float:
        return self.pairs / self.elapsed_s if self.elapsed_s > 0 else math.nan

    @property
    def messages(self) -> list[Profile | SweepDone]:
        """Every robot's Profiles followed by its SweepDone, robot by robot (as the robots publish them)."""
        out: list[Profile | SweepDone] = []
        for done in self.sweeps:
            out += [p for p in self.profiles if p.robot_id == done.robot_id]
            out.append(done)
        return out

    def lit_points(self, robots: list[str] | None = None) -> LitSurfaces:
        """The lit points of ``robots`` (None: all) as one :class:`LitSurfaces`."""
        ids = list(self.lit) if robots is None else robots
        return LitSurfaces.concat([self.lit[r] for r in ids if r in self.lit])


class _NoCamera:
    """The scan head's camera slot: the scan renders its frames itself."""

    width_px = 640
    height_px = 480

    def grab(self) -> Frame:
        raise CameraError("fleetscan renders its frames with the simulator; this head has no camera")

    def flush(self, n: int = 1) -> None:
        del n

    @property
    def exposure(self) -> None:
        """No exposure control: the scan renders at the scene's exposure."""
        return None

    @property
    def exposure_latency_frames(self) -> int:
        return 0

    def set_exposure(self, exposure: Exposure) -> Exposure:
        raise CameraError("fleetscan", "this head has no camera, hence no exposure control")

    def close(self) -> None:
        pass


# ----------------------------------------------------------------------------- surfaces


def _direction(local_xy: np.ndarray) -> np.ndarray:
    along_x = np.abs(local_xy[:, 0]) >= np.abs(local_xy[:, 1])
    return np.where(along_x, np.where(local_xy[:, 0] >= 0, "+x", "-x"), np.where(local_xy[:, 1] >= 0, "+y", "-y"))


def _rotate(yaw_rad: float, vec_xy: np.ndarray) -> np.ndarray:
    """Map-frame vectors (N, 2) into a frame turned by ``yaw_rad``."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.column_stack([c * vec_xy[:, 0] + s * vec_xy[:, 1], -s * vec_xy[:, 0] + c * vec_xy[:, 1]])


def surface_classes(world: World) -> np.ndarray:
    """The surface class (F,) of every triangle of the world mesh.

    ``"floor"``; ``"top"`` / ``"bottom"`` where the normal points up / down (a ramp's slope is its
    top); a vertical face by its outward direction in the object's frame, ``"+x"``, ``"-x"``,
    ``"+y"``, ``"-y"`` (robots' cubes too, in their base_link); a cylinder's mantle ``"side"``; a
    pit's bottom ``"bottom"`` and its walls ``"wall+x"`` … ``"wall-y"`` by the side of the pit
    they stand on (their outward direction, away from the pit's inside).
    """
    n = world.mesh.face_normals
    out = np.full(len(n), "", dtype="<U8")
    objects = {o.name: o for o in world.scene.objects}
    robots = {f"robot:{r.id}": r for r in world.scene.robots}
    for part, label in enumerate(world.labels):
        idx = np.flatnonzero(world.object_index == part)
        if label == FLOOR_LABEL:
            out[idx] = "floor"
            continue
        nz = n[idx, 2]
        obj = objects.get(label)
        yaw = obj.yaw_rad if obj is not None else robots[label].yaw_rad
        kind = obj.kind if obj is not None else "box"
        if kind == "hole":
            walls = np.char.add("wall", _direction(_rotate(yaw, -n[idx, :2])))
            out[idx] = np.where(nz > 0.5, "bottom", walls)
            continue
        side = np.full(len(idx), "side") if kind == "cylinder" else _direction(_rotate(yaw, n[idx, :2]))
        out[idx] = np.where(nz > 0.1, "top", np.where(nz < -0.1, "bottom", side))
    return out


def _object_names(obj: Any, pts: np.ndarray, nrm: np.ndarray, surf: np.ndarray, edge_band_m: float,
                  min_points: int, face_above_m: float | None = None) -> set[str]:
    """The surface names (truth's vocabulary) of one object's lit points seen at least ``min_points`` times.

    A pit's walls and bottom count only where lit deeper than
    :data:`~triscan.tools.truth.PIT_LIT_BELOW_M`; ``"face above"`` is a face lit above ``face_above_m``.
    """
    if obj.kind == "hole":
        deep = pts[:, 2] < -PIT_LIT_BELOW_M
        pts, nrm, surf = pts[deep], nrm[deep], surf[deep]
    names: list[str] = [str(x) for x in surf]
    faces = np.isin(surf, ("+x", "-x", "+y", "-y", "side"))
    if face_above_m is not None:
        names += ["face above"] * int((faces & (pts[:, 2] > face_above_m)).sum())
    if obj.kind == "cylinder":
        side = surf == "side"
        local = _rotate(obj.yaw_rad, nrm[side, :2])
        names += [f"side{d}" for d in _direction(local)]
        # 30-degree sectors of the outward normal: two opposite ones are never seen from one place
        sector = np.floor(np.degrees(np.arctan2(local[:, 1], local[:, 0])) % 360.0 / 30.0).astype(int) % 12
        n_sec = np.bincount(sector, minlength=12)
        if ((n_sec >= min_points) & (np.roll(n_sec, 6) >= min_points)).any():
            names += ["opposite sides"] * min_points
    if obj.kind != "hole":
        # a face just below its top edge: the ramp's high face ends at its full height too
        top_z = obj.z_m + obj.size_m[2]
        names += [f"{x}@top" for x in surf[faces & (pts[:, 2] >= top_z - edge_band_m)]]
        top = surf == "top"
        local = _rotate(obj.yaw_rad, pts[top, :2] - [obj.x_m, obj.y_m])
        for ax, col in (("x", 0), ("y", 1)):
            h = obj.size_m[0] / 2 if obj.kind == "cylinder" else obj.size_m[col] / 2
            names += [f"top@+{ax}"] * int((local[:, col] >= h - edge_band_m).sum())
            names += [f"top@-{ax}"] * int((local[:, col] <= -(h - edge_band_m)).sum())
    counts: dict[str, int] = {}
    for name in names:
        counts[name] = counts.get(name, 0) + 1
    return {k for k, c in counts.items() if c >= min_points}


def observed_surfaces(scan: FleetScan, obstacle: TrueObstacle, *, robots: list[str] | None = None,
                      min_points: int = 3, min_amplitude_dn: float = 0.0, edge_band_m: float = EDGE_BAND_M,
                      rim_band_m: float = 0.025, gap_tolerance_m: float = 0.01,
                      extractable_only: bool = False) -> set[str]:
    """The surfaces of a true obstacle that the scan lit within some camera's view.

    Names follow :mod:`triscan.tools.truth`: a raised object's ``"top"``, faces ``"+x"`` …
    (cylinders ``"side"``, ``"side+x"`` … and ``"opposite sides"``), ``"top@+x"`` … (its top within ``edge_band_m`` of
    that edge), ``"+x@top"`` … and ``"side@top"`` (a face within ``edge_band_m`` below the top
    edge), ``"face above"`` (a face lit above :attr:`TrueObstacle.face_above_m`); a pit's
    ``"bottom"``, ``"wall+x"`` … (lit deeper than :data:`~triscan.tools.truth.PIT_LIT_BELOW_M`)
    and ``"rim+x"`` … (floor within
    ``rim_band_m`` outside that edge, along it); a gateway's ``"floor"`` (floor whose distances to
    the two footprints add up to at most the gap plus ``gap_tolerance_m``: between them) and
    ``"<object>:<surface>"`` of its two objects.

    Parameters
    ----------
    scan : FleetScan
    obstacle : TrueObstacle
    robots : list of str, optional
        Count only these robots' views (None: all).
    min_points : int
        A surface counts as observed with at least this many lit points (columns).
    min_amplitude_dn : float
        Ignore lit points dimmer than this (expected peak above ambient, grey levels).
    extractable_only : bool
        Count only the lit points the extractor can have found (:meth:`LitSurfaces.extractable`).
    """
    lit = scan.lit_points(robots)
    keep = lit.amplitude_dn >= min_amplitude_dn
    if extractable_only:
        keep &= lit.extractable()
    pts, nrm, label, surf = lit.points_map[keep], lit.normals_map[keep], lit.label[keep], lit.surface[keep]
    objects = {o.name: o for o in scan.scene.objects}
    if obstacle.kind == "gateway":
        a, b = (objects[n] for n in obstacle.parts)
        out: set[str] = set()
        for o in (a, b):
            m = label == o.name
            out |= {f"{o.name}:{n}" for n in _object_names(o, pts[m], nrm[m], surf[m], edge_band_m, min_points)}
        floor = label == FLOOR_LABEL
        if floor.any():
            xy = pts[floor, :2]
            da, db = object_shape(a).signed_distance(xy), object_shape(b).signed_distance(xy)
            between = (da > 0) & (db > 0) & (da + db <= obstacle.width_m + gap_tolerance_m)
            if int(between.sum()) >= min_points:
                out.add("floor")
        return out
    obj = objects[obstacle.parts[0] if obstacle.parts else obstacle.name]
    m = label == obj.name
    out = _object_names(obj, pts[m], nrm[m], surf[m], edge_band_m, min_points, obstacle.face_above_m)
    if obj.kind == "hole":
        floor = label == FLOOR_LABEL
        local = _rotate(obj.yaw_rad, pts[floor, :2] - [obj.x_m, obj.y_m])
        for ax, col in (("x", 0), ("y", 1)):
            h, other = obj.size_m[col] / 2, obj.size_m[1 - col] / 2
            along = np.abs(local[:, 1 - col]) <= other
            for sign, name in ((1.0, f"rim+{ax}"), (-1.0, f"rim-{ax}")):
                v = sign * local[:, col]
                if int((along & (v > h) & (v <= h + rim_band_m)).sum()) >= min_points:
                    out.add(name)
    return out


def deciding_observed(scan: FleetScan, obstacle: TrueObstacle, **options: Any) -> bool:
    """Whether every surface of one of the obstacle's deciding alternatives was observed.

    ``options`` go to :func:`observed_surfaces`.
    """
    seen = observed_surfaces(scan, obstacle, **options)
    return any(alt <= seen for alt in obstacle.deciding)


# ----------------------------------------------------------------------------- the scan


def _robot_seed(seed: int, k: int, what: int) -> int:
    return int(np.random.SeedSequence([int(seed), int(k), int(what)]).generate_state(1, np.uint64)[0] >> 1)


def scan_scene(
    scene: Scene, seed: int = 0, sweep: SweepPlan = SweepPlan(), odometry_sigma_m: float = 0.004,
    odometry_sigma_rad: float = math.radians(0.4), robots: list[str] | None = None, *,
    stripe: StripeConfig = StripeConfig(), start_time_ns: int = DEFAULT_START_NS, exposure_control: bool = False,
) -> FleetScan:
    """Sweep every robot's rear scanner (module docstring) and collect Profiles, SweepDones and light.

    Parameters
    ----------
    scene : Scene
    seed : int
        Seeds the sensor noise (per robot) and the odometry errors: the same seed, scene and
        plan give the same Profiles.
    sweep : SweepPlan
        The joint plan (default −30° … +30° in 1° steps: 61 pairs per robot).
    odometry_sigma_m, odometry_sigma_rad : float
        σ of the reported pose's error in x and y (m) and in yaw (rad), drawn once per robot.
    robots : list of str, optional
        The robots that scan (None: all). A robot without a rear scanner takes one shot with
        its default scanner, as ``run_sweep`` does.
    stripe : StripeConfig
        The extractor's settings (the agent's default).
    start_time_ns : int
        Epoch of the simulated clock (capture times advance by the agent's pair timing).
    exposure_control : bool
        Choose each pair's exposure as the agent does with ``exposure_control = true``
        (:class:`~triscan.agent.exposure.ExposureController`, fed back pair by pair); each Profile
        carries it, a frame longer than the period takes its whole periods (the flushed frames
        one, as the agent asks them) and the lit light's amplitude is scaled with it.

    Returns
    -------
    FleetScan
    """
    ids = [r.id for r in scene.robots] if robots is None else list(robots)
    for rid in ids:
        scene.robot(rid)  # KeyError naming the scene's robots
    body = RobotBody()
    joint = JointSettings()
    world = World(scene, body)
    classes = surface_classes(world)
    normals = np.asarray(world.mesh.face_normals)
    labels = np.asarray(world.labels)
    profiles: list[Profile] = []
    sweeps: list[SweepDone] = []
    true_poses, reported, errors, lit = {}, {}, {}, {}
    total = sum(len(sweep.angles_rad(body)) if "rear" in scene.robot(r).scanners else 1 for r in ids)
    t0 = last_log = time.perf_counter()
    pairs = 0
    for k, rid in enumerate(ids):
        spec = scene.robot(rid)
        scanner = "rear" if "rear" in spec.scanners else spec.scanner
        geometry = spec.geometry(scanner)
        head = make_heads((scanner,), {scanner: _NoCamera()}, {scanner: geometry}, None)[scanner]
        renderer = Renderer(scene, rid, scanner, seed=_robot_seed(seed, k, 0), world=world, body=body)
        # the odometry error, drawn once per robot as the simulated firmware does at power-on
        err_rng = np.random.default_rng(_robot_seed(seed, k, 17))
        ex, ey, eyaw = (s * float(err_rng.standard_normal()) for s in
                        (odometry_sigma_m, odometry_sigma_m, odometry_sigma_rad))
        true_pose = (spec.x_m, spec.y_m, spec.yaw_rad)
        pose = (spec.x_m + ex, spec.y_m + ey, wrap_angle(spec.yaw_rad + eyaw))
        cov = covariance6(tuple(np.diag([odometry_sigma_m**2, odometry_sigma_m**2, odometry_sigma_rad**2]).ravel()))
        true_poses[rid], reported[rid], errors[rid] = true_pose, pose, (ex, ey, eyaw)
        boot_id = _robot_seed(seed, k, 1)
        angles = sweep.angles_rad(body) if scanner == "rear" else np.array([0.0])
        t_ns = start_time_ns
        start_ns, first_seq, n_points = t_ns, 0, 0
        parts: list[LitSurfaces] = []
        measured = 0.0
        ctl = ExposureController(ExposureSettings(), Exposure(renderer.sensor.exposure * NOMINAL_EXPOSURE_US,
                                                              renderer.sensor.gain)) if exposure_control else None
        for seq, q in enumerate(angles):
            q = float(q)
            e = ctl.current if ctl is not None else None
            periods = 1 if e is None else e.frame_periods()
            # the agent's timing: move and settle, then ON (one frame flushed) and OFF (one flushed)
            move_s = abs(q - measured) / joint.speed_rad_s + sweep.settle_s if scanner == "rear" else 0.0
            t_ns += round((move_s + FRAME_PERIOD_S) * 1e9)
            capture_ns = t_ns
            t_ns += round((2 * periods + 1) * FRAME_PERIOD_S * 1e9)
            if e is None:
                pair = renderer.render_pair(q if scanner == "rear" else 0.0)
            else:
                pair = renderer.render_pair(q if scanner == "rear" else 0.0,
                                            exposure=e.exposure_us / NOMINAL_EXPOSURE_US, gain=e.gain)
            pairs += 1
            # what the encoder reads (0.1 deg steps), as the agent records it
            measured = (round(q / joint.encoder_rad) * joint.encoder_rad) if scanner == "rear" else 0.0
            measured = float(np.clip(measured, body.joint_min_rad, body.joint_max_rad))
            st = extract_stripe(pair.on, pair.off, stripe)
            if ctl is not None:
                ctl.update(pair_levels(pair.on, pair.off, st.centers, st.peak, st.threshold,
                                       ctl.settings.ambient_quantile))
            c2b = head.cam2base(measured, body)
            points, intensity, quality = profile_arrays(st, head, measured, body, c2b)
            camera_origin, laser_origin = ray_origins(head, measured, body, c2b)
            profiles.append(Profile(
                robot_id=rid, boot_id=boot_id, seq=seq, sweep_id=1, capture_time_ns=capture_ns,
                joint_rad=measured, scanner=scanner, points=points, intensity=intensity, quality=quality,
                pose=Pose(x_m=pose[0], y_m=pose[1], yaw_rad=pose[2]), pose_covariance=cov,
                calibration_id=head.calibration_id, camera_origin_m=camera_origin, laser_origin_m=laser_origin,
                exposure_us=None if e is None else e.exposure_us, gain=None if e is None else e.gain,
            ))
            n_points += len(points)
            tr = pair.truth
            v = np.flatnonzero(tr.valid & (tr.triangle >= 0))
            tri = tr.triangle[v]
            # the light as this pair's exposure imaged it (the amplitudes are at the sensor's own)
            scale = 1.0 if e is None else e.relative / (renderer.sensor.exposure * renderer.sensor.gain)
            parts.append(LitSurfaces(tr.points_map[v].astype(np.float64), normals[tri], labels[tr.object_id[v]],
                                     classes[tri], scale * tr.amplitude_dn[v].astype(np.float64), np.full(len(v), q),
                                     np.full(len(v), float(st.threshold)),
                                     np.minimum(tr.rows_px[v], pair.on.shape[0] - 1 - tr.rows_px[v]),
                                     segment_columns(tr.rows_px, tr.amplitude_dn >= st.threshold, stripe)[v]))
            now = time.perf_counter()
            if now - last_log >= PROGRESS_PERIOD_S:
                log.info("fleet scan %s: robot %s (%d/%d), %d/%d pairs, %.1f pairs/s", scene.name, rid, k + 1,
                         len(ids), pairs, total, pairs / (now - t0))
                last_log = now
        lit[rid] = LitSurfaces.concat(parts)
        sweeps.append(SweepDone(
            robot_id=rid, boot_id=boot_id, sweep_id=1, scanner=scanner, first_seq=first_seq,
            last_seq=max(first_seq, len(angles) - 1), profiles=len(angles), points=n_points, frames_dropped=0,
            start_time_ns=start_ns, duration_s=(t_ns - start_ns) * 1e-9,
            joint_start_rad=profiles[-len(angles)].joint_rad, joint_end_rad=profiles[-1].joint_rad,
        ))
    elapsed = time.perf_counter() - t0
    log.info("fleet scan %s: %d robots, %d pairs in %.1f s (%.1f pairs/s)", scene.name, len(ids), pairs, elapsed,
             pairs / elapsed if elapsed > 0 else math.nan)
    return FleetScan(scene, tuple(profiles), tuple(sweeps), true_poses, reported, errors, lit, pairs, elapsed)


def raycast_scene(scene: Scene, seed: int = 0, odometry_sigma_m: float = 0.004,
                  odometry_sigma_rad: float = math.radians(0.4), settings: Any = None) -> FleetScan:
    """The same as :func:`scan_scene` with the ideal ray-cast scanner (:mod:`triscan.sim_scenes.raycast`)
    instead of the renderer and the stripe extractor: ten times faster, for benchmarks and tests over
    many arenas. What its lasers lit in view is collected as :func:`scan_scene` collects it.
    """
    from triscan.sim_scenes.raycast import Lit, RaycastSettings, sweep_profiles

    s = settings or RaycastSettings(odometry_sigma_m=odometry_sigma_m, odometry_sigma_rad=odometry_sigma_rad)
    world = World(scene, RobotBody())
    lit = Lit()
    t0 = time.perf_counter()
    msgs = sweep_profiles(scene, s, seed=seed, lit=lit)
    elapsed = time.perf_counter() - t0
    profiles = tuple(m for m in msgs if isinstance(m, Profile))
    sweeps = tuple(m for m in msgs if isinstance(m, SweepDone))
    by_robot: dict[str, list[LitSurfaces]] = {}
    raycast_lit(world, lit, by_robot)
    true_poses = {r.id: (r.x_m, r.y_m, r.yaw_rad) for r in scene.robots}
    reported = {p.robot_id: (p.pose.x_m, p.pose.y_m, p.pose.yaw_rad) for p in profiles}
    errors = {rid: tuple(float(a - b) for a, b in zip(reported[rid], true_poses[rid], strict=True))
              for rid in reported}
    return FleetScan(scene, profiles, sweeps, true_poses, reported, errors,  # type: ignore[arg-type]
                     {rid: LitSurfaces.concat(parts) for rid, parts in by_robot.items()}, len(profiles), elapsed)


def raycast_lit(world: World, lit: Any, by_robot: dict[str, list[LitSurfaces]]) -> None:
    """Append what the ray-cast scanner lit in ``world`` (a ``raycast.Lit``) to ``by_robot``, per robot."""
    classes = surface_classes(world)
    normals = np.asarray(world.mesh.face_normals)
    labels = np.asarray(world.labels)
    for rid, pts, tri, joint in zip(lit.robot, lit.points, lit.triangle, lit.joint_rad, strict=True):
        by_robot.setdefault(rid, []).append(LitSurfaces(
            pts, normals[tri], labels[world.object_index[tri]], classes[tri], np.full(len(pts), 100.0),
            np.full(len(pts), joint), np.zeros(len(pts)), np.full(len(pts), np.inf), np.full(len(pts), np.inf)))


def feed_through_wire(f: Any, messages: Any) -> None:
    """Give a :class:`~triscan.fusion.fuser.Fuser` ``messages`` as the fusion service receives them:
    each Profile and SweepDone encoded and decoded (the wire's codec) first."""
    from triscan.protocol import decode, encode

    for msg in messages:
        got = decode(encode(msg))
        if isinstance(got, Profile):
            f.ingest(got)
        elif isinstance(got, SweepDone):
            f.end_sweep(got)


def fuse_through_wire(messages: Any, settings: Any = None) -> Any:
    """A :class:`~triscan.fusion.fuser.Fuser` fed ``messages`` as the fusion service receives them
    (:func:`feed_through_wire`); the fleet is aligned at the end
    (:meth:`~triscan.fusion.fuser.Fuser.realign`). ``settings`` is a
    :class:`~triscan.fusion.settings.FusionSettings` (None: the defaults).
    """
    from triscan.fusion.fuser import Fuser
    from triscan.fusion.settings import FusionSettings

    f = Fuser(settings or FusionSettings())
    feed_through_wire(f, messages)
    f.realign()
    return f
