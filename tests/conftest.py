"""Fixtures shared by the test modules that need real parts."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from triscan.protocol.session import local_endpoint, open_session, router_config


@pytest.fixture(scope="module")
def endpoint() -> Iterator[str]:
    """A real Zenoh router on a free 127.0.0.1 port (multicast off), one per test module."""
    ep = local_endpoint()
    with open_session(router_config([ep])):
        yield ep
