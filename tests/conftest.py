"""Fixtures shared by the test modules that need real parts."""

from __future__ import annotations

import os
import time
from collections.abc import Iterator

import procs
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


@pytest.fixture(scope="session", autouse=True)
def no_process_left_behind() -> Iterator[None]:
    """The suite leaves no process behind: every triscan or multiprocessing process started during
    it (services, agents, pool workers, resource trackers, orphans of a kill -9) has ended."""
    before = procs.all_pids()
    yield
    me = os.getpid()

    def leftovers() -> list[str]:
        out = []
        for pid in procs.all_pids() - before - {me}:
            cmd = procs.cmdline(pid)
            if procs.alive(pid) and ("triscan" in cmd or "multiprocessing" in cmd):
                out.append(f"{pid}: {cmd[:200]}")
        return out

    deadline = time.monotonic() + 15
    while leftovers() and time.monotonic() < deadline:
        time.sleep(0.2)
    left = leftovers()
    assert not left, "processes left behind by the tests:\n" + "\n".join(left)
