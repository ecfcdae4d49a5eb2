"""Fixtures shared by the test modules that need real parts."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Iterator

import procs
import pytest
from hypothesis import settings
from system_tools import _missing_system_program  # noqa: F401  (autouse: fails what needs_program marks missing under CI)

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
    """The suite leaves no process behind: every process started during it (services, agents,
    pool workers, resource trackers, orphans of a kill -9) has ended. They are told apart from
    other programs' (another test run beside this one) by a marker in the environment they inherit."""
    marker = f"TRISCAN_TEST_SESSION={os.getpid()}-{time.time_ns()}"
    name, value = marker.split("=", 1)
    os.environ[name] = value
    yield
    me = os.getpid()

    def ours_until_exit(pid: int) -> bool:  # this process's own resource tracker ends when it does
        return procs.parent_of(pid) == me and "resource_tracker" in procs.cmdline(pid)

    def leftovers() -> list[str]:
        return [f"{pid}: {procs.cmdline(pid)[:200]}" for pid in procs.all_pids() - {me}
                if procs.has_env(pid, marker) and procs.alive(pid) and not ours_until_exit(pid)]

    deadline = time.monotonic() + 15
    while leftovers() and time.monotonic() < deadline:
        time.sleep(0.2)
    left = leftovers()
    for entry in left:  # said below; not left running after this run either
        try:
            os.kill(int(entry.split(":", 1)[0]), signal.SIGKILL)
        except OSError:
            pass
    assert not left, "processes left behind by the tests:\n" + "\n".join(left)
