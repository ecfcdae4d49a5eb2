"""``triscan-sim scan``: render one pair and run the agent's stripe and 2-D measurement pipeline.

Prints the faces (distance, lateral extent in base_link y (+ left), width, spot height, angle to
the optical axis), gateways and holes the agent measures, as a table or (``--json``) as
``{"faces": [...], "gateways": [...], "holes": [...]}``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from triscan.agent.measure import measure_profile
from triscan.agent.stripe import StripeConfig, extract_stripe
from triscan.protocol.cli import add_log_level, configure_logging, examples
from triscan.sim_scenes.scene import SceneError
from triscan.tools.sim_render import add_view_args, open_renderer

#: The agent's extractor as the robot runs it (its default accepts lines up to 48 px: the
#: simulated 4 mm line is ~20 px FWHM at 100 mm and wider where it saturates).
STRIPE_CONFIG = StripeConfig()


def build_parser(prog: str = "triscan-sim scan") -> argparse.ArgumentParser:
    p = add_view_args(argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0].replace("``", "")))
    p.add_argument("--max-width-px", type=float, default=STRIPE_CONFIG.max_width_px,
                   help="widest stripe accepted, px FWHM (default %(default)s)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--save", type=Path, default=None, help="also write on.png / off.png here")
    add_log_level(p, "WARNING")
    return examples(p, f"{prog} --scene paper_table1 --robot r1 --joint-deg -10 --json")


def _table(result: dict[str, Any]) -> str:
    def f(x: Any) -> str:
        return "-" if x is None else f"{x:8.1f}"

    lines = ["faces:  distance_mm  left_mm  right_mm  width_mm  height_mm  angle_deg"]
    for face in result["faces"]:
        lines.append(f"        {f(face['distance_mm'])}    {f(face['left_mm'])} {f(face['right_mm'])}  "
                     f"{f(face['width_mm'])}   {f(face['height_mm'])}   {f(face['angle_deg'])}")
    lines.append("gateways: width_mm  left_mm  right_mm  distance_mm")
    for g in result["gateways"]:
        lines.append(f"        {f(g['width_mm'])} {f(g['left_mm'])} {f(g['right_mm'])}  {f(g.get('distance_mm'))}")
    lines.append("holes:    width_mm  left_mm  right_mm  distance_mm")
    for h in result["holes"]:
        lines.append(f"        {f(h['width_mm'])} {f(h['left_mm'])} {f(h['right_mm'])}  {f(h.get('distance_mm'))}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_logging(args.log_level)
    try:
        renderer = open_renderer(args)
        joint = math.radians(args.joint_deg) if renderer.scanner == "rear" else 0.0
        if joint:
            renderer.body.check_joint(joint)
        pair = renderer.render_pair(joint)
    except (SceneError, ValueError) as exc:
        print(f"triscan-sim scan: {exc}", file=sys.stderr)
        return 2
    if args.save is not None:
        import cv2

        args.save.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(args.save / "on.png"), pair.on)
        cv2.imwrite(str(args.save / "off.png"), pair.off)
    import dataclasses

    stripe = extract_stripe(pair.on, pair.off, dataclasses.replace(STRIPE_CONFIG, max_width_px=args.max_width_px))
    result = measure_profile(stripe, renderer.geometry, joint_rad=joint).to_json_dict()
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{renderer.scene.name} {renderer.robot.id}/{renderer.scanner} joint {args.joint_deg:+.1f} deg: "
              f"line in {int(stripe.valid.sum())} columns")
        print(_table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
