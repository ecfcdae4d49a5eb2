"""``triscan-bench driving``: what scanning while driving does to the stripe, the pose and the points.

A simulated robot on ``paper_table1`` (MCU on a pty, the camera rendering from the firmware's true
pose on its real-time clock, odometry without noise and no start error, so what is measured is the
motion alone) drives forward at each of ``--speeds`` (mm/s) with its rear scanner at a fixed joint
angle, looking back at the objects and the floor, while the agent's own ``capture_profile`` takes
``--pairs`` frame pairs. Each speed runs twice: as the agent does now (the pose read on both sides
of the pair and interpolated to the ON frame; a laser-OFF frame on both sides of the ON frame, their
per-pixel maximum subtracted) and as it did before, the baseline (one OFF frame after the ON frame,
the pose read after the pair). For every pair the benchmark knows when the ON frame was exposed and
where the robot truly was then, and reports:

- ``pose_err_p50_mm``, ``pose_err_p95_mm``: distance between the Profile's pose and the true pose
  at the ON frame;
- ``point_err_p95_mm``: p95 distance of the points, placed in map by the Profile's pose, to the
  scene's surfaces; ``point_err_p95_mm_true_pose``: placed by the true pose (the stripe's own
  error: what the motion between the frames does to the line);
- ``coverage``: points per pair as a fraction of those of a pair rendered standing still at the
  same true pose (the same run, the same extractor); ``off_surface``: the fraction of the points
  placed by the true pose more than 5 mm from any surface (false line points); ``pair_ms``: wall
  time per pair (30 frames/s: the second OFF frame costs one frame period).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from triscan.protocol.cli import examples, plain

log = logging.getLogger("triscan.bench.driving")

SCENE = "paper_table1"
ROBOT = "r1"
#: the joint angle of the pairs, rad: the line crosses objects B, C, D and the floor
JOINT_RAD = math.radians(-5.0)


class TimedCamera:
    """A camera source that remembers when each frame it passed on was exposed (its ``t_ns``)."""

    def __init__(self, camera: Any) -> None:
        self.camera = camera
        self.times: list[int] = []

    def grab(self) -> Any:
        frame = self.camera.grab()
        self.times.append(int(frame.t_ns))
        return frame

    def __getattr__(self, name: str) -> Any:
        return getattr(self.camera, name)


def _placed(profile: Any, pose: tuple[float, float, float]) -> np.ndarray:
    """The Profile's points (N, 3) in map, placed at ``pose`` (x_m, y_m, yaw_rad)."""
    from triscan.agent.kinematics import base2map
    from triscan.protocol.geometry import transform_points

    return transform_points(base2map(*pose), profile.points.astype(np.float64))


def run_speed(speed_mm_s: float, pairs: int, seed: int, session: Any, spool: Path, now: bool) -> dict[str, Any]:
    """Drive at ``speed_mm_s`` and take ``pairs`` frame pairs (module docstring), as the agent does ``now``
    or as it did before; the figures of that run."""
    from triscan.agent.heads import make_heads, profile_arrays
    from triscan.agent.mcu import SerialMcuLink
    from triscan.agent.node import Agent
    from triscan.agent.settings import AgentSettings
    from triscan.agent.stripe import StripeTracker
    from triscan.sim_scenes.mcu_sim import FirmwareSettings, OdometrySettings
    from triscan.sim_scenes.plugin import SimRobot
    from triscan.tools.truth import cloud_distance_m

    quiet = OdometrySettings(v_noise_frac=0.0, omega_noise_frac=0.0, omega_noise_rad_s=0.0)
    sim = SimRobot(SCENE, ROBOT, seed=seed, odometry_error=(0.0, 0.0, 0.0),
                   firmware_settings=FirmwareSettings(odometry=quiet))
    mcu = SerialMcuLink(sim.serial_port)
    cam = TimedCamera(sim.camera("rear"))
    heads = make_heads(("rear",), {"rear": cam}, {"rear": sim.geometry("rear")}, None)
    settings = AgentSettings(robot_id=ROBOT, fleet="bench", spool_dir=spool / f"{speed_mm_s:g}-{now}",
                             off_both_sides=now)
    agent = Agent(settings, session, mcu, heads)
    rows: list[dict[str, Any]] = []
    try:
        agent._move_joint(JOINT_RAD, 0.05)
        if speed_mm_s:
            agent.command("drive", {"v_m_s": str(speed_mm_s * 1e-3)})
            time.sleep(0.2)  # past the tracks' ramp
        head = agent.heads["rear"]
        t0 = time.perf_counter()
        for _ in range(pairs):
            profile = agent.capture_profile(head, JOINT_RAD, 0)
            after = agent._last_pose  # the pose read after the pair: the baseline's
            assert after is not None
            on_ns = cam.times[-2]  # the pair's ON frame, then its OFF (flushed frames are not grabbed)
            truth = sim.true_pose(on_ns)
            p = profile.pose
            reported = (p.x_m, p.y_m, p.yaw_rad) if now else after
            rows.append({"profile": profile, "reported": reported, "truth": truth})
        pair_ms = 1e3 * (time.perf_counter() - t0) / pairs
        # the same poses standing still: what the extractor finds there without motion
        renderer = sim.renderer("rear")
        tracker = StripeTracker(settings.stripe)
        T = head.cam2base(JOINT_RAD, agent.body)
        for r in rows:
            pair = renderer.render_pair(JOINT_RAD, pose=r["truth"])
            tracker.reset()
            still, _, _ = profile_arrays(tracker.extract(pair.on, pair.off), head, JOINT_RAD, agent.body, T)
            r["still_points"] = len(still)
    finally:
        if speed_mm_s:
            agent.command("stop", {})
        agent.close(drain_s=0.0)
        mcu.close()
        sim.close()

    def pose_err_mm(which: str) -> np.ndarray:
        return np.array([1e3 * math.hypot(r[which][0] - r["truth"][0], r[which][1] - r["truth"][1]) for r in rows])

    def point_err_mm(which: str) -> np.ndarray:
        pts = [_placed(r["profile"], r[which]) for r in rows if r["profile"].n_points]
        if not pts:
            return np.zeros(0)
        scene = sim.scene
        return 1e3 * cloud_distance_m(scene, np.concatenate(pts))

    out: dict[str, Any] = {"speed_mm_s": speed_mm_s, "agent": "now" if now else "before", "pairs": len(rows),
                           "pair_ms": pair_ms}
    e = pose_err_mm("reported")
    out["pose_err_p50_mm"] = float(np.percentile(e, 50))
    out["pose_err_p95_mm"] = float(np.percentile(e, 95))
    d = point_err_mm("reported")
    out["point_err_p95_mm"] = float(np.percentile(d, 95)) if len(d) else None
    d_true = point_err_mm("truth")
    out["point_err_p95_mm_true_pose"] = float(np.percentile(d_true, 95)) if len(d_true) else None
    out["off_surface"] = float(np.mean(d_true > 5.0)) if len(d_true) else None
    out["points_per_pair"] = float(np.mean([r["profile"].n_points for r in rows]))
    still = sum(r["still_points"] for r in rows)
    out["coverage"] = sum(r["profile"].n_points for r in rows) / still if still else None
    return out


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``triscan-bench driving``."""
    p = argparse.ArgumentParser(prog="triscan-bench driving", description=plain(__doc__.split("\n\n")[0]))
    p.add_argument("--speeds", default="0,10,20,50", help="driving speeds, mm/s, comma-separated (default 0,10,20,50)")
    p.add_argument("--pairs", type=int, default=20, help="frame pairs per speed (default 20)")
    p.add_argument("--seed", type=int, default=1, help="seed of the simulated robot (default 1)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    examples(p, "triscan-bench driving --speeds 0,50 --pairs 10 --json")
    args = p.parse_args(argv)
    try:
        speeds = [float(x) for x in args.speeds.split(",") if x.strip()]
    except ValueError:
        p.error(f"--speeds: expected numbers in mm/s separated by commas, got {args.speeds!r}")
    if not speeds or any(not (math.isfinite(v) and 0 <= v <= 200) for v in speeds):
        p.error(f"--speeds: expected speeds within 0 .. 200 mm/s, got {args.speeds!r}")
    if args.pairs < 2:
        p.error(f"--pairs: expected at least 2, got {args.pairs}")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s driving: %(message)s", datefmt="%H:%M:%S")
    logging.getLogger("triscan").setLevel(logging.WARNING)
    log.setLevel(logging.INFO)

    from triscan.protocol.session import local_endpoint, open_session, router_config

    spool = Path(tempfile.mkdtemp(prefix="triscan-bench-driving-"))
    rows = []
    try:
        with open_session(router_config([local_endpoint()])) as session:
            for v in speeds:
                for now in (False, True):
                    r = run_speed(v, args.pairs, args.seed, session, spool, now)
                    rows.append(r)
                    log.info("%g mm/s, agent %s: %d pairs, pose error p95 %.2f mm, points p95 %.2f mm, coverage %.2f",
                             v, r["agent"], r["pairs"], r["pose_err_p95_mm"], r["point_err_p95_mm"] or math.nan,
                             r["coverage"] or math.nan)
    finally:
        shutil.rmtree(spool, ignore_errors=True)
    out = {"scene": SCENE, "joint_deg": round(math.degrees(JOINT_RAD), 3), "pairs": args.pairs, "runs": rows}
    if args.json:
        print(json.dumps(out))
        return 0

    def f(x: Any, fmt: str = ".2f") -> str:
        return "-" if x is None else format(x, fmt)

    print(f"driving benchmark: {SCENE}, rear scanner at {math.degrees(JOINT_RAD):g} deg, {args.pairs} pairs per run;"
          " the agent now vs before (one OFF frame after, the pose read after the pair)")
    print("speed mm/s | agent  | pose err p50 / p95 mm | points p95 mm (true pose) | coverage | off surface | ms/pair")
    for r in rows:
        print(f"{r['speed_mm_s']:10g} | {r['agent']:6s} | {f(r['pose_err_p50_mm'])} / {f(r['pose_err_p95_mm'])} | "
              f"{f(r['point_err_p95_mm'])} ({f(r['point_err_p95_mm_true_pose'])}) | {f(r['coverage'])} | "
              f"{f(r['off_surface'], '.3f')} | {r['pair_ms']:.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
