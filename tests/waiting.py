"""Polling for tests that wait on other processes or threads (never a timing assertion)."""

from __future__ import annotations

import time
from collections.abc import Callable


def wait_until(predicate: Callable[[], object], timeout_s: float = 20.0, period_s: float = 0.01) -> bool:
    """Poll ``predicate()`` until it is true or ``timeout_s`` passes; returns its last truth."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period_s)
    return bool(predicate())
