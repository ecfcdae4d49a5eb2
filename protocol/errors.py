"""The exception tree shared by every triscan package.

Each package raises a subclass of :class:`TriscanError` carrying the fields a caller needs;
input validation in pure maths raises :class:`ValueError` saying what was expected and what came.
"""

from __future__ import annotations


class TriscanError(Exception):
    """Base class of every error triscan raises on purpose."""
