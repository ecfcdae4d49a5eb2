"""``triscan-bench soak`` for 30 s: the running service, load generators as OS processes, everything counted."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import procs
import pytest

from triscan.tools import bench_soak

pytestmark = pytest.mark.slow


def _ours(root: Path) -> list[int]:
    """Live processes whose command line names ``root`` (the soak's folder)."""
    return [pid for pid in procs.all_pids() - {os.getpid()} if str(root) in procs.cmdline(pid) and procs.alive(pid)]


def test_the_status_the_soak_reads_costs_the_service_no_summary() -> None:
    """FusionStatus each second counts the last summary's obstacles: under a soak's load it computed a
    whole summary of its own every second, beside the summary thread (py-spy: as busy as that thread)."""
    from triscan.fusion.fuser import Fuser
    from triscan.fusion.service import FusionService
    from triscan.fusion.settings import FusionSettings
    from triscan.protocol.session import free_tcp_port, open_session, router_config
    from triscan.tools.bench_fusion import arena_scene, encoded, fleet_robots, rescan, sweep

    rng = np.random.default_rng(3)
    sweeps = [sweep(arena_scene(), r, rng) for r in fleet_robots(2, rng)]
    settings = FusionSettings(fleet="bench", align=False, summary_period_s=60.0)  # no summary thread round
    with open_session(router_config([f"tcp/127.0.0.1:{free_tcp_port()}"])) as router:
        service = FusionService(Fuser(settings), router, settings)
        try:
            for key, payload in encoded(sweeps):
                service.engine.submit(key, payload)
            assert service.engine.wait_idle(30)
            first = service.fuser.obstacles()  # a summary, as the summary thread makes them
            summaries = service.fuser.counters.summaries
            for key, payload in encoded([rescan(sw, 1) for sw in sweeps]):  # the map changes again
                service.engine.submit(key, payload)
            assert service.engine.wait_idle(30)
            st = service.status()
            assert st.profiles_accepted == 2 * 2 * 60 and st.obstacles == len(first) > 0
            assert service.fuser.counters.summaries == summaries  # the status computed none
            assert service.fuser.last_summary() is first
        finally:
            service.close()


def test_a_30_s_soak_of_8_robots_loses_nothing_and_accounts_for_every_put(
    tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    before = signal.getsignal(signal.SIGTERM)
    try:
        rc = bench_soak.main(["--robots", "8", "--seconds", "30", "--robots-per-process", "4", "--json",
                              "--keep", str(tmp_path)])
    finally:
        signal.signal(signal.SIGTERM, before)
    out = capsys.readouterr()
    assert rc == 0, out.err
    r = json.loads(out.out)
    assert r["generators"] == 2 and r["secure"] is True
    assert 0 < r["sent"] <= 8 * 30 * 30  # the schedule's, or what a loaded machine let through in 30 s
    assert r["received"] == r["sent"] and r["lost"] == 0 and r["delivered"] is True
    assert r["sweeps"] == sum(math.ceil(n / 60) for n in r["sent_by_robot"])  # a SweepDone ends every sweep
    # every put is a first send, or a copy the service counted as a duplicate: none went missing
    assert r["puts"] == r["sent"] + r["sweeps"] + r["duplicates"] and r["puts_unaccounted"] == 0
    assert r["rejected"] == 0 and r["service_exit"] == 0
    # all acknowledged before the service stopped: its last status already held what its final checkpoint holds
    assert r["received_live"] == r["received"] and r["duplicates_live"] == r["duplicates"]
    assert 0 < r["intake_share_during_load"] <= 1.0
    readings = [(t, v) for t, v in r["rss_readings"] if t <= 32.5]  # under load; later ones: the robots' wait
    assert len(readings) >= 4 and all(v > 50 for _t, v in readings)  # every 5 s, MB of a live service
    assert r["rss_mb_first"] == pytest.approx(readings[0][1], abs=0.1)
    assert r["rss_mb_last"] == pytest.approx(readings[-1][1], abs=0.1)
    assert r["rss_mb_after_wait"] == pytest.approx(r["rss_readings"][-1][1], abs=0.1)
    assert len(r["rss_mb_by_minute"]) == 1 and r["rss_ratio_last_vs_first_minute"] == 1.0
    assert r["latency_samples"] == r["sent"]  # every Profile's acknowledgement came back to its robot
    assert 0 < r["latency_p50_ms"] <= r["latency_p99_ms"] <= r["latency_max_ms"]
    assert len(r["latency_p99_ms_by_minute"]) == 1 and math.isfinite(r["latency_p99_ms_by_minute"][0])
    assert len(r["voxels_by_minute"]) == 1 and r["voxels_by_minute"][0] == pytest.approx(r["voxels"], rel=0.1)
    assert "soak" in out.err and "the service holds" in out.err  # the progress lines
    assert not _ours(tmp_path)


def test_the_soak_fails_clearly_when_the_service_exits_and_leaves_nothing_running(tmp_path: Path) -> None:
    soak = subprocess.Popen([sys.executable, "-m", "triscan.tools.bench", "soak", "--robots", "2", "--seconds", "60",
                             "--robots-per-process", "1", "--insecure", "--keep", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        service = None
        while service is None and time.monotonic() < deadline and soak.poll() is None:
            time.sleep(0.2)
            loads = list(tmp_path.glob("load-*.log"))
            if len(loads) == 2 and all("handed over" in p.read_text() for p in loads):  # 10 s into the load
                service = next((pid for pid in _ours(tmp_path) if "triscan.fusion.service" in procs.cmdline(pid)),
                               None)
        assert service is not None, "the soak did not get under way"
        os.kill(service, signal.SIGKILL)
        _out, err = soak.communicate(timeout=90)
    finally:
        if soak.poll() is None:
            soak.kill()
            soak.wait()
    assert soak.returncode == 1
    assert "the fusion service exited with code -9" in err and "fusion.log" in err
    deadline = time.monotonic() + 10
    while _ours(tmp_path) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not _ours(tmp_path)
