"""Fixtures shared by the test modules that need real parts."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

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


@pytest.fixture(scope="session", autouse=True)
def state_home_in_tmp(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """Whatever a test runs without naming its folders (an agent without ``--spool-dir``) writes
    into a temporary folder, never the checkout nor the user's home (``XDG_STATE_HOME``, inherited
    by subprocesses)."""
    old = os.environ.get("XDG_STATE_HOME")
    os.environ["XDG_STATE_HOME"] = str(tmp_path_factory.mktemp("xdg-state"))
    yield
    if old is None:
        os.environ.pop("XDG_STATE_HOME", None)
    else:
        os.environ["XDG_STATE_HOME"] = old


#: what tools write into the checkout by design while tests run (caches), not the tests' output
_CACHES = ("__pycache__", ".pytest_cache", ".hypothesis", ".mypy_cache", ".ruff_cache", ".venv", ".pkg")


def _new_in_checkout(root: Path) -> set[str] | None:
    """Untracked and ignored entries of the checkout (git collapses new folders), caches apart;
    None outside a git checkout."""
    try:
        out = subprocess.run(["git", "status", "--porcelain", "--ignored"], cwd=root, capture_output=True,
                             text=True, timeout=60)
    except (OSError, subprocess.SubprocessError):
        return None
    if out.returncode != 0:
        return None
    # new ignored entries, and new untracked ones except source and docs (written by hand meanwhile)
    entries = {line[3:] for line in out.stdout.splitlines()
               if line[:2] == "!!" or (line[:2] == "??" and Path(line[3:]).suffix not in (".py", ".md"))}
    return {e for e in entries if not any(part in _CACHES or part.endswith(".egg-info")
                                          for part in Path(e.rstrip("/")).parts)}


@pytest.fixture(scope="session", autouse=True)
def nothing_written_into_the_checkout() -> Iterator[None]:
    """No test writes outside its temporary folder: the checkout has no new file or folder after
    the run (caches apart; new ``.py`` and ``.md`` files are taken for work done by hand meanwhile)."""
    root = Path(__file__).resolve().parents[1]
    before = _new_in_checkout(root)
    yield
    after = _new_in_checkout(root)
    if before is None or after is None:
        return
    new = sorted(after - before)
    assert not new, f"the tests wrote into the checkout {root} (write into tmp_path instead): {new}"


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
