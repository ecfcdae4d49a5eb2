"""What a perfect fusion would report for a scene: its obstacles, their verdicts, and what decides them.

The scene file is the truth: every object's kind, centre, yaw, size and base height. This module
turns it into the obstacle list the fusion service should produce (``docs/crossing.md``) and says,
for each obstacle, which surfaces a scan must have lit for the verdict to be decidable at all.
The arena generator (:mod:`triscan.tools.arena_gen`) and the benchmarks both read it.

Kinds (the fusion's rules, ``ObstacleSettings``)
-----------------------------------------------
- pits (``hole`` objects): ``trench`` when the longer side is at least ``trench_aspect`` (3) times
  the shorter, else ``hole``;
- raised objects: ``step`` when the shorter side is at least ``step_min_side_m`` (150 mm) and the
  object is not a ramp; ``wall`` when it is long (longer side ≥ ``wall_aspect`` (4) × the shorter
  and ≥ 150 mm) or its scene kind is ``wall``; else ``obstacle``;
- ``gateway``: between two raised objects whose footprints (cylinders as discs) are
  ``0 < gap ≤ gateway_max_m`` (400 mm) apart; its width is that gap.

Verdicts (``CrossingSettings``, CROSSING.md)
--------------------------------------------
- raised: height h = the top above the floor (``z_m`` included); depth = the longer side for a
  step (an organism climbs along it), the shorter side otherwise (it crosses over it);
  :func:`~triscan.fusion.crossing.cross_step` ``(h, depth)``: one robot → ``drive``; feasible →
  ``climb`` (N robots); else ``impassable`` (None). A ramp is taken as a step of its highest
  height whose depth is its length along the rise (local x) — a convention: the organism climbs
  its high end like a step edge, and the slope in front of it is as deep as the ramp is long.
- pits: w = the shorter side; :func:`~triscan.fusion.crossing.cross_gap` ``(w)``: one robot →
  ``drive``; feasible → ``bridge`` (N robots, ``bridge_robots`` beside it); else ``impassable``.
- gateways: :func:`~triscan.fusion.crossing.pass_gateway` ``(g)``: one robot passes → ``pass``
  (1); else ``impassable`` (None).

Surfaces and what decides a verdict
-----------------------------------
Surfaces are named per obstacle, in the object's own frame (its yaw):

- ``"top"``, ``"bottom"``; a box, wall or ramp face by its outward direction ``"+x"``, ``"-x"``,
  ``"+y"``, ``"-y"`` (a ramp rises towards ``+x``; its slope is its ``"top"``); a cylinder's
  mantle ``"side"``, ``"side+x"`` … ``"side-y"`` for the part whose outward normal points
  mostly that way, and ``"opposite sides"`` when parts of it facing opposite ways were seen
  (normals in opposite 30° sectors: more than a half-turn apart, which one viewpoint never sees);
- edges (within a band, 10 mm by default, of the edge): ``"top@+x"`` … ``"top@-y"``, the top
  at that edge (the top seen to its edge bounds the depth as well as the face below the edge
  does); ``"+x@top"`` … ``"-y@top"`` and ``"side@top"``, a face just below the top edge;
  ``"face above"``, a face lit higher than any step an organism climbs (a lower bound that
  decides alone);
- pits: ``"bottom"``, a wall by the side of the pit it stands on, ``"wall+x"`` … ``"wall-y"``
  (its outward direction, away from the pit's inside), lit deeper than
  :data:`PIT_LIT_BELOW_M` (a wall's top millimetres look like floor to any scanner: where the
  4 mm line crosses a rim its centre lies half on the floor), and the rims ``"rim+x"`` …
  ``"rim-y"``: the floor within a band (25 mm) outside that edge, along the edge;
- gateways: ``"floor"`` (floor inside the gap between the two footprints) and
  ``"<object>:<surface>"`` for the faces of its two objects.

:attr:`TrueObstacle.deciding` lists alternatives: the verdict is decidable when *every* surface
of *one* alternative was observed. Raised: the height — its top seen, or a face lit above
the highest step any organism climbs (:func:`infeasible_height_m`) — alone when it decides by
itself (at most h_solo, or too high for any organism); otherwise the top and both ends along the
depth axis, each its face or the top at that edge (cylinders: opposite sides of the mantle, or
the top at two opposite edges). A face lit up to its top edge bounds the height from below only
(no ray of a camera below the top passes over it, and a line may end there for other reasons):
it stands for the top only where every height above its band gives the true verdict — a top
too shallow for the organism even the lower bound needs. Ramps: the top at their high end (or
its ``+x`` face there, as above), and where the depth decides, the top at the low end. Pits: both
rims across the width and something below the floor (any wall, or the bottom). Gateways: the
floor in the gap and both facing faces (one too narrow to pass: the faces alone, which bound its
width from above). :mod:`triscan.tools.fleetscan` checks them against what the lasers lit
(``observed_surfaces``, ``deciding_observed``).

:func:`filled_cells` rasterises the truth for scoring a map: the cells of a grid that lie
entirely inside a raised object's or a pit's footprint.

All lengths are metres, angles radians unless the name says otherwise.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from triscan.fusion.crossing import CrossingResult, CrossingSettings, cross_gap, cross_step, pass_gateway
from triscan.fusion.obstacles import ObstacleSettings
from triscan.protocol.messages import v1_verdict
from triscan.sim_scenes.shapes import Shape, object_shape

log = logging.getLogger(__name__)

#: the verdict vocabulary, shared with the benchmark
VERDICTS = ("drive", "climb", "bridge", "pass", "impassable")
#: obstacle kinds and the family a fused obstacle is matched in
FAMILY = {"obstacle": "raised", "wall": "raised", "step": "raised", "hole": "pit", "trench": "pit",
          "gateway": "gateway"}
#: the four outward directions of a footprint, in the object's frame
DIRECTIONS = ("+x", "-x", "+y", "-y")
#: how far below the floor a pit's wall or bottom must be lit to count as seen, m: twice the map's
#: 4 mm threshold (where the 4 mm laser line crosses a rim its centre lies half on the floor, so a
#: wall lit only at its top few millimetres is measured shallower still, and looks like floor)
PIT_LIT_BELOW_M = 0.008
#: a face lit this close below its top edge is ``"<face>@top"``, and the top this close to an edge
#: ``"top@<edge>"``, m
EDGE_BAND_M = 0.010

_EPS = 1e-9


@dataclass(frozen=True)
class TrueObstacle:
    """What the fusion should report for one scene object (or gap between two), SI units.

    Attributes
    ----------
    name : str
        The object's name; ``"A|B"`` for the gateway between objects A and B.
    kind : str
        ``step``, ``wall``, ``obstacle``, ``hole``, ``trench`` or ``gateway``.
    x_m, y_m : float
        Footprint centre (gateway: the middle of the gap), map frame, m.
    height_m : float
        Raised: the top above the floor, ``z_m`` included; pits: the depth; gateways: 0.
    width_m : float
        The extent a robot crosses: the shorter side (a cylinder's diameter); gateway: the gap, m.
    length_m : float
        The other extent (gateway: the length over which the two footprints face each other), m.
    crossing : CrossingResult
        The crossing rule's result for the true dimensions.
    verdict : str
        One of :data:`VERDICTS`.
    robots_needed : int or None
        ``crossing.robots_needed``: 1 to drive or pass, N to climb or bridge, None if impassable.
    deciding : tuple of frozenset of str
        Alternatives of surfaces (module docstring): decidable when all of one were observed.
    parts : tuple of str
        The scene objects it is made of (one; two for a gateway).
    object_kind : str
        The scene kind (``box``, ``cylinder``, ``hole``, ``ramp``, ``wall``; ``gateway``).
    depth_m : float or None
        The depth the step rule used (raised only), m.
    depth_axis : str or None
        The object-frame axis (``"x"`` or ``"y"``) of that depth (pits: of the width).
    face_above_m : float or None
        Raised objects too high to climb: a face lit above this height (:func:`infeasible_height_m`)
        is the surface ``"face above"``, m.
    """

    name: str
    kind: str
    x_m: float
    y_m: float
    height_m: float
    width_m: float
    length_m: float
    crossing: CrossingResult
    verdict: str = ""
    robots_needed: int | None = None
    deciding: tuple[frozenset[str], ...] = ()
    parts: tuple[str, ...] = ()
    object_kind: str = ""
    depth_m: float | None = None
    depth_axis: str | None = None
    face_above_m: float | None = None

    @property
    def family(self) -> str:
        """``raised``, ``pit`` or ``gateway``."""
        return FAMILY[self.kind]


# ----------------------------------------------------------------------------- footprints
# (a scene object's footprint, Shape and object_shape live in triscan.sim_scenes.shapes)


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[float, np.ndarray]:
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-18), 0, 1))
    q = a + t * ab
    return float(np.linalg.norm(p - q)), q


def _polygons_overlap(P: np.ndarray, Q: np.ndarray) -> bool:
    """Separating-axis test of two convex polygons (touching counts as overlapping)."""
    for poly in (P, Q):
        edges = np.roll(poly, -1, axis=0) - poly
        for e in edges:
            axis = np.array([-e[1], e[0]])
            pa, qa = P @ axis, Q @ axis
            if pa.max() < qa.min() - _EPS or qa.max() < pa.min() - _EPS:
                return False
    return True


def _closest_on_polygon(p: np.ndarray, P: np.ndarray) -> tuple[float, np.ndarray]:
    best, q = math.inf, P[0]
    for i in range(len(P)):
        d, c = _segment_distance(p, P[i], P[(i + 1) % len(P)])
        if d < best:
            best, q = d, c
    return best, q


def polygon_gap(P: np.ndarray, Q: np.ndarray) -> tuple[float, np.ndarray]:
    """Smallest distance between two convex polygons (0 if they overlap) and the midpoint of that gap."""
    d, p, q = _polygon_closest(P, Q)
    return d, (p + q) / 2


def _polygon_closest(P: np.ndarray, Q: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    if _polygons_overlap(P, Q):
        c = (P.mean(axis=0) + Q.mean(axis=0)) / 2
        return 0.0, c, c
    best, pp, qq = math.inf, P[0], Q[0]
    for A, B, swap in ((P, Q, False), (Q, P, True)):
        for a in A:
            d, b = _closest_on_polygon(a, B)
            if d < best:
                best, pp, qq = (d, b, a) if swap else (d, a, b)
    return best, pp, qq


def shape_gap(A: Shape, B: Shape) -> tuple[float, np.ndarray, np.ndarray]:
    """Smallest distance between two footprints and its end points on each.

    Returns
    -------
    gap_m : float
        0 where they overlap or touch.
    on_a, on_b : ndarray, shape (2,)
        The closest points, m.
    """
    if A.radius_m is not None and B.radius_m is not None:
        v = B.center - A.center
        dist = float(np.linalg.norm(v))
        u = v / dist if dist > 0 else np.array([1.0, 0.0])
        gap = dist - A.radius_m - B.radius_m
        if gap <= 0:
            mid = A.center + u * (dist / 2)
            return 0.0, mid, mid
        return gap, A.center + u * A.radius_m, B.center - u * B.radius_m
    if A.radius_m is not None or B.radius_m is not None:
        disc, poly = (A, B) if A.radius_m is not None else (B, A)
        r = float(disc.radius_m or 0.0)
        if poly.contains(disc.center[None])[0]:
            return 0.0, disc.center, disc.center
        d, q = _closest_on_polygon(disc.center, poly.corners)
        if d <= r:
            return 0.0, q, q
        p = disc.center + (q - disc.center) / d * r
        return (d - r, p, q) if disc is A else (d - r, q, p)
    return _polygon_closest(A.corners, B.corners)


def _to_local(obj: Any, pts: np.ndarray) -> np.ndarray:
    """Floor points (N, 2) in the object's frame (its centre, its yaw)."""
    c, s = math.cos(obj.yaw_rad), math.sin(obj.yaw_rad)
    d = np.asarray(pts, dtype=np.float64).reshape(-1, 2) - [obj.x_m, obj.y_m]
    return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])


def direction_name(obj: Any, vec_xy: np.ndarray) -> np.ndarray:
    """The object-frame direction names (N,) (``"+x"`` … ``"-y"``) of map directions ``vec_xy`` (N, 2)."""
    c, s = math.cos(obj.yaw_rad), math.sin(obj.yaw_rad)
    v = np.asarray(vec_xy, dtype=np.float64).reshape(-1, 2)
    local = np.column_stack([c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1]])
    along_x = np.abs(local[:, 0]) >= np.abs(local[:, 1])
    return np.where(along_x, np.where(local[:, 0] >= 0, "+x", "-x"), np.where(local[:, 1] >= 0, "+y", "-y"))


# ----------------------------------------------------------------------------- verdicts


def _raised_kind(o: Any, width: float, length: float, s: ObstacleSettings) -> str:
    if o.kind != "ramp" and width >= s.step_min_side_m:
        return "step"
    if o.kind == "wall" or (length >= s.wall_aspect * width and length >= s.step_min_side_m):
        return "wall"
    return "obstacle"


def step_verdict(result: CrossingResult) -> str:
    """``drive`` / ``climb`` / ``impassable`` of a :func:`cross_step` result."""
    if result.robots_needed is None:
        return "impassable"
    return "drive" if result.robots_needed == 1 else "climb"


def gap_verdict(result: CrossingResult) -> str:
    """``drive`` / ``bridge`` / ``impassable`` of a :func:`cross_gap` result."""
    if result.robots_needed is None:
        return "impassable"
    return "drive" if result.robots_needed == 1 else "bridge"


def gateway_verdict(result: CrossingResult) -> str:
    """``pass`` / ``impassable`` of a :func:`pass_gateway` result."""
    return "impassable" if result.robots_needed is None else "pass"


def infeasible_height_m(cs: CrossingSettings) -> float:
    """The least step height no organism climbs, whatever its top depth (m): a face lit above it
    decides the verdict by its lower bound alone."""
    lo, hi = 0.0, 2.0
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if cross_step(mid, None, cs).feasible else (lo, mid)
    return hi


def _raised_deciding(o: Any, h: float, axis: str, depth: float, cs: CrossingSettings) -> tuple[frozenset[str], ...]:
    """Alternatives for a raised object: the height, and where the depth decides, both its ends.

    The height is its top seen; a face lit up to its top edge (within :data:`EDGE_BAND_M`) bounds
    it from below only, so it decides where every height above that bound gives the true verdict:
    too high to climb whatever the depth, or a top too shallow for the organism even the lower
    bound asks for (its robots only grow with the height).
    """
    no_depth = cross_step(h, None, cs)
    depth_matters = h > cs.solo_step_m and no_depth.feasible
    if o.kind == "ramp":  # rises towards +x: the height is at its high end, the low end on the floor
        heights: tuple[str, ...] = ("top@+x",)
        below_top: tuple[str, ...] = ("+x@top",)
        ends: list[list[tuple[str, ...]]] = [[("top@-x",)]]
    elif o.kind == "cylinder":
        # a disc has no faces to bound it: its mantle seen from opposite sides, or its top at two
        # opposite edges (from one side a camera sees less than half the mantle)
        heights, below_top = ("top",), ("side@top",)
        ends = [[("opposite sides",)], [("top@+x",), ("top@-x",)], [("top@+y",), ("top@-y",)]]
    else:
        heights, below_top = ("top",), tuple(f"{d}@top" for d in DIRECTIONS)
        ends = [[(f"+{axis}", f"top@+{axis}"), (f"-{axis}", f"top@-{axis}")]]
    if not depth_matters:
        if not no_depth.feasible:  # too high to climb: a face lit above the limit shows it
            heights = (*heights, "face above")
        return tuple(frozenset({hh}) for hh in heights)
    lower = h - EDGE_BAND_M
    if lower > cs.solo_step_m and not cross_step(lower, depth, cs).feasible:
        heights = (*heights, *below_top)
    alts: list[frozenset[str]] = []
    for pair in ends:
        for combo in itertools.product(heights, *pair):
            alt = frozenset(combo)
            if alt not in alts:
                alts.append(alt)
    return tuple(alts)


def _pit_deciding(axis: str) -> tuple[frozenset[str], ...]:
    rims = {f"rim+{axis}", f"rim-{axis}"}
    below = (*(f"wall{d}" for d in DIRECTIONS), "bottom")
    return tuple(frozenset(rims | {b}) for b in below)


def _facing_face(obj: Any, on_obj: np.ndarray, towards: np.ndarray) -> str:
    """The surface of ``obj`` that faces ``towards`` from its closest point ``on_obj``."""
    v = np.asarray(towards, dtype=np.float64) - np.asarray(on_obj, dtype=np.float64)
    if obj.kind == "cylinder":
        return "side" + str(direction_name(obj, v[None])[0])
    name = str(direction_name(obj, v[None])[0])
    if obj.kind == "ramp" and name == "-x":
        return "top"  # a ramp's slope faces -x
    return name


def expected_obstacles(scene: Any, settings: ObstacleSettings | None = None) -> list[TrueObstacle]:
    """The summaries a perfect fusion would give for ``scene``: every object, then every gateway.

    Parameters
    ----------
    scene : Scene
    settings : ObstacleSettings, optional
        The kind rules and (``settings.crossing``) the crossing model; defaults when None.

    Returns
    -------
    list of TrueObstacle
        One per scene object in scene order, then one per gateway (pairs of raised objects in
        scene order).
    """
    s = settings or ObstacleSettings()
    cs: CrossingSettings = s.crossing
    out: list[TrueObstacle] = []
    raised = []
    too_high = infeasible_height_m(cs)
    for o in scene.objects:
        sx, sy, sz = o.size_m
        width, length = min(sx, sy), max(sx, sy)
        short_axis, long_axis = ("x", "y") if sx <= sy else ("y", "x")
        if o.kind == "hole":
            kind = "trench" if length >= s.trench_aspect * width else "hole"
            res = cross_gap(width, cs)
            out.append(TrueObstacle(o.name, kind, o.x_m, o.y_m, sz, width, length, res, gap_verdict(res),
                                    res.robots_needed, _pit_deciding(short_axis), (o.name,), o.kind,
                                    None, short_axis))
            continue
        top = sz + getattr(o, "z_m", 0.0)
        kind = _raised_kind(o, width, length, s)
        if o.kind == "ramp":
            depth, axis = sx, "x"
        elif kind == "step":
            depth, axis = length, long_axis
        else:
            depth, axis = width, short_axis
        res = cross_step(top, depth, cs)
        out.append(TrueObstacle(o.name, kind, o.x_m, o.y_m, top, width, length, res, step_verdict(res),
                                res.robots_needed, _raised_deciding(o, top, axis, depth, cs), (o.name,), o.kind,
                                depth, axis, too_high if top > too_high else None))
        raised.append(o)
    for a, b in itertools.combinations(raised, 2):
        gap, pa, pb = shape_gap(object_shape(a), object_shape(b))
        if 0 < gap <= s.gateway_max_m:
            length, mid = _facing(a, b, pa, pb)
            res = pass_gateway(gap, cs)
            faces = frozenset({f"{a.name}:{_facing_face(a, pa, pb)}", f"{b.name}:{_facing_face(b, pb, pa)}"})
            if res.robots_needed is not None:  # a pass needs the way seen open; too narrow, the faces show it
                faces |= {"floor"}
            out.append(TrueObstacle(
                f"{a.name}|{b.name}", "gateway", float(mid[0]), float(mid[1]), 0.0, gap,
                length, res, gateway_verdict(res), res.robots_needed, (faces,),
                (a.name, b.name), "gateway",
            ))
    return out


def _facing(a: Any, b: Any, pa: np.ndarray, pb: np.ndarray) -> tuple[float, np.ndarray]:
    """Length over which two footprints face each other across the gap, and the middle of the gap there.

    ``pa``, ``pb`` are the closest points; the facing part is the overlap of both footprints'
    extents perpendicular to ``pb − pa``; its middle, halfway across the gap, is the gateway's centre.
    """
    v = pb - pa
    n = float(np.linalg.norm(v))
    mid = (pa + pb) / 2
    if n == 0:
        return 0.0, mid
    t = np.array([-v[1], v[0]]) / n
    spans = []
    for o in (a, b):
        sh = object_shape(o)
        if sh.radius_m is not None:
            c = float(sh.center @ t)
            spans.append((c - sh.radius_m, c + sh.radius_m))
        else:
            proj = sh.corners @ t
            spans.append((float(proj.min()), float(proj.max())))
    lo, hi = max(spans[0][0], spans[1][0]), min(spans[0][1], spans[1][1])
    if hi <= lo:  # diagonal neighbours: no facing part, the closest points' middle
        return 0.0, mid
    return hi - lo, mid + t * ((lo + hi) / 2 - float(mid @ t))


# ----------------------------------------------------------------------------- the filled grid


def filled_cells(scene: Any, origin_xy_m: tuple[float, float], shape: tuple[int, int], cell_m: float,
                 drive_over_m: float | None = None) -> np.ndarray:
    """Cells of a 2-D grid that lie entirely inside a raised object's or a pit's footprint.

    A ramp's low end, where its slope is no higher than one robot drives over (``drive_over_m``,
    h_solo by default), is ground, not filled: its first millimetres are floor to any robot and any
    scanner.

    Cell ``(i, j)`` spans ``origin + [i, i+1)·cell_m`` in x and ``[j, j+1)·cell_m`` in y. A
    footprint is convex (a rotated rectangle, a cylinder's disc), so a cell lies inside it exactly
    when its four corners do (boundaries count as inside). A cell covered by two touching objects
    together but by neither alone is not filled.

    Parameters
    ----------
    scene : Scene
    origin_xy_m : (float, float)
        The grid's lower-left corner, map frame, m.
    shape : (int, int)
        Cells along x and along y.
    cell_m : float
        Cell edge, m.

    Returns
    -------
    ndarray of bool, shape ``shape``
    """
    nx, ny = int(shape[0]), int(shape[1])
    if nx < 0 or ny < 0 or not cell_m > 0:
        raise ValueError(f"expected a non-negative shape and cell_m > 0, got {shape} and {cell_m}")
    out = np.zeros((nx, ny), dtype=bool)
    if nx == 0 or ny == 0:
        return out
    xs = origin_xy_m[0] + cell_m * np.arange(nx + 1)
    ys = origin_xy_m[1] + cell_m * np.arange(ny + 1)
    low = CrossingSettings().solo_step_m if drive_over_m is None else drive_over_m
    for o in scene.objects:
        if o.kind == "ramp":  # rises along its own +x from the floor: its foot is ground
            top = o.size_m[2] + getattr(o, "z_m", 0.0)
            trim = o.size_m[0] * min(1.0, low / top) if top > 0 else o.size_m[0]
            if trim >= o.size_m[0]:
                continue
            o = dataclasses.replace(o, x_m=o.x_m + trim / 2 * math.cos(o.yaw_rad),
                                    y_m=o.y_m + trim / 2 * math.sin(o.yaw_rad),
                                    size_m=(o.size_m[0] - trim, o.size_m[1], o.size_m[2]))
        sh = object_shape(o)
        # only the corners near the footprint need testing
        lo = sh.corners.min(axis=0) if sh.radius_m is None else sh.center - sh.radius_m
        hi = sh.corners.max(axis=0) if sh.radius_m is None else sh.center + sh.radius_m
        i0 = max(0, math.floor((lo[0] - origin_xy_m[0]) / cell_m))
        i1 = min(nx, math.ceil((hi[0] - origin_xy_m[0]) / cell_m))
        j0 = max(0, math.floor((lo[1] - origin_xy_m[1]) / cell_m))
        j1 = min(ny, math.ceil((hi[1] - origin_xy_m[1]) / cell_m))
        if i1 <= i0 or j1 <= j0:
            continue
        gx, gy = np.meshgrid(xs[i0 : i1 + 1], ys[j0 : j1 + 1], indexing="ij")
        inside = sh.contains(np.column_stack([gx.ravel(), gy.ravel()])).reshape(gx.shape)
        cells = inside[:-1, :-1] & inside[1:, :-1] & inside[:-1, 1:] & inside[1:, 1:]
        out[i0:i1, j0:j1] |= cells
    return out


# ----------------------------------------------------------------------------- fused results against the truth


@dataclass
class Comparison:
    """Errors of a fused result against the truth.

    Attributes
    ----------
    cloud_rms_mm : float
        RMS distance of the fused cloud to the true surfaces, mm.
    cloud_points : int
    rows : list of dict
        One per matched true obstacle: ``truth``, ``id``, ``kind``, ``true_kind``,
        ``position_error_mm``, ``height_error_mm``, ``width_error_mm``, ``robots_needed``,
        ``true_robots_needed``, ``verdict``, ``true_verdict``.
    missed : list of str
        True obstacles (not gateways) without a fused counterpart.
    spurious : list of int
        Fused obstacle ids without a true counterpart.
    """

    cloud_rms_mm: float
    cloud_points: int
    rows: list[dict[str, Any]] = field(default_factory=list)
    missed: list[str] = field(default_factory=list)
    spurious: list[int] = field(default_factory=list)


def cloud_distance_m(scene: Any, points: np.ndarray) -> np.ndarray:
    """Distance (N,) in metres of map points (N, 3) to the scene's true surfaces (robots included)."""
    import open3d as o3d

    from triscan.sim_scenes.world import World

    world = World(scene)
    rs = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh(
        o3d.core.Tensor.from_numpy(np.ascontiguousarray(world.mesh.vertices, dtype=np.float32)),
        o3d.core.Tensor.from_numpy(np.ascontiguousarray(world.mesh.faces, dtype=np.int32)),
    )
    rs.add_triangles(mesh)
    query = o3d.core.Tensor.from_numpy(np.ascontiguousarray(np.asarray(points).reshape(-1, 3), dtype=np.float32))
    return np.asarray(rs.compute_distance(query).numpy(), dtype=np.float64)


def compare_to_truth(scene: Any, ply_path: Path, obstacles: list[dict[str, Any]],
                     match_radius_m: float = 0.12) -> Comparison:
    """Match reported obstacles (``obstacles.json`` entries) to the true ones (nearest of the same family)."""
    import open3d as o3d

    pcd = o3d.io.read_point_cloud(Path(ply_path))
    pts = np.asarray(pcd.points, dtype=np.float64)
    d = cloud_distance_m(scene, pts) if len(pts) else np.zeros(0)
    comp = Comparison(cloud_rms_mm=float(np.sqrt(np.mean(d**2)) * 1e3) if len(d) else math.nan,
                      cloud_points=len(pts))
    used: set[int] = set()
    for t in expected_obstacles(scene):
        cands = [o for o in obstacles if FAMILY.get(o["kind"]) == t.family and o["id"] not in used]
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
            "robots_needed": o["robots_needed"], "true_robots_needed": t.robots_needed,
            "verdict": o.get("verdict") or v1_verdict(o["kind"], o["robots_needed"], o.get("feasible")),
            "true_verdict": t.verdict,
        })
    comp.spurious = [o["id"] for o in obstacles if o["id"] not in used]
    return comp


def format_comparison(c: Comparison) -> str:
    """The error table people read."""
    lines = [f"fused cloud: {c.cloud_points} points, RMS distance to the true surfaces {c.cloud_rms_mm:.2f} mm",
             f"{'truth':<18} {'id':>3} {'kind':<9} {'true kind':<9} {'pos_mm':>7} {'height_err_mm':>13} "
             f"{'width_err_mm':>12} {'robots':>6} {'true':>5} {'verdict':<10} true"]
    for r in c.rows:
        he = "-" if r["height_error_mm"] is None else f"{r['height_error_mm']:+.1f}"
        lines.append(f"{r['truth']:<18} {r['id']:>3} {r['kind']:<9} {r['true_kind']:<9} {r['position_error_mm']:>7.1f} "
                     f"{he:>13} {r['width_error_mm']:>+12.1f} {r['robots_needed']!s:>6} "
                     f"{r['true_robots_needed']!s:>5} {r['verdict']:<10} {r['true_verdict']}")
    if c.missed:
        lines.append(f"not found: {', '.join(c.missed)}")
    if c.spurious:
        lines.append(f"reported without a true counterpart: ids {', '.join(map(str, c.spurious))}")
    return "\n".join(lines)
