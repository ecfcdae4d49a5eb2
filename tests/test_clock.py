"""The fusion service warns when a robot's clock is off: the minimum (receive − capture) over a
window of live Profiles. The bookkeeping on its own (times given), then the service over real
Zenoh with a publisher whose clock is shifted by two seconds."""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from triscan.fusion.clock import ClockWatch, RobotClock
from triscan.fusion.fuser import Fuser
from triscan.fusion.service import FusionService
from triscan.fusion.settings import FusionSettings
from triscan.protocol import Pose, Profile, encode, keys
from triscan.protocol.session import client_config, data_publisher, local_endpoint, open_session, router_config

S = 1_000_000_000  # ns per s
FLEET = "clk"


def feed(watch: ClockWatch, robot: str, t0_s: float, n: int, period_s: float, delay_s: float, skew_s: float = 0.0,
         ) -> list[tuple[bool, str]]:
    """``n`` Profiles captured every ``period_s`` from ``t0_s`` (base clock), each received
    ``delay_s`` later, stamped by a robot clock ``skew_s`` ahead; what the watch said."""
    said = []
    for i in range(n):
        t = t0_s + i * period_s
        out = watch.observe(robot, int((t + skew_s) * S), int((t + delay_s) * S))
        if out is not None:
            said.append(out)
    return said


def test_a_clock_ahead_is_said_at_once_and_its_return_too() -> None:
    watch = ClockWatch(tolerance_s=0.1, window_s=30.0, min_profiles=5)
    said = feed(watch, "r1", 0.0, 10, 0.1, delay_s=0.02, skew_s=2.0)
    assert len(said) == 1 and said[0][0] and "r1's clock is ahead" in said[0][1] and "1.980 s" in said[0][1]
    assert watch.offset_s("r1") == pytest.approx(1.98, abs=1e-6)
    # synced (chrony stepped it): within 30 s the window forgets the old Profiles and says so once
    said = feed(watch, "r1", 1.0, 400, 0.1, delay_s=0.02)
    assert len(said) == 1 and not said[0][0] and "within 0.1 s" in said[0][1]
    assert watch.warnings == 1


def test_a_clock_behind_is_said_only_after_a_whole_window() -> None:
    watch = ClockWatch(tolerance_s=0.1, window_s=30.0, min_profiles=5)
    assert feed(watch, "r2", 0.0, 290, 0.1, delay_s=0.02, skew_s=-1.0) == []  # 29 s: not judged yet
    said = feed(watch, "r2", 29.0, 20, 0.1, delay_s=0.02, skew_s=-1.0)
    assert len(said) == 1 and said[0][0] and "r2's clock is behind" in said[0][1] and "1.020 s" in said[0][1]


def test_a_spool_sent_late_in_one_go_is_not_taken_for_a_clock_behind() -> None:
    watch = ClockWatch(tolerance_s=0.1, window_s=30.0, min_profiles=5)
    # 500 Profiles scanned while nobody listened arrive within 5 s, up to 50 s late
    said = []
    for i in range(500):
        capture_s, receive_s = i * 0.1, 50.0 + i * 0.01
        out = watch.observe("r3", int(capture_s * S), int(receive_s * S))
        if out is not None:
            said.append(out)
    # then live ones, for minutes
    said += feed(watch, "r3", 55.0, 3000, 0.1, delay_s=0.03)
    assert said == [] and watch.offset_s("r3") == pytest.approx(-0.03, abs=1e-6)


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="tolerance_s > 0"):
        ClockWatch(tolerance_s=0.0)


def _profile(robot: str, seq: int, capture_ns: int) -> Profile:
    pts = np.array([[0.2, 0.0, 0.0], [0.2, 0.01, 0.0]], dtype=np.float32)
    return Profile(robot_id=robot, boot_id=7, seq=seq, sweep_id=1, capture_time_ns=capture_ns, joint_rad=0.0,
                   scanner="rear", points=pts, intensity=np.full(2, 200, np.uint8),
                   quality=np.full(2, 90, np.uint8), pose=Pose())


def test_the_service_warns_of_a_robot_whose_clock_is_ahead_over_zenoh(caplog: pytest.LogCaptureFixture) -> None:
    ep = local_endpoint()
    settings = FusionSettings(fleet=FLEET, align=False)
    caplog.set_level(logging.INFO, logger="triscan.fusion.service")
    with open_session(router_config([ep])) as router, open_session(client_config([ep])) as robots:
        service = FusionService(Fuser(settings), router, settings)
        try:
            pubs = {r: data_publisher(robots, keys.profile_key(FLEET, r)) for r in ("good", "ahead")}
            skew_ns = {"good": 0, "ahead": 2 * S}  # the second robot's clock runs 2 s ahead
            deadline = time.monotonic() + 10
            while not all(p.matching_status.matching for p in pubs.values()) and time.monotonic() < deadline:
                time.sleep(0.05)
            for seq in range(20):
                for robot, pub in pubs.items():
                    pub.put(encode(_profile(robot, seq, time.time_ns() + skew_ns[robot])))
                time.sleep(0.02)
            assert service.engine.wait_idle(30)
            clock = service.engine.clock
            assert clock is not None
            ahead, good = clock.offset_s("ahead"), clock.offset_s("good")
            assert ahead is not None and good is not None
            assert 1.5 < ahead <= 2.0  # 2 s less the least delay (loopback: well under 0.5 s)
            assert abs(good) < settings.clock_tolerance_s
            warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING
                        and "clock" in r.getMessage()]
            assert len(warnings) == 1 and "robot ahead's clock is ahead" in warnings[0]
            for pub in pubs.values():
                pub.undeclare()
        finally:
            service.close()


@settings(max_examples=200)
@given(st.lists(st.tuples(st.integers(0, 3_000_000_000), st.integers(-10**9, 10**9)), min_size=1, max_size=60))
def test_the_windows_minimum_is_the_minimum_of_its_arrivals(arrivals: list[tuple[int, int]]) -> None:
    # the running minimum (kept in O(1) per Profile) equals a scan of the arrivals in the window
    clock = RobotClock(first_receive_ns=0)
    window_ns = 1_000_000_000
    t = 0
    seen: list[tuple[int, int]] = []
    for step, delta in arrivals:
        t += step
        clock.add(t, delta, t - window_ns)
        seen.append((t, delta))
        assert clock.offset_ns() == min(d for r, d in seen if r >= t - window_ns)
        assert len(clock.window) == sum(1 for r, _ in seen if r >= t - window_ns)
