"""``triscan-bench render``: simulated ON/OFF frame pairs per second at 640x480.

Three figures, measured in the same run on the ``arena`` scene (robot r1, rear scanner):

- ``pairs_per_s``: a bending-joint sweep, a new joint angle (a new camera pose) every pair,
  so the ambient image is ray cast for every pair (on a 2-px grid) — the agent's sweep;
- ``pairs_per_s_fixed_pose``: repeated pairs at one pose (the ambient image comes from the cache);
- ``baseline_pairs_per_s``: the naive renderer, ray casting every pixel twice per pair (ON and
  OFF, full resolution, no cache).

``ratio`` is ``pairs_per_s / baseline_pairs_per_s``. Goal: ``pairs_per_s >= 30`` (camera rate).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np

from triscan.protocol.cli import examples, plain
from triscan.sim_scenes.render import Renderer
from triscan.sim_scenes.scene import Scene, load_scene
from triscan.sim_scenes.world import World


class _NaiveRenderer(Renderer):
    """Every pixel ray cast twice per pair: no ambient cache, full resolution."""

    def __init__(self, scene: Scene, robot_id: str, world: World) -> None:
        super().__init__(scene, robot_id, seed=0, world=world, ambient_step=1, cache_size=0)

    def naive_pair(self, joint_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        c2m = self.cam2map(joint_rad)
        amb_on = self.ambient_dn(c2m)
        self._ambient_cache.clear()
        las, _ = self.laser_dn(c2m)
        amb_off = self.ambient_dn(c2m)
        self._ambient_cache.clear()
        return self._expose(amb_on, las, "grey"), self._expose(amb_off, np.zeros_like(amb_off), "grey")


def _rate(fn: object, n: int) -> float:
    t0 = time.perf_counter()
    for i in range(n):
        fn(i)  # type: ignore[operator]
    return n / (time.perf_counter() - t0)


def run(pairs: int = 60, baseline_pairs: int = 10) -> dict[str, object]:
    scene = load_scene("arena")
    world = World(scene)
    r = Renderer(scene, "r1", seed=0, world=world)
    naive = _NaiveRenderer(scene, "r1", world)
    angles = np.radians(np.linspace(-30.0, 30.0, 61))
    r.render_pair(0.0)  # warm up (Open3D BVH, caches of the code path)
    naive.naive_pair(0.0)
    sweep = _rate(lambda i: r.render_pair(float(angles[i % len(angles)] + 1e-6 * (i // len(angles)))), pairs)
    fixed = _rate(lambda i: r.render_pair(0.0), pairs)
    base = _rate(lambda i: naive.naive_pair(float(angles[i % len(angles)])), baseline_pairs)
    return {
        "scene": "arena", "robot": "r1", "width_px": r.width_px, "height_px": r.height_px,
        "cpus": os.cpu_count(), "pairs": pairs,
        "pairs_per_s": round(sweep, 2), "pairs_per_s_fixed_pose": round(fixed, 2),
        "baseline_pairs_per_s": round(base, 2), "ratio": round(sweep / base, 2),
        "ms_per_pair": round(1000.0 / sweep, 2), "goal_pairs_per_s": 30,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="triscan-bench render", description=plain(__doc__.splitlines()[0]))
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--pairs", type=int, default=60, help="pairs per measurement (default 60)")
    p.add_argument("--baseline-pairs", type=int, default=10, help="pairs of the naive baseline (default 10)")
    examples(p, "triscan-bench render --json")
    args = p.parse_args(argv)
    if args.pairs < 1 or args.baseline_pairs < 1:
        print("triscan-bench render: expected --pairs and --baseline-pairs >= 1", file=sys.stderr)
        return 2
    res = run(args.pairs, args.baseline_pairs)
    if args.json:
        print(json.dumps(res))
        return 0
    print(f"render {res['width_px']}x{res['height_px']} on {res['cpus']} CPUs ({res['scene']}, {res['robot']})")
    print(f"  joint sweep (new pose every pair): {res['pairs_per_s']:7.1f} pairs/s  ({res['ms_per_pair']} ms/pair)")
    print(f"  fixed pose (cached ambient):       {res['pairs_per_s_fixed_pose']:7.1f} pairs/s")
    print(f"  baseline, every pixel cast twice:  {res['baseline_pairs_per_s']:7.1f} pairs/s")
    print(f"  ratio sweep / baseline:            {res['ratio']:7.2f} x   (goal >= {res['goal_pairs_per_s']} pairs/s: "
          f"{'met' if float(res['pairs_per_s']) >= 30 else 'NOT met'})")  # type: ignore[arg-type]
    return 0 if math.isfinite(float(res["pairs_per_s"])) else 1  # type: ignore[arg-type]


if __name__ == "__main__":
    sys.exit(main())
