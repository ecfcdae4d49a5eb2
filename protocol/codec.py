"""The wire format: :func:`encode` a message to bytes, :func:`decode` bytes to a message.

Little-endian, versioned, no padding except where stated; ``docs/protocol.md`` gives the byte
layout. Every message starts with a 12-byte header::

    offset 0  magic      4 bytes  b"TSCN"
    offset 4  version    u8       4 (encode writes 4; decode reads 1 to 4)
    offset 5  type       u8       1 Profile, 2 SweepDone, 3 RobotStatus, 4 ObstacleSummary,
                                  5 FusionStatus, 6 FusionAck (version 3 and later)
    offset 6  flags      u16      0 (reserved)
    offset 8  body_len   u32      bytes after the header

A Profile has a fixed part (456 bytes in version 4: version 3's 440 and the frames' exposure;
440 in versions 2 and 3, 392 in version 1; header included, so a C struct can map it) followed
by its arrays, which :func:`decode` returns as read-only numpy views of the input (zero-copy),
then its two strings. The other messages are sequences of fields in
a fixed order, one schema per version (see ``_SCHEMAS``).

:func:`decode` raises nothing but :class:`~triscan.protocol.errors.DecodeError`, whose
``field`` names the part that was wrong.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Callable
from typing import Any, Final

import numpy as np

from triscan.protocol.errors import DecodeError, FieldError
from triscan.protocol.messages import (
    MAX_POINTS,
    SCANNERS,
    AnyMessage,
    Dimension,
    FusionAck,
    FusionStatus,
    Message,
    Need,
    Obstacle,
    ObstacleSummary,
    Profile,
    RobotStatus,
    SweepDone,
    profile_from_wire,
)

MAGIC: Final = b"TSCN"
#: the version :func:`encode` writes (4: version 3 and the Profile's exposure)
VERSION: Final = 4
#: the versions :func:`decode` reads
VERSIONS: Final = (1, 2, 3, 4)
HEADER: Final = struct.Struct("<4sBBHI")
HEADER_SIZE: Final = HEADER.size  # 12

# Profile: header + sweep_id, boot_id, seq, capture_time_ns, joint_rad, pose[6]  (bytes 0-95)
_PROFILE_A: Final = struct.Struct("<4sBBHIIQQQd6d")
# covariance f64[36] (bytes 96-383); version 2: camera_origin_m, laser_origin_m f64[6] (bytes
# 384-431), then n_points, scanner, robot_id_len, calibration_id_len, flags (bytes 432-439)
_PROFILE_B: Final = struct.Struct("<6dIBBBB")
_COV_OFFSET: Final = _PROFILE_A.size  # 96
_ORIGINS_OFFSET: Final = _COV_OFFSET + 36 * 8  # 384
_ORIGINS_END: Final = _ORIGINS_OFFSET + 6 * 8  # 432
#: bytes before the points of a version-2 or -3 Profile (header included); 8-aligned
PROFILE_FIXED_SIZE_V2: Final = _ORIGINS_OFFSET + _PROFILE_B.size  # 440
#: version 4: exposure_us f64 and gain f64 (bytes 440-455) after the tail
_EXPOSURE: Final = struct.Struct("<2d")
_EXPOSURE_OFFSET: Final = PROFILE_FIXED_SIZE_V2  # 440
#: bytes before the points of a version-4 Profile (header included); 8-aligned
PROFILE_FIXED_SIZE: Final = _EXPOSURE_OFFSET + _EXPOSURE.size  # 456
#: the same for version 1, which had no origins: n_points... reserved at bytes 384-391
PROFILE_FIXED_SIZE_V1: Final = 392
#: bit 0 of a version-2 Profile's flags byte: the ray origins are present
PROFILE_FLAG_ORIGINS: Final = 0x01
#: bit 1 of a version-4 Profile's flags byte: the exposure (exposure_us, gain) is present
PROFILE_FLAG_EXPOSURE: Final = 0x02
#: the whole fixed part in one go (decode): header, scalars, pose, covariance, origins, tail
_PROFILE_ALL: Final = struct.Struct("<4sBBHIIQQQd6d36d6dIBBBB")
_PROFILE_ALL_V1: Final = struct.Struct("<4sBBHIIQQQd6d36dIBBBB")
_NO_ORIGINS: Final = bytes(_ORIGINS_END - _ORIGINS_OFFSET)
_NO_EXPOSURE: Final = bytes(_EXPOSURE.size)
_SCANNER_CODE: Final = {name: i for i, name in enumerate(SCANNERS)}
_F32 = np.dtype("<f4")
_F64 = np.dtype("<f8")


def profile_size(n_points: int, robot_id: str, calibration_id: str = "", version: int = VERSION) -> int:
    """Encoded size in bytes of a Profile with ``n_points`` points and these strings.

    ``version`` 4 (what :func:`encode` writes): 456 + 14·N + the two strings' UTF-8 bytes
    (whether or not the origins and the exposure are present); versions 2 and 3: 440 + the
    same; version 1: 392 + the same.
    """
    if version not in VERSIONS:
        raise ValueError(f"version: expected one of {VERSIONS}, got {version!r}")
    fixed = {1: PROFILE_FIXED_SIZE_V1, 2: PROFILE_FIXED_SIZE_V2, 3: PROFILE_FIXED_SIZE_V2}.get(version,
                                                                                          PROFILE_FIXED_SIZE)
    return fixed + 14 * n_points + len(robot_id.encode("utf-8")) + len(calibration_id.encode("utf-8"))


# ----------------------------------------------------------------------------- Profile
def _encode_profile(p: Profile) -> bytes:
    rid = p.robot_id.encode("ascii")
    cid = p.calibration_id.encode("utf-8")
    n = p.points.shape[0]
    body_len = PROFILE_FIXED_SIZE - HEADER_SIZE + 14 * n + len(rid) + len(cid)
    head = _PROFILE_A.pack(
        MAGIC, VERSION, Profile.TYPE, 0, body_len,
        p.sweep_id, p.boot_id, p.seq, p.capture_time_ns, p.joint_rad,
        *p.pose.as_tuple(),
    )  # fmt: skip
    camera, laser = p.camera_origin_m, p.laser_origin_m
    flags = 0
    if camera is None or laser is None:
        camera = laser = (0.0, 0.0, 0.0)
    else:
        flags |= PROFILE_FLAG_ORIGINS
    if p.exposure_us is None or p.gain is None:
        exposure = _NO_EXPOSURE
    else:
        flags |= PROFILE_FLAG_EXPOSURE
        exposure = _EXPOSURE.pack(p.exposure_us, p.gain)
    tail = _PROFILE_B.pack(*camera, *laser, n, _SCANNER_CODE[p.scanner], len(rid), len(cid), flags)
    return b"".join(
        (
            head,
            np.ascontiguousarray(p.pose_covariance, _F64).data,
            tail,
            exposure,
            np.ascontiguousarray(p.points, _F32).data,
            np.ascontiguousarray(p.intensity).data,
            np.ascontiguousarray(p.quality).data,
            rid,
            cid,
        )
    )


def _decode_profile(data: bytes, version: int) -> Profile:
    size = len(data)
    if version == 1:
        off = PROFILE_FIXED_SIZE_V1
        if size < off:
            raise DecodeError("length", f"truncated: a version-1 Profile needs >= {off} bytes, got {size}")
        v = _PROFILE_ALL_V1.unpack_from(data, 0)
        n, scanner_code, rid_len, cid_len, flags = v[52:]
    else:
        off = PROFILE_FIXED_SIZE if version >= 4 else PROFILE_FIXED_SIZE_V2
        if size < off:
            raise DecodeError("length", f"truncated: a version-{version} Profile needs >= {off} bytes, got {size}")
        v = _PROFILE_ALL.unpack_from(data, 0)
        n, scanner_code, rid_len, cid_len, flags = v[58:]
    if n > MAX_POINTS:
        raise DecodeError("n_points", f"expected at most {MAX_POINTS}, got {n}")
    expected = off + 14 * n + rid_len + cid_len
    if expected != size:
        raise DecodeError(
            "n_points",
            f"sizes disagree: {n} points with ids of {rid_len}+{cid_len} bytes need "
            f"{expected} bytes, message has {size}",
        )
    origins = None
    exposure: tuple[float, float] | None = None
    known = PROFILE_FLAG_ORIGINS | PROFILE_FLAG_EXPOSURE if version >= 4 else PROFILE_FLAG_ORIGINS
    if version == 1:
        if flags:
            raise DecodeError("reserved", f"expected 0, got {flags}")
    elif flags & ~known:
        allowed = "bits 0 (origins) and 1 (exposure)" if version >= 4 else "bit 0 only (origins)"
        raise DecodeError("flags", f"expected the Profile flags byte (offset 439) to have {allowed}, got {flags:#04x}")
    if version >= 4:
        if flags & PROFILE_FLAG_EXPOSURE:
            exposure = _EXPOSURE.unpack_from(data, _EXPOSURE_OFFSET)
        elif data[_EXPOSURE_OFFSET:PROFILE_FIXED_SIZE] != _NO_EXPOSURE:
            raise DecodeError("exposure_us", "expected zero bytes while flags bit 1 (exposure present) is clear, "
                              "got nonzero")
    if version >= 2 and flags & PROFILE_FLAG_ORIGINS:
        origins = v[52:58]
    elif version >= 2 and data[_ORIGINS_OFFSET:_ORIGINS_END] != _NO_ORIGINS:
        name = "camera_origin_m" if any(data[_ORIGINS_OFFSET : _ORIGINS_OFFSET + 24]) else "laser_origin_m"
        raise DecodeError(name, "expected zero bytes while flags bit 0 (origins present) is clear, got nonzero")
    if scanner_code >= len(SCANNERS):
        raise DecodeError("scanner", f"expected 0 (front) or 1 (rear), got {scanner_code}")
    end = off + 12 * n
    return profile_from_wire(
        robot_id=_text(data, end + 2 * n, rid_len, "robot_id"),
        boot_id=v[6],
        seq=v[7],
        sweep_id=v[5],
        capture_time_ns=v[8],
        floats=v[9:16],
        covariance=v[16:52],
        covariance_array=np.frombuffer(data, _F64, 36, _COV_OFFSET).reshape(6, 6),
        scanner=SCANNERS[scanner_code],
        points=np.frombuffer(data, _F32, 3 * n, off).reshape(n, 3),
        intensity=np.frombuffer(data, np.uint8, n, end),
        quality=np.frombuffer(data, np.uint8, n, end + n),
        calibration_id=_text(data, end + 2 * n + rid_len, cid_len, "calibration_id"),
        origins=origins,
        exposure=exposure,
    )


def _text(data: bytes, offset: int, length: int, field: str) -> str:
    try:
        return str(data[offset : offset + length], "utf-8")
    except UnicodeDecodeError as exc:
        raise DecodeError(field, f"expected UTF-8 text, {exc.reason} at byte {exc.start}") from None


# ----------------------------------------------------------------------------- field codecs
class _Reader:
    """Reads fields from ``data`` at ``pos``, raising DecodeError(field) when it runs out.

    ``version`` is the message's wire version: it picks the schema of nested records.
    """

    __slots__ = ("data", "pos", "version")

    def __init__(self, data: bytes, pos: int, version: int = VERSION) -> None:
        self.data = data
        self.pos = pos
        self.version = version

    def take(self, n: int, field: str) -> bytes:
        end = self.pos + n
        if end > len(self.data):
            raise DecodeError(
                field,
                f"truncated: needs {n} bytes at offset {self.pos}, message has {len(self.data)}",
            )
        out = self.data[self.pos : end]
        self.pos = end
        return out

    def unpack(self, st: struct.Struct, field: str) -> Any:
        (value,) = st.unpack(self.take(st.size, field))
        return value


_U8 = struct.Struct("<B")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_F64S = struct.Struct("<d")
_OPT_U32 = struct.Struct("<BI")
_OPT_F64 = struct.Struct("<Bd")


def _w_scalar(st: struct.Struct) -> Callable[[bytearray, Any], None]:
    return lambda out, v: out.extend(st.pack(v))


def _r_scalar(st: struct.Struct) -> Callable[[_Reader, str], Any]:
    return lambda r, f: r.unpack(st, f)


def _w_bool(out: bytearray, v: bool) -> None:
    out.append(1 if v else 0)


def _r_bool(r: _Reader, f: str) -> bool:
    b = r.unpack(_U8, f)
    if b > 1:
        raise DecodeError(f, f"expected 0 or 1, got {b}")
    return bool(b)


def _w_str(st: struct.Struct) -> Callable[[bytearray, str], None]:
    def write(out: bytearray, v: str) -> None:
        raw = v.encode("utf-8")
        out.extend(st.pack(len(raw)))
        out.extend(raw)

    return write


def _r_str(st: struct.Struct) -> Callable[[_Reader, str], str]:
    def read(r: _Reader, f: str) -> str:
        n = r.unpack(st, f)
        start = r.pos
        r.take(n, f)
        return _text(r.data, start, n, f)

    return read


def _w_list(item: Callable[[bytearray, Any], None]) -> Callable[[bytearray, Any], None]:
    def write(out: bytearray, values: Any) -> None:
        out.extend(_U16.pack(len(values)))
        for v in values:
            item(out, v)

    return write


def _r_list(item: Callable[[_Reader, str], Any]) -> Callable[[_Reader, str], tuple[Any, ...]]:
    def read(r: _Reader, f: str) -> tuple[Any, ...]:
        n = r.unpack(_U16, f)
        return tuple(item(r, f"{f}[{i}]") for i in range(n))

    return read


def _w_scanner(out: bytearray, v: str) -> None:
    out.append(_SCANNER_CODE[v])


def _r_scanner(r: _Reader, f: str) -> str:
    code = r.unpack(_U8, f)
    if code >= len(SCANNERS):
        raise DecodeError(f, f"expected 0 (front) or 1 (rear), got {code}")
    return SCANNERS[code]


def _w_opt_u32(out: bytearray, v: int | None) -> None:
    out.extend(_OPT_U32.pack(0, 0) if v is None else _OPT_U32.pack(1, v))


def _r_opt_u32(r: _Reader, f: str) -> int | None:
    (flag, value) = _OPT_U32.unpack(r.take(_OPT_U32.size, f))
    if flag > 1 or (flag == 0 and value != 0):
        raise DecodeError(f, f"expected presence 0 (with value 0) or 1, got {flag}, {value}")
    return value if flag else None


def _w_opt_f64(out: bytearray, v: float | None) -> None:
    out.extend(_OPT_F64.pack(0, 0.0) if v is None else _OPT_F64.pack(1, v))


def _r_opt_f64(r: _Reader, f: str) -> float | None:
    raw = r.take(_OPT_F64.size, f)
    (flag, value) = _OPT_F64.unpack(raw)
    if flag == 1:
        return float(value)
    if flag == 0 and not any(raw):
        return None
    raise DecodeError(f, f"expected presence 0 (with 8 zero bytes) or 1, got {flag}, {raw[1:].hex()}")


def _w_opt_bool(out: bytearray, v: bool | None) -> None:
    out.append(255 if v is None else int(bool(v)))


def _r_opt_bool(r: _Reader, f: str) -> bool | None:
    b = r.unpack(_U8, f)
    if b == 255:
        return None
    if b > 1:
        raise DecodeError(f, f"expected 0, 1 or 255 (null), got {b}")
    return bool(b)


def _no_constant(name: str) -> None:
    raise ValueError(f"non-finite number {name}")


def _w_json(out: bytearray, v: dict[str, Any]) -> None:
    raw = json.dumps(v, allow_nan=False, separators=(",", ":"), sort_keys=True).encode("utf-8")
    out.extend(_U32.pack(len(raw)))
    out.extend(raw)


def _r_json(r: _Reader, f: str) -> dict[str, Any]:
    text = _r_str(_U32)(r, f)
    try:
        value = json.loads(text, parse_constant=_no_constant)
    except (ValueError, RecursionError) as exc:
        raise DecodeError(f, f"expected a JSON object, {exc}") from None
    if not isinstance(value, dict):
        raise DecodeError(f, f"expected a JSON object, got {type(value).__name__}")
    return value


_Writer = Callable[[bytearray, Any], None]
_ReaderFn = Callable[[_Reader, str], Any]
_KINDS: Final[dict[str, tuple[_Writer, _ReaderFn]]] = {
    "u8": (_w_scalar(_U8), _r_scalar(_U8)),
    "u16": (_w_scalar(_U16), _r_scalar(_U16)),
    "u32": (_w_scalar(_U32), _r_scalar(_U32)),
    "u64": (_w_scalar(_U64), _r_scalar(_U64)),
    "f64": (_w_scalar(_F64S), _r_scalar(_F64S)),
    "bool": (_w_bool, _r_bool),
    "str8": (_w_str(_U8), _r_str(_U8)),
    "str16": (_w_str(_U16), _r_str(_U16)),
    "str8_list": (_w_list(_w_str(_U8)), _r_list(_r_str(_U8))),
    "str16_list": (_w_list(_w_str(_U16)), _r_list(_r_str(_U16))),
    "scanner": (_w_scanner, _r_scanner),
    "opt_u32": (_w_opt_u32, _r_opt_u32),
    "opt_bool": (_w_opt_bool, _r_opt_bool),
    "opt_f64": (_w_opt_f64, _r_opt_f64),
    "json": (_w_json, _r_json),
}

_Schema = tuple[tuple[str, str], ...]
#: version 1 (decode only): wire order and kind of each field of the schema-encoded messages
_SCHEMAS_V1: Final[dict[type, _Schema]] = {
    SweepDone: (
        ("robot_id", "str8"), ("boot_id", "u64"), ("sweep_id", "u32"), ("scanner", "scanner"),
        ("first_seq", "u64"), ("last_seq", "u64"), ("profiles", "u32"), ("points", "u64"),
        ("frames_dropped", "u32"), ("start_time_ns", "u64"), ("duration_s", "f64"),
        ("joint_start_rad", "f64"), ("joint_end_rad", "f64"),
    ),
    RobotStatus: (
        ("robot_id", "str8"), ("boot_id", "u64"), ("time_ns", "u64"), ("frame_rate_hz", "f64"),
        ("frames_dropped", "u64"), ("profiles_sent", "u64"), ("laser_on", "bool"),
        ("joint_rad", "f64"), ("battery_v", "f64"), ("battery_fraction", "f64"),
        ("temperature_c", "f64"), ("last_errors", "str16_list"),
    ),
    Obstacle: (
        ("id", "u32"), ("kind", "str8"), ("x_m", "f64"), ("y_m", "f64"), ("height_mm", "f64"),
        ("width_mm", "f64"), ("length_mm", "f64"), ("robots_needed", "opt_u32"),
        ("feasible", "bool"), ("rule", "str16"), ("bridge_robots", "opt_u32"),
        ("top_depth_known", "opt_bool"), ("observed_by", "str8_list"), ("points", "u32"),
        ("confidence", "f64"), ("extra", "json"),
    ),
    ObstacleSummary: (
        ("fleet", "str8"), ("seq", "u64"), ("time_ns", "u64"), ("obstacles", "obstacle_list"),
    ),
    FusionStatus: (
        ("fleet", "str8"), ("time_ns", "u64"), ("uptime_s", "f64"),
        ("robots_alive", "str8_list"), ("profiles_accepted", "u64"),
        ("profiles_rejected", "u64"), ("profiles_duplicate", "u64"),
        ("points_received", "u64"), ("voxels", "u64"), ("obstacles", "u32"),
    ),
}  # fmt: skip

#: version 2 (encode and decode): SweepDone, RobotStatus and FusionStatus as in version 1
_SCHEMAS_V2: Final[dict[type, _Schema]] = {
    SweepDone: _SCHEMAS_V1[SweepDone],
    RobotStatus: _SCHEMAS_V1[RobotStatus],
    Dimension: (
        ("name", "str8"), ("known", "str8"), ("value_mm", "opt_f64"), ("uncertainty_mm", "f64"),
    ),
    Need: (
        ("what", "str8"), ("x_m", "f64"), ("y_m", "f64"), ("yaw_rad", "f64"),
        ("joint_lo_deg", "f64"), ("joint_hi_deg", "f64"),
    ),
    Obstacle: (
        ("id", "u32"), ("kind", "str8"), ("x_m", "f64"), ("y_m", "f64"), ("height_mm", "f64"),
        ("width_mm", "f64"), ("length_mm", "f64"), ("robots_needed", "opt_u32"),
        ("feasible", "opt_bool"), ("rule", "str16"), ("bridge_robots", "opt_u32"),
        ("top_depth_known", "opt_bool"), ("observed_by", "str8_list"), ("points", "u32"),
        ("confidence", "f64"), ("verdict", "str8"), ("robots_needed_min", "opt_u32"),
        ("heading_deg", "f64"), ("voxels", "u32"), ("top_depth_mm", "opt_f64"),
        ("organism_width", "opt_u32"), ("open_confirmed", "opt_bool"),
        ("dimensions", "dimension_list"), ("needs", "need_list"), ("extra", "json"),
    ),
    ObstacleSummary: (
        ("fleet", "str8"), ("seq", "u64"), ("time_ns", "u64"), ("frame_id", "str8"),
        ("obstacles", "obstacle_list"),
    ),
    FusionStatus: _SCHEMAS_V1[FusionStatus],
}  # fmt: skip

#: version 3 (encode and decode): version 2, FusionAck (type 6) and FusionStatus.state_errors
_SCHEMAS_V3: Final[dict[type, _Schema]] = {
    **_SCHEMAS_V2,
    FusionStatus: (*_SCHEMAS_V2[FusionStatus], ("state_errors", "u32")),
    FusionAck: (
        ("fleet", "str8"), ("robot_id", "str8"), ("boot_id", "u64"), ("time_ns", "u64"),
        ("profiles_through", "u64"), ("sweeps_through", "u32"),
    ),
}  # fmt: skip

#: version 4 (encode and decode): version 3's schemas; only the Profile changed (its exposure)
_SCHEMAS_V4: Final[dict[type, _Schema]] = dict(_SCHEMAS_V3)

#: wire order and kind of each field of the schema-encoded messages, by version (docs/protocol.md)
_SCHEMAS: Final[dict[int, dict[type, _Schema]]] = {1: _SCHEMAS_V1, 2: _SCHEMAS_V2, 3: _SCHEMAS_V3, 4: _SCHEMAS_V4}


def _write_record(out: bytearray, msg: object) -> None:
    for name, kind in _SCHEMAS[VERSION][type(msg)]:
        _KINDS[kind][0](out, getattr(msg, name))


def _obstacle_from_v1(values: dict[str, Any]) -> Obstacle:
    """A version-1 Obstacle record as version 2 has it (the rule of :meth:`Obstacle.from_json`).

    ``extra`` keys that version 2 names (``heading_deg``, ``voxels``, ``top_depth_mm``,
    ``organism_width``...) fill those fields; the verdict is derived by ``v1_verdict``.
    """
    extra = values.pop("extra")
    clash = [k for k in extra if k in values]
    if clash:
        raise FieldError("extra", f"expected keys other than the named fields, got {clash}")
    return Obstacle.from_json({**values, **extra})


def _read_record(r: _Reader, cls: type, prefix: str = "") -> Any:
    values = {name: _KINDS[kind][1](r, prefix + name) for name, kind in _SCHEMAS[r.version][cls]}
    try:
        if cls is Obstacle and r.version == 1:
            return _obstacle_from_v1(values)
        return cls(**values)
    except FieldError as exc:
        raise DecodeError(prefix + exc.field, exc.reason) from None


def _r_records(cls: type) -> Callable[[_Reader, str], tuple[Any, ...]]:
    def read(r: _Reader, f: str) -> tuple[Any, ...]:
        n = r.unpack(_U16, f)
        return tuple(_read_record(r, cls, f"{f}[{i}].") for i in range(n))

    return read


_KINDS["obstacle_list"] = (_w_list(_write_record), _r_records(Obstacle))
_KINDS["dimension_list"] = (_w_list(_write_record), _r_records(Dimension))
_KINDS["need_list"] = (_w_list(_write_record), _r_records(Need))


# ----------------------------------------------------------------------------- public API
def encode(msg: Message) -> bytes:
    """Encode a message to its wire bytes.

    Parameters
    ----------
    msg : Profile, SweepDone, RobotStatus, ObstacleSummary or FusionStatus
        A message; its constructor has validated it.

    Returns
    -------
    bytes
        Header and body, little-endian, wire version :data:`VERSION` (4) for every message
        (``docs/protocol.md``).

    Raises
    ------
    TypeError
        If ``msg`` is not a triscan message.
    """
    if type(msg) is Profile:
        return _encode_profile(msg)
    if type(msg) not in _SCHEMAS[VERSION] or not isinstance(msg, Message):
        raise TypeError(f"expected a triscan message, got {type(msg).__name__}")
    out = bytearray(HEADER.pack(MAGIC, VERSION, msg.TYPE, 0, 0))
    _write_record(out, msg)
    struct.pack_into("<I", out, 8, len(out) - HEADER_SIZE)
    return bytes(out)


def decode(data: bytes | bytearray | memoryview) -> AnyMessage:
    """Decode wire bytes into a message, validating every field.

    Parameters
    ----------
    data : bytes, bytearray or memoryview
        One encoded message of wire version 1, 2, 3 or 4 (:data:`VERSIONS`), exactly (no trailing
        bytes); version 3 is version 2 with the FusionAck message added, version 4 is version 3
        with the Profile's exposure (``exposure_us``, ``gain``; None from older versions). Version 1 is read as
        version 2 would carry it: a Profile without ray origins, an ObstacleSummary in frame
        ``"map"`` whose obstacles get the verdict :func:`~triscan.protocol.messages.v1_verdict`
        derives. A Profile's arrays are read-only
        views of ``data`` when it is ``bytes`` (zero-copy); a mutable buffer is copied to
        ``bytes`` once first, so the arrays can never change under the caller.

    Returns
    -------
    Profile, SweepDone, RobotStatus, ObstacleSummary, FusionStatus or FusionAck

    Raises
    ------
    DecodeError
        For anything but a valid message; ``.field`` names what was wrong (``magic``,
        ``version``, ``type``, ``length``, ``n_points``, ``points``, ``robot_id``,
        ``obstacles[2].kind``...) and ``.reason`` says what was expected and what came.
    """
    if isinstance(data, memoryview | bytearray):
        data = bytes(data)
    elif not isinstance(data, bytes):
        raise DecodeError("data", f"expected bytes, got {type(data).__name__}")
    size = len(data)
    if size < HEADER_SIZE:
        raise DecodeError("length", f"truncated: header needs {HEADER_SIZE} bytes, got {size}")
    magic, version, msg_type, flags, body_len = HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        raise DecodeError("magic", f"expected {MAGIC!r}, got {bytes(magic)!r}")
    if version != VERSION and version not in VERSIONS:
        raise DecodeError("version", f"expected one of {VERSIONS}, got {version}")
    if flags:
        raise DecodeError("flags", f"expected 0 in the header of version {version}, got {flags:#06x}")
    if body_len != size - HEADER_SIZE:
        what = "truncated" if body_len > size - HEADER_SIZE else "sizes disagree"
        raise DecodeError("length", f"{what}: header says {body_len} body bytes, got {size - HEADER_SIZE}")
    try:
        if msg_type == Profile.TYPE:
            return _decode_profile(data, version)
        cls = _TYPES.get(msg_type)
        if cls is None or cls not in _SCHEMAS[version]:
            want = sorted(t for t in _ALL_TYPES if t == Profile.TYPE or _TYPES[t] in _SCHEMAS[version])
            raise DecodeError("type", f"expected one of {want} in version {version}, got {msg_type}")
        reader = _Reader(data, HEADER_SIZE, version)
        msg = _read_record(reader, cls)
        if reader.pos != size:
            raise DecodeError("length", f"sizes disagree: {size - reader.pos} bytes left over")
        return msg
    except DecodeError:
        raise
    except FieldError as exc:
        raise DecodeError(exc.field, exc.reason) from None
    except (ValueError, struct.error, OverflowError, RecursionError) as exc:  # safety net
        raise DecodeError("data", f"malformed message: {exc}") from None


_TYPES: Final[dict[int, type]] = {cls.TYPE: cls for cls in (SweepDone, RobotStatus, ObstacleSummary, FusionStatus,
                                                             FusionAck)}
_ALL_TYPES: Final = {Profile.TYPE, *_TYPES}
