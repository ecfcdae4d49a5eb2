"""Test helpers: scenes written in the documented scene format, scanned and fused the service's way.

:func:`scene_toml` writes a scene file; :func:`fuse` sweeps every robot's rear scanner with the
ideal ray-cast scanner (``triscan.sim_scenes.raycast``), passes each message through the wire
(``encode``/``decode``, as the service receives them) into a :class:`~triscan.fusion.fuser.Fuser`,
aligns, and returns the summary.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from triscan.fusion.fuser import Fuser
from triscan.fusion.settings import FusionSettings
from triscan.protocol import Obstacle
from triscan.sim_scenes.raycast import RaycastSettings, sweep_profiles
from triscan.sim_scenes.scene import Scene, load_scene
from triscan.tools.fleetscan import fuse_through_wire


def scene_toml(path: Path, objects: Sequence[dict[str, Any]], robots: Sequence[dict[str, Any]],
               floor_m: float = 2.0) -> Scene:
    """Write a scene file (``[[objects]]``/``[[robots]]`` tables) and load it back."""
    lines = ["[scene]", 'name = "test"', 'ambient = "office"', "floor_reflectivity = 0.5",
             f"floor_size_m = [{floor_m}, {floor_m}]", ""]
    for k, r in enumerate(robots, start=1):
        lines += ["[[robots]]", f'id = "r{k}"', 'scanner = "rear"']
        lines += [f"{key} = {_v(v)}" for key, v in r.items()] + [""]
    for o in objects:
        lines += ["[[objects]]"] + [f"{key} = {_v(v)}" for key, v in o.items()] + [""]
    path.write_text("\n".join(lines))
    return load_scene(path)


def _v(v: Any) -> str:
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_v(x) for x in v) + "]"
    return repr(v)


def facing(x_m: float, y_m: float, target: tuple[float, float]) -> dict[str, float]:
    """A robot at (x, y) whose rear camera (looking along its -x) faces ``target``."""
    yaw = math.degrees(math.atan2(y_m - target[1], x_m - target[0]))
    return {"x_m": x_m, "y_m": y_m, "yaw_deg": round(yaw, 3)}


def fuse(scene: Scene, settings: FusionSettings | None = None, raycast: RaycastSettings | None = None,
         seed: int = 0) -> tuple[list[Obstacle], Fuser]:
    """Scan ``scene`` with every robot, fuse it through the wire, align, summarise."""
    f = fuse_through_wire(sweep_profiles(scene, raycast or RaycastSettings(), seed=seed), settings)
    return f.obstacles(), f


def near(obstacles: Sequence[Obstacle], x: float, y: float, kinds: Sequence[str], tol_m: float) -> list[Obstacle]:
    """The entries of ``kinds`` centred within ``tol_m`` of (x, y), nearest first."""
    hits = [o for o in obstacles if o.kind in kinds and math.hypot(o.x_m - x, o.y_m - y) <= tol_m]
    return sorted(hits, key=lambda o: math.hypot(o.x_m - x, o.y_m - y))
