"""The agent's sweep plans, spool and outbox."""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from triscan.agent.kinematics import RobotBody
from triscan.agent.outbox import Outbox, pack_entry, unpack_entry
from triscan.agent.spool import Spool
from triscan.agent.sweep import SweepPlan


def test_default_sweep_is_minus30_to_30_in_1deg_with_50ms() -> None:
    plan = SweepPlan()
    a = np.degrees(plan.angles_rad(RobotBody()))
    assert len(a) == 61 and a[0] == pytest.approx(-30) and a[-1] == pytest.approx(30)
    assert plan.settle_s == pytest.approx(0.05)


@pytest.mark.parametrize(
    ("text", "expected"),
    [("-30:30:1", 61), ("10:-10:-5", 5), ("0:7:3", 4), ("5", 1), ("-2.5:2.5:0.5", 11)],
)
def test_sweep_parse(text: str, expected: int) -> None:
    a = np.degrees(SweepPlan.parse(text).angles_rad())
    assert len(a) == expected
    assert a[-1] == pytest.approx(float(text.split(":")[1]) if ":" in text else float(text))


@pytest.mark.parametrize(
    ("text", "match"),
    [("a:b:c", "FROM:TO:STEP"), ("0:10:-1", "leading from"), ("0:10:0", "leading from"), ("1:2", "FROM:TO:STEP"),
     ("nan:1:1", "finite")],
)
def test_bad_sweeps(text: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        SweepPlan.parse(text)


def test_sweep_outside_the_joint_range_is_refused() -> None:
    with pytest.raises(ValueError, match="joint angle"):
        SweepPlan.parse("-40:0:5").angles_rad(RobotBody())
    assert math.degrees(SweepPlan.parse("0:30:30").angles_rad(RobotBody())[-1]) == pytest.approx(30)


def test_spool_keeps_order_drops_oldest_and_survives_restart(tmp_path: Path) -> None:
    spool = Spool(tmp_path / "s", max_bytes=1000)
    for i in range(30):
        spool.append(bytes([i]) * 100)
    assert len(spool) == 10  # 1000 bytes hold ten 100-byte entries
    assert spool.stats.dropped_oldest == 20
    (tmp_path / "s" / "0000000000000099.tmp").write_bytes(b"half")  # an interrupted write
    again = Spool(tmp_path / "s", max_bytes=1000)
    assert len(again) == 10 and not list((tmp_path / "s").glob("*.tmp"))
    seen = []
    while (entry := again.peek()) is not None:
        seen.append(entry[0])
        again.pop()
    assert seen == list(range(20, 30))
    again.append(b"x")
    assert Spool(tmp_path / "s").peek() == b"x"


def test_entry_packing_and_damage() -> None:
    assert unpack_entry(pack_entry("triscan/f/robot/r1/profile", b"\x00\x01")) == ("triscan/f/robot/r1/profile",
                                                                                     b"\x00\x01")
    with pytest.raises(ValueError, match="truncated"):
        unpack_entry(b"\x10\x00abc")


def test_outbox_spools_while_nobody_listens_then_sends_in_order(tmp_path: Path) -> None:
    sent: list[tuple[str, bytes]] = []
    listening = threading.Event()
    box = Outbox(lambda k, p: sent.append((k, p)), listening.is_set, Spool(tmp_path / "o"))
    try:
        for i in range(50):
            box.send("k", i.to_bytes(2, "little"))
        assert sent == [] and len(box.spool) == 50
        listening.set()
        for i in range(50, 60):  # live messages queue behind the spool, never overtake it
            box.send("k", i.to_bytes(2, "little"))
        assert box.drain(5.0)
        box.send("k", (60).to_bytes(2, "little"))
        deadline = time.monotonic() + 5
        while len(sent) < 61 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert [int.from_bytes(p, "little") for _, p in sent] == list(range(61))
    finally:
        box.close()


def test_outbox_resends_the_kept_messages_in_order(tmp_path: Path) -> None:
    sent: list[tuple[str, bytes]] = []
    box = Outbox(lambda k, p: sent.append((k, p)), lambda: True, Spool(tmp_path / "o"), keep=5)
    try:
        for seq in range(8):
            box.send("k", seq.to_bytes(2, "little"), tag=seq)
        box.send("done", b"sweep")  # untagged: not kept
        del sent[:]
        resent, missing = box.resend([7, 1, 4, 3, 4])
        assert resent == [3, 4, 7] and missing == [1]  # only the last 5 are kept
        assert [int.from_bytes(p, "little") for _, p in sent] == [3, 4, 7] and box.resent == 3
        assert box.resend([99]) == ([], [99])
    finally:
        box.close()


def test_calibration_file_refines_the_scan_head(tmp_path: Path) -> None:
    """--calibration: the calibrated camera, laser plane, joint zero and hinge are what the agent uses."""
    from triscan.agent.calibration import Calibration, load_calibration, save_calibration
    from triscan.agent.heads import make_heads
    from triscan.agent.kinematics import cam2base
    from triscan.agent.optics import ScannerGeometry

    nominal = ScannerGeometry.default("rear")
    cal = Calibration.from_geometry(nominal, joint_offset_rad=math.radians(0.7),
                                    hinge_offset_m=np.array([0.002, -0.0015]))
    path = save_calibration(cal, tmp_path / "r1.toml")
    saved = load_calibration(path)
    heads = make_heads(("rear",), {"rear": None}, {"rear": nominal}, path)  # type: ignore[dict-item]
    head = heads["rear"]
    assert head.calibration_id == saved.id and head.joint_offset_rad == pytest.approx(math.radians(0.7))
    body = RobotBody()
    q = math.radians(12.0)
    np.testing.assert_allclose(head.cam2base(q, body), saved.cam2base(q + math.radians(0.7), body), atol=1e-12)
    # the hinge offset moves the camera away from the nominal kinematics at a non-zero angle
    assert not np.allclose(head.cam2base(q, body), cam2base(nominal, q, body), atol=1e-4)


def test_a_joint_reading_a_hair_past_its_stop_is_clipped_not_refused() -> None:
    import math

    from triscan.agent.kinematics import RobotBody

    body = RobotBody()
    top = body.joint_max_rad
    assert body.clip_joint(top + math.radians(0.05)) == top  # 30.05 deg from a 0.1 deg encoder
    assert body.clip_joint(-top - math.radians(0.1)) == -top
    assert body.clip_joint(0.1) == 0.1
    with pytest.raises(ValueError, match="joint angle"):
        body.clip_joint(top + math.radians(1.0))


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs Linux's /dev/full (a device that is always full)")
def test_a_full_disk_drops_the_oldest_entries_and_never_raises(tmp_path: Path) -> None:
    """The kernel's own ENOSPC: the next entry's temporary file is a link to /dev/full."""
    spool = Spool(tmp_path / "spool", max_bytes=10_000)
    for i in range(3):
        assert spool.append(b"old-%d" % i)
    (tmp_path / "spool" / f"{3:016d}.tmp").symlink_to("/dev/full")
    assert spool.append(b"newest")  # no room: the oldest goes, the newest is kept
    assert spool.stats.dropped_oldest == 1 and spool.stats.write_errors == 1
    kept = []
    while (p := spool.peek()) is not None:
        kept.append(p)
        spool.pop()
    assert kept == [b"old-1", b"old-2", b"newest"]
    assert not list((tmp_path / "spool").glob("*.tmp"))
    # a disk that fails otherwise (here the folder became a file): the message is counted, nothing raised,
    # and nothing older was deleted to cure what deleting cannot cure
    assert spool.append(b"keep me")
    import shutil

    shutil.rmtree(tmp_path / "spool")
    (tmp_path / "spool").write_text("")
    assert not spool.append(b"lost")
    assert spool.stats.dropped_unwritable == 1 and spool.stats.dropped_oldest == 1


def _profile_bytes(boot: int, seq: int) -> bytes:
    from triscan.protocol import encode
    from triscan.protocol.samples import random_profile

    return encode(random_profile(np.random.default_rng(seq), 8, boot_id=boot, seq=seq))


def _sweep_bytes(boot: int, sweep_id: int) -> bytes:
    from triscan.protocol import SweepDone, encode

    return encode(SweepDone(robot_id="r1", boot_id=boot, sweep_id=sweep_id, scanner="rear", first_seq=0,
                            last_seq=1, profiles=2, points=16, frames_dropped=0, start_time_ns=1, duration_s=1.0,
                            joint_start_rad=0.0, joint_end_rad=0.1))


def test_unacknowledged_messages_stay_on_disk_until_acknowledged(tmp_path: Path) -> None:
    from triscan.agent.pending import Pending, message_ident

    pk, sk = "triscan/f/robot/r1/profile", "triscan/f/robot/r1/sweep"
    assert message_ident(pk, _profile_bytes(7, 3)) == (7, "p", 3)
    assert message_ident(sk, _sweep_bytes(7, 2)) == (7, "s", 2)
    assert message_ident("triscan/f/robot/r1/status", b"x") is None
    pending = Pending(tmp_path / "unacked")
    for seq in range(4):
        assert pending.add(pk, _profile_bytes(7, seq), now=100.0)
    assert pending.add(sk, _sweep_bytes(7, 1), now=100.0)
    assert pending.add(pk, _profile_bytes(8, 0), now=100.0)  # another boot
    assert len(pending) == 6
    assert pending.ack(7, profiles_through=2, sweeps_through=0) == 2  # seqs 0 and 1 of boot 7
    assert pending.due(now=101.0, after_s=5.0) == []
    held = pending.due(now=106.0, after_s=5.0, hold={(7, "p", None), (8, "s", None)})  # boot 7's Profiles held
    assert sorted(message_ident(k, p) for k, p in held) == [(7, "s", 1), (8, "p", 0)]  # type: ignore[type-var]
    due = pending.due(now=112.0, after_s=5.0)
    assert len(due) == 4 and all(k in (pk, sk) for k, _ in due)
    assert pending.due(now=113.0, after_s=5.0) == []  # their clocks restarted
    assert pending.ack(7, profiles_through=4, sweeps_through=1) == 3
    # what is left survives the process: a new store finds it, and hands it back to be sent first
    again = Pending(tmp_path / "unacked")
    assert len(again) == 1
    (key, payload), = again.take_all()
    assert key == pk and message_ident(key, payload) == (8, "p", 0) and len(again) == 0
    assert not list((tmp_path / "unacked").iterdir())
    # a message for two regions is held back only while both regional services' acknowledgements advance
    from triscan.protocol import keys

    regional = Pending(tmp_path / "regional")
    assert regional.add(keys.region_key("f", "r1", "profile", ["a", "b"]), _profile_bytes(9, 0), now=100.0)
    assert len(regional.due(now=106.0, after_s=5.0, hold={(9, "p", "a")})) == 1  # b is not catching up
    assert regional.due(now=112.0, after_s=5.0, hold={(9, "p", "a"), (9, "p", "b")}) == []
    assert regional.due(now=118.0, after_s=5.0, hold={(9, "p", None)}) == []  # the fleet's one service


def test_the_outbox_offers_again_what_is_not_acknowledged_and_an_earlier_run_first(tmp_path: Path) -> None:
    from triscan.agent.pending import Pending

    sent: list[tuple[str, bytes]] = []
    pk = "triscan/f/robot/r1/profile"
    box = Outbox(lambda k, p: sent.append((k, p)), lambda: True, Spool(tmp_path / "spool"),
                 pending=Pending(tmp_path / "spool" / "unacked"), reoffer_s=0.5)
    try:
        for seq in range(3):
            box.send(pk, _profile_bytes(1, seq), tag=seq)
        assert len(sent) == 3 and len(box.pending) == 3  # type: ignore[arg-type]
        assert not box.wait_acked(0.1)  # no service seen: nothing to wait for
        box.on_ack(1, 1, 0)  # the service holds seq 0
        assert len(box.pending) == 2  # type: ignore[arg-type]
        assert wait_until_(lambda: len(sent) >= 5, 5.0)  # seqs 1 and 2 offered again
        assert sorted(message_seq(p) for _, p in sent[3:5]) == [1, 2]
        box.on_ack(1, 3, 0)
        assert box.wait_acked(1.0)
    finally:
        box.close()
    # an earlier run's unacknowledged messages go out first in the next
    box1 = Outbox(lambda k, p: None, lambda: True, Spool(tmp_path / "s2"), pending=Pending(tmp_path / "s2" / "u"))
    box1.send(pk, _profile_bytes(2, 0), tag=0)
    box1.close()
    sent.clear()
    box2 = Outbox(lambda k, p: sent.append((k, p)), lambda: True, Spool(tmp_path / "s2"),
                  pending=Pending(tmp_path / "s2" / "u"))
    try:
        box2.send(pk, _profile_bytes(3, 0), tag=0)
        assert wait_until_(lambda: len(sent) == 2, 5.0)
        assert [message_seq(p, boot=True) for _, p in sent] == [2, 3]
    finally:
        box2.close()


def test_nothing_is_offered_again_while_the_acknowledgements_of_its_kind_advance(tmp_path: Path) -> None:
    """A service behind but catching up (its acknowledgements advance) gets no copies of what waits in
    its queue; a SweepDone it does not acknowledge meanwhile is offered again; so is everything once the
    acknowledgements stop."""
    from triscan.agent.pending import Pending

    sent: list[tuple[str, bytes]] = []
    pk, sk = "triscan/f/robot/r1/profile", "triscan/f/robot/r1/sweep"
    box = Outbox(lambda k, p: sent.append((k, p)), lambda: True, Spool(tmp_path / "spool"),
                 pending=Pending(tmp_path / "spool" / "unacked"), reoffer_s=2.0)
    try:
        for seq in range(40):
            box.send(pk, _profile_bytes(1, seq), tag=seq)
        box.send(sk, _sweep_bytes(1, 1))
        assert len(sent) == 41
        for through in range(1, 31):  # one more Profile every 0.1 s for 3 s: all 40 were due after 2 s
            box.on_ack(1, through, 0)
            time.sleep(0.1)
        assert wait_until_(lambda: any(k == sk for k, _ in sent[41:]), 5.0)  # the SweepDone: not covered
        assert all(k == sk for k, _ in sent[41:])  # no Profile copies while their acknowledgements advanced
        assert wait_until_(lambda: len({message_seq(p) for k, p in sent[41:] if k == pk}) == 10, 10.0)
        assert {message_seq(p) for k, p in sent[41:] if k == pk} == set(range(30, 40))  # once they stopped
    finally:
        box.close()


def message_seq(payload: bytes, boot: bool = False) -> int:
    import struct

    b, s = struct.unpack_from("<QQ", payload, 16)
    return int(b if boot else s)


def wait_until_(cond: object, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():  # type: ignore[operator]
            return True
        time.sleep(0.02)
    return False


def test_the_unacknowledged_store_is_bounded(tmp_path: Path) -> None:
    from triscan.agent.pending import Pending

    pk = "triscan/f/robot/r1/profile"
    one = len(_profile_bytes(1, 0)) + 2 + len(pk)
    pending = Pending(tmp_path / "u", max_bytes=3 * one)
    for seq in range(5):
        pending.add(pk, _profile_bytes(1, seq), now=float(seq))
    assert len(pending) == 3 and pending.stats.dropped_oldest == 2 and pending.stats.bytes == 3 * one
    assert Pending(tmp_path / "u").stats.bytes == 3 * one  # counted the same from disk
