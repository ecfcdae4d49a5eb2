"""The message types agents and the fusion service exchange.

Every message is a frozen dataclass that validates itself when built: a field that cannot be
put on the wire raises :class:`~triscan.protocol.errors.FieldError` (a ``ValueError``) naming
the field and saying what was expected and what came. :func:`triscan.protocol.decode` builds
messages through the same constructors, so a message that decodes is as valid as one built
in code.

Units are SI unless a field's name says otherwise (``height_mm``, ``temperature_c``);
``*_ns`` are nanoseconds since the Unix epoch. Poses are in the ``map`` frame (REP 103/105),
points in ``base_link``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Final, Literal

import numpy as np
import numpy.typing as npt

from triscan.protocol.errors import FieldError
from triscan.protocol.keys import NAME_MAX_LEN, is_valid_name

Scanner = Literal["front", "rear"]
SCANNERS: Final[tuple[Scanner, ...]] = ("front", "rear")
#: a point or vector (x, y, z)
Vec3 = tuple[float, float, float]

#: largest point count a Profile may carry (a 640-px camera line gives at most 640 per laser line)
MAX_POINTS: Final = 1 << 20
#: the bending joint is ±30° on the reference robot (SCANNER.md); the wire accepts ±90°
JOINT_LIMIT_RAD: Final = math.pi / 2
#: largest |coordinate| of a Profile's ray origins (camera centre, laser exit) in base_link, m
ORIGIN_LIMIT_M: Final = 10.0
#: longest exposure a Profile may carry, µs (10 s; the OV7670 at 30 frames/s exposes up to 33 333 µs)
EXPOSURE_LIMIT_US: Final = 1e7
#: largest analog gain a Profile may carry (a factor; 1 = unity)
GAIN_LIMIT: Final = 1000.0
#: obstacle kinds the fusion service reports today; new lowercase kinds decode too
OBSTACLE_KINDS: Final = ("obstacle", "wall", "step", "hole", "trench", "gateway")
#: longest free text (calibration id: 255 bytes; rule and error strings: 65535 bytes, UTF-8)
SHORT_TEXT_MAX: Final = 255
LONG_TEXT_MAX: Final = 65535
#: most entries in a list field (last_errors, observed_by, robots_alive, obstacles)
LIST_MAX: Final = 65535

_U8: Final = (1 << 8) - 1
_U16: Final = (1 << 16) - 1
_U32: Final = (1 << 32) - 1
_U64: Final = (1 << 64) - 1
_I32: Final = (1 << 31) - 1
_KIND_RE: Final = re.compile(r"[a-z][a-z0-9_]{0,31}")


# ----------------------------------------------------------------------------- field checks
def _set(obj: object, name: str, value: object) -> None:
    object.__setattr__(obj, name, value)


def check_uint(name: str, value: object, maximum: int = _U64) -> int:
    """Return ``value`` as an int in ``[0, maximum]`` or raise FieldError."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise FieldError(name, f"expected an integer, got {type(value).__name__}")
    value = int(value)
    if not 0 <= value <= maximum:
        raise FieldError(name, f"expected an integer in [0, {maximum}], got {value}")
    return value


def check_float(name: str, value: object, lo: float = -math.inf, hi: float = math.inf) -> float:
    """Return ``value`` as a finite float in ``[lo, hi]`` or raise FieldError."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise FieldError(name, f"expected a finite number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value):
        raise FieldError(name, f"expected a finite number, got {value}")
    if not lo <= value <= hi:
        raise FieldError(name, f"expected a value in [{lo:.6g}, {hi:.6g}], got {value:.6g}")
    return value


def check_bool(name: str, value: object) -> bool:
    """Return ``value`` if it is a bool (or numpy bool) or raise FieldError."""
    if not isinstance(value, bool | np.bool_):
        raise FieldError(name, f"expected a bool, got {type(value).__name__}")
    return bool(value)


def check_robot_id(name: str, value: object) -> str:
    """Return ``value`` if it is a valid key chunk (see :mod:`triscan.protocol.keys`)."""
    if not is_valid_name(value):
        raise FieldError(
            name,
            f"expected 1-{NAME_MAX_LEN} characters of A-Z a-z 0-9 _ - . starting with a letter "
            f"or digit (no wildcard, separator or space), got {value!r}",
        )
    return value  # type: ignore[return-value]


def check_text(name: str, value: object, max_bytes: int = SHORT_TEXT_MAX) -> str:
    """Return ``value`` if it is a str without control characters that fits ``max_bytes``."""
    if not isinstance(value, str):
        raise FieldError(name, f"expected str, got {type(value).__name__}")
    if not value.isprintable():
        raise FieldError(name, f"expected printable text, got {value[:40]!r}")
    size = len(value.encode("utf-8"))
    if size > max_bytes:
        raise FieldError(name, f"expected at most {max_bytes} UTF-8 bytes, got {size}")
    return value


def check_scanner(name: str, value: object) -> Scanner:
    """Return ``value`` if it is ``"front"`` or ``"rear"``."""
    if value not in SCANNERS:
        raise FieldError(name, f"expected one of {SCANNERS}, got {value!r}")
    return value


def check_origin(name: str, value: object) -> Vec3 | None:
    """Return ``value`` as a tuple of 3 finite floats within ±:data:`ORIGIN_LIMIT_M`, or None.

    Accepts any sequence or (3,) array of numbers; the coordinate at fault is named
    ``name[i]``.
    """
    if value is None:
        return None
    if isinstance(value, np.ndarray):
        if value.shape != (3,):
            raise FieldError(name, f"expected 3 coordinates (x, y, z), got an array of shape {value.shape}")
        items: Sequence[object] = value.tolist()
    elif isinstance(value, str | bytes) or not isinstance(value, Sequence):
        raise FieldError(name, f"expected 3 coordinates (x, y, z) in metres or None, got {type(value).__name__}")
    else:
        items = value
    if len(items) != 3:
        raise FieldError(name, f"expected 3 coordinates (x, y, z), got {len(items)}")
    x, y, z = (check_float(f"{name}[{i}]", v, -ORIGIN_LIMIT_M, ORIGIN_LIMIT_M) for i, v in enumerate(items))
    return (x, y, z)


def check_exposure_us(name: str, value: object) -> float:
    """An exposure time in (0, :data:`EXPOSURE_LIMIT_US`] µs, as float."""
    v = check_float(name, value, 0.0, EXPOSURE_LIMIT_US)
    if v <= 0.0:
        raise FieldError(name, f"expected an exposure > 0 µs, got {v!r}")
    return v


def check_gain(name: str, value: object) -> float:
    """An analog gain in (0, :data:`GAIN_LIMIT`], as float."""
    v = check_float(name, value, 0.0, GAIN_LIMIT)
    if v <= 0.0:
        raise FieldError(name, f"expected a gain > 0, got {v!r}")
    return v


def _check_list(name: str, value: object, item: Any) -> tuple[Any, ...]:
    if isinstance(value, str | bytes) or not isinstance(value, Sequence):
        raise FieldError(name, f"expected a sequence, got {type(value).__name__}")
    if len(value) > LIST_MAX:
        raise FieldError(name, f"expected at most {LIST_MAX} entries, got {len(value)}")
    return tuple(item(f"{name}[{i}]", v) for i, v in enumerate(value))


def _check_u8_array(name: str, value: object, n: int) -> npt.NDArray[np.uint8]:
    arr = np.asarray(value)
    if arr.dtype != np.uint8:
        if arr.dtype.kind not in "iu" or (arr.size and (arr.min() < 0 or arr.max() > _U8)):
            raise FieldError(name, f"expected uint8 values, got dtype {arr.dtype}")
        arr = arr.astype(np.uint8)
    if arr.shape != (n,):
        raise FieldError(name, f"expected shape ({n},), got {arr.shape}")
    return arr


def _json_default(value: object) -> None:
    raise FieldError("extra", f"expected JSON values, got {type(value).__name__}")


def check_extra(name: str, value: object) -> dict[str, Any]:
    """Return ``value`` as a dict of JSON values with str keys (NaN and infinity refused)."""
    if not isinstance(value, Mapping):
        raise FieldError(name, f"expected a mapping, got {type(value).__name__}")
    out = dict(value)
    try:
        text = json.dumps(out, allow_nan=False, default=_json_default)
    except (TypeError, ValueError, RecursionError) as exc:
        raise FieldError(name, f"expected JSON-serialisable values, {exc}") from None
    if len(text.encode("utf-8")) > _U32:
        raise FieldError(name, "expected less than 4 GiB of JSON")
    return out


# ----------------------------------------------------------------------------- base class
class Message:
    """Base of every message: array-aware equality, a wire ``TYPE`` code."""

    __slots__ = ()
    #: the message type byte of the wire header (docs/protocol.md)
    TYPE: ClassVar[int] = 0

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray):
                if not (a.shape == b.shape and np.array_equal(a, b)):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]


# ----------------------------------------------------------------------------- Profile
@dataclass(frozen=True, slots=True)
class Pose:
    """A robot pose in the ``map`` frame (REP 103: x forward, y left, z up).

    Angles are Tait-Bryan z-y'-x'' (yaw, then pitch, then roll), as ROS ``tf2`` uses them.

    Attributes
    ----------
    x_m, y_m, z_m : float
        Position of ``base_link`` in ``map``, metres.
    yaw_rad : float
        Rotation about z, radians, in [-π, π].
    pitch_rad : float
        Rotation about y', radians, in [-π/2, π/2].
    roll_rad : float
        Rotation about x'', radians, in [-π, π].
    """

    x_m: float = 0.0
    y_m: float = 0.0
    z_m: float = 0.0
    yaw_rad: float = 0.0
    pitch_rad: float = 0.0
    roll_rad: float = 0.0

    def __post_init__(self) -> None:
        _set(self, "x_m", check_float("pose.x_m", self.x_m))
        _set(self, "y_m", check_float("pose.y_m", self.y_m))
        _set(self, "z_m", check_float("pose.z_m", self.z_m))
        _set(self, "yaw_rad", check_float("pose.yaw_rad", self.yaw_rad, -math.pi, math.pi))
        half = math.pi / 2
        _set(self, "pitch_rad", check_float("pose.pitch_rad", self.pitch_rad, -half, half))
        _set(self, "roll_rad", check_float("pose.roll_rad", self.roll_rad, -math.pi, math.pi))

    def as_tuple(self) -> tuple[float, float, float, float, float, float]:
        """``(x_m, y_m, z_m, yaw_rad, pitch_rad, roll_rad)``, the wire order."""
        return (self.x_m, self.y_m, self.z_m, self.yaw_rad, self.pitch_rad, self.roll_rad)

    def to_matrix(self) -> npt.NDArray[np.float64]:
        """``base_link`` to ``map`` as a (4, 4) homogeneous transform (:func:`pose_matrix`)."""
        return pose_matrix(self.x_m, self.y_m, self.yaw_rad, self.z_m, self.pitch_rad, self.roll_rad)


def pose_matrix(x_m: float, y_m: float, yaw_rad: float, z_m: float = 0.0, pitch_rad: float = 0.0,
                roll_rad: float = 0.0) -> npt.NDArray[np.float64]:
    """The (4, 4) transform of a pose: rotation z-y'-x'' (yaw, pitch, roll), then the translation.

    The one place this is written: the agent places its points with it (``base2map``), the
    fusion service places every Profile with :meth:`Pose.to_matrix`. Angles are not range-checked
    here (a :class:`Pose` checks its own).
    """
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    return np.array([  # one array from the values (the fusion builds one per Profile)
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr, float(x_m)],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr, float(y_m)],
        [-sp, cp * sr, cp * cr, float(z_m)],
        [0.0, 0.0, 0.0, 1.0],
    ])


def _zero_covariance() -> npt.NDArray[np.float64]:
    return np.zeros((6, 6), dtype=np.float64)


@dataclass(frozen=True, slots=True, eq=False)
class Profile(Message):
    """One laser-line profile: the points one camera frame pair gave, in ``base_link``.

    ``(robot_id, boot_id, seq)`` is unique across restarts of the agent.

    Attributes
    ----------
    robot_id : str
        The robot, a key chunk (see :mod:`triscan.protocol.keys`).
    boot_id : int
        u64, new at each agent start (random).
    seq : int
        u64, profile counter within one boot.
    sweep_id : int
        u32, the sweep this profile belongs to.
    capture_time_ns : int
        u64, capture time of the laser-ON frame, ns since the Unix epoch.
    joint_rad : float
        Bending-joint angle, radians, in [-π/2, π/2] (+ raises the beam).
    scanner : {"front", "rear"}
        Which scanner took it.
    pose : Pose
        Robot pose in ``map`` at capture time.
    pose_covariance : numpy.ndarray, shape (6, 6), float64
        Covariance of ``pose``, rows and columns in the order of :meth:`Pose.as_tuple`
        (m², m·rad, rad²); finite, non-negative diagonal.
    calibration_id : str
        Which calibration produced the points (printable, ≤ 255 UTF-8 bytes).
    points : numpy.ndarray, shape (N, 3), float32
        Points in ``base_link``, metres, finite. Decoded profiles hold read-only views of the
        received bytes (zero-copy).
    intensity : numpy.ndarray, shape (N,), uint8
        Laser line brightness per point.
    quality : numpy.ndarray, shape (N,), uint8
        Stripe-extraction quality per point (255 best).
    camera_origin_m : tuple of 3 float, or None
        The camera's optical centre in ``base_link`` at capture time, metres (every point's
        camera ray starts here); ``None`` when unknown. Wire version 2 and later.
    laser_origin_m : tuple of 3 float, or None
        The laser's exit point in ``base_link`` at capture time, metres (every point's laser ray
        starts here). Both origins are given or neither (FieldError otherwise); each coordinate
        finite, within ±10 m (:data:`ORIGIN_LIMIT_M`). The fusion service carves free space along
        both rays of every point.
    exposure_us : float or None
        Exposure time of the laser-ON frame (and of its OFF frame), microseconds, in
        (0, 10⁷] (:data:`EXPOSURE_LIMIT_US`); ``None`` when unknown (a camera without exposure
        control, or decoded from wire versions 1–3). Wire version 4 and later.
    gain : float or None
        Analog gain of the same frames, a factor (1 = unity), in (0, 1000]
        (:data:`GAIN_LIMIT`). Both of ``exposure_us`` and ``gain`` are given or neither.
    """

    TYPE: ClassVar[int] = 1

    robot_id: str
    boot_id: int
    seq: int
    sweep_id: int
    capture_time_ns: int
    joint_rad: float
    scanner: Scanner
    points: npt.NDArray[np.float32]
    intensity: npt.NDArray[np.uint8]
    quality: npt.NDArray[np.uint8]
    pose: Pose = field(default_factory=Pose)
    pose_covariance: npt.NDArray[np.float64] = field(default_factory=_zero_covariance)
    calibration_id: str = ""
    camera_origin_m: Vec3 | None = None
    laser_origin_m: Vec3 | None = None
    exposure_us: float | None = None
    gain: float | None = None

    def __post_init__(self) -> None:
        check_robot_id("robot_id", self.robot_id)
        _set(self, "boot_id", check_uint("boot_id", self.boot_id))
        _set(self, "seq", check_uint("seq", self.seq))
        _set(self, "sweep_id", check_uint("sweep_id", self.sweep_id, _U32))
        _set(self, "capture_time_ns", check_uint("capture_time_ns", self.capture_time_ns))
        _set(
            self,
            "joint_rad",
            check_float("joint_rad", self.joint_rad, -JOINT_LIMIT_RAD, JOINT_LIMIT_RAD),
        )
        check_scanner("scanner", self.scanner)
        if not isinstance(self.pose, Pose):
            raise FieldError("pose", f"expected Pose, got {type(self.pose).__name__}")
        cov = np.asarray(self.pose_covariance)
        if cov.dtype != np.float64:
            if cov.dtype.kind not in "fiu":
                raise FieldError("pose_covariance", f"expected float64, got dtype {cov.dtype}")
            cov = cov.astype(np.float64)
        if cov.shape != (6, 6):
            raise FieldError("pose_covariance", f"expected shape (6, 6), got {cov.shape}")
        if not math.isfinite(float(cov.sum())) or (np.diagonal(cov) < 0).any():
            raise FieldError("pose_covariance", "expected finite values with a non-negative diagonal")
        _set(self, "pose_covariance", cov)
        check_text("calibration_id", self.calibration_id)
        pts = np.asarray(self.points)
        if pts.dtype != np.float32:
            if pts.dtype.kind not in "fiu":
                raise FieldError("points", f"expected float32, got dtype {pts.dtype}")
            pts = pts.astype(np.float32)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise FieldError("points", f"expected shape (N, 3), got {pts.shape}")
        n = pts.shape[0]
        if n > MAX_POINTS:
            raise FieldError("points", f"expected at most {MAX_POINTS} points, got {n}")
        if not np.isfinite(pts).all():
            raise FieldError("points", "expected finite coordinates, got NaN or infinity")
        _set(self, "points", pts)
        _set(self, "intensity", _check_u8_array("intensity", self.intensity, n))
        _set(self, "quality", _check_u8_array("quality", self.quality, n))
        camera = check_origin("camera_origin_m", self.camera_origin_m)
        laser = check_origin("laser_origin_m", self.laser_origin_m)
        if (camera is None) != (laser is None):
            given, missing = ("camera_origin_m", "laser_origin_m") if laser is None else (
                "laser_origin_m", "camera_origin_m")
            raise FieldError(missing, f"expected both ray origins or neither: {given} is given, {missing} is None")
        _set(self, "camera_origin_m", camera)
        _set(self, "laser_origin_m", laser)
        if (self.exposure_us is None) != (self.gain is None):
            given, missing = ("exposure_us", "gain") if self.gain is None else ("gain", "exposure_us")
            raise FieldError(missing, f"expected both exposure_us and gain or neither: {given} is given, "
                             f"{missing} is None")
        if self.exposure_us is not None:
            _set(self, "exposure_us", check_exposure_us("exposure_us", self.exposure_us))
            _set(self, "gain", check_gain("gain", self.gain))

    @property
    def has_exposure(self) -> bool:
        """Whether the exposure (``exposure_us``, ``gain``) of the frames is known."""
        return self.exposure_us is not None

    @property
    def has_origins(self) -> bool:
        """Whether the ray origins (``camera_origin_m``, ``laser_origin_m``) are known."""
        return self.camera_origin_m is not None

    @property
    def n_points(self) -> int:
        """Number of points N."""
        return int(self.points.shape[0])


_PROFILE_FLOATS: Final = (
    "joint_rad", "pose.x_m", "pose.y_m", "pose.z_m", "pose.yaw_rad", "pose.pitch_rad",
    "pose.roll_rad",
)  # fmt: skip
_PI: Final = math.pi
_HALF_PI: Final = math.pi / 2


def profile_from_wire(
    robot_id: str,
    boot_id: int,
    seq: int,
    sweep_id: int,
    capture_time_ns: int,
    floats: tuple[float, ...],
    covariance: tuple[float, ...],
    covariance_array: npt.NDArray[np.float64],
    scanner: Scanner,
    points: npt.NDArray[np.float32],
    intensity: npt.NDArray[np.uint8],
    quality: npt.NDArray[np.uint8],
    calibration_id: str,
    origins: tuple[float, ...] | None = None,
    exposure: tuple[float, float] | None = None,
) -> Profile:
    """Build a Profile from decoded wire values, with the checks of ``Profile.__post_init__``.

    The decoder's fast path: the integers come from fixed-width struct fields (so they are in
    range), the arrays have the right dtype and shape by construction, and what is left to
    check is done without building intermediate objects. Raises FieldError as the
    constructor would.

    Parameters
    ----------
    floats : tuple of 7 float
        ``(joint_rad, x_m, y_m, z_m, yaw_rad, pitch_rad, roll_rad)``.
    covariance : tuple of 36 float
        The covariance values, row-major (for the checks).
    covariance_array : numpy.ndarray, shape (6, 6), float64
        The same values as an array (kept in the message).
    points : numpy.ndarray, shape (N, 3), float32
        Metres, in ``base_link``.
    intensity, quality : numpy.ndarray, shape (N,), uint8
    origins : tuple of 6 float, or None
        ``camera_origin_m`` then ``laser_origin_m`` (metres, ``base_link``); None when absent.
    exposure : (exposure_us, gain), or None
        The frames' exposure, µs, and analog gain; None when absent.
    """
    if _NAME_FAST(robot_id) is None:
        check_robot_id("robot_id", robot_id)
    if not math.isfinite(sum(floats)):
        for name, value in zip(_PROFILE_FLOATS, floats, strict=True):
            check_float(name, value)
    joint, x, y, z, yaw, pitch, roll = floats
    if not -JOINT_LIMIT_RAD <= joint <= JOINT_LIMIT_RAD:
        check_float("joint_rad", joint, -JOINT_LIMIT_RAD, JOINT_LIMIT_RAD)
    if not (-_PI <= yaw <= _PI and -_HALF_PI <= pitch <= _HALF_PI and -_PI <= roll <= _PI):
        Pose(x, y, z, yaw, pitch, roll)  # raises naming the angle
    if not math.isfinite(sum(covariance)) or min(covariance[::7]) < 0:
        raise FieldError("pose_covariance", "expected finite values with a non-negative diagonal")
    if calibration_id and not calibration_id.isprintable():
        check_text("calibration_id", calibration_id)
    if not np.isfinite(points).all():
        raise FieldError("points", "expected finite coordinates, got NaN or infinity")
    camera: Vec3 | None = None
    laser: Vec3 | None = None
    if origins is not None:
        cx, cy, cz, lx, ly, lz = origins
        lim = ORIGIN_LIMIT_M  # chained comparisons are False for NaN too
        if not (-lim <= cx <= lim and -lim <= cy <= lim and -lim <= cz <= lim
                and -lim <= lx <= lim and -lim <= ly <= lim and -lim <= lz <= lim):  # fmt: skip
            check_origin("camera_origin_m", (cx, cy, cz))
            check_origin("laser_origin_m", (lx, ly, lz))
        camera, laser = (cx, cy, cz), (lx, ly, lz)
    exposure_us: float | None = None
    gain: float | None = None
    if exposure is not None:
        exposure_us = check_exposure_us("exposure_us", exposure[0])
        gain = check_gain("gain", exposure[1])
    setattr_ = object.__setattr__  # frozen slots: set them as the dataclass __init__ would, without a call per field
    pose = object.__new__(Pose)
    for name, value in zip(_POSE_FIELDS, (x, y, z, yaw, pitch, roll), strict=True):
        setattr_(pose, name, value)
    msg = object.__new__(Profile)
    attrs: tuple[tuple[str, object], ...] = (
        ("robot_id", robot_id), ("boot_id", boot_id), ("seq", seq), ("sweep_id", sweep_id),
        ("capture_time_ns", capture_time_ns), ("joint_rad", joint), ("scanner", scanner),
        ("points", points), ("intensity", intensity), ("quality", quality), ("pose", pose),
        ("pose_covariance", covariance_array), ("calibration_id", calibration_id),
        ("camera_origin_m", camera), ("laser_origin_m", laser),
        ("exposure_us", exposure_us), ("gain", gain),
    )  # fmt: skip
    for attr, item in attrs:
        setattr_(msg, attr, item)
    return msg


_POSE_FIELDS: Final = ("x_m", "y_m", "z_m", "yaw_rad", "pitch_rad", "roll_rad")
_NAME_FAST: Final = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}").fullmatch


# ----------------------------------------------------------------------------- small messages
@dataclass(frozen=True, slots=True, eq=False)
class SweepDone(Message):
    """A robot finished a sweep of its bending joint (or of its motion, for the front scanner).

    Attributes
    ----------
    robot_id : str
        The robot.
    boot_id : int
        u64, as in its Profiles.
    sweep_id : int
        u32, the sweep that ended.
    scanner : {"front", "rear"}
        Which scanner swept.
    first_seq, last_seq : int
        u64, sequence numbers of the sweep's first and last Profile.
    profiles : int
        u32, Profiles published in the sweep.
    points : int
        u64, points in those Profiles.
    frames_dropped : int
        u32, camera frames lost during the sweep.
    start_time_ns : int
        u64, when the sweep started, ns since the Unix epoch.
    duration_s : float
        Sweep duration, seconds, ≥ 0.
    joint_start_rad, joint_end_rad : float
        Joint angles at the start and end of the sweep, radians, in [-π/2, π/2].
    """

    TYPE: ClassVar[int] = 2

    robot_id: str
    boot_id: int
    sweep_id: int
    scanner: Scanner
    first_seq: int
    last_seq: int
    profiles: int
    points: int
    frames_dropped: int
    start_time_ns: int
    duration_s: float
    joint_start_rad: float = 0.0
    joint_end_rad: float = 0.0

    def __post_init__(self) -> None:
        check_robot_id("robot_id", self.robot_id)
        for name, top in (
            ("boot_id", _U64),
            ("sweep_id", _U32),
            ("first_seq", _U64),
            ("last_seq", _U64),
            ("profiles", _U32),
            ("points", _U64),
            ("frames_dropped", _U32),
            ("start_time_ns", _U64),
        ):
            _set(self, name, check_uint(name, getattr(self, name), top))
        check_scanner("scanner", self.scanner)
        if self.last_seq < self.first_seq:
            raise FieldError("last_seq", f"expected >= first_seq {self.first_seq}, got {self.last_seq}")
        _set(self, "duration_s", check_float("duration_s", self.duration_s, 0.0))
        for name in ("joint_start_rad", "joint_end_rad"):
            value = check_float(name, getattr(self, name), -JOINT_LIMIT_RAD, JOINT_LIMIT_RAD)
            _set(self, name, value)


@dataclass(frozen=True, slots=True, eq=False)
class RobotStatus(Message):
    """A robot's health, published about once a second.

    Attributes
    ----------
    robot_id : str
        The robot.
    boot_id : int
        u64, as in its Profiles.
    time_ns : int
        u64, when the status was taken, ns since the Unix epoch.
    frame_rate_hz : float
        Camera frame pairs per second over the last interval, ≥ 0.
    frames_dropped : int
        u64, camera frames lost since boot.
    profiles_sent : int
        u64, Profiles published since boot.
    laser_on : bool
        Laser state reported by the MCU.
    joint_rad : float
        Bending-joint angle, radians, in [-π/2, π/2].
    battery_v : float
        Battery voltage, volts, ≥ 0.
    battery_fraction : float
        Estimated charge left, in [0, 1].
    temperature_c : float
        MCU/board temperature, degrees Celsius, in [-273.15, 1000].
    last_errors : tuple of str
        The most recent errors, newest last (each printable, ≤ 65535 UTF-8 bytes).
    """

    TYPE: ClassVar[int] = 3

    robot_id: str
    boot_id: int
    time_ns: int
    frame_rate_hz: float
    frames_dropped: int
    profiles_sent: int
    laser_on: bool
    joint_rad: float
    battery_v: float
    battery_fraction: float
    temperature_c: float
    last_errors: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        check_robot_id("robot_id", self.robot_id)
        for name in ("boot_id", "time_ns", "frames_dropped", "profiles_sent"):
            _set(self, name, check_uint(name, getattr(self, name)))
        _set(self, "frame_rate_hz", check_float("frame_rate_hz", self.frame_rate_hz, 0.0))
        _set(self, "laser_on", check_bool("laser_on", self.laser_on))
        _set(
            self,
            "joint_rad",
            check_float("joint_rad", self.joint_rad, -JOINT_LIMIT_RAD, JOINT_LIMIT_RAD),
        )
        _set(self, "battery_v", check_float("battery_v", self.battery_v, 0.0))
        _set(
            self,
            "battery_fraction",
            check_float("battery_fraction", self.battery_fraction, 0.0, 1.0),
        )
        _set(self, "temperature_c", check_float("temperature_c", self.temperature_c, -273.15, 1e3))
        errors = _check_list("last_errors", self.last_errors, lambda n, v: check_text(n, v, LONG_TEXT_MAX))
        _set(self, "last_errors", errors)


# ----------------------------------------------------------------------------- fusion side
#: the keys of one entry of obstacles.json format 1, in order (issue 6); format 2 starts with them
OBSTACLE_JSON_KEYS: Final = (
    "id", "kind", "x_m", "y_m", "height_mm", "width_mm", "length_mm", "robots_needed",
    "feasible", "rule", "bridge_robots", "top_depth_known", "observed_by", "points",
    "confidence",
)  # fmt: skip
#: the keys format 2 adds after :data:`OBSTACLE_JSON_KEYS`, in order (the ``extra`` keys follow)
OBSTACLE_JSON_KEYS_V2: Final = (
    "verdict", "robots_needed_min", "needs", "dimensions", "heading_deg", "voxels", "top_depth_mm",
    "organism_width", "open_confirmed",
)  # fmt: skip
#: every named field of an Obstacle (``extra`` may use none of them)
OBSTACLE_FIELDS: Final = (*OBSTACLE_JSON_KEYS, *OBSTACLE_JSON_KEYS_V2)
#: the ``obstacles.json`` format :meth:`ObstacleSummary.to_json` writes (format 1 had no ``format`` key)
OBSTACLES_FORMAT: Final = 2

Verdict = Literal["drive", "climb", "bridge", "pass", "impassable", "unknown"]
#: how the fleet can get past an obstacle: one robot drives over or across it, an organism climbs
#: it (steps, walls), bridges it (holes, trenches) or passes through it (gateways); nothing can
#: (impassable); or not decided yet (unknown: the evidence is not enough)
VERDICTS: Final[tuple[Verdict, ...]] = ("drive", "climb", "bridge", "pass", "impassable", "unknown")

DimensionKnown = Literal["measured", "min", "max", "unknown"]
#: how well a :class:`Dimension` is known: measured (value ± uncertainty), a lower bound (the
#: obstacle is at least ``value_mm``), an upper bound (at most ``value_mm``), or not at all
DIMENSION_KNOWN: Final[tuple[DimensionKnown, ...]] = ("measured", "min", "max", "unknown")

#: joint range a :class:`Need` may ask for, degrees (the wire's ±90° joint limit)
NEED_JOINT_LIMIT_DEG: Final = 90.0
_FRAME_MAX: Final = 255
_FRAME_RE: Final = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]*")


def _opt_count(name: str, value: object) -> int | None:
    return None if value is None else check_uint(name, value, _I32)


def _opt_bool(name: str, value: object) -> bool | None:
    return None if value is None else check_bool(name, value)


def _prefixed(prefix: str, exc: FieldError) -> FieldError:
    return FieldError(prefix + exc.field, exc.reason)


def _json_object(name: str, value: object, keys: tuple[str, ...], required: tuple[str, ...]) -> Mapping[str, Any]:
    """``value`` as a JSON object with only ``keys`` and every one of ``required``, else FieldError."""
    if not isinstance(value, Mapping):
        raise FieldError(name, f"expected a JSON object, got {type(value).__name__}")
    unknown = [k for k in value if k not in keys]
    if unknown:
        raise FieldError(f"{name}.{unknown[0]}", f"expected only the keys {keys}, got {unknown[0]!r}")
    missing = [k for k in required if k not in value]
    if missing:
        raise FieldError(f"{name}.{missing[0]}", f"expected key {missing[0]!r}, got none")
    return value


@dataclass(frozen=True, slots=True)
class Dimension:
    """One dimension of an obstacle and how well the map knows it.

    Attributes
    ----------
    name : str
        A lowercase identifier ``[a-z][a-z0-9_]{0,31}``: ``"height"``, ``"width"``, ``"length"``,
        ``"top_depth"``, ``"depth"``...; unique within an obstacle.
    known : {"measured", "min", "max", "unknown"}
        ``"measured"``: ``value_mm`` ± ``uncertainty_mm``; ``"min"``: at least ``value_mm`` (a
        lower bound, e.g. the part of a top that was seen); ``"max"``: at most ``value_mm`` (an
        upper bound); ``"unknown"``: no value (see :data:`DIMENSION_KNOWN`).
    value_mm : float or None
        The value or the bound, mm, finite; ``None`` exactly when ``known`` is ``"unknown"``.
    uncertainty_mm : float
        1-σ-ish half-width of a measured value, mm, ≥ 0; 0 for bounds and unknowns.
    """

    name: str
    known: DimensionKnown
    value_mm: float | None = None
    uncertainty_mm: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or _KIND_RE.fullmatch(self.name) is None:
            raise FieldError("name", f"expected a lowercase identifier ('height', 'top_depth'...), got {self.name!r}")
        if not isinstance(self.known, str) or self.known not in DIMENSION_KNOWN:
            raise FieldError("known", f"expected one of {DIMENSION_KNOWN}, got {self.known!r}")
        if self.known == "unknown":
            if self.value_mm is not None:
                raise FieldError("value_mm", f"expected None when known is 'unknown', got {self.value_mm!r}")
        elif self.value_mm is None:
            raise FieldError("value_mm", f"expected a value when known is {self.known!r}, got None")
        else:
            _set(self, "value_mm", check_float("value_mm", self.value_mm))
        uncertainty = check_float("uncertainty_mm", self.uncertainty_mm, 0.0)
        if uncertainty and self.known != "measured":
            raise FieldError(
                "uncertainty_mm",
                f"expected 0 when known is {self.known!r} (only a measured value has one), got {uncertainty:g}",
            )
        _set(self, "uncertainty_mm", uncertainty)

    def to_json(self) -> dict[str, Any]:
        """``{"known": ..., "value_mm": ..., "uncertainty_mm": ...}`` (the name is its key)."""
        return {"known": self.known, "value_mm": self.value_mm, "uncertainty_mm": self.uncertainty_mm}

    @classmethod
    def from_json(cls, name: str, entry: Mapping[str, Any]) -> Dimension:
        """Build from the JSON value under key ``name`` of an obstacle's ``"dimensions"``."""
        d = _json_object(f"dimensions.{name}", entry, ("known", "value_mm", "uncertainty_mm"), ("known",))
        try:
            return cls(name, d["known"], d.get("value_mm"), d.get("uncertainty_mm", 0.0))
        except FieldError as exc:
            raise _prefixed(f"dimensions.{name}.", exc) from None


@dataclass(frozen=True, slots=True)
class Need:
    """A view that would settle what the map does not know yet about an obstacle.

    A robot standing at (``x_m``, ``y_m``) with heading ``yaw_rad`` and sweeping its bending joint
    over [``joint_lo_deg``, ``joint_hi_deg``] would see what is missing.

    Attributes
    ----------
    what : str
        What is missing, printable, 1–255 UTF-8 bytes: ``"top depth"``, ``"far edge"``,
        ``"floor in the gap"``, ``"top height"``...
    x_m, y_m : float
        Where to stand, ``map``, metres, finite.
    yaw_rad : float
        Heading there, radians, in [-π, π].
    joint_lo_deg, joint_hi_deg : float
        Joint range to sweep, degrees, within ±90, ``joint_lo_deg <= joint_hi_deg``.
    """

    what: str
    x_m: float
    y_m: float
    yaw_rad: float
    joint_lo_deg: float
    joint_hi_deg: float

    def __post_init__(self) -> None:
        check_text("what", self.what)
        if not self.what:
            raise FieldError("what", "expected 1-255 bytes of text saying what is missing, got ''")
        _set(self, "x_m", check_float("x_m", self.x_m))
        _set(self, "y_m", check_float("y_m", self.y_m))
        _set(self, "yaw_rad", check_float("yaw_rad", self.yaw_rad, -math.pi, math.pi))
        top = NEED_JOINT_LIMIT_DEG
        _set(self, "joint_lo_deg", check_float("joint_lo_deg", self.joint_lo_deg, -top, top))
        _set(self, "joint_hi_deg", check_float("joint_hi_deg", self.joint_hi_deg, -top, top))
        if self.joint_lo_deg > self.joint_hi_deg:
            raise FieldError(
                "joint_hi_deg",
                f"expected >= joint_lo_deg {self.joint_lo_deg:g}, got {self.joint_hi_deg:g}",
            )

    def to_json(self) -> dict[str, Any]:
        """``{"what": ..., "view": {"x_m", "y_m", "yaw_rad", "joint_deg": [lo, hi]}}``."""
        view = {"x_m": self.x_m, "y_m": self.y_m, "yaw_rad": self.yaw_rad,
                "joint_deg": [self.joint_lo_deg, self.joint_hi_deg]}  # fmt: skip
        return {"what": self.what, "view": view}

    @classmethod
    def from_json(cls, entry: Mapping[str, Any], name: str = "need") -> Need:
        """Build from the JSON form; ``name`` is its path in errors (``needs[0]``)."""
        d = _json_object(name, entry, ("what", "view"), ("what", "view"))
        view = _json_object(f"{name}.view", d["view"], ("x_m", "y_m", "yaw_rad", "joint_deg"),
                            ("x_m", "y_m", "yaw_rad", "joint_deg"))  # fmt: skip
        joints = view["joint_deg"]
        if isinstance(joints, str) or not isinstance(joints, Sequence) or len(joints) != 2:
            raise FieldError(f"{name}.view.joint_deg", f"expected [lo, hi] in degrees, got {joints!r}")
        try:
            return cls(d["what"], view["x_m"], view["y_m"], view["yaw_rad"], joints[0], joints[1])
        except FieldError as exc:
            raise _prefixed(f"{name}.", exc) from None


def _check_dimension(name: str, value: object) -> Dimension:
    if not isinstance(value, Dimension):
        raise FieldError(name, f"expected Dimension, got {type(value).__name__}")
    return value


def _check_need(name: str, value: object) -> Need:
    if not isinstance(value, Need):
        raise FieldError(name, f"expected Need, got {type(value).__name__}")
    return value


def v1_verdict(kind: object, robots_needed: object, feasible: object) -> Verdict:
    """The verdict of an obstacle from version 1 (wire) or format 1 (``obstacles.json``), which had none.

    Version 1 gave only ``robots_needed`` and ``feasible``; a verdict is read off them: a gateway
    with ``robots_needed`` set is ``"pass"``; a hole or trench with 1 (or 0) robots is
    ``"drive"``, with more ``"bridge"``; any other kind with 1 (or 0) is ``"drive"``, with more
    ``"climb"``; ``robots_needed`` None with ``feasible`` False is ``"impassable"``; ``feasible``
    None (never written by version 1) is ``"unknown"``. Version 1 did not rest these on evidence
    (its service decided every obstacle it reported), so a derived verdict says what the old
    service concluded, not how sure it was.

    Values of the wrong type are left to the :class:`Obstacle` constructor to report.

    Raises
    ------
    FieldError
        ``feasible`` True with ``robots_needed`` None: version 1 has no verdict for that.
    """
    if robots_needed is not None:
        few = isinstance(robots_needed, int | np.integer) and robots_needed <= 1
        if kind == "gateway":
            return "pass"
        if kind in ("hole", "trench"):
            return "drive" if few else "bridge"
        return "drive" if few else "climb"
    if not isinstance(feasible, bool | np.bool_):
        return "unknown"  # None; anything else the constructor reports
    if feasible:
        raise FieldError(
            "feasible",
            "expected false with robots_needed null in a version-1 obstacle (impassable), got true: "
            "version 1 has no verdict for a feasible obstacle without a robot count",
        )
    return "impassable"


@dataclass(frozen=True, slots=True)
class Obstacle:
    """One obstacle the fusion service found: an entry of ``obstacles.json`` and of the wire summary.

    The one obstacle record of the project: the fusion service builds it, :func:`encode` puts it
    on the wire (ObstacleSummary), :meth:`to_json` writes the ``obstacles.json`` entry.

    Attributes
    ----------
    id : int
        u32, stable while the obstacle stays in the map.
    kind : str
        One of :data:`OBSTACLE_KINDS` (any lowercase identifier decodes, for newer services).
    x_m, y_m : float
        Centre in ``map``, metres (for a gateway the centre of the gap).
    height_mm : float
        Top above the floor, mm; for a hole or trench its depth below the floor.
    width_mm : float
        Horizontal extent across the way a robot would cross it, mm, ≥ 0 (trench: its short
        side; gateway: the gap); measured along ``heading_deg``.
    length_mm : float
        The other horizontal extent, mm, ≥ 0.
    robots_needed : int or None
        Robots that must assemble to cross it; set only with a decided ``verdict`` (not
        ``"unknown"``), ``None`` where infeasible or impassable.
    feasible : bool or None
        Whether the fleet can cross it; ``None`` (only) while ``verdict`` is ``"unknown"``;
        False when ``"impassable"``.
    rule : str
        Which CROSSING.md rule decided, in words a user can check.
    bridge_robots : int or None
        Robots needed to bridge a hole or trench; ``None`` for other kinds.
    top_depth_known : bool or None
        For steps: whether the far side was seen; ``None`` for other kinds.
    observed_by : tuple of str
        Robot ids that saw it.
    points : int
        u32, map points that make it up.
    confidence : float
        In [0, 1].
    verdict : str
        One of :data:`VERDICTS`: ``"drive"``, ``"climb"``, ``"bridge"``, ``"pass"``,
        ``"impassable"`` or ``"unknown"`` (default).
    robots_needed_min : int or None
        A lower bound on the robots needed (e.g. while the verdict is unknown); ≤
        ``robots_needed`` when both are set.
    heading_deg : float
        Direction in ``map`` along which ``width_mm`` is measured, degrees, finite.
    voxels : int
        u32, occupied voxels that make it up.
    top_depth_mm : float or None
        Depth of a step's top along the climb, mm, ≥ 0; ``None`` when not seen or not a step.
    organism_width : int or None
        Gateways: the widest organism (in robots) that passes.
    open_confirmed : bool or None
        Gateways: whether the gap was seen open all the way through (``None``: not a gateway).
    dimensions : tuple of Dimension
        How well each dimension is known (names unique).
    needs : tuple of Need
        Views that would settle what is still unknown.
    extra : dict
        Further JSON keys a newer fusion service adds (kept, and written to obstacles.json); no
        key may be a named field (:data:`OBSTACLE_FIELDS`).
    """

    id: int
    kind: str
    x_m: float
    y_m: float
    height_mm: float
    width_mm: float
    length_mm: float
    robots_needed: int | None
    feasible: bool | None
    rule: str
    bridge_robots: int | None = None
    top_depth_known: bool | None = None
    observed_by: tuple[str, ...] = ()
    points: int = 0
    confidence: float = 1.0
    verdict: Verdict = "unknown"
    robots_needed_min: int | None = None
    heading_deg: float = 0.0
    voxels: int = 0
    top_depth_mm: float | None = None
    organism_width: int | None = None
    open_confirmed: bool | None = None
    dimensions: tuple[Dimension, ...] = ()
    needs: tuple[Need, ...] = ()
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _set(self, "id", check_uint("id", self.id, _U32))
        if not isinstance(self.kind, str) or _KIND_RE.fullmatch(self.kind) is None:
            raise FieldError("kind", f"expected a lowercase identifier such as {OBSTACLE_KINDS}, got {self.kind!r}")
        for name in ("x_m", "y_m", "height_mm"):
            _set(self, name, check_float(name, getattr(self, name)))
        for name in ("width_mm", "length_mm"):
            _set(self, name, check_float(name, getattr(self, name), 0.0))
        _set(self, "robots_needed", _opt_count("robots_needed", self.robots_needed))
        _set(self, "feasible", _opt_bool("feasible", self.feasible))
        check_text("rule", self.rule, LONG_TEXT_MAX)
        _set(self, "bridge_robots", _opt_count("bridge_robots", self.bridge_robots))
        _set(self, "top_depth_known", _opt_bool("top_depth_known", self.top_depth_known))
        _set(self, "observed_by", _check_list("observed_by", self.observed_by, check_robot_id))
        _set(self, "points", check_uint("points", self.points, _U32))
        _set(self, "confidence", check_float("confidence", self.confidence, 0.0, 1.0))
        if not isinstance(self.verdict, str) or self.verdict not in VERDICTS:
            raise FieldError("verdict", f"expected one of {VERDICTS}, got {self.verdict!r}")
        _set(self, "robots_needed_min", _opt_count("robots_needed_min", self.robots_needed_min))
        _set(self, "heading_deg", check_float("heading_deg", self.heading_deg))
        _set(self, "voxels", check_uint("voxels", self.voxels, _U32))
        if self.top_depth_mm is not None:
            _set(self, "top_depth_mm", check_float("top_depth_mm", self.top_depth_mm, 0.0))
        _set(self, "organism_width", _opt_count("organism_width", self.organism_width))
        _set(self, "open_confirmed", _opt_bool("open_confirmed", self.open_confirmed))
        dims = _check_list("dimensions", self.dimensions, _check_dimension)
        first: dict[str, int] = {}
        for i, d in enumerate(dims):
            if d.name in first:
                raise FieldError(
                    f"dimensions[{i}].name",
                    f"expected unique names, got {d.name!r} again (first at dimensions[{first[d.name]}])",
                )
            first[d.name] = i
        _set(self, "dimensions", dims)
        _set(self, "needs", _check_list("needs", self.needs, _check_need))
        extra = check_extra("extra", self.extra)
        clash = [k for k in extra if k in OBSTACLE_FIELDS]
        if clash:
            raise FieldError("extra", f"expected keys other than the named fields, got {clash}")
        _set(self, "extra", extra)
        self._check_verdict()

    def _check_verdict(self) -> None:
        verdict, needed, feasible = self.verdict, self.robots_needed, self.feasible
        if verdict == "unknown":
            if needed is not None:
                raise FieldError(
                    "robots_needed",
                    f"expected None while verdict is 'unknown' (robots_needed_min holds a lower bound), got {needed}",
                )
            if feasible is not None:
                raise FieldError("feasible", f"expected None while verdict is 'unknown', got {feasible}")
        elif verdict == "impassable":
            if needed is not None:
                raise FieldError("robots_needed", f"expected None when verdict is 'impassable', got {needed}")
            if feasible is not False:
                raise FieldError("feasible", f"expected False when verdict is 'impassable', got {feasible}")
        elif feasible is None:
            raise FieldError(
                "feasible", f"expected True or False with verdict {verdict!r} (None only while 'unknown'), got None"
            )
        low = self.robots_needed_min
        if low is not None and needed is not None and low > needed:
            raise FieldError("robots_needed_min", f"expected <= robots_needed {needed}, got {low}")

    def to_json(self) -> dict[str, Any]:
        """The ``obstacles.json`` entry (format 2).

        The keys of :data:`OBSTACLE_JSON_KEYS` in order, then those of
        :data:`OBSTACLE_JSON_KEYS_V2` (``needs`` as a list of ``{"what", "view"}`` objects,
        ``dimensions`` as an object keyed by name), then ``extra``. Floats as they are.
        """
        out: dict[str, Any] = {k: getattr(self, k) for k in OBSTACLE_JSON_KEYS}
        out["observed_by"] = list(self.observed_by)
        out["verdict"] = self.verdict
        out["robots_needed_min"] = self.robots_needed_min
        out["needs"] = [n.to_json() for n in self.needs]
        out["dimensions"] = {d.name: d.to_json() for d in self.dimensions}
        for k in ("heading_deg", "voxels", "top_depth_mm", "organism_width", "open_confirmed"):
            out[k] = getattr(self, k)
        out.update(self.extra)
        return out

    @classmethod
    def from_json(cls, entry: Mapping[str, Any]) -> Obstacle:
        """Build from an ``obstacles.json`` entry of format 2 or format 1.

        Keys that name a field fill it, any others go to ``extra``. Format 1 carried
        ``heading_deg``, ``voxels``, ``top_depth_mm`` and ``organism_width`` as extra keys: they
        fill their fields the same way. An entry without ``verdict`` (format 1) gets the verdict
        :func:`v1_verdict` derives from ``kind``, ``robots_needed`` and ``feasible``.

        Raises
        ------
        FieldError
            Naming the key (``needs[0].view.joint_deg``, ``dimensions.height.known``...).
        """
        if not isinstance(entry, Mapping):
            raise FieldError("entry", f"expected a JSON object, got {type(entry).__name__}")
        missing = [k for k in OBSTACLE_JSON_KEYS[:10] if k not in entry]
        if missing:
            raise FieldError(missing[0], f"expected key {missing[0]!r} in the entry, got none")
        known: dict[str, Any] = {k: entry[k] for k in OBSTACLE_FIELDS if k in entry}
        if isinstance(known.get("observed_by"), list):
            known["observed_by"] = tuple(known["observed_by"])
        if "needs" in known:
            needs = known["needs"]
            if not isinstance(needs, list):
                raise FieldError("needs", f"expected a list, got {type(needs).__name__}")
            known["needs"] = tuple(Need.from_json(n, f"needs[{i}]") for i, n in enumerate(needs))
        if "dimensions" in known:
            dims = known["dimensions"]
            if not isinstance(dims, Mapping):
                raise FieldError("dimensions", f"expected an object keyed by name, got {type(dims).__name__}")
            known["dimensions"] = tuple(Dimension.from_json(k, v) for k, v in dims.items())
        if "verdict" not in known:
            known["verdict"] = v1_verdict(entry["kind"], entry["robots_needed"], entry["feasible"])
        extra = {k: v for k, v in entry.items() if k not in OBSTACLE_FIELDS}
        return cls(**known, extra=extra)


def _check_obstacle(name: str, value: object) -> Obstacle:
    if not isinstance(value, Obstacle):
        raise FieldError(name, f"expected Obstacle, got {type(value).__name__}")
    return value


@dataclass(frozen=True, slots=True, eq=False)
class ObstacleSummary(Message):
    """Every obstacle of the fused map, published when the summary changes.

    Attributes
    ----------
    fleet : str
        The fleet the map belongs to.
    seq : int
        u64, increases with every published summary.
    time_ns : int
        u64, when the summary was made, ns since the Unix epoch.
    obstacles : tuple of Obstacle
        The obstacles (at most 65535).
    frame_id : str
        The frame the obstacles' positions and headings are in, ``"map"`` by default: 1–255
        characters of ``A-Z a-z 0-9 _ - .`` starting with a letter or digit (a key chunk's
        characters). Wire version 2 and later.
    """

    TYPE: ClassVar[int] = 4

    fleet: str
    seq: int
    time_ns: int
    obstacles: tuple[Obstacle, ...] = ()
    frame_id: str = "map"

    def __post_init__(self) -> None:
        check_robot_id("fleet", self.fleet)
        _set(self, "seq", check_uint("seq", self.seq))
        _set(self, "time_ns", check_uint("time_ns", self.time_ns))
        _set(self, "obstacles", _check_list("obstacles", self.obstacles, _check_obstacle))
        frame = self.frame_id
        if not isinstance(frame, str) or len(frame) > _FRAME_MAX or _FRAME_RE.fullmatch(frame) is None:
            raise FieldError(
                "frame_id",
                f"expected 1-{_FRAME_MAX} characters of A-Z a-z 0-9 _ - . starting with a letter or digit, "
                f"got {frame!r}",
            )

    def to_json(self) -> dict[str, Any]:
        """The ``obstacles.json`` document, format 2.

        ``{"format": 2, "fleet": ..., "frame_id": ..., "stamp_ns": time_ns, "seq": seq,
        "obstacles": [...]}`` with the entries of :meth:`Obstacle.to_json`.
        """
        return {
            "format": OBSTACLES_FORMAT,
            "fleet": self.fleet,
            "frame_id": self.frame_id,
            "stamp_ns": self.time_ns,
            "seq": self.seq,
            "obstacles": [o.to_json() for o in self.obstacles],
        }

    @classmethod
    def from_json(cls, doc: Mapping[str, Any]) -> ObstacleSummary:
        """Read an ``obstacles.json`` document of format 2, or of format 1.

        Format 1 is ``{"obstacles": [...]}`` (no ``format`` key): fleet ``"default"``, seq 0,
        time 0 and frame ``"map"``, entries as :meth:`Obstacle.from_json` reads them (verdict
        derived by :func:`v1_verdict`). Other top-level keys are ignored.

        Raises
        ------
        FieldError
            Naming the key (``format``, ``stamp_ns``, ``obstacles[2].verdict``...).
        """
        if not isinstance(doc, Mapping):
            raise FieldError("document", f"expected a JSON object, got {type(doc).__name__}")
        fmt = doc.get("format", 1)
        if type(fmt) is not int or fmt not in (1, OBSTACLES_FORMAT):
            raise FieldError("format", f"expected {OBSTACLES_FORMAT} (or no key, format 1), got {fmt!r}")
        required = ("obstacles",) if fmt == 1 else ("fleet", "frame_id", "stamp_ns", "seq", "obstacles")
        missing = [k for k in required if k not in doc]
        if missing:
            raise FieldError(missing[0], f"expected key {missing[0]!r} in a format-{fmt} document, got none")
        entries = doc["obstacles"]
        if not isinstance(entries, list):
            raise FieldError("obstacles", f"expected a list, got {type(entries).__name__}")
        obstacles = []
        for i, entry in enumerate(entries):
            try:
                obstacles.append(Obstacle.from_json(entry))
            except FieldError as exc:
                raise _prefixed(f"obstacles[{i}].", exc) from None
        if fmt == 1:
            return cls(fleet="default", seq=0, time_ns=0, obstacles=tuple(obstacles))
        return cls(fleet=doc["fleet"], seq=doc["seq"], time_ns=doc["stamp_ns"], obstacles=tuple(obstacles),
                   frame_id=doc["frame_id"])  # fmt: skip


@dataclass(frozen=True, slots=True, eq=False)
class FusionStatus(Message):
    """The fusion service's health, published about once a second.

    Attributes
    ----------
    fleet : str
        The fleet served.
    time_ns : int
        u64, ns since the Unix epoch.
    uptime_s : float
        Seconds since the service started, ≥ 0.
    robots_alive : tuple of str
        Robot ids whose liveliness token is present.
    profiles_accepted, profiles_rejected, profiles_duplicate : int
        u64 counters since start: merged, refused by validation, dropped as repeats of
        (robot, boot, seq).
    points_received : int
        u64, points in accepted Profiles.
    voxels : int
        u64, occupied voxels in the map.
    obstacles : int
        u32, obstacles in the latest summary.
    state_errors : int
        u32, checkpoints and write-ahead-log writes that failed since start (a full or read-only
        state disk: the map is kept in memory, nothing is acknowledged meanwhile). Wire version 3
        (0 when decoded from older versions).
    """

    TYPE: ClassVar[int] = 5

    fleet: str
    time_ns: int
    uptime_s: float
    robots_alive: tuple[str, ...] = ()
    profiles_accepted: int = 0
    profiles_rejected: int = 0
    profiles_duplicate: int = 0
    points_received: int = 0
    voxels: int = 0
    obstacles: int = 0
    state_errors: int = 0

    def __post_init__(self) -> None:
        check_robot_id("fleet", self.fleet)
        _set(self, "time_ns", check_uint("time_ns", self.time_ns))
        _set(self, "uptime_s", check_float("uptime_s", self.uptime_s, 0.0))
        _set(self, "robots_alive", _check_list("robots_alive", self.robots_alive, check_robot_id))
        for name in (
            "profiles_accepted", "profiles_rejected", "profiles_duplicate", "points_received",
            "voxels",
        ):  # fmt: skip
            _set(self, name, check_uint(name, getattr(self, name)))
        _set(self, "obstacles", check_uint("obstacles", self.obstacles, _U32))
        _set(self, "state_errors", check_uint("state_errors", self.state_errors, _U32))


@dataclass(frozen=True, slots=True, eq=False)
class FusionAck(Message):
    """What the fusion service holds durably of one robot's boot (wire version 3).

    Published on ``triscan/<fleet>/fusion/ack/<robot>`` when it changes, at most every 200 ms;
    the agent forgets what it covers and offers the rest again.

    Attributes
    ----------
    fleet, robot_id : str
        The fleet and the robot acknowledged.
    boot_id : int
        u64, the robot's boot the counts are of.
    time_ns : int
        u64, ns since the Unix epoch.
    profiles_through : int
        u64: every Profile of the boot with ``seq < profiles_through`` is durable (0: none yet).
    sweeps_through : int
        u32: every SweepDone of the boot with ``1 <= sweep_id <= sweeps_through`` is durable.
    """

    TYPE: ClassVar[int] = 6

    fleet: str
    robot_id: str
    boot_id: int
    time_ns: int
    profiles_through: int = 0
    sweeps_through: int = 0

    def __post_init__(self) -> None:
        check_robot_id("fleet", self.fleet)
        check_robot_id("robot_id", self.robot_id)
        for name in ("boot_id", "time_ns", "profiles_through"):
            _set(self, name, check_uint(name, getattr(self, name)))
        _set(self, "sweeps_through", check_uint("sweeps_through", self.sweeps_through, _U32))


#: every top-level message type, by wire type byte
MESSAGE_TYPES: Final[dict[int, type[Message]]] = {
    cls.TYPE: cls for cls in (Profile, SweepDone, RobotStatus, ObstacleSummary, FusionStatus, FusionAck)
}
AnyMessage = Profile | SweepDone | RobotStatus | ObstacleSummary | FusionStatus | FusionAck
