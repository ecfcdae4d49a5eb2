"""``triscan-sim render``: render a laser ON/OFF pair of a robot's camera, with ground truth.

Writes ``on.png``, ``off.png`` (8-bit grey: the red channel; ``--bgr`` for colour) and
``truth.json`` (the true row per column, the true 3-D points in mm, the object per column, the
camera pose) into ``--out``; ``--mesh`` also writes the scene as ``scene.ply``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import cv2

from triscan.protocol.cli import add_log_level, configure_logging, examples
from triscan.sim_scenes.render import Renderer
from triscan.sim_scenes.scene import SceneError, load_scene
from triscan.sim_scenes.world import World


def add_view_args(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The flags that pick what is rendered: scene, robot, scanner, joint angle, seed."""
    p.add_argument("scene_arg", nargs="?", default=None, metavar="scene",
                   help="a scene file (TOML) or the name of a shipped scene (or --scene)")
    p.add_argument("--scene", default=None, help="the same, as an option (as every triscan command names a scene)")
    p.add_argument("--robot", default=None, help="robot id (default: the scene's first robot)")
    p.add_argument("--scanner", choices=("front", "rear"), default=None, help="default: the robot's scanner")
    p.add_argument("--joint-deg", type=float, default=0.0, help="bending-joint angle, degrees (rear scanner)")
    p.add_argument("--seed", type=int, default=0, help="sensor-noise seed")
    return p


def build_parser(prog: str = "triscan-sim render") -> argparse.ArgumentParser:
    p = add_view_args(argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0].replace("``", "")))
    p.add_argument("--speed-mm-s", type=float, default=0.0, help="robot speed between the ON and OFF frames, mm/s")
    p.add_argument("--out", type=Path, default=Path("."), help="output directory (created)")
    p.add_argument("--bgr", action="store_true", help="write colour (BGR) PNGs instead of the red channel")
    p.add_argument("--mesh", action="store_true", help="also write the scene mesh as scene.ply (ground truth)")
    add_log_level(p, "WARNING")
    return examples(p, f"{prog} --scene paper_table1 --robot r1 --out pair/")


def scene_of(args: argparse.Namespace) -> str:
    """The scene named by ``--scene`` or the positional argument (one, not two different ones)."""
    if args.scene and args.scene_arg and args.scene != args.scene_arg:
        raise ValueError(f"two scenes named: {args.scene_arg!r} and --scene {args.scene!r}")
    scene = args.scene or args.scene_arg
    if not scene:
        raise ValueError("no scene: give --scene NAME (a shipped scene) or a scene file")
    return str(scene)


def open_renderer(args: argparse.Namespace) -> Renderer:
    """Load the scene and build the renderer named by ``args`` (raises SceneError / ValueError)."""
    scene = load_scene(scene_of(args))
    if not scene.robots:
        raise SceneError(scene.source, "robots", "the scene has no robot to render")
    robot = args.robot if args.robot is not None else scene.robots[0].id
    try:
        scene.robot(robot)
    except KeyError as exc:
        raise SceneError(scene.source, "robots", str(exc.args[0])) from None
    return Renderer(scene, robot, args.scanner, seed=args.seed, world=World(scene))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging(args.log_level)
    try:
        renderer = open_renderer(args)
        joint = math.radians(args.joint_deg) if renderer.scanner == "rear" else 0.0
        if joint:
            renderer.body.check_joint(joint)
        pair = renderer.render_pair(joint, speed_m_s=args.speed_mm_s / 1000.0, color="bgr" if args.bgr else "grey")
    except SceneError as exc:
        print(f"triscan-sim render: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"triscan-sim render: {exc}", file=sys.stderr)
        return 2
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out / "on.png"), pair.on)
    cv2.imwrite(str(out / "off.png"), pair.off)
    truth = pair.truth.to_json_dict()
    truth.update(scene=renderer.scene.name, robot=renderer.robot.id, scanner=renderer.scanner, seed=args.seed)
    (out / "truth.json").write_text(json.dumps(truth) + "\n", encoding="utf-8")
    written = ["on.png", "off.png", "truth.json"]
    if args.mesh:
        renderer.world.export_mesh(out / "scene.ply")
        written.append("scene.ply")
    n = int(pair.truth.valid.sum())
    print(f"{renderer.scene.name} {renderer.robot.id}/{renderer.scanner} joint {args.joint_deg:+.1f} deg: "
          f"line in {n} of {renderer.width_px} columns; wrote {', '.join(written)} to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
