"""The exception tree shared by every triscan package.

Each package raises a subclass of :class:`TriscanError` carrying the fields a caller needs;
input validation in pure maths raises :class:`ValueError` saying what was expected and what came.
"""

from __future__ import annotations


class TriscanError(Exception):
    """Base class of every error triscan raises on purpose."""


class DecodeError(TriscanError, ValueError):
    """Bytes that are not a valid triscan message.

    Parameters
    ----------
    field : str
        The field (or envelope part: ``"magic"``, ``"version"``, ``"type"``, ``"length"``)
        that was wrong, e.g. ``"points"`` or ``"obstacles[2].kind"``.
    reason : str
        What was expected and what came.
    """

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason

    def __reduce__(self) -> tuple[type[DecodeError], tuple[str, str]]:
        return (type(self), (self.field, self.reason))


class FieldError(ValueError):
    """A message field given a value it cannot hold (raised when a message is built).

    :func:`triscan.protocol.decode` turns it into a :class:`DecodeError` naming the same field.

    Parameters
    ----------
    field : str
        Name of the offending field.
    reason : str
        What was expected and what came.
    """

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason

    def __reduce__(self) -> tuple[type[FieldError], tuple[str, str]]:
        return (type(self), (self.field, self.reason))


class KeyExprError(TriscanError, ValueError):
    """A key expression or a name in it (fleet, robot, topic) that triscan does not accept."""
