"""triscan.protocol: the messages agents and the fusion service exchange over Zenoh.

Public API
----------
- messages: :class:`Profile`, :class:`Pose`, :class:`SweepDone`, :class:`RobotStatus`,
  :class:`Obstacle` (with :class:`Dimension`, :class:`Need`, :data:`VERDICTS`,
  :data:`DIMENSION_KNOWN`), :class:`ObstacleSummary` (``obstacles.json`` format
  :data:`OBSTACLES_FORMAT`), :class:`FusionStatus`
- wire format: :func:`encode` (writes version :data:`VERSION`, 4), :func:`decode` (reads
  :data:`VERSIONS`, 1 to 4), :class:`DecodeError` (``docs/protocol.md``)
- key expressions: :mod:`triscan.protocol.keys` (``profile_key``, ``parse_key``...)
- Zenoh sessions, publishers, receivers: :mod:`triscan.protocol.session`,
  :mod:`triscan.protocol.receiver` (imported on use, so the codec needs no Zenoh)
"""

from __future__ import annotations

from triscan.protocol import keys
from triscan.protocol.codec import MAGIC, VERSION, VERSIONS, decode, encode, profile_size
from triscan.protocol.errors import DecodeError, FieldError, KeyExprError, TriscanError
from triscan.protocol.keys import (
    KeyParts,
    ack_key,
    alive_key,
    all_robots_key,
    check_name,
    cmd_key,
    fusion_key,
    parse_key,
    profile_key,
    status_key,
    sweep_key,
)
from triscan.protocol.messages import (
    DIMENSION_KNOWN,
    MESSAGE_TYPES,
    OBSTACLE_KINDS,
    OBSTACLES_FORMAT,
    VERDICTS,
    AnyMessage,
    Dimension,
    FusionAck,
    FusionStatus,
    Message,
    Need,
    Obstacle,
    ObstacleSummary,
    Pose,
    Profile,
    RobotStatus,
    Scanner,
    SweepDone,
)

__all__ = [
    "DIMENSION_KNOWN",
    "MAGIC",
    "MESSAGE_TYPES",
    "OBSTACLES_FORMAT",
    "OBSTACLE_KINDS",
    "VERDICTS",
    "VERSION",
    "VERSIONS",
    "AnyMessage",
    "DecodeError",
    "Dimension",
    "FieldError",
    "FusionAck",
    "FusionStatus",
    "KeyExprError",
    "KeyParts",
    "Message",
    "Need",
    "Obstacle",
    "ObstacleSummary",
    "Pose",
    "Profile",
    "RobotStatus",
    "Scanner",
    "SweepDone",
    "TriscanError",
    "ack_key",
    "alive_key",
    "all_robots_key",
    "check_name",
    "cmd_key",
    "decode",
    "encode",
    "fusion_key",
    "keys",
    "parse_key",
    "profile_key",
    "profile_size",
    "status_key",
    "sweep_key",
]
