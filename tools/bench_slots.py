"""``triscan-bench slots``: two robots facing each other sweep at once, without and with laser time slots.

The scene is :func:`~triscan.sim_scenes.facing.facing_scene` (robot r2 450 mm in front of r1's rear
scanner, facing it, boxes between them). Both robots are simulated in this process (MCUs on ptys,
cameras rendering from their true poses and each seeing the other's laser as its MCU switches it)
and each runs the agent's own ``capture_profile`` over a sweep of ``--pairs`` joint angles, at the
same time, in two threads. Each run is done without a schedule (each lights its laser whenever it
captures) and with one (:mod:`triscan.protocol.slots`: slot 0 and 1 of 2, ``slot_frames`` each).
Per run:

- ``overlap_s``: how long both lasers were lit at once (from the MCUs' laser histories), s;
- ``false_points``: points of either robot, placed by its pose, more than 5 mm from every surface
  (a line of the other robot's triangulated on this one's plane lands off the surfaces), and their
  ``false_fraction`` of all points;
- ``competing_columns``: columns where the extractor found two lines and gave no point;
- ``pairs_per_s``: each robot's frame pairs per second (the schedule's cost), ``slot_overruns``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from triscan.protocol.cli import examples, plain

log = logging.getLogger("triscan.bench.slots")

#: the joint angles of each robot's sweep, degrees (its line on the floor 100–220 mm from its face;
#: the other robot's lines fall there too: issue 14's facing case)
JOINTS_DEG = (-24.0, -22.0, -20.0, -18.0, -16.0, -14.0, -12.0, -10.0)


def _lit_overlap_s(a: Any, b: Any, t0_ns: int, t1_ns: int) -> float:
    """Seconds within [t0, t1) both firmwares' rear lasers were lit (their laser histories)."""
    def intervals(fw: Any) -> list[tuple[int, int]]:
        hist = fw.laser_history("rear")
        out, start = [], None
        for ch in hist:
            if ch.on and start is None:
                start = ch.effective_ns
            elif not ch.on and start is not None:
                out.append((start, ch.effective_ns))
                start = None
        if start is not None:
            out.append((start, t1_ns))
        return [(max(s, t0_ns), min(e, t1_ns)) for s, e in out if e > t0_ns and s < t1_ns]

    total = 0
    for s1, e1 in intervals(a):
        for s2, e2 in intervals(b):
            total += max(0, min(e1, e2) - max(s1, s2))
    return total / 1e9


def run_facing(scheduled: bool, pairs: int, seed: int, workdir: Path, slot_frames: int = 4) -> dict[str, Any]:
    """One run of the two facing robots (module docstring)."""
    from triscan.agent.heads import make_heads
    from triscan.agent.kinematics import base2map
    from triscan.agent.mcu import SerialMcuLink
    from triscan.agent.node import Agent
    from triscan.agent.settings import AgentSettings
    from triscan.protocol.geometry import transform_points
    from triscan.protocol.session import local_endpoint, open_session, router_config
    from triscan.sim_scenes.facing import ROBOT_A, ROBOT_B, facing_scene
    from triscan.sim_scenes.plugin import SimRobot
    from triscan.tools.arena_gen import scene_to_toml
    from triscan.tools.truth import cloud_distance_m

    scene = facing_scene(seed)
    path = workdir / f"facing_{seed}.toml"
    path.write_text(scene_to_toml(scene))
    sims = {rid: SimRobot(str(path), rid, seed=seed + k, odometry_error=(0.0, 0.0, 0.0))
            for k, rid in enumerate((ROBOT_A, ROBOT_B))}
    sims[ROBOT_A].see_lasers_of(sims[ROBOT_B])
    sims[ROBOT_B].see_lasers_of(sims[ROBOT_A])
    agents: dict[str, Agent] = {}
    mcus = []
    got: dict[str, list[Any]] = {ROBOT_A: [], ROBOT_B: []}
    out: dict[str, Any] = {"scheduled": scheduled, "pairs": pairs, "slot_frames": slot_frames}
    try:
        with open_session(router_config([local_endpoint()])) as session:
            for k, (rid, sim) in enumerate(sims.items()):
                mcu = SerialMcuLink(sim.serial_port)
                mcus.append(mcu)
                heads = make_heads(("rear",), {"rear": sim.camera("rear")}, {"rear": sim.geometry("rear")}, None)
                settings = AgentSettings(robot_id=rid, fleet="slots", spool_dir=workdir / f"spool-{rid}-{scheduled}",
                                         laser_slot=(k, 2) if scheduled else None, slot_frames=slot_frames)
                agents[rid] = Agent(settings, session, mcu, heads)

            def sweep(rid: str) -> None:
                agent = agents[rid]
                head = agent.heads["rear"]
                for q in JOINTS_DEG[:pairs] if pairs <= len(JOINTS_DEG) else np.linspace(-24, -10, pairs):
                    joint = agent._move_joint(math.radians(float(q)), 0.05)
                    got[rid].append(agent.capture_profile(head, joint, 1))

            fw = sims[ROBOT_A].firmware
            t0 = fw.now_ns()
            w0 = time.perf_counter()
            threads = [threading.Thread(target=sweep, args=(rid,)) for rid in agents]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            wall = time.perf_counter() - w0
            t1 = fw.now_ns()
            out["overlap_s"] = _lit_overlap_s(sims[ROBOT_A].firmware, sims[ROBOT_B].firmware, t0, t1)
            out["pairs_per_s"] = pairs / wall
            out["competing_columns"] = sum(a.counters.competing_columns for a in agents.values())
            out["slot_overruns"] = sum(a.counters.slot_overruns for a in agents.values())
            for a in agents.values():
                a.close(drain_s=0.0)
    finally:
        for m in mcus:
            m.close()
        for sim in sims.values():
            sim.close()
    pts = []
    for profiles in got.values():
        for p in profiles:
            if p.n_points:
                pts.append(transform_points(base2map(p.pose.x_m, p.pose.y_m, p.pose.yaw_rad),
                                            p.points.astype(np.float64)))
    P = np.concatenate(pts) if pts else np.zeros((0, 3))
    d = cloud_distance_m(scene, P) if len(P) else np.zeros(0)
    out["points"] = len(P)
    out["false_points"] = int(np.sum(d > 0.005))
    out["false_fraction"] = float(np.mean(d > 0.005)) if len(d) else None
    return out


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``triscan-bench slots``."""
    p = argparse.ArgumentParser(prog="triscan-bench slots", description=plain(__doc__.split("\n\n")[0]))
    p.add_argument("--pairs", type=int, default=8, help="frame pairs per robot and run (default 8)")
    p.add_argument("--repeats", type=int, default=3, help="runs of each kind, seeds 0, 1, ... (default 3)")
    p.add_argument("--slot-frames", type=int, default=4, help="camera frames per slot (default 4)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    examples(p, "triscan-bench slots --repeats 1 --json")
    args = p.parse_args(argv)
    if not 2 <= args.pairs <= 64:
        p.error(f"--pairs: expected 2 .. 64, got {args.pairs}")
    if not 1 <= args.repeats <= 20:
        p.error(f"--repeats: expected 1 .. 20, got {args.repeats}")
    if not 3 <= args.slot_frames <= 100:
        p.error(f"--slot-frames: expected 3 .. 100, got {args.slot_frames}")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s slots: %(message)s", datefmt="%H:%M:%S")
    logging.getLogger("triscan").setLevel(logging.WARNING)
    log.setLevel(logging.INFO)
    work = Path(tempfile.mkdtemp(prefix="triscan-bench-slots-"))
    runs = []
    try:
        for seed in range(args.repeats):
            for scheduled in (False, True):
                r = run_facing(scheduled, args.pairs, seed, work, args.slot_frames)
                r["seed"] = seed
                runs.append(r)
                log.info("seed %d, %s: lasers lit together %.3f s, false points %d of %d, %.1f pairs/s per robot",
                         seed, "slots" if scheduled else "no slots", r["overlap_s"], r["false_points"], r["points"],
                         r["pairs_per_s"])
    finally:
        shutil.rmtree(work, ignore_errors=True)

    def total(key: str, scheduled: bool) -> float:
        return float(sum(r[key] for r in runs if r["scheduled"] == scheduled))

    summary = {
        kind: {"overlap_s": total("overlap_s", s), "false_points": int(total("false_points", s)),
               "points": int(total("points", s)), "competing_columns": int(total("competing_columns", s)),
               "slot_overruns": int(total("slot_overruns", s)),
               "pairs_per_s": total("pairs_per_s", s) / args.repeats}
        for kind, s in (("without", False), ("with", True))
    }
    out = {"pairs": args.pairs, "repeats": args.repeats, "slot_frames": args.slot_frames, "runs": runs, **summary}
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"slots benchmark: two facing robots sweeping at once, {args.pairs} pairs each, {args.repeats} runs of each "
          f"kind, slots of {args.slot_frames} frames")
    for kind in ("without", "with"):
        s = summary[kind]
        print(f"{kind:7s} slots: lasers lit together {s['overlap_s']:.3f} s, false points {s['false_points']} of "
              f"{s['points']} ({s['false_points'] / max(1, s['points']):.4f}), competing columns "
              f"{s['competing_columns']}, {s['pairs_per_s']:.2f} pairs/s per robot, overruns {s['slot_overruns']}")
    w, o = summary["with"], summary["without"]
    print(f"ratio with / without: pairs/s x{w['pairs_per_s'] / o['pairs_per_s']:.2f}, false points "
          f"{w['false_points']} vs {o['false_points']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
