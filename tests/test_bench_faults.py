"""``triscan-bench faults`` on a small scale: two rows on the real processes."""

from __future__ import annotations

import json

import pytest

from triscan.tools import bench_faults

pytestmark = pytest.mark.slow


def test_a_kill_9_after_the_sweeps_loses_nothing_and_leaves_no_process(capsys: pytest.CaptureFixture[str]) -> None:
    assert bench_faults.main(["--json", "--sweep=-2:2:1", "--only", "kill9-after", "--only", "two-services"]) == 0
    rows = {r["fault"]: r for r in json.loads(capsys.readouterr().out)}
    kill = rows["service kill -9 after the sweeps, restart"]
    assert kill["sent"] == 2 * 5 and kill["accepted"] == kill["sent"] and kill["lost"] == 0 and kill["leaked"] == 0
    two = rows["a second service on the same --state"]
    assert two["extra"]["second_exit"] == 2 and two["lost"] == 0 and two["leaked"] == 0


def test_a_frozen_service_loses_nothing_the_agents_wait_for_its_acknowledgements(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """SIGSTOP for 10 s while the agents sweep: before the acknowledgements, 40 of 42 Profiles were lost."""
    assert bench_faults.main(["--json", "--sweep=-4:4:1", "--only", "frozen"]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert row["sent"] == 2 * 9 and row["accepted"] == row["sent"] and row["lost"] == 0 and row["leaked"] == 0
