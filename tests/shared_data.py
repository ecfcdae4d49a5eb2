"""Where the real inputs no simulator made live: ``shared/`` beside the repository.

CI lays a copy of ``shared/`` beside its clone (``$TRISCAN_SHARED`` points elsewhere). A user's
clone has none: the tests that need these files skip there, saying where they looked
(:data:`needs_ciclop`), and run wherever the files are.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

SHARED = Path(os.environ.get("TRISCAN_SHARED") or Path(__file__).resolve().parents[2] / "shared")
CICLOP = SHARED / "data" / "ciclop"
#: skips a test when the real Ciclop frames, views and PLY are not beside the repository
needs_ciclop = pytest.mark.skipif(
    not CICLOP.is_dir(),
    reason=f"the real Ciclop data is not at {CICLOP} (shared/ beside the repository, or $TRISCAN_SHARED; CI has it)",
)
REALSTRIPE = SHARED / "data" / "realstripe"
#: skips a test when the eight real frames of other scanners (with their references) are absent
needs_realstripe = pytest.mark.skipif(
    not REALSTRIPE.is_dir(),
    reason=f"the real frames of other scanners are not at {REALSTRIPE} "
    "(shared/ beside the repository, or $TRISCAN_SHARED; CI has it)",
)
