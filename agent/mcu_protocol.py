"""The microcontroller wire protocol: byte framing, CRC, header and message codec. Pure, no I/O.

A frame on the wire is ``00 | COBS(header | payload | crc16) | 00`` (``docs/mcu-protocol.md``
documents it byte by byte, with a worked example, for firmware written in C).

Why COBS and not SLIP
---------------------
COBS (Consistent Overhead Byte Stuffing, Cheshire & Baker 1999) makes ``0x00`` impossible
inside a frame at a fixed cost of one byte per 254 bytes (2 bytes for every frame of this
protocol), so a receiver resynchronises at the very next ``0x00`` after any noise, cut or
dropped byte. SLIP has two escape sequences, doubles the size of a frame in the worst case and a
lost escape byte silently changes the next byte. Sending a delimiter *before* each frame too
means noise that arrived between two frames is closed off as garbage and never spoils the frame
that follows.

CRC
---
CRC-16/CCITT-FALSE: polynomial 0x1021, initial value 0xFFFF, no reflection, no final XOR;
check value ``crc16("123456789") == 0x29B1``. It covers header and payload and is sent
little-endian like every multi-byte field.

Layers
------
- :func:`cobs_encode` / :func:`cobs_decode`, :func:`crc16_ccitt_false`;
- :class:`Frame` (header fields + payload bytes), :func:`pack_frame` / :func:`unpack_frame`,
  :func:`encode_frame` (wire bytes) and the incremental :class:`Packetizer`;
- commands (:class:`SetLaser`, :class:`SetJoint`, ...) and replies (:class:`Ack`, :class:`Nack`,
  :class:`Boot`) with their typed bodies (:class:`LaserState`, :class:`JointState`,
  :class:`OdometryPose`, :class:`McuStatus`), encoded by :func:`encode_command`,
  :func:`encode_ack`, :func:`encode_nack`, :func:`encode_boot` and decoded by
  :func:`decode_command` / :func:`decode_reply`.

Physical quantities travel as IEEE-754 float32 in SI units (m, rad, s, V, °C) except the laser
power, a uint16 in microwatts.
"""

from __future__ import annotations

import binascii
import enum
import logging
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TypeVar

from triscan.protocol.errors import TriscanError

log = logging.getLogger(__name__)

#: protocol version carried in every header
VERSION = 1
#: frame delimiter; never appears inside a COBS-encoded frame
DELIMITER = 0x00
#: header: version u8, type u8, seq u16, payload length u16 (little-endian)
HEADER = struct.Struct("<BBHH")
HEADER_SIZE = HEADER.size
CRC_SIZE = 2
#: largest payload a frame may carry, bytes
MAX_PAYLOAD = 255
#: largest decoded frame (header + payload + CRC), bytes
MAX_FRAME = HEADER_SIZE + MAX_PAYLOAD + CRC_SIZE
#: largest COBS-encoded frame without delimiters, bytes
MAX_ENCODED = MAX_FRAME + (MAX_FRAME + 253) // 254
#: sequence numbers wrap at this value
SEQ_MODULO = 1 << 16
#: laser power field value meaning "keep the current power"
POWER_UNCHANGED = 0xFFFF


class FrameError(TriscanError):
    """Bytes that are not a valid frame (bad COBS, CRC, length or version).

    Attributes
    ----------
    kind : str
        One of ``"cobs"``, ``"short"``, ``"length"``, ``"crc"``, ``"version"``, ``"payload"``.
    """

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


class MsgType(enum.IntEnum):
    """Message type byte. Commands are 0x01-0x7F, replies and notices 0x80-0xFF."""

    SET_LASER = 0x10
    SET_JOINT = 0x20
    READ_JOINT = 0x21
    DRIVE = 0x30
    STOP = 0x31
    READ_ODOMETRY = 0x32
    READ_STATUS = 0x40
    RESET = 0x50
    ACK = 0x80
    NACK = 0x81
    BOOT = 0x82


class Scanner(enum.IntEnum):
    """Which scanner a laser command addresses."""

    FRONT = 0
    REAR = 1

    @classmethod
    def parse(cls, value: Scanner | str | int) -> Scanner:
        """Accept ``"front"``/``"rear"``, a :class:`Scanner` or its number."""
        if isinstance(value, Scanner):
            return value
        if isinstance(value, str):
            try:
                return cls[value.upper()]
            except KeyError:
                raise ValueError(f"expected scanner 'front' or 'rear', got {value!r}") from None
        try:
            return cls(value)
        except ValueError:
            raise ValueError(f"expected scanner 0 (front) or 1 (rear), got {value!r}") from None


class NackCode(enum.IntEnum):
    """Why the firmware refused a command (second byte of a NACK payload)."""

    UNKNOWN_TYPE = 1
    BAD_LENGTH = 2
    BAD_VALUE = 3
    BAD_VERSION = 4
    BUSY = 5
    HARDWARE_FAULT = 6


class Fault(enum.IntFlag):
    """Fault bits of :class:`McuStatus` (uint32 on the wire)."""

    NONE = 0
    LOW_BATTERY = 1 << 0
    OVER_TEMPERATURE = 1 << 1
    JOINT_STALL = 1 << 2
    LASER_FAULT = 1 << 3
    MOTOR_FAULT = 1 << 4
    WATCHDOG_RESET = 1 << 5
    #: the body touched something it cannot drive over; the tracks stopped (until the next DRIVE or STOP)
    BUMP = 1 << 6
    #: the robot fell (off a drop or into a gap wider than it drives across); its tracks move it no more
    FALL = 1 << 7


class BootReason(enum.IntEnum):
    """Why the firmware (re)started, carried by a BOOT notice."""

    POWER_ON = 0
    COMMAND = 1
    WATCHDOG = 2
    BROWN_OUT = 3


# --------------------------------------------------------------------------- CRC and COBS


def crc16_ccitt_false(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, unreflected, xorout 0).

    The standard library's :func:`binascii.crc_hqx` is this polynomial, unreflected, with the
    start value as a parameter: started at 0xFFFF it is CCITT-FALSE (and runs in C).

    Parameters
    ----------
    data : bytes-like
        Bytes to check.
    crc : int
        Running value, to continue a CRC over several chunks.

    Returns
    -------
    int
        The CRC, 0..0xFFFF; ``crc16_ccitt_false(b"123456789") == 0x29B1``.
    """
    return binascii.crc_hqx(data, crc)


def cobs_encode(data: bytes | bytearray) -> bytes:
    """COBS-encode ``data``: the result holds no ``0x00`` and is 1 + len/254 bytes longer."""
    out = bytearray()
    block = bytearray()
    for byte in data:
        if byte == 0:
            out.append(len(block) + 1)
            out += block
            block.clear()
        else:
            block.append(byte)
            if len(block) == 254:
                out.append(255)
                out += block
                block.clear()
    out.append(len(block) + 1)
    out += block
    return bytes(out)


def cobs_decode(data: bytes | bytearray) -> bytes:
    """Invert :func:`cobs_encode`; raises :class:`FrameError` (kind ``"cobs"``) on bad input."""
    out = bytearray()
    i, n = 0, len(data)
    if n == 0:
        raise FrameError("cobs", "expected a COBS block, got 0 bytes")
    while i < n:
        code = data[i]
        if code == 0:
            raise FrameError("cobs", f"expected no 0x00 inside a COBS frame, got one at byte {i}")
        end = i + code
        if end > n:
            raise FrameError("cobs", f"COBS block at byte {i} needs {code - 1} bytes, {n - i - 1} left")
        block = data[i + 1 : end]
        if 0 in block:
            raise FrameError("cobs", f"expected no 0x00 inside a COBS frame, got one after byte {i}")
        out += block
        i = end
        if code != 255 and i < n:
            out.append(0)
    return bytes(out)


# --------------------------------------------------------------------------- frames


@dataclass(frozen=True, slots=True)
class Frame:
    """One decoded frame: header fields and the raw payload.

    Attributes
    ----------
    msg_type : int
        Message type byte (:class:`MsgType` for known types).
    seq : int
        Sequence number, 0..65535; a reply carries its command's number.
    payload : bytes
        At most :data:`MAX_PAYLOAD` bytes.
    version : int
        Protocol version, :data:`VERSION`.
    """

    msg_type: int
    seq: int
    payload: bytes = b""
    version: int = VERSION

    def __post_init__(self) -> None:
        if not 0 <= self.msg_type <= 0xFF:
            raise ValueError(f"expected msg_type 0..255, got {self.msg_type}")
        if not 0 <= self.seq < SEQ_MODULO:
            raise ValueError(f"expected seq 0..{SEQ_MODULO - 1}, got {self.seq}")
        if len(self.payload) > MAX_PAYLOAD:
            raise ValueError(f"expected a payload of at most {MAX_PAYLOAD} bytes, got {len(self.payload)}")
        if not 0 <= self.version <= 0xFF:
            raise ValueError(f"expected version 0..255, got {self.version}")


def pack_frame(frame: Frame) -> bytes:
    """Header, payload and CRC of ``frame`` (before COBS), bytes."""
    body = HEADER.pack(frame.version, frame.msg_type, frame.seq, len(frame.payload)) + frame.payload
    return body + struct.pack("<H", crc16_ccitt_false(body))


def unpack_frame(raw: bytes | bytearray) -> Frame:
    """Check and split a decoded frame; raises :class:`FrameError` naming what is wrong."""
    if len(raw) < HEADER_SIZE + CRC_SIZE:
        raise FrameError("short", f"expected at least {HEADER_SIZE + CRC_SIZE} bytes, got {len(raw)}")
    version, msg_type, seq, length = HEADER.unpack_from(raw)
    if length > MAX_PAYLOAD:  # a frame may say so and still fit in 265 bytes: refused, not a crash
        raise FrameError("length", f"expected a payload length of at most {MAX_PAYLOAD}, got {length}")
    expected = HEADER_SIZE + length + CRC_SIZE
    if len(raw) != expected:
        kind = "short" if len(raw) < expected else "length"
        raise FrameError(kind, f"expected {expected} bytes for payload length {length}, got {len(raw)}")
    (crc,) = struct.unpack_from("<H", raw, expected - CRC_SIZE)
    actual = crc16_ccitt_false(memoryview(raw)[: expected - CRC_SIZE])
    if crc != actual:
        raise FrameError("crc", f"expected CRC 0x{actual:04X}, got 0x{crc:04X}")
    if version != VERSION:
        raise FrameError("version", f"expected protocol version {VERSION}, got {version}")
    return Frame(msg_type, seq, bytes(raw[HEADER_SIZE : HEADER_SIZE + length]), version)


def encode_frame(frame: Frame) -> bytes:
    """Wire bytes of ``frame``: ``00 | COBS(header | payload | crc) | 00``."""
    return b"\x00" + cobs_encode(pack_frame(frame)) + b"\x00"


@dataclass(slots=True)
class PacketizerStats:
    """What a :class:`Packetizer` has seen and skipped (counts since creation).

    Attributes
    ----------
    frames : int
        Valid frames returned.
    garbage : int
        Chunks that were not COBS (noise between frames, or inside one).
    truncated : int
        Frames shorter than their header says (cut on the wire).
    crc_errors : int
        Frames whose CRC did not match.
    length_errors : int
        Frames longer than their header says.
    version_errors : int
        Frames of another protocol version.
    overflows : int
        Runs of more than :data:`MAX_ENCODED` bytes without a delimiter, dropped.
    bytes_skipped : int
        Bytes thrown away by all of the above.
    """

    frames: int = 0
    garbage: int = 0
    truncated: int = 0
    crc_errors: int = 0
    length_errors: int = 0
    version_errors: int = 0
    overflows: int = 0
    bytes_skipped: int = 0

    @property
    def resyncs(self) -> int:
        """Times the packetizer threw bytes away and waited for the next delimiter."""
        return (
            self.garbage
            + self.truncated
            + self.crc_errors
            + self.length_errors
            + self.version_errors
            + self.overflows
        )


_KIND_TO_COUNTER = {
    "cobs": "garbage",
    "short": "truncated",
    "crc": "crc_errors",
    "length": "length_errors",
    "version": "version_errors",
}


@dataclass(slots=True)
class Packetizer:
    """Incremental receiver: feed it bytes as they come, get complete valid frames.

    Anything that is not a valid frame (noise, cut frames, bad CRCs, overlong runs) is counted
    in :attr:`stats` and skipped; :meth:`feed` never raises because of the bytes it gets.
    Empty frames (two delimiters in a row) are the normal gap between frames and are not counted.
    """

    stats: PacketizerStats = field(default_factory=PacketizerStats)
    _buffer: bytearray = field(default_factory=bytearray)
    _overflowing: bool = False

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Add received bytes; return the frames they complete, oldest first."""
        frames: list[Frame] = []
        buf = self._buffer
        buf += data
        start = 0
        while True:
            end = buf.find(b"\x00", start)
            if end < 0:
                break
            chunk = buf[start:end]
            start = end + 1
            if self._overflowing:
                self._overflowing = False
                self.stats.bytes_skipped += len(chunk)
                continue
            if not chunk:
                continue
            if len(chunk) > MAX_ENCODED:  # as if it had come byte by byte: an overlong run
                self.stats.overflows += 1
                self.stats.bytes_skipped += len(chunk)
                continue
            frame = self._decode(chunk)
            if frame is not None:
                frames.append(frame)
        del buf[:start]
        if len(buf) > MAX_ENCODED:
            if not self._overflowing:
                self.stats.overflows += 1
                log.debug("packetizer: %d bytes without a delimiter, dropping", len(buf))
            self._overflowing = True
            self.stats.bytes_skipped += len(buf)
            buf.clear()
        return frames

    def reset(self) -> None:
        """Forget any partial frame (counters are kept)."""
        self.stats.bytes_skipped += len(self._buffer)
        self._buffer.clear()
        self._overflowing = False

    @property
    def pending(self) -> int:
        """Bytes held waiting for a delimiter."""
        return len(self._buffer)

    def _decode(self, chunk: bytearray) -> Frame | None:
        try:
            frame = unpack_frame(cobs_decode(chunk))
        except FrameError as exc:
            counter = _KIND_TO_COUNTER.get(exc.kind, "garbage")
            setattr(self.stats, counter, getattr(self.stats, counter) + 1)
            self.stats.bytes_skipped += len(chunk)
            log.debug("packetizer: skipped %d bytes (%s): %s", len(chunk), exc.kind, exc)
            return None
        self.stats.frames += 1
        return frame


# --------------------------------------------------------------------------- payload helpers


def _f32(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"expected a finite {name}, got {value}")
    if abs(value) > _F32_MAX:
        raise ValueError(f"expected {name} within float32 range (|x| <= {_F32_MAX:.7g}), got {value}")
    return value


#: the largest finite float32, 3.4028235e38 (not 3.4e38: that refused the top of the range)
_F32_MAX: float = struct.unpack("<f", b"\xff\xff\x7f\x7f")[0]


def _check_len(frame: Frame, size: int, what: str) -> None:
    if len(frame.payload) != size:
        raise FrameError(
            "payload", f"expected a {size}-byte {what} payload, got {len(frame.payload)} bytes"
        )


# --------------------------------------------------------------------------- commands

_SET_LASER = struct.Struct("<BBH")  # scanner, on, power µW
_F32 = struct.Struct("<f")
_F32X2 = struct.Struct("<ff")


@dataclass(frozen=True, slots=True)
class SetLaser:
    """Switch a scanner's line laser; ``power_mw=None`` keeps its current power."""

    scanner: Scanner
    on: bool
    power_mw: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "scanner", Scanner.parse(self.scanner))
        object.__setattr__(self, "on", bool(self.on))
        if self.power_mw is not None:
            p = _f32("power_mw", self.power_mw)
            if not 0.0 <= p <= 65.534:
                raise ValueError(f"expected power_mw in 0..65.534 mW, got {p}")
            object.__setattr__(self, "power_mw", p)

    msg_type = MsgType.SET_LASER

    def payload(self) -> bytes:
        power = POWER_UNCHANGED if self.power_mw is None else round(self.power_mw * 1000.0)
        return _SET_LASER.pack(int(self.scanner), int(self.on), power)


@dataclass(frozen=True, slots=True)
class SetJoint:
    """Command the bending joint to ``angle_rad`` (positive raises the beam)."""

    angle_rad: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "angle_rad", _f32("angle_rad", self.angle_rad))

    msg_type = MsgType.SET_JOINT

    def payload(self) -> bytes:
        return _F32.pack(self.angle_rad)


@dataclass(frozen=True, slots=True)
class Drive:
    """Drive at ``v_m_s`` forward and ``omega_rad_s`` about z (REP 103, left positive)."""

    v_m_s: float
    omega_rad_s: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "v_m_s", _f32("v_m_s", self.v_m_s))
        object.__setattr__(self, "omega_rad_s", _f32("omega_rad_s", self.omega_rad_s))

    msg_type = MsgType.DRIVE

    def payload(self) -> bytes:
        return _F32X2.pack(self.v_m_s, self.omega_rad_s)


class _NoPayload:
    """A command that is its header alone."""

    __slots__ = ()

    def payload(self) -> bytes:
        return b""


@dataclass(frozen=True, slots=True)
class ReadJoint(_NoPayload):
    """Ask for the joint encoder (reply body :class:`JointState`)."""

    msg_type = MsgType.READ_JOINT


@dataclass(frozen=True, slots=True)
class Stop(_NoPayload):
    """Stop the tracks at once (v = 0, omega = 0)."""

    msg_type = MsgType.STOP


@dataclass(frozen=True, slots=True)
class ReadOdometry(_NoPayload):
    """Ask for the odometry pose (reply body :class:`OdometryPose`)."""

    msg_type = MsgType.READ_ODOMETRY


@dataclass(frozen=True, slots=True)
class ReadStatus(_NoPayload):
    """Ask for battery, temperature and faults (reply body :class:`McuStatus`)."""

    msg_type = MsgType.READ_STATUS


@dataclass(frozen=True, slots=True)
class Reset(_NoPayload):
    """Restart the firmware: it ACKs, restarts, then sends a BOOT notice."""

    msg_type = MsgType.RESET


Command = SetLaser | SetJoint | ReadJoint | Drive | Stop | ReadOdometry | ReadStatus | Reset

_EMPTY_COMMANDS: dict[int, Callable[[], Command]] = {
    MsgType.READ_JOINT: ReadJoint,
    MsgType.STOP: Stop,
    MsgType.READ_ODOMETRY: ReadOdometry,
    MsgType.READ_STATUS: ReadStatus,
    MsgType.RESET: Reset,
}

#: command types the protocol defines
COMMAND_TYPES: frozenset[int] = frozenset(
    {MsgType.SET_LASER, MsgType.SET_JOINT, MsgType.DRIVE, *_EMPTY_COMMANDS}
)


def encode_command(command: Command, seq: int) -> bytes:
    """Wire bytes of ``command`` with sequence number ``seq``."""
    return encode_frame(Frame(int(command.msg_type), seq, command.payload()))


def decode_command(frame: Frame) -> Command:
    """The command a frame carries.

    Raises
    ------
    FrameError
        ``kind="payload"`` for an unknown type or a payload of the wrong size or value.
    """
    t = frame.msg_type
    if t == MsgType.SET_LASER:
        _check_len(frame, _SET_LASER.size, "SET_LASER")
        scanner, on, power = _SET_LASER.unpack(frame.payload)
        if scanner not in (0, 1) or on not in (0, 1):
            raise FrameError("payload", f"expected scanner 0/1 and on 0/1, got {scanner}, {on}")
        return SetLaser(Scanner(scanner), bool(on), None if power == POWER_UNCHANGED else power / 1000.0)
    if t == MsgType.SET_JOINT:
        _check_len(frame, _F32.size, "SET_JOINT")
        (angle,) = _F32.unpack(frame.payload)
        if not math.isfinite(angle):
            raise FrameError("payload", f"expected a finite angle_rad, got {angle}")
        return SetJoint(angle)
    if t == MsgType.DRIVE:
        _check_len(frame, _F32X2.size, "DRIVE")
        v, omega = _F32X2.unpack(frame.payload)
        if not (math.isfinite(v) and math.isfinite(omega)):
            raise FrameError("payload", f"expected finite v and omega, got {v}, {omega}")
        return Drive(v, omega)
    if t in _EMPTY_COMMANDS:
        _check_len(frame, 0, MsgType(t).name)
        return _EMPTY_COMMANDS[t]()
    raise FrameError("payload", f"expected a command type, got 0x{t:02X}")


# --------------------------------------------------------------------------- reply bodies

_LASER_STATE = struct.Struct("<BBH")
_JOINT_STATE = struct.Struct("<ffB")
_ODOMETRY = struct.Struct("<I3f6f")
_STATUS = struct.Struct("<ffII")
_BOOT = struct.Struct("<HIB")


@dataclass(frozen=True, slots=True)
class LaserState:
    """ACK body of SET_LASER: the laser state the firmware applies at its next frame boundary."""

    scanner: Scanner
    on: bool
    power_mw: float

    def pack(self) -> bytes:
        return _LASER_STATE.pack(int(self.scanner), int(self.on), round(self.power_mw * 1000.0))

    @classmethod
    def unpack(cls, body: bytes) -> LaserState:
        scanner, on, power = _LASER_STATE.unpack(body)
        return cls(Scanner.parse(scanner), bool(on), power / 1000.0)


@dataclass(frozen=True, slots=True)
class JointState:
    """ACK body of SET_JOINT and READ_JOINT.

    Attributes
    ----------
    angle_rad : float
        Encoder reading, rad (quantised to the encoder resolution).
    target_rad : float
        Commanded angle, rad.
    moving : bool
        True while the joint is travelling or settling.
    """

    angle_rad: float
    target_rad: float
    moving: bool

    def pack(self) -> bytes:
        return _JOINT_STATE.pack(self.angle_rad, self.target_rad, int(self.moving))

    @classmethod
    def unpack(cls, body: bytes) -> JointState:
        angle, target, moving = _JOINT_STATE.unpack(body)
        return cls(angle, target, bool(moving & 1))


@dataclass(frozen=True, slots=True)
class OdometryPose:
    """ACK body of READ_ODOMETRY: the firmware's dead-reckoned pose of ``base_link`` in ``odom``.

    Attributes
    ----------
    stamp_s : float
        Firmware time of the estimate, s since boot (uint32 milliseconds on the wire).
    x_m, y_m : float
        Position, m.
    yaw_rad : float
        Heading about z, rad, counter-clockwise from x.
    covariance : tuple of 9 floats
        Row-major 3 × 3 covariance of (x m, y m, yaw rad); units m², m·rad, rad².
        The wire carries its upper triangle (xx, xy, xyaw, yy, yyaw, yawyaw).
    """

    stamp_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    covariance: tuple[float, ...] = (0.0,) * 9

    def __post_init__(self) -> None:
        if len(self.covariance) != 9:
            raise ValueError(f"expected 9 covariance terms (3 x 3), got {len(self.covariance)}")

    def pack(self) -> bytes:
        c = self.covariance
        return _ODOMETRY.pack(
            round(self.stamp_s * 1000.0) & 0xFFFFFFFF,
            self.x_m, self.y_m, self.yaw_rad,
            c[0], c[1], c[2], c[4], c[5], c[8],
        )  # fmt: skip

    @classmethod
    def unpack(cls, body: bytes) -> OdometryPose:
        ms, x, y, yaw, xx, xy, xa, yy, ya, aa = _ODOMETRY.unpack(body)
        return cls(ms / 1000.0, x, y, yaw, (xx, xy, xa, xy, yy, ya, xa, ya, aa))


@dataclass(frozen=True, slots=True)
class McuStatus:
    """ACK body of READ_STATUS.

    Attributes
    ----------
    battery_v : float
        Battery voltage, V.
    temperature_c : float
        Board temperature, °C.
    faults : Fault
        Active fault bits.
    uptime_s : float
        Time since the firmware booted, s (uint32 milliseconds on the wire).
    """

    battery_v: float
    temperature_c: float
    faults: Fault
    uptime_s: float

    def pack(self) -> bytes:
        return _STATUS.pack(
            self.battery_v, self.temperature_c, int(self.faults), round(self.uptime_s * 1000.0) & 0xFFFFFFFF
        )

    @classmethod
    def unpack(cls, body: bytes) -> McuStatus:
        battery, temp, faults, ms = _STATUS.unpack(body)
        return cls(battery, temp, Fault(faults), ms / 1000.0)


ReplyBody = LaserState | JointState | OdometryPose | McuStatus
ReplyBodyT = TypeVar("ReplyBodyT", LaserState, JointState, OdometryPose, McuStatus)

#: the body class an ACK of each command carries (None: empty ACK)
ACK_BODY: dict[int, type[ReplyBody] | None] = {
    MsgType.SET_LASER: LaserState,
    MsgType.SET_JOINT: JointState,
    MsgType.READ_JOINT: JointState,
    MsgType.DRIVE: None,
    MsgType.STOP: None,
    MsgType.READ_ODOMETRY: OdometryPose,
    MsgType.READ_STATUS: McuStatus,
    MsgType.RESET: None,
}

_BODY_SIZE: dict[type, int] = {
    LaserState: _LASER_STATE.size,
    JointState: _JOINT_STATE.size,
    OdometryPose: _ODOMETRY.size,
    McuStatus: _STATUS.size,
}


# --------------------------------------------------------------------------- replies


@dataclass(frozen=True, slots=True)
class Ack:
    """The firmware did ``command_type``; ``body`` is its answer (None for an empty ACK)."""

    seq: int
    command_type: int
    body: ReplyBody | None = None


@dataclass(frozen=True, slots=True)
class Nack:
    """The firmware refused ``command_type`` with ``code``."""

    seq: int
    command_type: int
    code: NackCode | int


@dataclass(frozen=True, slots=True)
class Boot:
    """Unsolicited notice sent once the firmware has (re)started.

    Attributes
    ----------
    seq : int
        Always 0.
    firmware_version : int
        Firmware build number (uint16).
    boot_id : int
        Random per boot (uint32): tells one boot from the next.
    reason : BootReason | int
        Why it started.
    """

    seq: int
    firmware_version: int
    boot_id: int
    reason: BootReason | int


Reply = Ack | Nack | Boot


def encode_ack(seq: int, command_type: int, body: ReplyBody | None = None) -> bytes:
    """Wire bytes of an ACK of ``command_type`` with an optional body."""
    payload = bytes([command_type]) + (body.pack() if body is not None else b"")
    return encode_frame(Frame(MsgType.ACK, seq, payload))


def encode_nack(seq: int, command_type: int, code: NackCode | int) -> bytes:
    """Wire bytes of a NACK of ``command_type`` with error ``code``."""
    return encode_frame(Frame(MsgType.NACK, seq, bytes([command_type & 0xFF, int(code) & 0xFF])))


def encode_boot(firmware_version: int, boot_id: int, reason: BootReason | int) -> bytes:
    """Wire bytes of a BOOT notice."""
    payload = _BOOT.pack(firmware_version & 0xFFFF, boot_id & 0xFFFFFFFF, int(reason) & 0xFF)
    return encode_frame(Frame(MsgType.BOOT, 0, payload))


def decode_reply(frame: Frame) -> Reply:
    """The reply or notice a frame carries.

    Raises
    ------
    FrameError
        ``kind="payload"`` for a non-reply type or a payload of the wrong size.
    """
    p = frame.payload
    if frame.msg_type == MsgType.ACK:
        if not p:
            raise FrameError("payload", "expected an ACK payload of at least 1 byte, got 0")
        cmd = p[0]
        if cmd not in ACK_BODY:
            raise FrameError("payload", f"expected an ACK of a command type, got 0x{cmd:02X}")
        body_type = ACK_BODY[cmd]
        size = 0 if body_type is None else _BODY_SIZE[body_type]
        if len(p) - 1 != size:
            raise FrameError(
                "payload", f"expected a {size}-byte ACK body for 0x{cmd:02X}, got {len(p) - 1} bytes"
            )
        body = None if body_type is None else body_type.unpack(p[1:])
        return Ack(frame.seq, cmd, body)
    if frame.msg_type == MsgType.NACK:
        if len(p) != 2:
            raise FrameError("payload", f"expected a 2-byte NACK payload, got {len(p)} bytes")
        code: NackCode | int = NackCode(p[1]) if p[1] in NackCode._value2member_map_ else p[1]
        return Nack(frame.seq, p[0], code)
    if frame.msg_type == MsgType.BOOT:
        if len(p) != _BOOT.size:
            raise FrameError("payload", f"expected a {_BOOT.size}-byte BOOT payload, got {len(p)} bytes")
        version, boot_id, reason = _BOOT.unpack(p)
        why: BootReason | int = BootReason(reason) if reason in BootReason._value2member_map_ else reason
        return Boot(frame.seq, version, boot_id, why)
    raise FrameError("payload", f"expected a reply type (0x80-0x82), got 0x{frame.msg_type:02X}")

