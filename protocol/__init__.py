"""triscan.protocol: the messages agents and the fusion service exchange over Zenoh.

Public API
----------
- messages: :class:`Profile`, :class:`Pose`, :class:`SweepDone`, :class:`RobotStatus`,
  :class:`Obstacle`, :class:`ObstacleSummary`, :class:`FusionStatus`
- wire format: :func:`encode`, :func:`decode`, :class:`DecodeError` (``docs/protocol.md``)
- key expressions: :mod:`triscan.protocol.keys` (``profile_key``, ``parse_key``...)
- Zenoh sessions, publishers, receivers: :mod:`triscan.protocol.session`,
  :mod:`triscan.protocol.receiver` (imported on use, so the codec needs no Zenoh)
"""

from __future__ import annotations

from triscan.protocol import keys
from triscan.protocol.codec import MAGIC, VERSION, decode, encode, profile_size
from triscan.protocol.errors import DecodeError, FieldError, KeyExprError, TriscanError
from triscan.protocol.keys import (
    KeyParts,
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
    MESSAGE_TYPES,
    OBSTACLE_KINDS,
    AnyMessage,
    FusionStatus,
    Message,
    Obstacle,
    ObstacleSummary,
    Pose,
    Profile,
    RobotStatus,
    Scanner,
    SweepDone,
)

__all__ = [
    "MAGIC",
    "MESSAGE_TYPES",
    "OBSTACLE_KINDS",
    "VERSION",
    "AnyMessage",
    "DecodeError",
    "FieldError",
    "FusionStatus",
    "KeyExprError",
    "KeyParts",
    "Message",
    "Obstacle",
    "ObstacleSummary",
    "Pose",
    "Profile",
    "RobotStatus",
    "Scanner",
    "SweepDone",
    "TriscanError",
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
