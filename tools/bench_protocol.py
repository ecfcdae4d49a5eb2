"""``triscan-bench protocol``: message codec rates and Zenoh loopback throughput and latency.

Measured in the same run:

- encode and decode rates (messages/s) of 640-point Profiles with :func:`triscan.protocol.encode`
  / :func:`~triscan.protocol.decode` (decode validates every field), against two baselines on
  the same data: ``pickle`` (protocol 5) of the Profile object, and JSON of its fields (the
  arrays as lists);
- Zenoh loopback through an embedded router on 127.0.0.1 (multicast off): a client in its
  own process (a robot) publishes ``--count`` Profiles RELIABLE + BLOCK, a client in this
  process receives and decodes every one (as the fusion service does): profiles/s and MB/s
  at the receiver, lost; the same stream with Zenoh's default put (DROP) as the baseline,
  to show what it loses;
- latency from the publisher's stamp just before ``put`` to the decoded Profile on the
  subscriber (one machine, one system clock), p50/p99, of Profiles paced at
  ``--latency-rate`` per second;
- the same stream and latency over mutual TLS with access control (a throw-away fleet CA: the
  router as base station, the publisher as robot r1), beside plain TCP, both received on the
  router's own session as the fusion service receives them (one link, robot to base), and the
  time to open a session over each.

Goals (issue 4): encode+decode >= 50,000 profiles/s; Zenoh >= 20,000 profiles/s, 0 lost;
(issue 12) TLS >= 0.8x TCP's profiles/s in the same run, 0 lost.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pickle
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from triscan.protocol import Profile, decode, encode, keys
from triscan.protocol.cli import HelpFormatter, examples, plain
from triscan.protocol.pki import KeyFolder
from triscan.protocol.samples import random_profile
from triscan.protocol.session import (
    client_config,
    data_publisher,
    local_endpoint,
    open_session,
    router_config,
    wait_for_subscribers,
)

FLEET = "bench"


def _rate(fn: Callable[[], object], seconds: float) -> float:
    """Calls per second of ``fn``: the best of 5 rounds of about ``seconds / 5`` each."""
    n = 1
    while True:  # calibrate the batch size
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        dt = time.perf_counter() - t0
        if dt > 0.02:
            break
        n *= 2
    batch = max(1, int(n * (seconds / 5) / dt))
    best = 0.0
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(batch):
            fn()
        best = max(best, batch / (time.perf_counter() - t0))
    return best


def _json_encode(p: Profile) -> bytes:
    d = {f.name: getattr(p, f.name) for f in dataclasses.fields(p)}
    d["pose"] = dataclasses.asdict(p.pose)
    for name in ("points", "intensity", "quality", "pose_covariance"):
        d[name] = d[name].tolist()
    return json.dumps(d).encode()


def _json_decode(data: bytes) -> Profile:
    from triscan.protocol import Pose

    d = json.loads(data)
    d["pose"] = Pose(**d["pose"])
    d["points"] = np.asarray(d["points"], np.float32).reshape(-1, 3)
    d["intensity"] = np.asarray(d["intensity"], np.uint8)
    d["quality"] = np.asarray(d["quality"], np.uint8)
    d["pose_covariance"] = np.asarray(d["pose_covariance"], np.float64)
    return Profile(**d)


def codec_figures(profile: Profile, seconds: float) -> dict[str, float]:
    """Encode/decode rates of the triscan codec and of the pickle and JSON baselines."""
    data = encode(profile)
    assert decode(data) == profile
    pick = pickle.dumps(profile, protocol=5)
    js = _json_encode(profile)
    assert _json_decode(js) == profile
    out = {
        "message_bytes": len(data),
        "encode_per_s": _rate(lambda: encode(profile), seconds),
        "decode_per_s": _rate(lambda: decode(data), seconds),
        "pickle_bytes": len(pick),
        "pickle_encode_per_s": _rate(lambda: pickle.dumps(profile, protocol=5), seconds),
        "pickle_decode_per_s": _rate(lambda: pickle.loads(pick), seconds),
        "json_bytes": len(js),
        "json_encode_per_s": _rate(lambda: _json_encode(profile), seconds / 2),
        "json_decode_per_s": _rate(lambda: _json_decode(js), seconds / 2),
    }
    both = 1.0 / (1.0 / out["encode_per_s"] + 1.0 / out["decode_per_s"])
    pickle_both = 1.0 / (1.0 / out["pickle_encode_per_s"] + 1.0 / out["pickle_decode_per_s"])
    json_both = 1.0 / (1.0 / out["json_encode_per_s"] + 1.0 / out["json_decode_per_s"])
    out.update(
        encode_decode_per_s=both,
        pickle_encode_decode_per_s=pickle_both,
        json_encode_decode_per_s=json_both,
        ratio_vs_pickle=both / pickle_both,
        ratio_vs_json=both / json_both,
    )
    return out


class _Sink:
    """Subscriber callback: decode each Profile, count it, note its latency.

    Latency is receipt time minus the Profile's ``capture_time_ns``, which the publisher
    stamps just before ``put`` (both processes read the same system clock).
    """

    def __init__(self, expected: int) -> None:
        self.expected = expected
        self.count = 0
        self.bytes = 0
        self.latencies_ns: list[int] = []
        self.t_first = 0.0
        self.t_last = 0.0
        self.done = threading.Event()

    def __call__(self, sample: zenoh.Sample) -> None:
        now_ns = time.time_ns()
        data = sample.payload.to_bytes()
        msg = decode(data)
        assert isinstance(msg, Profile)
        self.latencies_ns.append(now_ns - msg.capture_time_ns)
        if self.count == 0:
            self.t_first = time.perf_counter()
        self.count += 1
        self.bytes += len(data)
        self.t_last = time.perf_counter()
        if self.count >= self.expected:
            self.done.set()


def _publish(endpoint: str, count: int, points: int, block: bool, rate_hz: float, keys_dir: str | None = None) -> int:
    """The publishing side, run in its own process (a robot): put ``count`` Profiles.

    Each Profile is encoded beforehand; its ``capture_time_ns`` is stamped in place just
    before ``put`` (``rate_hz`` 0: as fast as possible). With ``keys_dir``, over mutual TLS as
    that robot.
    """
    profile = random_profile(np.random.default_rng(0), points)
    base = bytearray(encode(profile))
    key = keys.profile_key(FLEET, profile.robot_id)
    identity = None if keys_dir is None else KeyFolder.load(Path(keys_dir))
    with open_session(client_config([endpoint], identity=identity)) as session:
        pub = data_publisher(session, key) if block else session.declare_publisher(key)
        if not wait_for_subscribers(pub, 20.0):
            return 1
        time.sleep(0.2)
        t0 = time.perf_counter()
        for i in range(count):
            if rate_hz > 0:
                while time.perf_counter() < t0 + i / rate_hz:
                    time.sleep(0.0002)
            struct.pack_into("<QQ", base, _SEQ_OFFSET, i, time.time_ns())
            pub.put(bytes(base))
        time.sleep(0.5)  # let the last samples leave before the session closes
        pub.undeclare()
    return 0


_SEQ_OFFSET = 24  # seq u64 then capture_time_ns u64 (docs/protocol.md)


def _stream(
    endpoint: str, sub_session: zenoh.Session, count: int, points: int, *, block: bool,
    rate_hz: float = 0.0, keys_dir: Path | None = None,
) -> _Sink:  # fmt: skip
    """Run a publisher process against a subscriber here; return the sink once it is done."""
    sink = _Sink(count)
    sub = sub_session.declare_subscriber(keys.profile_key(FLEET, "r1"), sink)
    cmd = [sys.executable, "-m", "triscan.tools.bench_protocol", "--publish", endpoint,
           "--count", str(count), "--points", str(points), "--latency-rate", str(rate_hz)]  # fmt: skip
    if not block:
        cmd.append("--drop")
    if keys_dir is not None:
        cmd += ["--keys", str(keys_dir)]
    try:
        proc = subprocess.run(cmd, check=False, timeout=300, capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"publisher failed ({proc.returncode}): {proc.stderr[-2000:]}")
        sink.done.wait(timeout=5.0)
        return sink
    finally:
        sub.undeclare()


def zenoh_figures(points: int, count: int, latency_count: int, latency_rate: float) -> dict[str, float | int]:
    """Throughput and latency through an embedded router, and the DROP baseline.

    The router and the subscriber (which decodes every Profile, as the fusion service does)
    run in this process; each publisher runs in its own process, as a robot does.
    """
    endpoint = local_endpoint()
    with (
        open_session(router_config([endpoint])),
        open_session(client_config([endpoint])) as sub_session,
    ):
        sink = _stream(endpoint, sub_session, count, points, block=True)
        elapsed = max(sink.t_last - sink.t_first, 1e-9)
        out: dict[str, float | int] = {
            "zenoh_profiles_per_s": (sink.count - 1) / elapsed,
            "zenoh_mb_per_s": sink.bytes / elapsed / 1e6,
            "zenoh_sent": count,
            "lost": count - sink.count,
        }
        drop = _stream(endpoint, sub_session, count, points, block=False)
        out["drop_baseline_profiles_per_s"] = (drop.count - 1) / max(drop.t_last - drop.t_first, 1e-9)
        out["drop_baseline_lost"] = count - drop.count
        lat = _stream(endpoint, sub_session, latency_count, points, block=True,
                      rate_hz=latency_rate)  # fmt: skip
        ms = np.asarray(lat.latencies_ns, dtype=np.float64) / 1e6
        out["latency_rate_hz"] = latency_rate
        out["latency_p50_ms"] = float(np.percentile(ms, 50)) if ms.size else float("nan")
        out["latency_p99_ms"] = float(np.percentile(ms, 99)) if ms.size else float("nan")
        out["latency_max_ms"] = float(ms.max()) if ms.size else float("nan")
        out["latency_lost"] = latency_count - lat.count
        out["lost"] = int(out["lost"]) + int(out["latency_lost"])
    return out


def _latency(sink: _Sink, sent: int, prefix: str) -> dict[str, float | int]:
    ms = np.asarray(sink.latencies_ns, dtype=np.float64) / 1e6
    nan = float("nan")
    return {f"{prefix}p50_ms": float(np.percentile(ms, 50)) if ms.size else nan,
            f"{prefix}p99_ms": float(np.percentile(ms, 99)) if ms.size else nan,
            f"{prefix}max_ms": float(ms.max()) if ms.size else nan, f"{prefix}lost": sent - sink.count}


def _connect_ms(endpoint: str, identity: KeyFolder | None, n: int = 10) -> float:
    """Median time to open (and see connected) a client session on ``endpoint``, ms."""
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        with open_session(client_config([endpoint], identity=identity)):
            times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def tls_figures(points: int, count: int, latency_count: int, latency_rate: float,
                rounds: int = 2) -> dict[str, float | int]:
    """The stream and the latency of :func:`zenoh_figures` over mutual TLS with access control,
    then over plain TCP in the same run (the baseline), and the session opening times.

    The subscriber is the router's own session, as in the fusion service: each Profile crosses
    one link, robot to base station, encrypted once. The streams alternate TLS, TCP for
    ``rounds`` rounds; the best rate of each is kept and every loss counted.
    """
    from triscan.protocol.pki import FleetCA
    from triscan.protocol.session import secure_router_config

    out: dict[str, float | int] = {}
    with tempfile.TemporaryDirectory(prefix="triscan-bench-keys-") as tmp:
        ca = FleetCA.init(Path(tmp) / "ca", FLEET)
        ca.issue("base", "base", ("127.0.0.1",))
        ca.issue("r1")
        base = KeyFolder.load(ca.dir / "base")
        for round_ in range(rounds):  # alternated, so a slow moment of the machine does not pick the winner
            for proto in ("tls", "tcp"):
                if proto == "tls":
                    endpoint = "tls/" + local_endpoint().split("/", 1)[1]
                    robot = KeyFolder.load(ca.dir / "r1")
                    router_settings, identity, keys_dir = secure_router_config(base, [endpoint]), robot, robot.dir
                else:
                    endpoint = local_endpoint()
                    router_settings, identity, keys_dir = router_config([endpoint]), None, None
                with open_session(router_settings) as sub_session:
                    sink = _stream(endpoint, sub_session, count, points, block=True, keys_dir=keys_dir)
                    rate = (sink.count - 1) / max(sink.t_last - sink.t_first, 1e-9)
                    out[f"{proto}_profiles_per_s"] = max(rate, float(out.get(f"{proto}_profiles_per_s", 0.0)))
                    out[f"{proto}_stream_lost"] = int(out.get(f"{proto}_stream_lost", 0)) + count - sink.count
                    if round_ == 0:
                        lat = _stream(endpoint, sub_session, latency_count, points, block=True, rate_hz=latency_rate,
                                      keys_dir=keys_dir)
                        out |= _latency(lat, latency_count, f"{proto}_")
                        out[f"{proto}_connect_ms"] = _connect_ms(endpoint, identity)
    out["tls_vs_tcp"] = float(out["tls_profiles_per_s"]) / max(float(out["tcp_profiles_per_s"]), 1e-9)
    for proto in ("tls", "tcp"):
        out[f"{proto}_lost"] = int(out[f"{proto}_stream_lost"]) + int(out[f"{proto}_lost"])
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the protocol benchmark; print figures (or one JSON object with ``--json``)."""
    parser = argparse.ArgumentParser(prog="triscan-bench protocol", description=plain(__doc__),
                                     formatter_class=HelpFormatter)  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--points", type=int, default=640, help="points per Profile (default 640)")
    parser.add_argument("--count", type=int, default=20_000,
                        help="Profiles streamed through Zenoh (default 20000)")  # fmt: skip
    parser.add_argument("--latency-count", type=int, default=2000,
                        help="paced Profiles for the latency figures (default 2000)")  # fmt: skip
    parser.add_argument("--latency-rate", type=float, default=1000.0,
                        help="pace of the latency Profiles, per second (default 1000)")  # fmt: skip
    parser.add_argument("--seconds", type=float, default=2.0,
                        help="time spent on each codec rate, s (default 2)")  # fmt: skip
    parser.add_argument("--publish", metavar="ENDPOINT", help=argparse.SUPPRESS)
    parser.add_argument("--drop", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--keys", help=argparse.SUPPRESS)
    parser.add_argument("--no-tls", action="store_true", help="skip the TLS figures")
    examples(parser, "triscan-bench protocol --count 5000")
    args = parser.parse_args(argv)
    if args.publish:  # the publisher process of zenoh_figures
        return _publish(args.publish, args.count, args.points, not args.drop, args.latency_rate, args.keys)

    profile = random_profile(np.random.default_rng(0), args.points)
    result: dict[str, Any] = {"points_per_profile": args.points}
    result.update(codec_figures(profile, args.seconds))
    result.update(zenoh_figures(args.points, args.count, args.latency_count, args.latency_rate))
    result["goal_codec_met"] = result["encode_decode_per_s"] >= 50_000
    result["goal_zenoh_met"] = result["zenoh_profiles_per_s"] >= 20_000 and result["lost"] == 0
    if not args.no_tls:
        result.update(tls_figures(args.points, args.count, args.latency_count, args.latency_rate))
        result["goal_tls_met"] = result["tls_vs_tcp"] >= 0.8 and result["tls_lost"] == 0
    if args.json:
        print(json.dumps(result))
        return 0
    r = result
    print(
        f"Profile of {args.points} points: {r['message_bytes']} B "
        f"(pickle {r['pickle_bytes']} B, JSON {r['json_bytes']} B)"
    )
    print(
        f"encode         {r['encode_per_s']:>12,.0f} msg/s   pickle {r['pickle_encode_per_s']:>10,.0f}"
        f"   JSON {r['json_encode_per_s']:>8,.0f}"
    )
    print(
        f"decode         {r['decode_per_s']:>12,.0f} msg/s   pickle {r['pickle_decode_per_s']:>10,.0f}"
        f"   JSON {r['json_decode_per_s']:>8,.0f}   (triscan validates every field)"
    )
    print(
        f"encode+decode  {r['encode_decode_per_s']:>12,.0f} msg/s   x{r['ratio_vs_pickle']:.2f} "
        f"vs pickle, x{r['ratio_vs_json']:.1f} vs JSON   (goal >= 50,000)"
    )
    print(
        f"zenoh via router {r['zenoh_profiles_per_s']:>10,.0f} profiles/s  "
        f"{r['zenoh_mb_per_s']:.1f} MB/s  lost {r['lost']} of {r['zenoh_sent']}  (goal >= 20,000, 0 lost)"
    )
    print(
        f"  baseline default put (DROP): {r['drop_baseline_profiles_per_s']:,.0f} profiles/s, "
        f"lost {r['drop_baseline_lost']}"
    )
    print(
        f"latency at {r['latency_rate_hz']:.0f}/s: p50 {r['latency_p50_ms']:.3f} ms  "
        f"p99 {r['latency_p99_ms']:.3f} ms  max {r['latency_max_ms']:.3f} ms"
    )
    if not args.no_tls:
        print(
            f"mutual TLS + ACL {r['tls_profiles_per_s']:>10,.0f} profiles/s  vs plain TCP "
            f"{r['tcp_profiles_per_s']:,.0f} in the same run: x{r['tls_vs_tcp']:.2f}  lost {r['tls_lost']}  "
            f"(goal >= x0.8, 0 lost)"
        )
        print(
            f"  latency at {r['latency_rate_hz']:.0f}/s: TLS p50 {r['tls_p50_ms']:.3f} ms p99 {r['tls_p99_ms']:.3f} ms"
            f"  TCP p50 {r['tcp_p50_ms']:.3f} ms p99 {r['tcp_p99_ms']:.3f} ms"
        )
        print(f"  session open: TLS {r['tls_connect_ms']:.1f} ms  TCP {r['tcp_connect_ms']:.1f} ms (median of 10)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
