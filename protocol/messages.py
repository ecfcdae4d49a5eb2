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

#: largest point count a Profile may carry (a 640-px camera line gives at most 640 per laser line)
MAX_POINTS: Final = 1 << 20
#: the bending joint is ±30° on the reference robot (SCANNER.md); the wire accepts ±90°
JOINT_LIMIT_RAD: Final = math.pi / 2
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
    T = np.eye(4)
    T[:3, :3] = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    T[:3, 3] = [x_m, y_m, z_m]
    return T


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
    pose = object.__new__(Pose)
    for name, value in zip(_POSE_FIELDS, (x, y, z, yaw, pitch, roll), strict=True):
        _set(pose, name, value)
    msg = object.__new__(Profile)
    attrs: tuple[tuple[str, object], ...] = (
        ("robot_id", robot_id), ("boot_id", boot_id), ("seq", seq), ("sweep_id", sweep_id),
        ("capture_time_ns", capture_time_ns), ("joint_rad", joint), ("scanner", scanner),
        ("points", points), ("intensity", intensity), ("quality", quality), ("pose", pose),
        ("pose_covariance", covariance_array), ("calibration_id", calibration_id),
    )  # fmt: skip
    for attr, item in attrs:
        _set(msg, attr, item)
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
#: the keys of one entry of obstacles.json, in order (issue 6)
OBSTACLE_JSON_KEYS: Final = (
    "id", "kind", "x_m", "y_m", "height_mm", "width_mm", "length_mm", "robots_needed",
    "feasible", "rule", "bridge_robots", "top_depth_known", "observed_by", "points",
    "confidence",
)  # fmt: skip


def _opt_count(name: str, value: object) -> int | None:
    return None if value is None else check_uint(name, value, _I32)


@dataclass(frozen=True, slots=True)
class Obstacle:
    """One obstacle the fusion service found: an entry of ``obstacles.json``.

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
        side; gateway: the gap).
    length_mm : float
        The other horizontal extent, mm, ≥ 0.
    robots_needed : int or None
        Robots that must assemble to cross it; ``None`` where infeasible or impassable.
    feasible : bool
        Whether the fleet can cross it.
    rule : str
        Which CROSSING.md rule decided, in words a user can check.
    bridge_robots : int or None
        Robots needed to bridge a hole or trench; ``None`` for other kinds.
    top_depth_known : bool or None
        For steps: whether the far side was seen; ``None`` for other kinds.
    observed_by : tuple of str
        Robot ids that saw it.
    points : int
        u32, map points (voxels) that make it up.
    confidence : float
        In [0, 1].
    extra : dict
        Further JSON keys a newer fusion service adds (kept, and written to obstacles.json).
    """

    id: int
    kind: str
    x_m: float
    y_m: float
    height_mm: float
    width_mm: float
    length_mm: float
    robots_needed: int | None
    feasible: bool
    rule: str
    bridge_robots: int | None = None
    top_depth_known: bool | None = None
    observed_by: tuple[str, ...] = ()
    points: int = 0
    confidence: float = 1.0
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
        _set(self, "feasible", check_bool("feasible", self.feasible))
        check_text("rule", self.rule, LONG_TEXT_MAX)
        _set(self, "bridge_robots", _opt_count("bridge_robots", self.bridge_robots))
        if self.top_depth_known is not None:
            _set(self, "top_depth_known", check_bool("top_depth_known", self.top_depth_known))
        _set(self, "observed_by", _check_list("observed_by", self.observed_by, check_robot_id))
        _set(self, "points", check_uint("points", self.points, _U32))
        _set(self, "confidence", check_float("confidence", self.confidence, 0.0, 1.0))
        extra = check_extra("extra", self.extra)
        clash = sorted(set(extra) & set(OBSTACLE_JSON_KEYS))
        if clash:
            raise FieldError("extra", f"expected keys other than the named fields, got {clash}")
        _set(self, "extra", extra)

    def to_json(self) -> dict[str, Any]:
        """The ``obstacles.json`` entry: the named keys in order, then ``extra``."""
        out: dict[str, Any] = {k: getattr(self, k) for k in OBSTACLE_JSON_KEYS}
        out["observed_by"] = list(self.observed_by)
        out.update(self.extra)
        return out

    @classmethod
    def from_json(cls, entry: Mapping[str, Any]) -> Obstacle:
        """Build from an ``obstacles.json`` entry; unknown keys go to ``extra``."""
        missing = [k for k in ("id", "kind", "x_m", "y_m", "height_mm", "width_mm",
                               "length_mm", "robots_needed", "feasible", "rule") if k not in entry]  # fmt: skip
        if missing:
            raise FieldError(missing[0], f"expected key {missing[0]!r} in the entry, got none")
        known = {k: entry[k] for k in OBSTACLE_JSON_KEYS if k in entry}
        if "observed_by" in known:
            known["observed_by"] = tuple(known["observed_by"])
        extra = {k: v for k, v in entry.items() if k not in OBSTACLE_JSON_KEYS}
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
    """

    TYPE: ClassVar[int] = 4

    fleet: str
    seq: int
    time_ns: int
    obstacles: tuple[Obstacle, ...] = ()

    def __post_init__(self) -> None:
        check_robot_id("fleet", self.fleet)
        _set(self, "seq", check_uint("seq", self.seq))
        _set(self, "time_ns", check_uint("time_ns", self.time_ns))
        _set(self, "obstacles", _check_list("obstacles", self.obstacles, _check_obstacle))

    def to_json(self) -> dict[str, Any]:
        """``{"obstacles": [...]}`` as ``obstacles.json`` holds it."""
        return {"obstacles": [o.to_json() for o in self.obstacles]}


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


#: every top-level message type, by wire type byte
MESSAGE_TYPES: Final[dict[int, type[Message]]] = {
    cls.TYPE: cls for cls in (Profile, SweepDone, RobotStatus, ObstacleSummary, FusionStatus)
}
AnyMessage = Profile | SweepDone | RobotStatus | ObstacleSummary | FusionStatus
