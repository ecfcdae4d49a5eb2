"""What one message may ask of the service (protocol/limits.py): past a limit it is a counted reject."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator

import numpy as np
import pytest

from triscan.fusion.fuser import Fuser
from triscan.fusion.service import FusionEngine
from triscan.fusion.settings import FusionSettings
from triscan.protocol import SweepDone, encode, keys
from triscan.protocol.limits import MAX_PROFILE_POINTS, Limits
from triscan.protocol.samples import random_profile

FLEET = "lim"


@pytest.fixture
def engine() -> Iterator[FusionEngine]:
    e = FusionEngine(Fuser(FusionSettings(fleet=FLEET, align=False)), align_in_background=False)
    yield e
    e.close()


def sweep_done(first: int, last: int) -> SweepDone:
    return SweepDone(robot_id="r1", boot_id=1, sweep_id=1, scanner="rear", first_seq=first, last_seq=last,
                     profiles=last - first + 1, points=0, frames_dropped=0, start_time_ns=1, duration_s=1.0,
                     joint_start_rad=-0.5, joint_end_rad=0.5)


def test_messages_past_a_limit_are_counted_rejects_and_the_rest_goes_on(engine: FusionEngine) -> None:
    rng = np.random.default_rng(3)
    pkey, skey = keys.profile_key(FLEET, "r1"), keys.sweep_key(FLEET, "r1")
    ok = random_profile(rng, 640, boot_id=1, seq=0)
    big = random_profile(rng, MAX_PROFILE_POINTS + 1, boot_id=1, seq=1)
    far = dataclasses.replace(random_profile(rng, 100, boot_id=1, seq=2), points=np.array(
        [[0.3, 0.0, 0.0]] * 99 + [[4.0, 0.0, 0.0]], dtype=np.float32))
    edge = random_profile(rng, MAX_PROFILE_POINTS, boot_id=1, seq=3)  # at the limit: admitted
    for key, msg in ((pkey, ok), (pkey, big), (pkey, far), (pkey, edge), (skey, sweep_done(0, 20_000_000)),
                     (skey, sweep_done(0, 3))):
        engine.submit(key, encode(msg))
    engine.submit(pkey, encode(ok)[:100] + bytes(300_000))  # over the size cap, before any decoding
    assert engine.wait_idle(60)
    st = engine.receiver.stats()
    assert st.by_field == {"points": 2, "last_seq": 1, "size": 1}
    assert engine.fuser.counters.profiles == 2 and engine.rejected() == 4
    assert engine.fuser.missing_profiles(now=1e12) == [("r1", 1, [1, 2])]  # the real sweep's gap, asked for
    assert "beyond the scanner's range" in st.last_reject.reason or st.last_reject.field == "size"


def test_the_limits_are_documented_figures() -> None:
    lim = Limits()
    assert (lim.profile_points, lim.sweep_seqs, lim.point_range_m) == (4096, 10_000, 3.0)
    assert keys.MAX_SEQS == lim.sweep_seqs
    from triscan.protocol.codec import profile_size

    assert profile_size(lim.profile_points, "r" * 64, "c" * 255) < lim.message_bytes  # the largest admitted fits


def test_the_worst_admitted_messages_are_measured() -> None:
    """The benchmark's figures exist and are sane (their size is the benchmark's business, not a test's)."""
    from triscan.tools.bench_fusion import worst_message_cost

    cost = worst_message_cost(repeats=1)
    assert set(cost) == {"typical_profile_ms", "worst_profile_ms", "worst_profile_peak_mb", "worst_sweep_done_ms",
                         "worst_vs_typical"}
    assert all(v > 0 for v in cost.values())
