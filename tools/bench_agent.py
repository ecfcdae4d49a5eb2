"""``triscan-bench agent``: the robot node's profiles/s, capture→publish latency and CPU share.

The node runs as it does on a robot — the simulated MCU on a real pty (pyserial), Zenoh to a
router in another process, where a subscriber decodes every Profile — but its camera replays
frames rendered before the measurement (``paper_table1``, robot r1, rear scanner, 640x480),
chosen by what the firmware says at each frame time (laser on or off, joint angle), so the
rendering cost is measured apart and kept out of the node's figures:

- ``render_ms_per_pair``: rendering one ON/OFF pair (the simulator's cost, not the node's);
- ``max_pairs_per_s``: shots back to back with a camera that never waits (laser ON, flush,
  grab, laser OFF, flush, grab, odometry, stripe, triangulation, encoding, publish) — the
  node's own ceiling;
- ``paced``: the same on the firmware's 30 frames/s clock (a pair takes 4 frames with one
  frame flushed after each laser change): pairs/s, the node's CPU share of one core
  (process CPU time minus the firmware thread's, per wall second), and the latencies;
- ``sweep_profiles_per_s``: a joint sweep at 30 frames/s with the default 50 ms settling;
- ``cpu_share_at_30_pairs_s``: CPU per pair × 30 pairs/s (goal < 0.20 of one core);
- baseline, same run: the render-only cost (``ratio_render_to_node_cpu``) and the stripe stage
  of the node next to the paper's baseline stripe (``triscan.tools.paper_pipeline``).

Latencies: ``publish_latency`` from the OFF frame's capture to the Profile handed to Zenoh
(node side); ``delivery_latency`` from the ON frame's capture time in the Profile to its
arrival at the subscriber (includes the OFF frame's wait).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from triscan.protocol.cli import examples, plain

FLEET = "bench"
ROBOT = "r1"
SCENE = "paper_table1"


# ----------------------------------------------------------------------------- the subscriber process


def _subscriber(endpoint: str) -> int:
    """Child: a router on ``endpoint`` and a subscriber; prints latencies as JSON at EOF on stdin."""
    from triscan.protocol import Profile, decode, keys
    from triscan.protocol.session import open_session, router_config

    lat_ms: list[float] = []
    seqs: list[int] = []
    lock = threading.Lock()

    def on_sample(sample: Any) -> None:
        now = time.time_ns()
        msg = decode(sample.payload.to_bytes())
        if isinstance(msg, Profile):
            with lock:
                lat_ms.append((now - msg.capture_time_ns) / 1e6)
                seqs.append(msg.seq)

    with open_session(router_config([endpoint])) as session:
        sub = session.declare_subscriber(keys.profile_key(FLEET, ROBOT), on_sample)
        print("ready", flush=True)
        for line in sys.stdin:
            if line.strip() == "report":
                with lock:
                    print(json.dumps({"latency_ms": lat_ms, "seqs": seqs}), flush=True)
                    lat_ms.clear()
                    seqs.clear()
        sub.undeclare()
    return 0


# ----------------------------------------------------------------------------- the replayed camera


class CachedRenderer:
    """Stands in for a :class:`~triscan.sim_scenes.render.Renderer`: frames rendered in advance,
    looked up by the nearest joint angle and the laser state."""

    def __init__(self, renderer: Any, joints_rad: np.ndarray) -> None:
        self.scanner = renderer.scanner
        self.width_px = renderer.width_px
        self.height_px = renderer.height_px
        self.joints_rad = np.asarray(joints_rad, dtype=np.float64)
        self.frames: dict[tuple[int, bool], np.ndarray] = {}
        t0 = time.perf_counter()
        for i, q in enumerate(self.joints_rad):
            for on in (True, False):
                self.frames[(i, on)] = renderer.render_frame(float(q), on)[0]
        self.render_s_per_pair = (time.perf_counter() - t0) / len(self.joints_rad)

    def render_frame(self, joint_rad: float, laser_on: bool, **_: Any) -> tuple[np.ndarray, None]:
        i = int(np.argmin(np.abs(self.joints_rad - joint_rad)))
        return self.frames[(i, bool(laser_on))], None


def _cpu_s(fw_thread: threading.Thread | None) -> tuple[float, float]:
    """(process CPU s, the firmware thread's CPU s)."""
    fw = 0.0
    if fw_thread is not None and fw_thread.ident is not None:
        fw = time.clock_gettime(time.pthread_getcpuclockid(fw_thread.ident))
    return time.process_time(), fw


def _pct(values: list[float] | np.ndarray, q: float) -> float:
    return round(float(np.percentile(values, q)), 2) if len(values) else math.nan


# ----------------------------------------------------------------------------- the measurement


def run(seconds: float = 4.0, shots_n: int = 60, sweep: str = "-10:10:1") -> dict[str, Any]:
    """Measure; returns the figures (see the module docstring)."""
    from triscan.agent.heads import make_heads
    from triscan.agent.mcu import SerialMcuLink
    from triscan.agent.node import Agent
    from triscan.agent.settings import AgentSettings
    from triscan.agent.stripe import extract_stripe
    from triscan.agent.sweep import SweepPlan
    from triscan.protocol.session import client_config, local_endpoint, open_session
    from triscan.sim_scenes.camera import SimCamera
    from triscan.sim_scenes.mcu_sim import FirmwareSettings
    from triscan.sim_scenes.plugin import FirmwareClockCamera, SimRobot
    from triscan.tools.paper_pipeline import paper_stripe

    endpoint = local_endpoint()
    child = subprocess.Popen([sys.executable, "-m", "triscan.tools.bench_agent", "--subscriber", endpoint],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert child.stdout is not None and child.stdin is not None
    if child.stdout.readline().strip() != "ready":
        raise RuntimeError("the subscriber process did not start")

    def report() -> dict[str, list[float]]:
        time.sleep(0.3)  # the last samples in flight
        assert child.stdin is not None and child.stdout is not None
        child.stdin.write("report\n")
        child.stdin.flush()
        out: dict[str, list[float]] = json.loads(child.stdout.readline())
        return out

    plan = SweepPlan.parse(sweep)
    spool_root = Path(tempfile.mkdtemp(prefix="triscan-bench-agent-"))  # each node its own spool
    settings = AgentSettings(robot_id=ROBOT, fleet=FLEET, sweep=plan, spool_dir=spool_root / "n0")
    nodes = iter(range(1, 10**6))
    session = open_session(client_config([endpoint]))
    cache: CachedRenderer | None = None
    res: dict[str, Any] = {"scene": SCENE, "robot": ROBOT, "cpus": os.cpu_count()}

    def node(frame_period_s: float) -> tuple[Any, Agent, FirmwareClockCamera, threading.Thread]:
        """A simulated robot with pre-rendered frames and an Agent on it."""
        nonlocal cache
        sim = SimRobot(SCENE, ROBOT, seed=1, realtime=True,
                       firmware_settings=FirmwareSettings(frame_period_s=frame_period_s))
        if cache is None:
            cache = CachedRenderer(sim.renderer("rear"), np.concatenate([plan.angles_rad(), [0.0]]))
        sim_cam = SimCamera(cache, sim.firmware, t0_ns=sim.firmware.now_ns())
        camera = FirmwareClockCamera(sim_cam, sim.firmware, realtime=True)
        heads = make_heads(("rear",), {"rear": camera}, {"rear": sim.geometry("rear")}, None)
        agent = Agent(dataclasses.replace(settings, spool_dir=spool_root / f"n{next(nodes)}"), session,
                      SerialMcuLink(sim.serial_port), heads)
        deadline = time.monotonic() + 10
        while not agent._listening() and time.monotonic() < deadline:
            time.sleep(0.01)
        agent._move_joint(0.0, 0.05)
        return sim, agent, camera, sim.pty._thread  # the firmware thread's CPU is the simulator's

    def shots(
        agent: Agent, n: int | None, wall_s: float | None, fw_thread: threading.Thread
    ) -> tuple[int, float, float]:
        """Shots back to back: (pairs, wall s, node CPU s)."""
        head = agent.heads["rear"]
        agent.counters.publish_latency_s.clear()
        c0, f0 = _cpu_s(fw_thread)
        t0 = time.perf_counter()
        k = 0
        while (n is not None and k < n) or (wall_s is not None and time.perf_counter() - t0 < wall_s):
            agent.publish_profile(agent.capture_profile(head, 0.0, 0))
            k += 1
        wall = time.perf_counter() - t0
        c1, f1 = _cpu_s(fw_thread)
        return k, wall, (c1 - c0) - (f1 - f0)

    def paced(agent: Agent, camera: FirmwareClockCamera, fw_thread: threading.Thread) -> dict[str, Any]:
        camera.realtime = True
        camera.resync()
        k, wall, cpu = shots(agent, None, seconds, fw_thread)
        lat = [x * 1e3 for x in agent.counters.publish_latency_s]
        sub = report()
        return {
            "frames_per_s": round(1e9 / camera.firmware.frame_period_ns, 1), "flush_frames": settings.flush_frames,
            "pairs": k, "pairs_per_s": round(k / wall, 2),
            "cpu_share": round(cpu / wall, 3), "cpu_ms_per_pair": round(cpu / k * 1e3, 2),
            "publish_latency_ms_p50": _pct(lat, 50), "publish_latency_ms_p95": _pct(lat, 95),
            "delivery_latency_ms_p50": _pct(sub["latency_ms"], 50),
            "delivery_latency_ms_p95": _pct(sub["latency_ms"], 95),
            "received": len(sub["seqs"]), "in_order": sub["seqs"] == sorted(sub["seqs"]),
        }

    sims: list[Any] = []
    agents: list[Agent] = []
    try:
        # the 30 frames/s camera: ceiling (a camera that never waits), paced, a joint sweep
        sim, agent, camera, fw_thread = node(1.0 / 30.0)
        sims.append(sim)
        agents.append(agent)
        assert cache is not None
        res.update(width_px=cache.width_px, height_px=cache.height_px,
                   render_ms_per_pair=round(cache.render_s_per_pair * 1e3, 2))
        camera.realtime = False
        shots(agent, 5, None, fw_thread)  # warm up
        report()
        k, wall, cpu = shots(agent, shots_n, None, fw_thread)
        sub = report()
        res["max_pairs_per_s"] = round(k / wall, 1)
        res["cpu_ms_per_pair"] = round(cpu / k * 1e3, 2)
        res["unpaced_received"] = len(sub["seqs"])
        res["paced_30fps"] = paced(agent, camera, fw_thread)
        t0 = time.perf_counter()
        done = agent.run_sweep("rear", plan)
        wall = time.perf_counter() - t0
        sub = report()
        res["sweep"] = str(plan)
        res["sweep_profiles_per_s"] = round(done.profiles / wall, 2)
        res["sweep_received"] = len(sub["seqs"])
        res["link"] = agent.link_counters()
        agent.close(drain_s=2.0)
        # 30 pairs/s: a 120 frames/s camera clock, so 4 frames per pair make 30 pairs/s
        sim, agent, camera, fw_thread = node(1.0 / 120.0)
        sims.append(sim)
        agents.append(agent)
        res["paced_30_pairs_s"] = paced(agent, camera, fw_thread)
        res["cpu_share_at_30_pairs_s"] = res["paced_30_pairs_s"]["cpu_share"]
        agent.close(drain_s=2.0)
        # baseline: the stripe stage alone, the node's and the paper's, on the same pairs
        pairs = [(cache.frames[(i, True)], cache.frames[(i, False)]) for i in range(len(cache.joints_rad))]
        for name, fn in (("stripe_ms_per_pair", lambda on, off: extract_stripe(on, off, settings.stripe)),
                         ("paper_stripe_ms_per_pair", paper_stripe)):
            t0 = time.perf_counter()
            for on, off in pairs:
                fn(on, off)
            res[name] = round((time.perf_counter() - t0) / len(pairs) * 1e3, 2)
        res["ratio_render_to_node_cpu"] = round(res["render_ms_per_pair"] / res["cpu_ms_per_pair"], 2)
        res["ratio"] = res["ratio_render_to_node_cpu"]  # against the render-only baseline
        res["goal_cpu_share"] = 0.20
        res["goal_met"] = bool(res["cpu_share_at_30_pairs_s"] < 0.20 and res["paced_30_pairs_s"]["pairs_per_s"] > 29)
    finally:
        for agent in agents:
            agent.close(drain_s=0.5)
        session.close()
        shutil.rmtree(spool_root, ignore_errors=True)
        for sim in sims:
            sim.close()
        if child.stdin is not None:
            child.stdin.close()
        try:
            child.wait(10)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()
    return res


def _print(res: dict[str, Any]) -> None:
    print(f"triscan-agent node, {res['scene']} {res['robot']} rear {res['width_px']}x{res['height_px']}, "
          f"{res['cpus']} CPUs; frames pre-rendered (rendering apart), MCU on a pty, Zenoh to another process")
    print(f"  rendering (simulator, not node):   {res['render_ms_per_pair']:7.2f} ms/pair")
    print(f"  node ceiling (camera never waits): {res['max_pairs_per_s']:7.1f} pairs/s, "
          f"{res['cpu_ms_per_pair']:.2f} ms CPU/pair")
    for key, what in (("paced_30fps", "30 frames/s camera"), ("paced_30_pairs_s", "30 pairs/s (120 frames/s clock)")):
        p = res[key]
        print(f"  {what}, flush {p['flush_frames']}: {p['pairs_per_s']:.2f} pairs/s, node CPU "
              f"{p['cpu_share'] * 100:.1f} % of one core ({p['cpu_ms_per_pair']:.2f} ms/pair)")
        print(f"      capture->publish (OFF frame -> Zenoh) p50 {p['publish_latency_ms_p50']} ms, "
              f"p95 {p['publish_latency_ms_p95']} ms; ON frame -> subscriber p50 {p['delivery_latency_ms_p50']} ms, "
              f"p95 {p['delivery_latency_ms_p95']} ms; {p['received']}/{p['pairs']} received, in order {p['in_order']}")
    print(f"  CPU share at 30 pairs/s: {res['cpu_share_at_30_pairs_s'] * 100:.1f} % of one core "
          f"(goal < 20 %: {'met' if res['goal_met'] else 'NOT met'})")
    print(f"  sweep {res['sweep']}: {res['sweep_profiles_per_s']:.2f} profiles/s")
    print(f"  baseline: stripe stage {res['stripe_ms_per_pair']} ms/pair vs the paper's "
          f"{res['paper_stripe_ms_per_pair']} ms/pair; rendering / node CPU per pair = "
          f"{res['ratio_render_to_node_cpu']} x")


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``triscan-bench agent``."""
    p = argparse.ArgumentParser(prog="triscan-bench agent", description=plain(__doc__.splitlines()[0]))
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--seconds", type=float, default=4.0, help="length of the paced measurement, s (default 4)")
    p.add_argument("--shots", type=int, default=60, help="pairs of the unpaced measurement (default 60)")
    p.add_argument("--sweep", default="-10:10:1", help="sweep plan FROM:TO:STEP in degrees (default -10:10:1)")
    p.add_argument("--subscriber", metavar="ENDPOINT", help=argparse.SUPPRESS)
    examples(p, "triscan-bench agent --seconds 5")
    args = p.parse_args(argv)
    if args.subscriber:
        return _subscriber(args.subscriber)
    if not (args.seconds > 0 and args.shots >= 1):
        print("triscan-bench agent: expected --seconds > 0 and --shots >= 1", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.WARNING)
    from triscan.agent.cli import configure_process

    configure_process()  # the node's process as triscan-agent sets it up
    res = run(args.seconds, args.shots, args.sweep)
    if args.json:
        print(json.dumps(res))
    else:
        _print(res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
