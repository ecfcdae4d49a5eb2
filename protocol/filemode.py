"""Files triscan writes get the user's umask (private keys apart: 0600, :mod:`triscan.protocol.pki`).

``tempfile.mkstemp`` creates its file 0600 whatever the umask, so a file written to a temporary
name and renamed (the atomic writes of checkpoints, exports, calibrations) would stay readable by
its owner only; :func:`apply_umask` gives it the mode ``open()`` would have: ``0o666 & ~umask``.
"""

from __future__ import annotations

import os
import threading

__all__ = ["apply_umask", "current_umask", "user_file_mode"]

_lock = threading.Lock()


def current_umask() -> int:
    """The process's umask, read without changing it where Linux says it (``/proc/self/status``),
    else by setting and restoring it (under a lock: the umask is process-wide)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    with _lock:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def user_file_mode() -> int:
    """The mode of a new regular file under the current umask: ``0o666 & ~umask``."""
    return 0o666 & ~current_umask()


def apply_umask(fd: int) -> None:
    """Give the open file ``fd`` (made by ``mkstemp``, 0600) the mode the user's umask asks for."""
    os.fchmod(fd, user_file_mode())
