"""The protocol over real Zenoh: an embedded router and clients on 127.0.0.1, multicast off."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import zenoh

from triscan.protocol import Profile, decode, encode, keys
from triscan.protocol.receiver import Receiver, check_message_key
from triscan.protocol.samples import example_messages, random_profile
from triscan.protocol.session import (
    ZenohSettings,
    add_zenoh_args,
    client_config,
    data_publisher,
    declare_alive,
    first_reply,
    open_session,
    router_config,
    settings_from_args,
    wait_for_subscribers,
    watch_alive,
)

FLEET = "test"
ROBOTS = ("r1", "r2", "r3", "r4")
PER_ROBOT = 2500


def _wait(predicate: object, timeout_s: float = 60.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():  # type: ignore[operator]
            return True
        time.sleep(0.01)
    return bool(predicate())  # type: ignore[operator]


def _expected(robot: str, seq: int, bases: dict[str, Profile]) -> Profile:
    base = bases[robot]
    return dataclasses.replace(base, seq=seq, capture_time_ns=base.capture_time_ns + seq)


def test_10000_profiles_from_4_robots_through_a_router(endpoint: str) -> None:
    rng = np.random.default_rng(4)
    bases = {r: random_profile(rng, 640, robot_id=r) for r in ROBOTS}
    got: dict[str, list[int]] = defaultdict(list)
    unequal: list[tuple[str, int]] = []
    lock = threading.Lock()

    warmed: set[str] = set()
    warm_count = [0]
    warm_boot = 0xBEEF

    def on_message(parts: keys.KeyParts, msg: object) -> None:
        assert isinstance(msg, Profile)
        if msg.boot_id == warm_boot:
            with lock:
                warmed.add(msg.robot_id)
                warm_count[0] += 1
            return
        if msg != _expected(msg.robot_id, msg.seq, bases):
            unequal.append((msg.robot_id, msg.seq))
        with lock:
            got[msg.robot_id].append(msg.seq)

    with (
        open_session(client_config([endpoint])) as sub_session,
        open_session(client_config([endpoint])) as pub_session,
        Receiver(sub_session, keys.all_robots_key(FLEET, "profile"), on_message) as rx,
    ):
        pubs = {r: data_publisher(pub_session, keys.profile_key(FLEET, r)) for r in ROBOTS}
        assert all(wait_for_subscribers(p, 10.0) for p in pubs.values())
        # Matching status can turn true a moment before the router delivers on the new route:
        # under CPU load (a fresh-clone CI rehearsal) the first 16 Profiles of every publisher
        # vanished once. The service recovers such a loss by resend; this test measures the
        # stream, so it first puts a warm-up Profile (another boot) until each has arrived.
        warm = {r: encode(dataclasses.replace(bases[r], boot_id=warm_boot)) for r in ROBOTS}
        deadline = time.monotonic() + 20
        while len(warmed) < len(ROBOTS) and time.monotonic() < deadline:
            for r in set(ROBOTS) - warmed:
                pubs[r].put(warm[r])
            time.sleep(0.05)
        assert len(warmed) == len(ROBOTS), f"no warm-up Profile arrived from {set(ROBOTS) - warmed}"
        for seq in range(PER_ROBOT):
            for r in ROBOTS:
                pubs[r].put(encode(_expected(r, seq, bases)))
        arrived = _wait(lambda: sum(len(v) for v in got.values()) >= len(ROBOTS) * PER_ROBOT)
        with lock:
            missing = {r: sorted(set(range(PER_ROBOT)) - set(got[r])) for r in ROBOTS}
        assert arrived, f"{rx.stats()}; missing per robot (count, first, last): " + str(
            {r: (len(m), m[:3], m[-3:]) for r, m in missing.items() if m})
        time.sleep(0.2)  # anything extra (duplicates) would arrive now
        for p in pubs.values():
            p.undeclare()
        stats = rx.stats()
    assert stats.rejected == 0 and stats.handler_errors == 0
    assert stats.accepted - warm_count[0] == len(ROBOTS) * PER_ROBOT
    for r in ROBOTS:
        assert got[r] == list(range(PER_ROBOT)), f"{r}: lost or reordered"
    assert unequal == []


def test_receiver_counts_and_logs_rejects_and_carries_on(endpoint: str, caplog: pytest.LogCaptureFixture) -> None:
    # A fleet of its own: a publisher can match the previous test's subscriber on the same keys while
    # the router still undeclares it, and its first puts then go to a subscriber already gone.
    fleet = "rejects"
    good = random_profile(np.random.default_rng(0), 64, robot_id="r1")
    accepted: list[Profile] = []
    caplog.set_level(logging.WARNING, logger="triscan.protocol.receiver")
    with (
        open_session(client_config([endpoint])) as a,
        open_session(client_config([endpoint])) as b,
        Receiver(b, keys.all_robots_key(fleet), lambda _p, m: accepted.append(m)) as rx,
    ):
        pub = data_publisher(a, keys.profile_key(fleet, "r1"))
        impostor = data_publisher(a, keys.profile_key(fleet, "r2"))
        status = data_publisher(a, keys.status_key(fleet, "r1"))
        assert all(wait_for_subscribers(p) for p in (pub, impostor, status))
        # matched is not yet routed: puts right after matching vanished (1 run in 6 on an idle machine,
        # none of 5 arriving), so each publisher first puts a valid message until one has arrived
        warm = {pub: dataclasses.replace(good, boot_id=0xBEEF), impostor: random_profile(
            np.random.default_rng(1), 8, robot_id="r2"), status: example_messages()["robot_status"]}
        for p, msg in warm.items():
            before = rx.stats().accepted
            deadline = time.monotonic() + 20.0
            while rx.stats().accepted == before and time.monotonic() < deadline:
                p.put(encode(dataclasses.replace(msg, robot_id="r1") if p is status else msg))
                _wait(lambda b=before: rx.stats().accepted > b, 0.2)
            assert rx.stats().accepted > before, f"no warm-up message arrived on {p.key_expr}"
        time.sleep(0.2)  # the warm-ups' repeats arrive
        base = rx.stats()
        accepted.clear()
        pub.put(b"garbage, not a message")
        impostor.put(encode(good))  # r1's profile under r2's key
        status.put(encode(good))  # a Profile where a RobotStatus belongs
        good_bytes = encode(good)
        pub.put(good_bytes[:-1])
        pub.put(good_bytes)
        assert _wait(lambda: rx.stats().accepted + rx.stats().rejected >= base.accepted + 5, 20.0)
        stats = rx.stats()
        for p in (pub, impostor, status):
            p.undeclare()
    assert stats.accepted - base.accepted == 1 and accepted == [good]
    assert stats.rejected == 4 and base.rejected == 0
    assert stats.by_field == {"magic": 1, "robot_id": 1, "type": 1, "length": 1}
    text = caplog.text
    assert f"triscan/{fleet}/robot/r2/profile" in text and "expected 'r2'" in text
    assert "magic" in text and "truncated" in text


def test_handle_without_zenoh_and_handler_errors(caplog: pytest.LogCaptureFixture) -> None:
    def boom(_parts: keys.KeyParts, _msg: object) -> None:
        raise RuntimeError("handler bug")

    rx = Receiver(None, keys.all_robots_key(FLEET), boom)
    status = example_messages()["robot_status"]
    assert rx.handle(keys.status_key(FLEET, "r1"), encode(status)) == status
    assert rx.handle("not/a/triscan/key", encode(status)) is None
    stats = rx.stats()
    assert (stats.accepted, stats.rejected, stats.handler_errors) == (1, 1, 1)
    assert "handler bug" in caplog.text
    summary = example_messages()["obstacle_summary"]
    check_message_key(keys.parse_key(keys.fusion_key("lab", "obstacles")), summary)
    assert rx.handle(keys.fusion_key("other", "obstacles"), encode(summary)) is None
    assert rx.stats().last_reject is not None
    assert rx.stats().last_reject.field == "fleet"


def test_liveliness_tracks_presence(endpoint: str) -> None:
    events: list[tuple[str, bool]] = []
    with (
        open_session(client_config([endpoint])) as robot,
        open_session(client_config([endpoint])) as base,
    ):
        early = declare_alive(robot, FLEET, "r9")
        sub = watch_alive(base, FLEET, lambda r, alive: events.append((r, alive)))
        assert _wait(lambda: ("r9", True) in events, 10.0)  # history: already present
        late = declare_alive(robot, FLEET, "r10")
        assert _wait(lambda: ("r10", True) in events, 10.0)
        early.undeclare()
        assert _wait(lambda: ("r9", False) in events, 10.0)
        late.undeclare()
        assert _wait(lambda: ("r10", False) in events, 10.0)
        sub.undeclare()


def test_first_reply_waits_for_a_queryable_declared_later(endpoint: str) -> None:
    key = keys.cmd_key(FLEET, "r7", "status")
    asked: list[str] = []
    with (
        open_session(client_config([endpoint])) as robot,
        open_session(client_config([endpoint])) as base,
    ):
        assert not list(base.get(key, timeout=5.0))  # nobody there: a plain get ends empty
        assert first_reply(base, key, 0.3) is None  # and so does first_reply, at its deadline

        def declare() -> None:
            asked.append("declared")
            robot.declare_queryable(key, lambda q: (asked.append("asked"), q.reply(q.key_expr, b"pong")))

        timer = threading.Timer(0.5, declare)
        timer.start()
        try:
            reply = first_reply(base, key, 20.0)
        finally:
            timer.join()
        assert reply is not None and reply.ok is not None and reply.ok.payload.to_bytes() == b"pong"
        assert asked == ["declared", "asked"]  # answered once, by the queryable declared after the first attempt


def test_cli_flags_and_json5_config(endpoint: str, tmp_path: Path) -> None:
    config = tmp_path / "zenoh.json5"
    config.write_text(
        f'{{\n  // a client of the test router\n  mode: "client",\n  connect: {{ endpoints: ["{endpoint}"] }},\n}}\n'
    )
    parser = add_zenoh_args(argparse.ArgumentParser())
    args = parser.parse_args(["--config", str(config), "--no-multicast"])
    settings = settings_from_args(args)
    assert settings == ZenohSettings(config_path=config, multicast=False)
    cfg = settings.to_config()
    assert cfg.get_json("mode") == '"client"'
    assert cfg.get_json("scouting/multicast/enabled") == "false"
    assert cfg.get_json("transport/shared_memory/enabled") == "false"  # off unless asked for
    assert json.loads(settings_from_args(parser.parse_args(["--shared-memory"])).to_config().get_json(
        "transport/shared_memory/enabled")) is True
    assert json.loads(zenoh.Config().get_json("transport/shared_memory/enabled")) is True  # zenoh's own default
    flags = parser.parse_args(["--mode", "peer", "--connect", "tcp/127.0.0.1:1",
                               "--connect", "tcp/127.0.0.1:2", "--listen", "tcp/127.0.0.1:3"])  # fmt: skip
    s2 = settings_from_args(flags)
    assert s2.connect == ("tcp/127.0.0.1:1", "tcp/127.0.0.1:2") and s2.multicast is None
    assert s2.to_config().get_json("listen/endpoints") == '["tcp/127.0.0.1:3"]'
    received: list[bytes] = []
    with open_session(args) as a, open_session(args) as b:
        sub = b.declare_subscriber(keys.fusion_key(FLEET, "status"),
                                   lambda s: received.append(s.payload.to_bytes()))  # fmt: skip
        pub = data_publisher(a, keys.fusion_key(FLEET, "status"))
        assert wait_for_subscribers(pub)
        assert pub.reliability == zenoh.Reliability.RELIABLE
        assert pub.congestion_control == zenoh.CongestionControl.BLOCK
        msg = example_messages()["fusion_status"]
        pub.put(encode(msg))
        assert _wait(lambda: bool(received), 10.0)
        assert decode(received[0]) == msg
        pub.undeclare()
        sub.undeclare()
    assert a.is_closed() and b.is_closed()


def test_settings_validate() -> None:
    with pytest.raises(ValueError, match="mode"):
        ZenohSettings(mode="broker")
    with pytest.raises(ValueError, match="connect"):
        ZenohSettings(connect="tcp/127.0.0.1:7447")
    assert router_config("tcp/127.0.0.1:7000").listen == ("tcp/127.0.0.1:7000",)


def test_benchmark_runs_and_reports_json(capsys: pytest.CaptureFixture[str]) -> None:
    from triscan.tools import bench_protocol

    argv = ["--json", "--count", "300", "--latency-count", "30", "--seconds", "0.05"]
    assert bench_protocol.main(argv) == 0
    result = json.loads(capsys.readouterr().out)
    for key in ("encode_per_s", "decode_per_s", "zenoh_profiles_per_s", "latency_p99_ms", "tls_profiles_per_s",
                "tcp_profiles_per_s", "tls_p99_ms", "tls_connect_ms"):
        assert result[key] > 0
    assert result["lost"] == 0 and result["tls_lost"] == 0
    assert result["message_bytes"] <= 10_000
