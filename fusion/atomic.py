"""Files the fusion service writes appear whole or not at all.

:func:`atomic_write` opens a temporary file beside the target, and on success flushes, fsyncs and
renames it onto the target: a reader (or a restart after a crash) finds the previous file or the
new one, never half of one. Every file the fusion writes — checkpoints, exports — goes through it,
with the mode the user's umask gives (``0o666 & ~umask``; mkstemp alone would leave it 0600).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

from triscan.protocol.filemode import apply_umask


@contextmanager
def atomic_write(path: str | os.PathLike[str]) -> Iterator[IO[bytes]]:
    """Open a temporary file beside ``path`` (binary); rename it onto ``path`` if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        apply_umask(fd)
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
