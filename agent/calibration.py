"""The calibration file every agent uses: camera, laser plane and joint, with uncertainties.

A :class:`Calibration` holds what ``triscan-calibrate`` measured (SI units inside); the agent
loads it with :func:`load_calibration` and stamps :attr:`Calibration.id` into every Profile, so
each point can be traced to the calibration that made it. The file is TOML, written by hand by
:func:`save_calibration` (atomically: a temporary file renamed over the target) with units in
every key name; see ``docs/calibration.md`` for the format.

The ``id`` is a content hash (``cal-`` + 16 hex digits of SHA-256 over the file's text without
the ``id`` line), so two files with the same content share an id and any edit shows up as a
mismatch (logged as a warning on load; the id written in the file is kept). Numbers are written
with 12 significant digits; a calibration loaded and saved again keeps its id, and its values
agree with the original's to about 1e-12 (the laser normal is renormalised on load).

Frames: the laser plane is in the camera optical frame (x right, y down, z forward); the hinge
offset is in base_link (REP 103).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import tempfile
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from triscan.agent.calib_fit import cam2base_corrected, plane_to_baseline_tilt
from triscan.agent.kinematics import RobotBody, cam2base_level
from triscan.agent.optics import CameraModel, LaserPlane, Mount, ScannerGeometry, triangulate
from triscan.protocol.errors import TriscanError
from triscan.protocol.filemode import apply_umask

log = logging.getLogger(__name__)

__all__ = [
    "FORMAT_VERSION",
    "Calibration",
    "CalibrationFileError",
    "Uncertainty",
    "calibration_text",
    "load_calibration",
    "save_calibration",
]

#: Version of the file format written by :func:`save_calibration`.
FORMAT_VERSION = 1
_NAN = math.nan


class CalibrationFileError(TriscanError, ValueError):
    """A calibration file that cannot be read.

    Parameters
    ----------
    path : str
        The file.
    key : str
        The key (``"laser.normal"``) or ``""`` for the whole file.
    reason : str
        What was expected and what came.
    """

    def __init__(self, path: str, key: str, reason: str) -> None:
        super().__init__(f"{path}: {key + ': ' if key else ''}{reason}")
        self.path = path
        self.key = key
        self.reason = reason

    def __reduce__(self) -> tuple[type[CalibrationFileError], tuple[str, str, str]]:
        return (type(self), (self.path, self.key, self.reason))


@dataclass(frozen=True)
class Uncertainty:
    """One-sigma uncertainties of a calibration; NaN where not measured.

    Attributes
    ----------
    fx_px, fy_px, cx_px, cy_px : float
        Camera matrix, px.
    baseline_m, tilt_rad, plane_offset_m : float
        Laser plane: baseline d, tilt θ, the plane's offset from the optical centre.
    joint_offset_rad : float
    hinge_offset_m : tuple of float
        (Δx, Δz), metres.
    """

    fx_px: float = _NAN
    fy_px: float = _NAN
    cx_px: float = _NAN
    cy_px: float = _NAN
    baseline_m: float = _NAN
    tilt_rad: float = _NAN
    plane_offset_m: float = _NAN
    joint_offset_rad: float = _NAN
    hinge_offset_m: tuple[float, float] = (_NAN, _NAN)


def _now() -> str:
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


@dataclass(frozen=True, eq=False)
class Calibration:
    """A scanner's calibration (SI units inside).

    Attributes
    ----------
    camera : CameraModel
        Intrinsics and distortion.
    plane_cam : LaserPlane
        The laser plane in the camera optical frame.
    mount : "front" or "rear"
    joint_offset_rad : float
        Encoder zero error of the bending joint (what the encoder reads at a true zero): the true
        angle is the reading minus this, and the agent commands ``q + offset`` to reach ``q``.
    hinge_offset_m : ndarray, shape (2,)
        (Δx, Δz) in base_link, metres: where the hinge axis really is relative to the nominal
        :class:`RobotBody`'s, the camera's mounting at zero angle unchanged (equivalently
        ``hinge_inset_m += Δx``, ``hinge_height_m += Δz``). The axis is parallel to y, so a
        y offset has no effect and is not stored.
    uncertainty : Uncertainty
    nominal : ScannerGeometry or None
        The nominal geometry this calibration refines, if known (its camera height is kept by
        :meth:`to_geometry`).
    intrinsics_rms_px, laser_rms_m, joint_rms_m : float
        Residuals of each step (NaN where not measured).
    intrinsics_method, laser_method, joint_method : str
        How each part was obtained: ``"nominal"`` (not calibrated), ``"chessboard"``,
        ``"two-distance"``, ``"plane"``, ``"sweep"``.
    source : str
        Free note on the data (``"sim corridor r1"``, image folder).
    created : str
        ISO 8601 UTC time; now when left empty.
    id : str
        Content hash; computed when left empty.
    """

    camera: CameraModel
    plane_cam: LaserPlane
    mount: Mount
    joint_offset_rad: float = 0.0
    hinge_offset_m: np.ndarray = field(default_factory=lambda: np.zeros(2))
    uncertainty: Uncertainty = Uncertainty()
    nominal: ScannerGeometry | None = None
    intrinsics_rms_px: float = _NAN
    laser_rms_m: float = _NAN
    joint_rms_m: float = _NAN
    intrinsics_method: str = "nominal"
    laser_method: str = "nominal"
    joint_method: str = "nominal"
    source: str = ""
    created: str = ""
    id: str = ""

    def __post_init__(self) -> None:
        if self.mount not in ("front", "rear"):
            raise ValueError(f"mount: expected 'front' or 'rear', got {self.mount!r}")
        h = np.asarray(self.hinge_offset_m, dtype=np.float64).ravel()
        if h.shape != (2,) or not np.all(np.isfinite(h)):
            raise ValueError(f"hinge_offset_m: expected (dx, dz) finite metres, shape (2,), got {h.tolist()}")
        h.setflags(write=False)
        object.__setattr__(self, "hinge_offset_m", h)
        if not math.isfinite(self.joint_offset_rad):
            raise ValueError(f"joint_offset_rad: expected a finite number, got {self.joint_offset_rad}")
        plane_to_baseline_tilt(self.plane_cam)  # raises on a plane that cannot triangulate
        if not self.created:
            object.__setattr__(self, "created", _now())
        if not self.id:
            object.__setattr__(self, "id", _content_id(_body_text(self)))

    # --- construction -----------------------------------------------------------------------

    @classmethod
    def from_geometry(cls, geometry: ScannerGeometry, **changes: Any) -> Calibration:
        """The uncalibrated (nominal) calibration of a geometry, with optional field changes."""
        base = cls(geometry.camera, geometry.laser_plane_cam(), geometry.mount, nominal=geometry,
                   created=changes.pop("created", "") or _now(), id="-")
        return base.updated(**changes)

    def updated(self, **changes: Any) -> Calibration:
        """A copy with ``changes``, a new ``created`` time and a new id."""
        changes.setdefault("created", _now())
        changes["id"] = ""
        return replace(self, **changes)

    # --- the paper's parameters -----------------------------------------------------------------

    @property
    def laser_offset_m(self) -> float:
        """Signed y of the laser exit in the camera frame (+ below: front; − above: rear)."""
        return plane_to_baseline_tilt(self.plane_cam)[0]

    @property
    def baseline_m(self) -> float:
        """d, metres."""
        return abs(self.laser_offset_m)

    @property
    def tilt_rad(self) -> float:
        """θ, + up."""
        return plane_to_baseline_tilt(self.plane_cam)[1]

    @property
    def roll_rad(self) -> float:
        """Roll of the laser plane about the optical axis (0 in the paper's geometry)."""
        return plane_to_baseline_tilt(self.plane_cam)[2]

    def to_geometry(self) -> ScannerGeometry:
        """The paper's geometry with the calibrated camera, baseline and tilt (roll dropped).

        The camera height above the floor is the nominal geometry's (the laser exit height
        follows from the calibrated baseline); without a nominal, the mount's default.
        """
        nominal = self.nominal if self.nominal is not None else ScannerGeometry.default(self.mount)
        y_l = self.laser_offset_m
        return ScannerGeometry(abs(y_l), self.tilt_rad, nominal.camera_height_m - y_l, self.mount, self.camera)

    def joint_true_rad(self, encoder_rad: float | np.ndarray) -> float | np.ndarray:
        """The true joint angle from the encoder's reading (radians)."""
        return encoder_rad - self.joint_offset_rad

    def body(self, body: RobotBody = RobotBody()) -> RobotBody:
        """``body`` with the calibrated hinge position."""
        dx, dz = (float(v) for v in self.hinge_offset_m)
        return replace(body, hinge_inset_m=body.hinge_inset_m + dx, hinge_height_m=body.hinge_height_m + dz)

    def cam2base(self, joint_rad: float = 0.0, body: RobotBody = RobotBody()) -> np.ndarray:
        """Camera optical frame to base_link (4, 4) at an encoder reading, calibration applied."""
        geometry = self.to_geometry()
        if self.mount == "front":
            if joint_rad != 0.0:
                raise ValueError(f"front scanner: expected joint angle 0 (no joint), got {joint_rad} rad")
            return cam2base_level(geometry, body)
        return cam2base_corrected(geometry, joint_rad, self.joint_offset_rad, self.hinge_offset_m, body)

    def triangulate(self, uv: np.ndarray) -> np.ndarray:
        """Stripe pixels (N, 2) to points (N, 3) in the camera optical frame, metres."""
        return triangulate(self.camera, self.plane_cam, uv)


# --- writing -----------------------------------------------------------------------------------


def _num(x: float) -> str:
    """A float as TOML text, 12 significant digits (stable through load → save)."""
    x = float(x)
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    s = format(x, ".12g")
    return s if any(c in s for c in ".en") else s + ".0"


def _num9(x: float) -> str:
    """A derived, informational value: 9 significant digits."""
    return _num(float(format(float(x), ".9g"))) if math.isfinite(x) else _num(x)


def _arr(xs: Any) -> str:
    return "[" + ", ".join(_num(x) for x in np.asarray(xs, dtype=np.float64).ravel()) + "]"


def _str(s: str) -> str:
    return json.dumps(s, ensure_ascii=False)


def _body_text(cal: Calibration) -> str:
    """The file's text without the id line (what the id hashes)."""
    cam, u = cal.camera, cal.uncertainty
    y_l, tilt, roll = plane_to_baseline_tilt(cal.plane_cam)
    lines = [
        "# triscan calibration file, written by triscan-calibrate (docs/calibration.md).",
        "# Units are in the key names; std = one standard deviation; nan = not measured.",
        f"format = {FORMAT_VERSION}",
        f"created = {_str(cal.created)}",
        f"mount = {_str(cal.mount)}",
        f"source = {_str(cal.source)}",
        "",
        "[camera]",
        f"method = {_str(cal.intrinsics_method)}",
        f"width_px = {cam.width_px}",
        f"height_px = {cam.height_px}",
        f"fx_px = {_num(cam.fx)}",
        f"fy_px = {_num(cam.fy)}",
        f"cx_px = {_num(cam.cx)}",
        f"cy_px = {_num(cam.cy)}",
        f"skew_px = {_num(cam.K[0, 1])}",
        "# OpenCV distortion (k1, k2, p1, p2[, k3[, k4, k5, k6]])",
        f"dist = {_arr(cam.dist)}",
    ]
    if cam.focal_m is not None:
        lines.append(f"focal_mm = {_num(cam.focal_m * 1e3)}")
    if cam.pixel_pitch_m is not None:
        lines.append(f"pixel_pitch_um = {_num(cam.pixel_pitch_m * 1e6)}")
    lines += [
        f"rms_px = {_num(cal.intrinsics_rms_px)}",
        f"fx_std_px = {_num(u.fx_px)}",
        f"fy_std_px = {_num(u.fy_px)}",
        f"cx_std_px = {_num(u.cx_px)}",
        f"cy_std_px = {_num(u.cy_px)}",
        "",
        "[laser]",
        "# the laser plane normal . X = offset in the camera optical frame (x right, y down, z forward)",
        f"method = {_str(cal.laser_method)}",
        f"normal = {_arr(cal.plane_cam.normal)}",
        f"offset_mm = {_num(cal.plane_cam.offset_m * 1e3)}",
        "# derived from the plane (ignored on load): laser exit offset (+ below the camera), d, tilt (+ up)",
        f"laser_offset_mm = {_num9(y_l * 1e3)}",
        f"baseline_mm = {_num9(abs(y_l) * 1e3)}",
        f"tilt_deg = {_num9(math.degrees(tilt))}",
        f"roll_deg = {_num9(math.degrees(roll))}",
        f"rms_mm = {_num(cal.laser_rms_m * 1e3)}",
        f"baseline_std_mm = {_num(u.baseline_m * 1e3)}",
        f"tilt_std_deg = {_num(math.degrees(u.tilt_rad))}",
        f"offset_std_mm = {_num(u.plane_offset_m * 1e3)}",
        "",
        "[joint]",
        "# true joint angle = encoder reading - offset; hinge axis offset (dx, dz) in base_link",
        f"method = {_str(cal.joint_method)}",
        f"offset_deg = {_num(math.degrees(cal.joint_offset_rad))}",
        f"hinge_offset_mm = {_arr(np.asarray(cal.hinge_offset_m) * 1e3)}",
        f"rms_mm = {_num(cal.joint_rms_m * 1e3)}",
        f"offset_std_deg = {_num(math.degrees(u.joint_offset_rad))}",
        f"hinge_offset_std_mm = {_arr(np.asarray(u.hinge_offset_m) * 1e3)}",
    ]
    if cal.nominal is not None:
        g = cal.nominal
        lines += [
            "",
            "[nominal]",
            "# the nominal geometry this calibration refines",
            f"mount = {_str(g.mount)}",
            f"baseline_mm = {_num(g.baseline_m * 1e3)}",
            f"tilt_deg = {_num(math.degrees(g.tilt_rad))}",
            f"laser_height_mm = {_num(g.laser_height_m * 1e3)}",
        ]
    return "\n".join(lines) + "\n"


def _content_id(body: str) -> str:
    return "cal-" + hashlib.sha256(body.encode("utf-8")).hexdigest()[:16]


def calibration_text(cal: Calibration) -> str:
    """The TOML text :func:`save_calibration` writes (the id on the line after ``format``)."""
    body = _body_text(cal)
    head, _, rest = body.partition("\ncreated = ")
    return f"{head}\nid = {_str(cal.id)}\ncreated = {rest}"


def save_calibration(cal: Calibration, path: str | os.PathLike[str]) -> Path:
    """Write ``cal`` as TOML to ``path`` atomically (temporary file, fsync, rename).

    Returns
    -------
    Path
        The file written.
    """
    target = Path(path)
    text = calibration_text(cal)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        apply_umask(fd)  # the user's umask, not mkstemp's 0600
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    log.info("calibration %s written to %s", cal.id, target)
    return target


# --- reading -----------------------------------------------------------------------------------


class _Reader:
    """Typed access to one TOML table; errors name the file and the key."""

    def __init__(self, path: str, table: str, data: object) -> None:
        self.path, self.table = path, table
        if not isinstance(data, dict):
            raise CalibrationFileError(path, table, f"expected a table, got {type(data).__name__}")
        self.data: dict[str, Any] = data
        self.used: set[str] = set()

    def key(self, k: str) -> str:
        return f"{self.table}.{k}" if self.table else k

    def err(self, k: str, reason: str) -> CalibrationFileError:
        return CalibrationFileError(self.path, self.key(k), reason)

    def get(self, k: str, required: bool) -> Any:
        self.used.add(k)
        if k not in self.data:
            if required:
                raise self.err(k, "missing")
            return None
        return self.data[k]

    def number(self, k: str, *, required: bool = True, default: float = _NAN, finite: bool = False) -> float:
        v = self.get(k, required)
        if v is None:
            return default
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.err(k, f"expected a number, got {v!r}")
        if finite and not math.isfinite(v):
            raise self.err(k, f"expected a finite number, got {v}")
        return float(v)

    def integer(self, k: str) -> int:
        v = self.get(k, True)
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise self.err(k, f"expected a positive integer, got {v!r}")
        return int(v)

    def string(self, k: str, *, required: bool = True, default: str = "", choices: tuple[str, ...] = ()) -> str:
        v = self.get(k, required)
        if v is None:
            return default
        if not isinstance(v, str):
            raise self.err(k, f"expected a string, got {v!r}")
        if choices and v not in choices:
            raise self.err(k, f"expected one of {list(choices)}, got {v!r}")
        return v

    def vector(
        self, k: str, sizes: tuple[int, ...], *, required: bool = True, finite: bool = True
    ) -> np.ndarray | None:
        v = self.get(k, required)
        if v is None:
            return None
        if not isinstance(v, list) or any(isinstance(x, bool) or not isinstance(x, int | float) for x in v):
            raise self.err(k, f"expected an array of numbers, got {v!r}")
        if len(v) not in sizes:
            raise self.err(k, f"expected {' or '.join(map(str, sizes))} numbers, got {len(v)}")
        arr = np.asarray(v, dtype=np.float64)
        if finite and not np.all(np.isfinite(arr)):
            raise self.err(k, f"expected finite numbers, got {v}")
        return arr

    def finish(self) -> None:
        extra = sorted(set(self.data) - self.used)
        if extra:
            raise self.err(extra[0], f"unknown key (expected one of {sorted(self.used)})")


def _check(path: str, key: str, fn: Callable[[], Any]) -> Any:
    """Run a constructor, turning its ValueError into a CalibrationFileError on ``key``."""
    try:
        return fn()
    except CalibrationFileError:
        raise
    except ValueError as exc:
        raise CalibrationFileError(path, key, str(exc)) from None


def load_calibration(path: str | os.PathLike[str]) -> Calibration:
    """Read a calibration file written by :func:`save_calibration` (or by hand).

    Raises
    ------
    CalibrationFileError
        The file is missing, not TOML, or a key is missing or wrong (the message names the
        file and the key).
    """
    p = str(path)
    try:
        raw = Path(p).read_bytes()
    except OSError as exc:
        raise CalibrationFileError(p, "", f"cannot read: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
        data = tomllib.loads(text)
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise CalibrationFileError(p, "", f"expected a TOML file, got: {exc}") from None
    top = _Reader(p, "", data)
    version = top.get("format", True)
    if version != FORMAT_VERSION:
        raise top.err("format", f"expected {FORMAT_VERSION}, got {version!r}")
    cal_id = top.string("id")
    created = top.string("created", required=False)
    mount = top.string("mount", choices=("front", "rear"))
    source = top.string("source", required=False)

    cam_t = _Reader(p, "camera", top.get("camera", True))
    width, height = cam_t.integer("width_px"), cam_t.integer("height_px")
    fx, fy = cam_t.number("fx_px", finite=True), cam_t.number("fy_px", finite=True)
    cx, cy = cam_t.number("cx_px", finite=True), cam_t.number("cy_px", finite=True)
    skew = cam_t.number("skew_px", required=False, default=0.0, finite=True)
    dist = cam_t.vector("dist", (0, 4, 5, 8, 12, 14))
    focal_mm = cam_t.number("focal_mm", required=False)
    pitch_um = cam_t.number("pixel_pitch_um", required=False)
    K = np.array([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    camera = _check(p, "camera", lambda: CameraModel(
        K, dist, width, height,
        focal_mm * 1e-3 if math.isfinite(focal_mm) else None,
        pitch_um * 1e-6 if math.isfinite(pitch_um) else None,
    ))
    u_cam = {k: cam_t.number(f"{k}_std_px", required=False) for k in ("fx", "fy", "cx", "cy")}
    intr = (cam_t.string("method", required=False, default="nominal"), cam_t.number("rms_px", required=False))
    cam_t.finish()

    las = _Reader(p, "laser", top.get("laser", True))
    normal = las.vector("normal", (3,))
    offset_mm = las.number("offset_mm", finite=True)
    plane = _check(p, "laser.normal", lambda: LaserPlane(normal, offset_mm * 1e-3))
    _check(p, "laser.normal", lambda: plane_to_baseline_tilt(plane))
    for k in ("laser_offset_mm", "baseline_mm", "tilt_deg", "roll_deg"):
        las.number(k, required=False)  # derived, informational
    laser_method = las.string("method", required=False, default="nominal")
    laser_rms = las.number("rms_mm", required=False) * 1e-3
    u_las = (las.number("baseline_std_mm", required=False) * 1e-3,
             math.radians(las.number("tilt_std_deg", required=False)),
             las.number("offset_std_mm", required=False) * 1e-3)
    las.finish()

    jt = _Reader(p, "joint", top.get("joint", False) or {})
    joint_method = jt.string("method", required=False, default="nominal")
    joint_offset = math.radians(jt.number("offset_deg", required=False, default=0.0, finite=True))
    hinge = jt.vector("hinge_offset_mm", (2,), required=False)
    hinge_m = np.zeros(2) if hinge is None else hinge * 1e-3
    joint_rms = jt.number("rms_mm", required=False) * 1e-3
    u_joint = math.radians(jt.number("offset_std_deg", required=False))
    hs = jt.vector("hinge_offset_std_mm", (2,), required=False, finite=False)
    u_hinge = (_NAN, _NAN) if hs is None else (float(hs[0]) * 1e-3, float(hs[1]) * 1e-3)
    jt.finish()

    nominal = None
    if "nominal" in data:
        nt = _Reader(p, "nominal", top.get("nominal", True))
        n_mount = nt.string("mount", required=False, default=mount, choices=("front", "rear"))
        b = nt.number("baseline_mm", finite=True) * 1e-3
        t = math.radians(nt.number("tilt_deg", finite=True))
        h1 = nt.number("laser_height_mm", finite=True) * 1e-3
        nt.finish()
        nominal = _check(p, "nominal", lambda: ScannerGeometry(b, t, h1, n_mount, camera))
    top.get("nominal", False)  # mark the table as known
    top.finish()

    unc = Uncertainty(u_cam["fx"], u_cam["fy"], u_cam["cx"], u_cam["cy"], *u_las, u_joint, u_hinge)
    cal = _check(p, "", lambda: Calibration(
        camera, plane, mount, joint_offset, hinge_m, unc, nominal,
        intr[1], laser_rms, joint_rms, intr[0], laser_method, joint_method, source or "", created or "", cal_id,
    ))
    body = "".join(line for line in text.splitlines(keepends=True) if not line.startswith("id = "))
    expected = _content_id(body)
    if expected != cal_id:
        log.warning("%s: id %s does not match the content (%s): edited by hand?", p, cal_id, expected)
    return cal

