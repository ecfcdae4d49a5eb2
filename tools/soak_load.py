"""The soak's load generator: several robots' recorded Profiles replayed through the agent's own link.

``python -m triscan.tools.soak_load --connect ENDPOINT --robots r1,r2 --fleet-size 32 --seconds 600
--spool-dir DIR --result FILE.json [--keys-dir DIR | --insecure]`` — started by ``triscan-bench soak``
(:mod:`triscan.tools.bench_soak`), one process per several robots (2 cores cannot run 32 renderers).

Each robot is what a real one is on the wire: its own Zenoh session (its own certificate on a
secured fleet), its liveliness token, a :class:`~triscan.agent.link.RobotLink` (data publishers
RELIABLE with congestion control BLOCK, the outbox with its spool and unacknowledged store, the
service's acknowledgements) and a ``cmd/**`` queryable answering ``resend``. Its Profiles come from
one sweep of a synthetic robot (:func:`triscan.tools.bench_fusion.sweep`: the same surfaces every
sweep, so the map stops growing once covered), re-stamped per send with a new sequence number,
sweep id and capture time, and handed to the link at ``--rate-hz`` on a fixed schedule (robot
``g`` of the fleet offset by ``g / (rate · fleet size)`` s); a SweepDone ends every sweep (and the
last, partial one).

Protocol with the parent: the process prints ``ready`` on stdout once every link has a matching
subscriber and has seen the service's liveliness, then waits for one line ``go T0`` on stdin,
``T0`` a ``time.monotonic()`` value (the system-wide monotonic clock: the same in every process of
the machine) at which the schedule starts. After the last put it waits (``--ack-wait-s``) until
the service acknowledged everything and writes ``--result``: counts, and per minute of put time
the latencies from each Profile's hand-over to the link to the arrival of the FusionAck that
covers it, ms. It exits when its parent does.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from triscan.agent.link import RobotLink
from triscan.protocol import FusionAck, Profile, SweepDone, encode, keys
from triscan.protocol.cli import HelpFormatter, add_log_level, configure_logging, examples, plain

log = logging.getLogger(__name__)

FLEET = "soak"


@dataclass
class LatencyBook:
    """Hand-over times of one robot's Profiles not yet acknowledged, and the latencies of those that are.

    ``put(seq, t)`` and ``acked(through, t)`` may come from different threads. Latencies are kept
    per minute of their put time since ``t0`` (s on the monotonic clock), ms.
    """

    t0: float
    window_s: float = 60.0
    waiting: deque[tuple[int, float]] = field(default_factory=deque)
    by_window: dict[int, list[float]] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def put(self, seq: int, t: float) -> None:
        with self.lock:
            self.waiting.append((seq, t))

    def acked(self, profiles_through: int, t: float) -> None:
        """An acknowledgement covering every ``seq < profiles_through`` arrived at ``t``."""
        with self.lock:
            while self.waiting and self.waiting[0][0] < profiles_through:
                _seq, put_at = self.waiting.popleft()
                w = max(0, int((put_at - self.t0) // self.window_s))
                self.by_window.setdefault(w, []).append(round(1e3 * (t - put_at), 2))


class LoadRobot:
    """One replayed robot: its session, link, liveliness token, resend queryable and Profiles."""

    def __init__(self, robot_id: str, index: int, fleet: str, endpoint: str, keys_dir: Path | None,
                 spool_dir: Path, sweep_profiles: list[Profile], reoffer_s: float) -> None:
        from triscan.protocol.session import client_config, declare_alive, open_session

        identity = None
        if keys_dir is not None:
            from triscan.protocol.pki import KeyFolder

            identity = KeyFolder.load(keys_dir / robot_id)
        self.robot_id = robot_id
        self.index = index
        self.fleet = fleet
        self.boot_id = int.from_bytes(os.urandom(8), "little") >> 1
        self.template = [replace(p, robot_id=robot_id, boot_id=self.boot_id) for p in sweep_profiles]
        self.book: LatencyBook | None = None
        self.session = open_session(client_config([endpoint], identity=identity))
        self.link = RobotLink(self.session, fleet, robot_id, self.boot_id, spool_dir / robot_id,
                              reoffer_s=reoffer_s, on_ack=self._on_ack)
        self._queryable = self.session.declare_queryable(keys.cmd_key(fleet, robot_id), self._on_query)
        self._token = declare_alive(self.session, fleet, robot_id)
        self.sent_profiles = 0
        self.sent_sweeps = 0
        self._sweep_first = 0
        self._sweep_points = 0
        self._sweep_start_ns = 0

    def _on_ack(self, msg: FusionAck) -> None:
        if self.book is not None and msg.boot_id == self.boot_id:
            self.book.acked(msg.profiles_through, time.monotonic())

    def _on_query(self, query: Any) -> None:
        """``cmd/resend`` as the agent answers it; every other command is refused (nothing to drive)."""
        key = str(query.key_expr)
        command = key.rsplit("/cmd/", 1)[-1]
        params = {str(k): str(v) for k, v in dict(query.parameters).items()}
        try:
            if command != "resend":
                raise ValueError(f"a replayed robot answers only resend, got {command!r}")
            query.reply(key, json.dumps(self.link.resend_command(params)))
        except (ValueError, KeyError) as exc:
            query.reply_err(json.dumps({"error": str(exc)}))

    def ready(self) -> bool:
        return self.link.listening() and self.link.outbox.service_seen

    def send(self, seq: int) -> None:
        """Profile ``seq`` (the ``seq % len(template)``-th of a sweep); a SweepDone after a sweep's last."""
        n = len(self.template)
        k = seq % n
        if k == 0:
            self._sweep_first, self._sweep_points, self._sweep_start_ns = seq, 0, time.time_ns()
        prof = replace(self.template[k], seq=seq, sweep_id=seq // n + 1, capture_time_ns=time.time_ns())
        payload = encode(prof)
        assert self.book is not None
        self.book.put(seq, time.monotonic())
        self.link.publish_profile(prof, payload)
        self.sent_profiles += 1
        self._sweep_points += prof.n_points
        if k == n - 1:
            self.end_sweep(seq)

    def end_sweep(self, last_seq: int) -> None:
        """The SweepDone of the sweep whose last Profile was ``last_seq``."""
        first = self._sweep_first
        done = SweepDone(robot_id=self.robot_id, boot_id=self.boot_id, sweep_id=first // len(self.template) + 1,
                         scanner="rear", first_seq=first, last_seq=last_seq, profiles=last_seq - first + 1,
                         points=self._sweep_points, frames_dropped=0, start_time_ns=self._sweep_start_ns,
                         duration_s=(time.time_ns() - self._sweep_start_ns) * 1e-9)
        self.link.publish_sweep(done)
        self.sent_sweeps += 1

    def close(self) -> None:
        self.link.close()
        for entity in (self._token, self._queryable):
            try:
                entity.undeclare()
            except Exception as exc:
                log.debug("undeclare: %s", exc)
        try:
            self.session.close()
        except Exception as exc:  # zenoh: "close operation timed out" with a router that is far behind
            log.warning("robot %s: closing its session: %s", self.robot_id, exc)


def build_robots(args: argparse.Namespace) -> list[LoadRobot]:
    """This process's robots, their sweeps computed as ``triscan-bench fusion`` does (seeded per robot)."""
    from triscan.tools.bench_fusion import ScanSettings, arena_scene, fleet_robots, sweep

    names = [r for r in args.robots.split(",") if r]
    fleet = fleet_robots(args.fleet_size, np.random.default_rng(args.seed))
    by_name = {r.robot_id: (i, r) for i, r in enumerate(fleet)}
    scene = arena_scene()
    scan = ScanSettings(profiles=args.profiles, points=args.points)
    robots = []
    for name in names:
        if name not in by_name:
            raise ValueError(f"--robots: expected names r1..r{args.fleet_size}, got {name!r}")
        i, synthetic = by_name[name]
        profiles = sweep(scene, synthetic, np.random.default_rng([args.seed, i]), scan).profiles
        robots.append(LoadRobot(name, i, args.fleet, args.connect, args.keys_dir, args.spool_dir, profiles,
                                args.reoffer_s))
    return robots


def run(robots: list[LoadRobot], t0: float, rate_hz: float, seconds: float, fleet_size: int,
        stop: threading.Event, progress_s: float = 10.0) -> dict[str, float]:
    """Hand every robot's Profiles to its link on the schedule from ``t0`` until ``t0 + seconds``: a
    link that blocks (congestion control BLOCK: the service's router is not taking them) delays the
    rest, and what the schedule's end leaves unsent is not sent. Returns how late it ran."""
    count = max(1, round(rate_hz * seconds))
    end = t0 + seconds
    late: list[float] = []
    next_log = t0 + progress_s
    for r in robots:
        r.book = LatencyBook(t0)
    j = 0
    for j in range(count):
        stop_at = -1
        for r in robots:
            at = t0 + (j + r.index / fleet_size) / rate_hz
            delay = at - time.monotonic()
            if delay > 0:
                if stop.wait(delay):
                    break
            else:
                late.append(-delay)
                if time.monotonic() >= end:  # behind, and the run is over
                    stop_at = j
                    break
            r.send(j)
        if stop.is_set() or stop_at >= 0:
            if stop_at >= 0:
                log.warning("the run's end reached %.0f s behind the schedule: %d of %d profiles per robot handed "
                            "over", max(late, default=0.0), j, count)
            break
        if time.monotonic() >= next_log:
            next_log += progress_s
            log.info("%.0f s: %d profiles handed over per robot of %d; %.2f s behind at worst",
                     time.monotonic() - t0, j + 1, count, max(late, default=0.0))
    for r in robots:  # the last sweep, cut short by the end of the run
        if r.sent_profiles and r.sent_profiles % len(r.template):
            r.end_sweep(r.sent_profiles - 1)
    return {"send_s": time.monotonic() - t0, "late_max_s": max(late, default=0.0),
            "late_p99_s": float(np.percentile(late, 99)) if late else 0.0,
            "late_share": len(late) / max(1, sum(r.sent_profiles for r in robots))}


def result_of(robots: list[LoadRobot], timing: dict[str, float], delivered: bool) -> dict[str, Any]:
    """What the parent reads: counts of this process's robots and their latencies by minute."""
    windows: dict[int, list[float]] = {}
    for r in robots:
        assert r.book is not None
        for w, lat in r.book.by_window.items():
            windows.setdefault(w, []).extend(lat)
    spools = [r.link.outbox.spool.stats for r in robots]
    pendings = [r.link.outbox.pending.stats for r in robots if r.link.outbox.pending is not None]
    return {
        "robots": [r.robot_id for r in robots],
        "sent_profiles": sum(r.sent_profiles for r in robots),
        "sent_by_robot": [r.sent_profiles for r in robots],
        "sent_sweeps": sum(r.sent_sweeps for r in robots),
        "puts_profile": sum(r.link.puts.get("profile", 0) for r in robots),
        "puts_sweep": sum(r.link.puts.get("sweep", 0) for r in robots),
        "resent": sum(r.link.outbox.resent for r in robots),
        "reoffered": sum(p.reoffered for p in pendings),
        "spooled": sum(s.spooled for s in spools),
        "spool_dropped": sum(s.dropped_oldest + s.dropped_unwritable for s in spools),
        "unacked_dropped": sum(p.dropped_oldest for p in pendings),
        "unacked_left": sum(p.entries for p in pendings),
        "not_acked_profiles": sum(len(r.book.waiting) for r in robots if r.book is not None),
        "delivered": delivered,
        "cpu_s": time.process_time(),
        "latency_ms_by_minute": [windows.get(w, []) for w in range(max(windows, default=-1) + 1)],
        **timing,
    }


def _exit_with_parent(parent: int, stop: threading.Event, grace_s: float = 5.0) -> None:
    """Stop when the parent is gone; exit hard if stopping takes longer than ``grace_s``."""
    while os.getppid() == parent:
        time.sleep(0.5)
    log.warning("the parent process is gone: stopping")
    stop.set()
    time.sleep(grace_s)
    os._exit(3)


def main(argv: list[str] | None = None) -> int:
    """Entry point (started by ``triscan-bench soak``)."""
    p = argparse.ArgumentParser(prog="python -m triscan.tools.soak_load", description=plain(__doc__),
                                formatter_class=HelpFormatter)
    p.add_argument("--connect", required=True, help="the fusion service's router endpoint")
    p.add_argument("--robots", required=True, help="comma-separated robot ids of this process (r1..rN)")
    p.add_argument("--fleet-size", type=int, required=True, help="robots in the whole soak (their schedule offsets)")
    p.add_argument("--fleet", default=FLEET)
    p.add_argument("--keys-dir", type=Path, default=None, help="the fleet's key folders (DIR/<robot>/); else plain")
    p.add_argument("--rate-hz", type=float, default=30.0, help="Profiles per second per robot (default 30)")
    p.add_argument("--seconds", type=float, required=True, help="length of the schedule, s")
    p.add_argument("--profiles", type=int, default=60, help="Profiles per sweep (default 60)")
    p.add_argument("--points", type=int, default=640, help="at most this many points per Profile (default 640)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--spool-dir", type=Path, required=True)
    p.add_argument("--reoffer-s", type=float, default=5.0, help="the agents' reoffer_s (default 5)")
    p.add_argument("--ack-wait-s", type=float, default=60.0, help="after the last put, wait this long for the "
                   "acknowledgements, s (default 60)")
    p.add_argument("--ready-timeout-s", type=float, default=60.0)
    p.add_argument("--result", type=Path, required=True, help="write the counts and latencies here (JSON)")
    add_log_level(p, default="INFO")
    examples(p, "python -m triscan.tools.soak_load --connect tcp/127.0.0.1:7447 --robots r1,r2 --fleet-size 2 "
             "--seconds 10 --spool-dir /tmp/spool --result /tmp/r.json")
    args = p.parse_args(argv)
    configure_logging(args.log_level)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda _s, _f: stop.set())
    threading.Thread(target=_exit_with_parent, args=(os.getppid(), stop), name="parent-watch", daemon=True).start()
    robots: list[LoadRobot] = []
    try:
        robots = build_robots(args)
        deadline = time.monotonic() + args.ready_timeout_s
        while not all(r.ready() for r in robots):
            if time.monotonic() > deadline or stop.is_set():
                log.error("not every robot saw the fusion service within %.0f s", args.ready_timeout_s)
                return 2
            time.sleep(0.05)
        print("ready", flush=True)
        line = sys.stdin.readline().split()
        if len(line) != 2 or line[0] != "go":
            log.error("expected 'go T0' on stdin, got %r", " ".join(line))
            return 2
        timing = run(robots, float(line[1]), args.rate_hz, args.seconds, args.fleet_size, stop)
        if stop.is_set():  # told to stop (SIGTERM, the parent gone): no waiting for acknowledgements
            return 1
        deadline = time.monotonic() + args.ack_wait_s
        delivered = all([r.link.deliver(5.0, max(0.0, deadline - time.monotonic())) for r in robots])
        time.sleep(0.5)  # an acknowledgement on its way to the latency book
        result = result_of(robots, timing, delivered and not stop.is_set())
        args.result.write_text(json.dumps(result))
        log.info("done: %d profiles, %d sweeps, %d puts; delivered %s", result["sent_profiles"],
                 result["sent_sweeps"], result["puts_profile"] + result["puts_sweep"], delivered)
        return 0 if not stop.is_set() else 1
    finally:
        for r in robots:
            r.close()


if __name__ == "__main__":
    sys.exit(main())
