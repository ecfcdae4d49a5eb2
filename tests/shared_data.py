"""Where the real inputs no simulator made live: ``shared/`` beside the repository.

CI lays a copy of ``shared/`` beside its clone (``$TRISCAN_SHARED`` points elsewhere). A user's
clone has none: the tests that need these files skip there, saying where they looked
(:data:`needs_ciclop`), and run wherever the files are. The one place that says where the data
is: :mod:`triscan.tools.shared_data` (the benchmarks read the same).
"""

from __future__ import annotations

import pytest

from triscan.tools.shared_data import CICLOP_DIR as CICLOP
from triscan.tools.shared_data import REALSTRIPE_DIR as REALSTRIPE
from triscan.tools.shared_data import SHARED_DIR as SHARED

__all__ = ["CICLOP", "REALSTRIPE", "SHARED", "needs_ciclop", "needs_realstripe"]

#: skips a test when the real Ciclop frames, views and PLY are not beside the repository
needs_ciclop = pytest.mark.skipif(
    not CICLOP.is_dir(),
    reason=f"the real Ciclop data is not at {CICLOP} (shared/ beside the repository, or $TRISCAN_SHARED; CI has it)",
)
#: skips a test when the eight real frames of other scanners (with their references) are absent
needs_realstripe = pytest.mark.skipif(
    not REALSTRIPE.is_dir(),
    reason=f"the real frames of other scanners are not at {REALSTRIPE} "
    "(shared/ beside the repository, or $TRISCAN_SHARED; CI has it)",
)
