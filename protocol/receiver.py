"""Receivers: decode what arrives on a key expression, count and log rejects, carry on.

A :class:`Receiver` subscribes to a key expression; each sample is decoded and checked
against its key (a Profile on ``.../robot/r1/profile`` must say ``robot_id="r1"`` and be a
Profile), then handed to the callback. A sample that fails is counted, logged with its key
and the reason (the first few each, then every thousandth), and dropped; the receiver goes
on. :meth:`Receiver.handle` is the same path without Zenoh (replays, tests).
"""

from __future__ import annotations

import logging
import threading
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Final

import zenoh

from triscan.protocol.codec import decode
from triscan.protocol.errors import DecodeError, KeyExprError
from triscan.protocol.keys import KeyParts, parse_key
from triscan.protocol.limits import Limits
from triscan.protocol.messages import (
    AnyMessage,
    FusionAck,
    FusionStatus,
    ObstacleSummary,
    Profile,
    RobotStatus,
    SweepDone,
)

log = logging.getLogger(__name__)

#: which message type belongs under which (side, topic) of a key
TOPIC_TYPES: Final[dict[tuple[str, str], type]] = {
    ("robot", "profile"): Profile,
    ("robot", "status"): RobotStatus,
    ("robot", "sweep"): SweepDone,
    ("fusion", "obstacles"): ObstacleSummary,
    ("fusion", "status"): FusionStatus,
    ("fusion", "ack"): FusionAck,
}

Handler = Callable[[KeyParts, AnyMessage], Any]


@dataclass(frozen=True, slots=True)
class Reject:
    """One refused sample: its key, the field that was wrong and why."""

    key: str
    field: str
    reason: str


@dataclass(frozen=True, slots=True)
class ReceiverStats:
    """Counters of a :class:`Receiver` at one moment.

    Attributes
    ----------
    accepted : int
        Samples decoded, checked and handed to the callback.
    rejected : int
        Samples refused (undecodable, wrong key, wrong type for the key).
    handler_errors : int
        Accepted samples whose callback raised (logged with its traceback).
    by_field : dict of str to int
        Rejects per field named by the error.
    last_reject : Reject or None
        The most recent reject.
    """

    accepted: int = 0
    rejected: int = 0
    handler_errors: int = 0
    by_field: dict[str, int] = field(default_factory=dict)
    last_reject: Reject | None = None


def check_message_key(parts: KeyParts, msg: AnyMessage) -> None:
    """Raise DecodeError unless ``msg`` may travel on the key ``parts`` describes.

    The type must be the topic's, a robot message's ``robot_id`` must be the key's robot
    (a robot publishes only under its own prefix), a fusion message's ``fleet`` the key's.
    """
    expected = TOPIC_TYPES.get((parts.kind, parts.topic))
    if expected is None or type(msg) is not expected:
        want = expected.__name__ if expected else "no message"
        raise DecodeError("type", f"expected {want} on {parts.kind}/{parts.topic}, got "
                          f"{type(msg).__name__}")  # fmt: skip
    if parts.kind == "robot":
        robot_id = getattr(msg, "robot_id", None)
        if robot_id != parts.robot:
            raise DecodeError("robot_id", f"expected {parts.robot!r} (from the key), got {robot_id!r}")
    else:
        fleet = getattr(msg, "fleet", None)
        if fleet != parts.fleet:
            raise DecodeError("fleet", f"expected {parts.fleet!r} (from the key), got {fleet!r}")
        if parts.robot is not None and getattr(msg, "robot_id", None) != parts.robot:
            raise DecodeError("robot_id", f"expected {parts.robot!r} (from the key), got "
                                          f"{getattr(msg, 'robot_id', None)!r}")


class Receiver:
    """Subscribe to ``key_expr``; decode, check and hand each message to ``on_message``.

    Parameters
    ----------
    session : zenoh.Session or None
        The session to subscribe with; ``None`` makes a receiver fed only by :meth:`handle`.
    key_expr : str
        What to subscribe to, e.g. ``all_robots_key("lab", "profile")``.
    on_message : callable
        ``on_message(parts, msg)`` with the parsed key and the decoded message. Runs on a
        Zenoh thread: keep it short, or hand the message to a queue.
    log_first : int
        Rejects logged one by one before only every ``log_every``-th is.
    log_every : int
        After ``log_first``, log one reject in this many (with the running count).
    admit : callable, optional
        ``admit(robot_id) -> bool``: robots whose messages are accepted (the fleet's roster);
        a message of any other robot is rejected with field ``"roster"``. ``None`` admits all.
    limits : Limits, optional
        What one message may ask (:mod:`triscan.protocol.limits`): size, points, ranges; past
        them it is rejected with the field named. ``None``: only the wire format's own bounds.

    Examples
    --------
    >>> with Receiver(session, all_robots_key("lab", "profile"), handle) as rx:  # doctest: +SKIP
    ...     run_until_stopped()
    ...     log.info("rejected %d", rx.stats().rejected)
    """

    def __init__(
        self,
        session: zenoh.Session | None,
        key_expr: str,
        on_message: Handler,
        *,
        log_first: int = 10,
        log_every: int = 1000,
        admit: Callable[[str], bool] | None = None,
        limits: Limits | None = None,
    ) -> None:
        self.key_expr = key_expr
        self._admit = admit
        self._limits = limits
        self._on_message = on_message
        self._log_first = log_first
        self._log_every = max(1, log_every)
        self._lock = threading.Lock()
        self._accepted = 0
        self._rejected = 0
        self._handler_errors = 0
        self._by_field: Counter[str] = Counter()
        self._last_reject: Reject | None = None
        self._subscriber: zenoh.Subscriber[None] | None = None
        if session is not None:
            self._subscriber = session.declare_subscriber(key_expr, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self.handle(str(sample.key_expr), sample.payload.to_bytes())

    def handle(self, key: str, payload: bytes) -> AnyMessage | None:
        """Decode, check and dispatch one payload received on ``key``.

        Returns
        -------
        message or None
            The accepted message, or ``None`` if it was rejected.
        """
        try:
            parts = parse_key(key)
            if self._limits is not None:
                self._limits.check_size(len(payload))
            msg = decode(payload)
            check_message_key(parts, msg)
            if self._limits is not None:
                self._limits.check(msg)
            if self._admit is not None and parts.kind == "robot" and not self._admit(str(parts.robot)):
                raise DecodeError("roster", f"robot {parts.robot!r} is not on the fleet's roster (never issued, or "
                                            f"revoked)")
        except (DecodeError, KeyExprError) as exc:
            self._reject(key, getattr(exc, "field", "key"), getattr(exc, "reason", str(exc)))
            return None
        with self._lock:
            self._accepted += 1
        try:
            self._on_message(parts, msg)
        except Exception:
            with self._lock:
                self._handler_errors += 1
            log.exception("handler failed for a message on %s", key)
        return msg

    def _reject(self, key: str, field: str, reason: str) -> None:
        with self._lock:
            self._rejected += 1
            self._by_field[field] += 1
            self._last_reject = Reject(key, field, reason)
            count = self._rejected
        if count <= self._log_first or count % self._log_every == 0:
            log.warning("rejected message on %s: %s: %s (%d rejected so far)",
                        key, field, reason, count)  # fmt: skip

    def stats(self) -> ReceiverStats:
        """A snapshot of the counters."""
        with self._lock:
            return ReceiverStats(
                accepted=self._accepted,
                rejected=self._rejected,
                handler_errors=self._handler_errors,
                by_field=dict(self._by_field),
                last_reject=self._last_reject,
            )

    def close(self) -> None:
        """Undeclare the subscriber (idempotent)."""
        if self._subscriber is not None:
            self._subscriber.undeclare()
            self._subscriber = None

    def __enter__(self) -> Receiver:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
