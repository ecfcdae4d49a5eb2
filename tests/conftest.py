"""Fixtures shared by the test modules that need real parts."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest
from hypothesis import settings

from triscan.protocol.session import local_endpoint, open_session, router_config

# every run draws new examples (a fresh machine has no example database), so a property that
# fails one time in many is found sooner or later; `HYPOTHESIS_PROFILE=thorough` draws 20 times
# as many, to look for such cases on purpose before they turn up in CI
settings.register_profile("thorough", max_examples=2000, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))


@pytest.fixture(scope="module")
def endpoint() -> Iterator[str]:
    """A real Zenoh router on a free 127.0.0.1 port (multicast off), one per test module."""
    ep = local_endpoint()
    with open_session(router_config([ep])):
        yield ep
