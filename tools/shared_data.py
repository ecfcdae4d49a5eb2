"""Where the real inputs no simulator made live are: ``shared/data/`` beside the repository.

The real frames and clouds (the Ciclop scanner's, other scanners' line frames) are not ours to
commit into the repository; they stay in ``shared/`` beside the clone (``../shared/data``), or
wherever ``$TRISCAN_SHARED`` names the ``shared`` folder. Tests and benchmarks find them here and
only here: where present (CI always has them) they run; where absent the tests skip saying where
the data should be, and the benchmarks print that those figures were not measured.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["CICLOP_DIR", "REALSTRIPE_DIR", "SHARED_DATA", "SHARED_DIR", "shared_dir"]


def shared_dir() -> Path:
    """The ``shared`` folder: ``$TRISCAN_SHARED``, else ``shared/`` beside the repository."""
    env = os.environ.get("TRISCAN_SHARED")
    return Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared"


#: the ``shared`` folder (``$TRISCAN_SHARED`` or ``../shared`` from the repository)
SHARED_DIR = shared_dir()
#: its data folder
SHARED_DATA = SHARED_DIR / "data"
#: the real Ciclop frames, chessboard views and PLY
CICLOP_DIR = SHARED_DATA / "ciclop"
#: the eight real frames of other scanners, with their references
REALSTRIPE_DIR = SHARED_DATA / "realstripe"
