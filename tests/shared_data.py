"""Where the real inputs no simulator made live: ``shared/`` beside the repository.

CI lays a copy of ``shared/`` beside its clone; a developer's work tree has it at ``/work/shared``.
Tests that need these files fail (never skip) when they are missing.
"""

from __future__ import annotations

from pathlib import Path

_CANDIDATES = (Path(__file__).resolve().parents[2] / "shared", Path("/work/shared"))
SHARED = next((p for p in _CANDIDATES if (p / "data" / "ciclop").is_dir()), _CANDIDATES[0])
CICLOP = SHARED / "data" / "ciclop"
