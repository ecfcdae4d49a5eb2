"""The triscan messages in MCAP files: message encoding, schemas, and an mcap ``DecoderFactory``.

A channel that carries triscan messages declares

- message encoding ``triscan/1`` (:data:`MESSAGE_ENCODING`): the triscan binary family — every
  message starts with the 12-byte ``TSCN`` header whose version byte says its wire version, so one
  decoder (:func:`triscan.protocol.decode`) reads versions 1 to 4 alike. The ``/1`` counts changes
  of that family (the header, the version byte's place), not wire versions.
- a schema named ``triscan.<Type>`` (``triscan.Profile``, ``triscan.SweepDone``...), schema
  encoding ``triscan/1`` too, whose data is the byte layout of that message in the wire version
  this writer writes (:data:`~triscan.protocol.codec.VERSION`) as Markdown text; its first line
  names the wire version (``wire version 4``). ``docs/protocol.md`` is the full reference.

Readers: ``make_reader(f, decoder_factories=[DecoderFactory()])`` and ``iter_decoded_messages``
give the decoded :class:`~triscan.protocol.messages.Message` objects.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Final

from triscan.protocol.codec import _SCHEMAS, VERSION, VERSIONS, decode
from triscan.protocol.errors import KeyExprError
from triscan.protocol.keys import parse_key
from triscan.protocol.messages import (
    MESSAGE_TYPES,
    Dimension,
    Message,
    Need,
    Obstacle,
    ObstacleSummary,
)

#: MCAP message encoding of every channel that carries triscan wire messages
MESSAGE_ENCODING: Final = "triscan/1"
#: MCAP schema encoding of their schemas (Markdown text of the byte layout)
SCHEMA_ENCODING: Final = "triscan/1"
#: the message encoding recordings made before the schemas used (read, never written)
LEGACY_MESSAGE_ENCODING: Final = "triscan.profile"
#: the message encodings whose channels hold triscan wire messages
TRISCAN_ENCODINGS: Final = (MESSAGE_ENCODING, LEGACY_MESSAGE_ENCODING)
#: schema of a channel whose key names no message type (any triscan message)
GENERIC_SCHEMA: Final = "triscan.Message"

#: the key topic (``keys.parse_key(...).topic``) → the message type it carries
_TOPIC_TYPES: Final[dict[tuple[str, str], str]] = {
    ("robot", "profile"): "Profile",
    ("robot", "sweep"): "SweepDone",
    ("robot", "status"): "RobotStatus",
    ("fusion", "obstacles"): "ObstacleSummary",
    ("fusion", "status"): "FusionStatus",
    ("fusion", "ack"): "FusionAck",
}

_HEADER_TEXT = """\
Every message starts with the 12-byte header, little-endian:

| offset | type | field | value |
| --- | --- | --- | --- |
| 0 | 4 bytes | magic | `TSCN` |
| 4 | u8 | version | {versions} (this writer: {version}) |
| 5 | u8 | type | {types} |
| 6 | u16 | flags | 0 |
| 8 | u32 | body_len | bytes after the header |
"""

_CODES_TEXT = """\
Codes: u8/u16/u32/u64 unsigned little-endian; f64 IEEE 754 binary64, finite; bool u8 (0, 1);
scanner u8 (0 front, 1 rear); str8/str16 a u8/u16 byte length then UTF-8; str8_list/str16_list a u16
count then the strings; opt_u32 u8 present then u32; opt_f64 u8 present then f64; opt_bool u8 (0, 1,
255 null); json a u32 byte length then a UTF-8 JSON object; X_list a u16 count then X records.
"""

_PROFILE_TEXT = """\
Fixed part (456 bytes, header included), then arrays, then strings:

| offset | type | field | unit / rule |
| --- | --- | --- | --- |
| 0 | 12 bytes | header | version 4, type 1 |
| 12 | u32 | sweep_id | |
| 16 | u64 | boot_id | |
| 24 | u64 | seq | per boot |
| 32 | u64 | capture_time_ns | ns since the Unix epoch |
| 40 | f64 | joint_rad | rad |
| 48 | f64[6] | pose x_m, y_m, z_m, yaw_rad, pitch_rad, roll_rad | `base_link` in `map`; z-y'-x'' |
| 96 | f64[36] | pose_covariance | 6x6 row-major, order x, y, z, yaw, pitch, roll |
| 384 | f64[3] | camera_origin_m | m, `base_link`; zero unless flags bit 0 |
| 408 | f64[3] | laser_origin_m | m, `base_link`; zero unless flags bit 0 |
| 432 | u32 | n_points | N |
| 436 | u8 | scanner | 0 front, 1 rear |
| 437 | u8 | robot_id_len | R |
| 438 | u8 | calibration_id_len | C |
| 439 | u8 | flags | bit 0 origins, bit 1 exposure |
| 440 | f64 | exposure_us | µs; zero unless flags bit 1 |
| 448 | f64 | gain | factor; zero unless flags bit 1 |
| 456 | f32[N][3] | points | m, `base_link` (x forward, y left, z up) |
| 456 + 12N | u8[N] | intensity | |
| 456 + 13N | u8[N] | quality | 255 best |
| 456 + 14N | R bytes | robot_id | |
| 456 + 14N + R | C bytes | calibration_id | UTF-8 |

Versions 2 and 3 end the fixed part at 440 (no exposure), version 1 at 392 (no origins).
"""


def _fields_table(cls: type) -> str:
    rows = ["| field | code |", "| --- | --- |"]
    rows += [f"| {name} | {kind} |" for name, kind in _SCHEMAS[VERSION][cls]]
    return "\n".join(rows) + "\n"


def schema_text(type_name: str) -> str:
    """The Markdown byte layout of a message type in the wire version this package writes.

    Parameters
    ----------
    type_name : str
        A message class name (``Profile``, ``SweepDone``, ...), or ``Message`` for the header
        alone (a channel of any message type).

    Raises
    ------
    ValueError
        If ``type_name`` is no triscan message type.
    """
    classes = {cls.__name__: (code, cls) for code, cls in MESSAGE_TYPES.items()}
    types = ", ".join(f"{code} {cls.__name__}" for code, cls in MESSAGE_TYPES.items())
    header = _HEADER_TEXT.format(versions=", ".join(map(str, VERSIONS)), version=VERSION, types=types)
    title = (f"# triscan.{type_name}, wire version {VERSION}\n\n"
             "Little-endian, no padding; decoders read wire versions "
             f"{', '.join(map(str, VERSIONS))} (the header's version byte). Reference: docs/protocol.md.\n\n")
    if type_name == "Message":
        return title + header
    if type_name not in classes:
        raise ValueError(f"expected a triscan message type ({', '.join(classes)}), got {type_name!r}")
    code, cls = classes[type_name]
    if type_name == "Profile":
        body = _PROFILE_TEXT
    else:
        body = f"Body: the fields in this order (type {code}):\n\n" + _fields_table(cls)
        if cls is ObstacleSummary:
            for rec in (Obstacle, Dimension, Need):
                body += f"\n{rec.__name__} record:\n\n" + _fields_table(rec)
        body += "\n" + _CODES_TEXT
    return title + header + "\n" + body


def schema_name_for_key(key: str) -> str:
    """The schema name (``triscan.Profile``...) of the messages on a Zenoh key expression.

    A key that names no message type (not a triscan key, or a topic without one) gets
    :data:`GENERIC_SCHEMA`.
    """
    try:
        parts = parse_key(key)
    except KeyExprError:
        return GENERIC_SCHEMA
    name = _TOPIC_TYPES.get((parts.kind, parts.topic))
    return GENERIC_SCHEMA if name is None else f"triscan.{name}"


def schema_for_key(key: str) -> tuple[str, str, bytes]:
    """``(name, encoding, data)`` of the MCAP schema for the messages on ``key``."""
    name = schema_name_for_key(key)
    return name, SCHEMA_ENCODING, schema_text(name.removeprefix("triscan.")).encode()


class DecoderFactory:
    """An mcap decoder factory for the ``triscan/1`` message encoding.

    Subclasses ``mcap.decoder.DecoderFactory`` at run time (:func:`decoder_factory`), so this module
    imports without mcap. ``decoder_for`` returns :func:`triscan.protocol.decode` for channels of
    encoding ``triscan/1`` (or the legacy ``triscan.profile``) whose schema is absent or a
    ``triscan.*`` one; the decoded object is a :class:`~triscan.protocol.messages.Message`, and a
    message that breaks a rule raises :class:`~triscan.protocol.errors.DecodeError` naming the field.
    """

    def decoder_for(self, message_encoding: str, schema: Any | None) -> Callable[[bytes], Message] | None:
        """The decoding function for a channel, or None when it is not a triscan channel."""
        if message_encoding not in TRISCAN_ENCODINGS:
            return None
        if schema is not None and schema.name and not str(schema.name).startswith("triscan."):
            return None
        return _decode


def _decode(data: bytes) -> Message:
    return decode(bytes(data))


def decoder_factory() -> Any:
    """A :class:`DecoderFactory` that is also an ``mcap.decoder.DecoderFactory`` (mcap's readers
    check nothing but ``decoder_for``; this makes the type right for typed callers)."""
    from mcap.decoder import DecoderFactory as McapDecoderFactory

    class _Factory(DecoderFactory, McapDecoderFactory):
        pass

    return _Factory()
