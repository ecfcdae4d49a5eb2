"""Fused results against a scene's truth: cloud distance to the true surfaces, obstacle errors.

The scene file is the truth: every object's kind, centre and size. Expected summaries follow
from it with the same rules the fusion service states (a pit three times longer than wide is a
trench, a raised region at least 150 mm on its shorter side is a step, ...), and the robots
needed from CROSSING.md's rules applied to the true dimensions.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from triscan.fusion.crossing import CrossingResult, CrossingSettings, cross_gap, cross_step, pass_gateway
from triscan.fusion.obstacles import ObstacleSettings


@dataclass(frozen=True)
class TrueObstacle:
    """What the fusion should report for one scene object (or gap), SI units."""

    name: str
    kind: str
    x_m: float
    y_m: float
    height_m: float
    width_m: float
    length_m: float
    crossing: CrossingResult


def footprint(obj: Any) -> np.ndarray:
    """The four floor corners (4, 2) of a scene object's footprint, m (cylinders: their box)."""
    hx, hy = obj.size_m[0] / 2, obj.size_m[1] / 2
    c, s = math.cos(obj.yaw_rad), math.sin(obj.yaw_rad)
    local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    return local @ np.array([[c, s], [-s, c]]) + [obj.x_m, obj.y_m]


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[float, np.ndarray]:
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-18), 0, 1))
    q = a + t * ab
    return float(np.linalg.norm(p - q)), q


def polygon_gap(P: np.ndarray, Q: np.ndarray) -> tuple[float, np.ndarray]:
    """Smallest distance between two disjoint convex polygons and the midpoint of that gap."""
    best, mid = math.inf, np.zeros(2)
    for A, B in ((P, Q), (Q, P)):
        for p in A:
            for i in range(len(B)):
                d, q = _segment_distance(p, B[i], B[(i + 1) % len(B)])
                if d < best:
                    best, mid = d, (p + q) / 2
    return best, mid


def expected_obstacles(scene: Any, settings: ObstacleSettings | None = None) -> list[TrueObstacle]:
    """The summaries a perfect fusion would give for ``scene``."""
    s = settings or ObstacleSettings()
    cs: CrossingSettings = s.crossing
    out: list[TrueObstacle] = []
    raised = []
    for o in scene.objects:
        sx, sy, sz = o.size_m
        width, length = min(sx, sy), max(sx, sy)
        if o.kind == "hole":
            kind = "trench" if length >= s.trench_aspect * width else "hole"
            out.append(TrueObstacle(o.name, kind, o.x_m, o.y_m, sz, width, length, cross_gap(width, cs)))
            continue
        top = sz + getattr(o, "z_m", 0.0)
        if o.kind != "ramp" and width >= s.step_min_side_m:
            kind = "step"
        elif length >= s.wall_aspect * width or o.kind == "wall":
            kind = "wall"
        else:
            kind = "obstacle"
        depth = length if kind == "step" else width
        out.append(TrueObstacle(o.name, kind, o.x_m, o.y_m, top, width, length, cross_step(top, depth, cs)))
        raised.append(o)
    for a, b in itertools.combinations(raised, 2):
        gap, mid = polygon_gap(footprint(a), footprint(b))
        if 0 < gap <= s.gateway_max_m:
            out.append(TrueObstacle(f"{a.name}|{b.name}", "gateway", float(mid[0]), float(mid[1]), 0.0, gap, 0.0,
                                    pass_gateway(gap, cs)))
    return out


@dataclass
class Comparison:
    """Errors of a fused result against the truth."""

    cloud_rms_mm: float
    cloud_points: int
    rows: list[dict[str, Any]] = field(default_factory=list)
    missed: list[str] = field(default_factory=list)
    spurious: list[int] = field(default_factory=list)


def cloud_distance_m(scene: Any, points: np.ndarray) -> np.ndarray:
    """Distance (N,) in metres of map points to the scene's true surfaces (robots included)."""
    import open3d as o3d

    from triscan.sim_scenes.world import World

    world = World(scene)
    rs = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh(
        o3d.core.Tensor.from_numpy(np.ascontiguousarray(world.mesh.vertices, dtype=np.float32)),
        o3d.core.Tensor.from_numpy(np.ascontiguousarray(world.mesh.faces, dtype=np.int32)),
    )
    rs.add_triangles(mesh)
    query = o3d.core.Tensor.from_numpy(np.ascontiguousarray(points, dtype=np.float32))
    return np.asarray(rs.compute_distance(query).numpy(), dtype=np.float64)


def compare_to_truth(scene: Any, ply_path: Path, obstacles: list[dict[str, Any]],
                     match_radius_m: float = 0.12) -> Comparison:
    """Match reported obstacles to the expected ones (nearest of the same kind family)."""
    import open3d as o3d

    pcd = o3d.io.read_point_cloud(Path(ply_path))
    pts = np.asarray(pcd.points, dtype=np.float64)
    d = cloud_distance_m(scene, pts) if len(pts) else np.zeros(0)
    comp = Comparison(cloud_rms_mm=float(np.sqrt(np.mean(d**2)) * 1e3) if len(d) else math.nan,
                      cloud_points=len(pts))
    used: set[int] = set()
    family = {"obstacle": "raised", "wall": "raised", "step": "raised", "hole": "pit", "trench": "pit",
              "gateway": "gateway"}
    for t in expected_obstacles(scene):
        cands = [o for o in obstacles if family.get(o["kind"]) == family[t.kind] and o["id"] not in used]
        o = min(cands, key=lambda o: math.hypot(o["x_m"] - t.x_m, o["y_m"] - t.y_m)) if cands else None
        dist = math.inf if o is None else math.hypot(o["x_m"] - t.x_m, o["y_m"] - t.y_m)
        if o is None or dist > match_radius_m:
            if t.kind != "gateway":  # any two objects closer than gateway_max_m make a candidate gap
                comp.missed.append(t.name)
            continue
        used.add(o["id"])
        comp.rows.append({
            "truth": t.name, "id": o["id"], "kind": o["kind"], "true_kind": t.kind,
            "position_error_mm": dist * 1e3,
            "height_error_mm": None if t.kind == "gateway" else o["height_mm"] - t.height_m * 1e3,
            "width_error_mm": o["width_mm"] - t.width_m * 1e3,
            "robots_needed": o["robots_needed"], "true_robots_needed": t.crossing.robots_needed,
        })
    comp.spurious = [o["id"] for o in obstacles if o["id"] not in used]
    return comp


def format_comparison(c: Comparison) -> str:
    """The error table people read."""
    lines = [f"fused cloud: {c.cloud_points} points, RMS distance to the true surfaces {c.cloud_rms_mm:.2f} mm",
             f"{'truth':<18} {'id':>3} {'kind':<9} {'true kind':<9} {'pos_mm':>7} {'height_err_mm':>13} "
             f"{'width_err_mm':>12} {'robots':>6} {'true':>5}"]
    for r in c.rows:
        he = "-" if r["height_error_mm"] is None else f"{r['height_error_mm']:+.1f}"
        lines.append(f"{r['truth']:<18} {r['id']:>3} {r['kind']:<9} {r['true_kind']:<9} {r['position_error_mm']:>7.1f} "
                     f"{he:>13} {r['width_error_mm']:>+12.1f} {r['robots_needed']!s:>6} "
                     f"{r['true_robots_needed']!s:>5}")
    if c.missed:
        lines.append(f"not found: {', '.join(c.missed)}")
    if c.spurious:
        lines.append(f"reported without a true counterpart: ids {', '.join(map(str, c.spurious))}")
    return "\n".join(lines)
