"""System programs some tests need beyond Python (a cross compiler, a browser, a simulator).

``./run setup`` installs them where it can (root or password-less sudo on Debian/Ubuntu). On a
user's machine without them the tests that need them skip, saying which Debian package brings
the program. CI installs them all and sets ``TRISCAN_REQUIRE_SYSTEM_TOOLS=1``: there a missing
program fails the test instead of skipping it, so no check is skipped to make CI green.
"""

from __future__ import annotations

import os
import shutil

import pytest

#: set by .ci/run: a missing system program is an error, not a skip
REQUIRED = os.environ.get("TRISCAN_REQUIRE_SYSTEM_TOOLS", "") == "1"


def needs_program(program: str, package: str) -> pytest.MarkDecorator:
    """A marker that skips a test when `program` is not on PATH (fails under CI's requirement).

    Parameters
    ----------
    program : str
        The executable the test runs, e.g. ``avr-gcc`` or ``chromium``.
    package : str
        The Debian package that installs it, named in the reason.
    """
    found = shutil.which(program) is not None
    reason = (f"{program} is not installed (Debian/Ubuntu: sudo apt-get install -y {package}; "
              "./run setup does it as root)")
    if REQUIRED and not found:
        return pytest.mark.missing_system_program(reason)  # the fixture below fails the test with it
    return pytest.mark.skipif(not found, reason=reason)


@pytest.fixture(autouse=True)
def _missing_system_program(request: pytest.FixtureRequest) -> None:
    """Fails a test marked by :func:`needs_program` whose program is missing under CI's requirement."""
    mark = request.node.get_closest_marker("missing_system_program")
    if mark is not None:
        pytest.fail(f"{mark.args[0]}; TRISCAN_REQUIRE_SYSTEM_TOOLS=1, so CI must have installed it")
