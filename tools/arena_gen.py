"""Random arenas for measuring the fusion's obstacle verdicts: ``triscan-sim generate``.

:func:`generate_scene` draws a scene in the documented scene format (``docs/sim.md``) from a seed
(the same seed gives the same scene, byte for byte through :func:`scene_to_toml`):

- a floor of 1.5–2.5 m on each side, office light;
- 3–6 *items*, each one obstacle of interest, drawn from: platforms (boxes at least 150 mm on
  their shorter side: ``step``\\ s) whose height straddles one of the step thresholds — h_solo,
  the rear camera's height, and every ``k·L − c`` where the number of robots lifted changes (the
  last one, ``2L − c`` = 190 mm with the defaults, is where climbing becomes infeasible) — or
  whose depth straddles ``n_b·L`` (200 / 300 mm) at a height where that depth decides; walls;
  blocks; gateways (two blocks) whose gap straddles ``L + 2e`` (120 mm, passable above) or
  ``2L + 2e`` (220 mm, two abreast); holes and trenches whose width straddles every point where
  :func:`~triscan.fusion.crossing.cross_gap` changes its answer (``L/2 − δ`` = 40 mm, the
  N = 2 → 3 → 4 → 5 boundaries at 89.9 / 134.8 / 179.8 mm and ``L_cant`` = 202 mm), 15–100 mm
  deep; ramps; cylinders. Surfaces are dark (reflectivity 0.1–0.2), bright (0.8–0.95) or
  in between (0.35–0.7);
- 2–4 robots (``robots=`` overrides) with rear scanners, placed so that every object is seen by
  one to three of them from 100–500 mm (rear camera to the object's nearest face), the rear
  camera turned towards the object it was placed for (the rear camera looks along base_link −x,
  so ``yaw = atan2(robot − object)``), some objects from one side only and some from two opposite
  sides.

Every threshold is computed from :class:`~triscan.fusion.crossing.CrossingSettings` and
:class:`~triscan.fusion.obstacles.ObstacleSettings` (:func:`thresholds`), never written down. A
size that straddles one is placed 5–20 mm from it, and *every* size that matters for a verdict
(a raised object's height and depth, a step's shorter side, a pit's width, any gap between two
raised objects) is kept at least 5 mm from every threshold of its kind, so that no verdict hangs
on a millimetre. Heights below 5 mm are pointless (a 1 mm step is floor): with h_solo = 6 mm the
"below h_solo" side would need 1 mm or less, so it is skipped, and only the side above is drawn.
Objects stand at least 130 mm apart (footprint to footprint) unless they form a gateway; robots
(their 100 mm cube grown by a 30 mm margin) never overlap an object, a pit or another robot's
cube and stay on the floor.

The generator's intent goes into the scene's ``[truth]`` table: ``generator_seed``, and per item
(``[truth.items.<name>]``) its objects, what it straddles (``dimension``, ``straddles``,
``threshold_mm``, ``value_mm``, ``side``, ``distance_mm``), its true kind and verdict (from
:mod:`triscan.tools.truth`), the robots that see each of its objects and whether from one side or
two; so a reader sees why each size was chosen.

Robots are placed first, each for an *anchor* item it looks at (some look at an anchor from its
far side); the other items go into a robot's view, in front of its anchor — a 50° view holds no
more, so an arena has at most two items per robot (2 robots: 3–4 items) and only small ones
(blocks, cylinders, short ramps, narrow holes) are put beside an anchor. Drawing is rejection
sampling over whole layouts (seeded, so deterministic): a layout whose robots cannot see
everything within the rules is drawn again; the first half of the attempts also insist on objects
seen from one side and objects seen from two. :func:`audit` checks a finished scene against every
rule and the generator returns only scenes it passes. The sampling leans towards the layouts that
fit (fewer items with two robots; platforms and gateways always anchors).
"""

from __future__ import annotations

import argparse
import functools
import itertools
import json
import logging
import math
import sys
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from triscan.agent.kinematics import RobotBody
from triscan.agent.optics import ScannerGeometry
from triscan.fusion.crossing import CrossingSettings, cross_gap, cross_step, pass_gateway
from triscan.fusion.obstacles import ObstacleSettings
from triscan.protocol.cli import add_log_level, configure_logging, examples
from triscan.sim_scenes.scene import AMBIENT_LEVELS, ObjectSpec, RobotSpec, Scene
from triscan.tools.truth import Shape, TrueObstacle, expected_obstacles, object_shape, shape_gap

log = logging.getLogger(__name__)

#: the dimensions thresholds apply to
DIMENSIONS = ("height", "step_depth", "step_side", "pit_width", "gateway_width")


@dataclass(frozen=True)
class ArenaSettings:
    """What :func:`generate_scene` draws (SI units; counts inclusive).

    Attributes
    ----------
    floor_min_m, floor_max_m : float
        Range of each side of the floor rectangle, m.
    items_min, items_max : int
        Items (obstacles of interest; a gateway is one item of two objects) per arena.
    items_per_robot : int
        At most this many items per robot (the rear camera's 50° view holds no more at 130 mm
        spacing within 500 mm): 2 robots get 3–4 items, 3 or more 3–6.
    robots_min, robots_max : int
        Robots per arena when ``generate_scene(robots=None)``.
    spacing_m : float
        Least footprint-to-footprint distance between objects that do not form a gateway, m.
    near_min_m, near_max_m : float
        A straddling size lies this far from its threshold; every size keeps ``near_min_m``
        from every threshold of its dimension, m.
    min_height_m : float
        Lowest raised object (a lower "step" is floor), m.
    view_min_m, view_max_m : float
        Range of the distance from a viewing robot's rear camera to the object's nearest face, m.
    viewers_min, viewers_max : int
        Robots that see each object.
    robot_margin_m : float
        Clearance around a robot's cube that no object, pit or other robot's cube may enter, m.
    edge_margin_m : float
        Clearance between an object's footprint and the floor's edge, m.
    fov_margin_rad : float
        An object counts as seen when a point of its footprint is this far inside the rear
        camera's horizontal field of view, rad.
    opposite_rad : float
        Two viewers see an object from opposite sides when their bearings from it differ by at
        least this, rad.
    pit_depth_m : (float, float)
        Range of pit depths, m.
    gateway_targets : int
        How many of the gateway-width thresholds (from the narrowest: ``L + 2e``, ``2L + 2e``, ...)
        gateways straddle.
    attempts : int
        Layouts drawn before giving up.
    obstacles : ObstacleSettings
        The fusion's kind rules and (``obstacles.crossing``) the crossing model.
    """

    floor_min_m: float = 1.5
    floor_max_m: float = 2.5
    items_min: int = 3
    items_max: int = 6
    items_per_robot: int = 2
    robots_min: int = 2
    robots_max: int = 4
    spacing_m: float = 0.130
    near_min_m: float = 0.005
    near_max_m: float = 0.020
    min_height_m: float = 0.005
    view_min_m: float = 0.100
    view_max_m: float = 0.500
    viewers_min: int = 1
    viewers_max: int = 3
    robot_margin_m: float = 0.030
    edge_margin_m: float = 0.050
    fov_margin_rad: float = math.radians(4.0)
    opposite_rad: float = math.radians(120.0)
    pit_depth_m: tuple[float, float] = (0.015, 0.100)
    gateway_targets: int = 2
    attempts: int = 400
    obstacles: ObstacleSettings = field(default_factory=ObstacleSettings)

    def __post_init__(self) -> None:
        if not 0 < self.floor_min_m <= self.floor_max_m:
            raise ValueError(f"floor: expected 0 < floor_min_m <= floor_max_m, got {self.floor_min_m}, "
                             f"{self.floor_max_m}")
        for lo, hi in (("items_min", "items_max"), ("robots_min", "robots_max"), ("viewers_min", "viewers_max")):
            if not 1 <= getattr(self, lo) <= getattr(self, hi):
                raise ValueError(f"{lo}, {hi}: expected 1 <= min <= max, got {getattr(self, lo)}, {getattr(self, hi)}")
        if not 0 < self.near_min_m < self.near_max_m:
            raise ValueError(f"near: expected 0 < near_min_m < near_max_m, got {self.near_min_m}, {self.near_max_m}")
        if not 0 < self.view_min_m < self.view_max_m:
            raise ValueError(f"view: expected 0 < view_min_m < view_max_m, got {self.view_min_m}, {self.view_max_m}")
        if not 0 < self.pit_depth_m[0] <= self.pit_depth_m[1]:
            raise ValueError(f"pit_depth_m: expected 0 < min <= max, got {self.pit_depth_m}")
        if self.attempts < 1:
            raise ValueError(f"attempts: expected >= 1, got {self.attempts}")

    @property
    def crossing(self) -> CrossingSettings:
        return self.obstacles.crossing


@dataclass(frozen=True)
class Threshold:
    """A size at which a verdict (or the kind that picks the rule) changes.

    Attributes
    ----------
    name : str
        Its formula: ``"h_solo"``, ``"camera height"``, ``"L - c"``, ``"2L - c"``, ``"n_b*L (N=3)"``,
        ``"step_min_side"``, ``"L/2 - delta"``, ``"gap N 2->3"``, ``"L_cant"``, ``"L + 2e"``, ...
    dimension : str
        One of :data:`DIMENSIONS`.
    value_m : float
    why : str
        What changes across it.
    """

    name: str
    dimension: str
    value_m: float
    why: str


# ----------------------------------------------------------------------------- thresholds


def _changes(f: Callable[[float], Hashable], lo: float, hi: float, step: float) -> list[tuple[float, Any, Any]]:
    """Where ``f`` changes its value on ``(lo, hi]``: (x, value below, value above), bisected to 1e-10."""
    xs = np.arange(lo + step, hi + step / 2, step)
    vals = [f(float(x)) for x in xs]
    out = []
    for i in range(len(xs) - 1):
        if vals[i] != vals[i + 1]:
            a, b = float(xs[i]), float(xs[i + 1])
            while b - a > 1e-10:
                m = (a + b) / 2
                if f(m) == vals[i]:
                    a = m
                else:
                    b = m
            out.append((b, vals[i], vals[i + 1]))
    return out


def _needed_depth(h: float, cs: CrossingSettings) -> float | None:
    """Least top depth that makes a step of height ``h`` climbable (None: no depth does, or any does)."""
    if h <= cs.solo_step_m or not cross_step(h, None, cs).feasible:
        return None
    a, b = 0.0, 10.0
    while b - a > 1e-10:
        m = (a + b) / 2
        if cross_step(h, m, cs).feasible:
            b = m
        else:
            a = m
    return b


@functools.lru_cache(maxsize=16)
def thresholds(settings: ArenaSettings = ArenaSettings()) -> tuple[Threshold, ...]:
    """Every threshold the generator keeps sizes away from, computed from the crossing rules.

    Heights: where :func:`cross_step` ``(h)`` changes (h_solo, then each ``k·L − c``) and the rear
    camera's height (above it the camera cannot see a top); step depths: for each height band
    where the depth matters, the least depth :func:`cross_step` accepts (``n_b·L``); the step
    kind's shorter side (``step_min_side_m``); pit widths: where :func:`cross_gap` changes;
    gateway widths: where :func:`pass_gateway` changes (the organism width) and
    ``gateway_max_m`` (a wider gap is no gateway).
    """
    cs, s = settings.crossing, settings.obstacles
    L, c = cs.cube_m, cs.step_clearance_m
    out: list[Threshold] = []
    for x, below, above in _changes(lambda h: (cross_step(h, None, cs).robots_needed,), 0.0, 6 * L, 0.0005):
        if below == (1,):
            name, why = "h_solo", f"one robot climbs alone up to it; above, {above[0]} robots"
        else:
            k = round((x + c) / L)
            name = f"{k}L - c" if k > 1 else "L - c"
            why = (f"{below[0]} robots up to it, infeasible above (overhang {k + 1}L > L_cant)" if above == (None,)
                   else f"{below[0]} robots up to it, {above[0]} above ({k + 1} lifted at once)")
        out.append(Threshold(name, "height", x, why))
    cam = ScannerGeometry.default("rear").camera_height_m
    out.append(Threshold("camera height", "height", cam, "the rear camera sees a top only below its own height"))
    heights = sorted(t.value_m for t in out if t.dimension == "height" and t.name != "camera height")
    for lo, hi in itertools.pairwise([0.0, *heights, 6 * L]):
        d = _needed_depth((lo + hi) / 2, cs)
        if d is not None and all(abs(d - t.value_m) > 1e-9 for t in out if t.dimension == "step_depth"):
            n_b = round(d / L)
            n = cross_step((lo + hi) / 2, d, cs).robots_needed
            out.append(Threshold(f"n_b*L (N={n})", "step_depth", d,
                                 f"a top shallower than n_b*L (n_b = {n_b}) cannot hold the counterweight"))
    out.append(Threshold("step_min_side", "step_side", s.step_min_side_m,
                         "a shorter side at least this long makes a step (depth = the longer side)"))
    for x, below, above in _changes(lambda w: (cross_gap(w, cs).robots_needed,), 0.0, 4 * L, 0.0005):
        if below == (1,):
            name = "L/2 - delta"
        elif above == (None,):
            name = "L_cant"
        else:
            name = f"gap N {below[0]}->{above[0]}"
        after = "infeasible" if above[0] is None else str(above[0])
        out.append(Threshold(name, "pit_width", x, f"robots needed {below[0]} up to it, {after} above"))
    for x, below, above in _changes(lambda g: (pass_gateway(g, cs).robots_needed, pass_gateway(g, cs).organism_width),
                                    0.0, s.gateway_max_m, 0.0005):
        k = above[1]
        name = "L + 2e" if k == 1 else f"{k}L + 2e"
        why = "impassable below, one robot passes above" if below[0] is None else f"organisms {k} wide pass above"
        out.append(Threshold(name, "gateway_width", x, why))
    out.append(Threshold("gateway_max", "gateway_width", s.gateway_max_m, "a wider gap is no gateway"))
    return tuple(sorted(out, key=lambda t: (DIMENSIONS.index(t.dimension), t.value_m)))


def _by_dim(settings: ArenaSettings, dim: str) -> list[Threshold]:
    return [t for t in thresholds(settings) if t.dimension == dim]


def nearest_threshold(settings: ArenaSettings, dimension: str, value_m: float) -> tuple[Threshold, float]:
    """The threshold of ``dimension`` nearest to ``value_m`` and the distance to it, m."""
    ts = _by_dim(settings, dimension)
    best = min(ts, key=lambda t: abs(t.value_m - value_m))
    return best, abs(best.value_m - value_m)


# ----------------------------------------------------------------------------- drawing sizes


def _r4(x: float) -> float:
    """Metres on a 0.1 mm grid."""
    return round(float(x), 4)


class _Draw:
    """Size draws that keep their distance from thresholds."""

    def __init__(self, rng: np.random.Generator, settings: ArenaSettings) -> None:
        self.rng, self.s = rng, settings

    def clear(self, dim: str, v: float) -> bool:
        return all(abs(v - t.value_m) >= self.s.near_min_m - 1e-9 for t in _by_dim(self.s, dim))

    def free(self, dim: str, lo: float, hi: float) -> float:
        for _ in range(200):
            v = _r4(self.rng.uniform(lo, hi))
            if self.clear(dim, v):
                return v
        raise _Retry(f"no {dim} in [{lo}, {hi}] clear of the thresholds")

    def near(self, t: Threshold, side: str, lo: float = 0.0) -> float | None:
        """A value ``near_min..near_max`` below or above ``t``, clear of the others; None if none exists."""
        s = self.s
        sign = -1.0 if side == "below" else 1.0
        for _ in range(60):
            v = _r4(t.value_m + sign * self.rng.uniform(s.near_min_m, s.near_max_m))
            off = abs(v - t.value_m)
            if v >= lo and s.near_min_m - 1e-9 <= off <= s.near_max_m + 1e-9 and self.clear(t.dimension, v):
                return v
        return None

    def straddle(self, targets: list[Threshold], lo: float = 0.0) -> tuple[Threshold, str, float]:
        """Pick a threshold and a side at random, and a value there (sides that cannot be drawn are skipped)."""
        options = [(t, side) for t in targets for side in ("below", "above")]
        order = self.rng.permutation(len(options))
        for i in order:
            t, side = options[int(i)]
            v = self.near(t, side, lo)
            if v is not None:
                return t, side, v
        raise _Retry("no threshold could be straddled")

    def reflectivity(self) -> tuple[float, str]:
        u = self.rng.random()
        if u < 0.25:
            return round(float(self.rng.uniform(0.10, 0.20)), 3), "dark"
        if u < 0.5:
            return round(float(self.rng.uniform(0.80, 0.95)), 3), "bright"
        return round(float(self.rng.uniform(0.35, 0.70)), 3), "mid"

    def yaw_deg(self) -> float:
        return round(float(self.rng.uniform(-90.0, 90.0)), 1)


class _Retry(Exception):
    """This layout cannot be finished: draw another."""


@dataclass
class _Item:
    """One drawn obstacle of interest: its objects (placed around the origin) and the intent."""

    name: str
    item: str
    objects: list[ObjectSpec]
    intent: dict[str, Any]
    #: the gateway's passage axis (map rad) for robots to look along; None: any direction
    axis_rad: float | None = None


ITEMS = ("platform", "wall", "block", "gateway", "hole", "trench", "ramp", "cylinder")
#: the items that fit beside another in one robot's view
SMALL_ITEMS = ("block", "hole", "ramp", "cylinder")
_WEIGHTS = np.array([3.0, 1.0, 1.0, 2.0, 1.5, 1.5, 1.0, 1.0])


def _renamed(it: _Item, counts: dict[str, int]) -> _Item:
    """A trench drawn too long for the floor becomes a hole: name it so."""
    counts[it.item] = counts.get(it.item, 0) + 1
    name = f"{it.item}{counts[it.item]}"
    return replace(it, name=name, objects=[replace(o, name=name) for o in it.objects])


def _intent(t: Threshold, side: str, value: float, dimension: str | None = None) -> dict[str, Any]:
    return {"dimension": dimension or t.dimension, "straddles": t.name, "threshold_mm": round(t.value_m * 1e3, 3),
            "value_mm": round(value * 1e3, 3), "side": side,
            "distance_mm": round(abs(value - t.value_m) * 1e3, 3), "why": t.why}


def _obj(kind: str, name: str, size: tuple[float, float, float], yaw: float, refl: float,
         x: float = 0.0, y: float = 0.0) -> ObjectSpec:
    return ObjectSpec(kind=kind, x_m=x, y_m=y, yaw_deg=yaw, size_m=(_r4(size[0]), _r4(size[1]), _r4(size[2])),
                      reflectivity=refl, name=name)


def _draw_item(kind: str, name: str, d: _Draw, small: bool = False) -> _Item:
    """Draw one item; ``small``: one that fits in front of another in a robot's view (short ramps,
    holes straddling the narrow thresholds only, at most 1.5 times as long as wide)."""
    s, rng = d.s, d.rng
    cs = s.crossing
    refl, look = d.reflectivity()
    yaw = d.yaw_deg()
    heights = _by_dim(s, "height")
    if kind == "platform":
        depth_targets = _by_dim(s, "step_depth")
        if rng.random() < 0.35 and depth_targets:
            t, side, depth = d.straddle(depth_targets)
            # a height where exactly this depth decides
            for _ in range(200):
                h = d.free("height", s.min_height_m, 6 * cs.cube_m)
                need = _needed_depth(h, cs)
                if need is not None and abs(need - t.value_m) < 1e-9:
                    break
            else:
                raise _Retry(f"no height where {t.name} decides")
            intent = _intent(t, side, depth)
        else:
            t, side, h = d.straddle(heights, lo=s.min_height_m)
            # deep enough on both sides of the threshold, so the height alone decides
            needs = [n for n in (_needed_depth(x, cs) for x in (t.value_m - s.near_max_m, t.value_m + s.near_max_m, h))
                     if n is not None]
            depth = d.free("step_depth", max(needs) + 0.01, max(needs) + 0.12) if needs else d.free(
                "step_depth", 0.16, 0.40)
            intent = _intent(t, side, h)
        short = d.free("step_side", s.obstacles.step_min_side_m + s.near_min_m + 0.0001, min(depth, 0.30))
        short = min(short, depth)
        sx, sy = (depth, short) if rng.random() < 0.5 else (short, depth)
        return _Item(name, kind, [_obj("box", name, (sx, sy, h), yaw, refl)], {**intent, "surface": look})
    if kind == "wall":
        size = (_r4(rng.uniform(0.02, 0.04)), _r4(rng.uniform(0.30, 0.60)), d.free("height", 0.04, 0.20))
        return _Item(name, kind, [_obj("wall", name, size, yaw, refl)], {"dimension": "none", "surface": look})
    if kind == "block":
        size = (_r4(rng.uniform(0.04, 0.12)), _r4(rng.uniform(0.04, 0.12)), d.free("height", 0.015, 0.16))
        return _Item(name, kind, [_obj("box", name, size, yaw, refl)], {"dimension": "none", "surface": look})
    if kind == "cylinder":
        dia = _r4(rng.uniform(0.05, 0.14))
        return _Item(name, kind, [_obj("cylinder", name, (dia, dia, d.free("height", 0.02, 0.20)), 0.0, refl)],
                     {"dimension": "none", "surface": look})
    if kind == "ramp":
        length = d.free("step_depth", 0.15, 0.19 if small else 0.40)
        size = (length, _r4(rng.uniform(0.11, 0.16 if small else 0.25)), d.free("height", 0.02, 0.12))
        return _Item(name, kind, [_obj("ramp", name, size, yaw, refl)], {"dimension": "none", "surface": look})
    if kind in ("hole", "trench"):
        widths = _by_dim(s, "pit_width")
        t, side, w = d.straddle(widths[:2] if small else widths, lo=0.02)
        depth = _r4(rng.uniform(*s.pit_depth_m))
        if kind == "trench" and w * 3.5 <= 0.8:
            length = _r4(w * rng.uniform(3.5, min(5.0, 0.8 / w)))
        else:
            kind = "hole"
            length = _r4(w * rng.uniform(1.0, 1.5 if small else 2.0))
        sx, sy = (length, w) if rng.random() < 0.5 else (w, length)
        return _Item(name, kind, [_obj("hole", name, (sx, sy, depth), yaw, 0.0)], _intent(t, side, w))
    if kind == "gateway":
        targets = [t for t in _by_dim(s, "gateway_width") if t.name != "gateway_max"][: s.gateway_targets]
        t, side, g = d.straddle(targets, lo=0.01)
        ax = _r4(rng.uniform(0.05, 0.10))
        by = [_r4(rng.uniform(0.05, 0.10)) for _ in range(2)]
        hs = [d.free("height", 0.04, 0.15) for _ in range(2)]
        refl2, _ = d.reflectivity()
        phi = math.radians(yaw)
        u = np.array([-math.sin(phi), math.cos(phi)])  # the blocks' local +y: across the passage
        objs = []
        for k, (sign, b, h, rf) in enumerate(zip((1.0, -1.0), by, hs, (refl, refl2), strict=True)):
            c = sign * (g / 2 + b / 2) * u
            objs.append(_obj("box", f"{name}_{'ab'[k]}", (ax, b, h), yaw, rf, float(c[0]), float(c[1])))
        return _Item(name, kind, objs, {**_intent(t, side, g), "surface": look}, axis_rad=phi)
    raise ValueError(f"item: expected one of {ITEMS}, got {kind!r}")


# ----------------------------------------------------------------------------- placement geometry


def _square(x: float, y: float, yaw: float, side: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    h = side / 2
    local = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    return local @ np.array([[c, s], [-s, c]]) + [x, y]


def _samples(shape: Any) -> np.ndarray:
    """Points of a footprint (centre, near-corners, edge middles; a disc's rim) for line-of-sight tests."""
    if shape.radius_m is not None:
        a = np.linspace(0, 2 * math.pi, 8, endpoint=False)
        rim = shape.center + (shape.radius_m - 1e-3) * np.column_stack([np.cos(a), np.sin(a)])
        return np.vstack([shape.center, rim])
    c = shape.corners
    inner = c + (shape.center - c) * 0.02
    mids = (c + np.roll(c, -1, axis=0)) / 2
    mids = mids + (shape.center - mids) * 0.02
    return np.vstack([shape.center, inner, mids])


def _cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _blocked(p0: np.ndarray, p1: np.ndarray, edges: np.ndarray, owner_seg: np.ndarray,
             owner_edge: np.ndarray) -> np.ndarray:
    """(M,) bool: segments p0→p1 (M, 2) properly crossing an edge (E, 2, 2) of another owner."""
    if len(edges) == 0 or len(p0) == 0:
        return np.zeros(len(p0), dtype=bool)
    d = (p1 - p0)[:, None, :]
    q0, q1 = edges[None, :, 0, :], edges[None, :, 1, :]
    e = q1 - q0
    o1 = _cross2(d, q0 - p0[:, None, :])
    o2 = _cross2(d, q1 - p0[:, None, :])
    o3 = _cross2(e, p0[:, None, :] - q0)
    o4 = _cross2(e, p1[:, None, :] - q0)
    hit = (o1 * o2 < 0) & (o3 * o4 < 0) & (owner_edge[None, :] != owner_seg[:, None])
    return np.asarray(hit.any(axis=1))


def _radius(sh: Shape) -> float:
    if sh.radius_m is not None:
        return float(sh.radius_m)
    return float(np.linalg.norm(sh.corners - sh.center, axis=1).max())


def _gap(a: Shape, b: Shape) -> float:
    """Footprint-to-footprint distance, m (0 where they overlap): :func:`shape_gap`, vectorised."""
    if a.radius_m is not None or b.radius_m is not None:
        if a.radius_m is not None and b.radius_m is not None:
            return max(0.0, float(np.linalg.norm(a.center - b.center)) - a.radius_m - b.radius_m)
        disc, poly = (a, b) if a.radius_m is not None else (b, a)
        return max(0.0, float(poly.signed_distance(disc.center[None])[0]) - float(disc.radius_m or 0.0))
    P, Q = a.corners, b.corners
    for A, B in ((P, Q), (Q, P)):  # separating axis: the edge normals of both
        e = np.roll(A, -1, axis=0) - A
        n = np.column_stack([-e[:, 1], e[:, 0]])
        pa, pb = A @ n.T, B @ n.T
        if ((pa.max(axis=0) < pb.min(axis=0)) | (pb.max(axis=0) < pa.min(axis=0))).any():
            break
    else:
        return 0.0
    return float(min(np.min(np.maximum(Q_sd, 0.0)) for Q_sd in (_vertex_edge(P, Q), _vertex_edge(Q, P))))


def _vertex_edge(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Distances (|P|,) of the vertices of P to the outline of Q."""
    a = Q
    ab = np.roll(Q, -1, axis=0) - a
    ap = P[:, None, :] - a[None, :, :]
    t = np.clip(np.einsum("nmk,mk->nm", ap, ab) / np.einsum("mk,mk->m", ab, ab), 0.0, 1.0)
    return np.asarray(np.linalg.norm(ap - t[..., None] * ab[None], axis=2).min(axis=1))


def _overlap(a: Shape, b: Shape) -> bool:
    """Whether two footprints overlap or touch (a bounding-circle test first: most pairs are far apart)."""
    if float(np.linalg.norm(a.center - b.center)) > _radius(a) + _radius(b):
        return False
    return _gap(a, b) <= 0


def _edges(poly: np.ndarray) -> np.ndarray:
    return np.stack([poly, np.roll(poly, -1, axis=0)], axis=1)


@dataclass
class _View:
    """What one robot's rear camera sees of the objects."""

    camera: np.ndarray
    bearing: float  # direction the camera looks, map rad
    in_range: np.ndarray  # (n_obj,)
    seg_ok: np.ndarray  # (n_obj, S): in the field of view, not blocked by objects
    cube: np.ndarray  # (4, 2)
    inflated: np.ndarray  # (4, 2)


class _Layout:
    """Objects placed; robots being placed; who sees what."""

    def __init__(self, scene_objects: list[ObjectSpec], settings: ArenaSettings, floor: tuple[float, float],
                 floor_center: tuple[float, float] = (0.0, 0.0)) -> None:
        self.s = settings
        self.objects = scene_objects
        self.floor_center = np.asarray(floor_center, dtype=np.float64)
        self.shapes = [object_shape(o) for o in scene_objects]
        self.raised = np.array([o.kind != "hole" for o in scene_objects])
        self.floor = floor
        self.samples = [_samples(sh) for sh in self.shapes]
        self.n_s = max(len(p) for p in self.samples)
        pts = np.full((len(scene_objects), self.n_s, 2), np.nan)
        for i, p in enumerate(self.samples):
            pts[i, : len(p)] = p
            pts[i, len(p):] = p[0]
        self.pts = pts
        edges, owner = [], []
        self.discs: list[tuple[int, np.ndarray, float]] = []
        for i, (o, sh) in enumerate(zip(scene_objects, self.shapes, strict=True)):
            if o.kind == "hole":
                continue
            if sh.radius_m is not None:
                self.discs.append((i, sh.center, sh.radius_m))
            else:
                edges.append(_edges(sh.corners))
                owner += [i] * 4
        self.edges = np.concatenate(edges) if edges else np.zeros((0, 2, 2))
        self.owner = np.array(owner, dtype=np.int64)
        self.views: list[_View] = []
        geom = ScannerGeometry.default("rear")
        self.half_fov = geom.camera.horizontal_fov_rad() / 2 - settings.fov_margin_rad
        self.body = RobotBody()

    def view(self, x: float, y: float, yaw: float) -> _View:
        cube_m = self.body.cube_m
        cam = np.array([x, y]) - cube_m / 2 * np.array([math.cos(yaw), math.sin(yaw)])
        bearing = yaw + math.pi
        dist = np.array([max(0.0, float(sh.signed_distance(cam[None])[0])) for sh in self.shapes])
        in_range = (dist >= self.s.view_min_m) & (dist <= self.s.view_max_m)
        n, S = self.pts.shape[:2]
        p1 = self.pts.reshape(-1, 2)
        p0 = np.broadcast_to(cam, p1.shape)
        v = p1 - cam
        ang = np.arctan2(v[:, 1], v[:, 0]) - bearing
        ang = np.abs(np.arctan2(np.sin(ang), np.cos(ang)))
        owner_seg = np.repeat(np.arange(n), S)
        ok = ang <= self.half_fov
        ok &= ~_blocked(p0, p1, self.edges, owner_seg, self.owner)
        for i, c, r in self.discs:
            w = p1 - p0
            t = np.clip(np.einsum("ij,ij->i", c - p0, w) / np.maximum(np.einsum("ij,ij->i", w, w), 1e-18), 0, 1)
            near = np.linalg.norm(p0 + t[:, None] * w - c, axis=1) < r
            ok &= ~(near & (owner_seg != i))
        return _View(cam, bearing, in_range, ok.reshape(n, S), _square(x, y, yaw, cube_m),
                     _square(x, y, yaw, cube_m + 2 * self.s.robot_margin_m))

    def robot_fits(self, v: _View) -> bool:
        """The robot's cube grown by the margin stays on the floor, off every object and other robots' cubes."""
        (fx, fy), c = self.floor, self.floor_center
        if (np.abs(v.inflated - c) > [fx / 2, fy / 2]).any():
            return False
        infl = Shape(v.inflated, v.inflated.mean(axis=0))
        if any(_overlap(infl, sh) for sh in self.shapes):
            return False
        return not any(_overlap(infl, Shape(w.cube, w.cube.mean(axis=0))) for w in self.views)

    def seen(self, views: list[_View]) -> np.ndarray:
        """(R, n_obj) bool: robot r sees object i (range, field of view, nothing in the way)."""
        n, S = self.pts.shape[:2]
        out = np.zeros((len(views), n), dtype=bool)
        p1 = self.pts.reshape(-1, 2)
        for r, v in enumerate(views):
            ok = v.seg_ok.reshape(-1).copy()
            p0 = np.broadcast_to(v.camera, p1.shape)
            others = [w for k, w in enumerate(views) if k != r]
            if others:
                edges = np.concatenate([_edges(w.cube) for w in others])
                ok &= ~_blocked(p0, p1, edges, np.full(len(p1), -1), np.zeros(len(edges), dtype=np.int64))
            out[r] = v.in_range & ok.reshape(n, S).any(axis=1)
        return out



def _camera_pose(shapes: list[Shape], theta: float, d_face: float, cube_m: float) -> tuple[float, float, float] | None:
    """Robot pose ``(x_m, y_m, yaw_rad)`` whose rear camera is ``d_face`` from the nearest of ``shapes``.

    The camera stands on the ray at angle ``theta`` from the shapes' centre and looks back along it
    (the rear camera looks along base_link −x: ``yaw = theta``, the robot's centre half a cube
    further out). None when no point of the ray within 1.5 m is that far.
    """
    centre = np.mean([sh.center for sh in shapes], axis=0)
    u = np.array([math.cos(theta), math.sin(theta)])

    def face(rho: np.ndarray) -> np.ndarray:
        p = centre + rho[:, None] * u
        return np.min([sh.signed_distance(p) for sh in shapes], axis=0)

    step = 0.01
    rhos = np.arange(0.0, 1.5, step)
    far = np.flatnonzero(face(rhos) >= d_face)
    if far.size == 0:
        return None
    b = float(rhos[far[0]])
    if far[0] > 0:  # refine within the step
        fine = np.linspace(b - step, b, 101)
        b = float(fine[np.flatnonzero(face(fine) >= d_face)[0]])
    base = centre + (b + cube_m / 2) * u
    return float(base[0]), float(base[1]), theta


def _moved(it: _Item, x: float, y: float, yaw_deg: float) -> list[ObjectSpec]:
    """The item's objects turned to ``yaw_deg`` (about the item's origin) and moved to ``(x, y)``, 0.1 mm grid."""
    d = math.radians(yaw_deg - it.objects[0].yaw_deg)
    c, s = math.cos(d), math.sin(d)
    out = []
    for o in it.objects:
        yaw = 0.0 if o.kind == "cylinder" else round(yaw_deg, 1)
        out.append(replace(o, x_m=_r4(x + c * o.x_m - s * o.y_m), y_m=_r4(y + s * o.x_m + c * o.y_m), yaw_deg=yaw))
    return out


def _item_radius(it: _Item) -> float:
    return max(math.hypot(o.x_m, o.y_m) + math.hypot(o.size_m[0], o.size_m[1]) / 2 for o in it.objects)


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


class _Placer:
    """Objects and robots as they are put down, and the rules each new one must keep."""

    def __init__(self, s: ArenaSettings, floor: tuple[float, float], rng: np.random.Generator) -> None:
        self.s, self.floor, self.rng = s, floor, rng
        self.draw = _Draw(rng, s)
        self.objects: list[tuple[int, ObjectSpec, Shape]] = []
        self.robots: list[tuple[tuple[float, float, float], Shape, Shape]] = []
        #: per robot, the distance from its camera to the nearest face of the item it looks at
        self.robot_face: list[float] = []
        self.body = RobotBody()

    def item_fits(self, k: int, objs: list[ObjectSpec]) -> bool:
        s, (fx, fy) = self.s, self.floor
        m = s.edge_margin_m
        for o in objs:
            sh = object_shape(o)
            lo = sh.corners.min(axis=0) if sh.radius_m is None else sh.center - sh.radius_m
            hi = sh.corners.max(axis=0) if sh.radius_m is None else sh.center + sh.radius_m
            if lo[0] < -fx / 2 + m or lo[1] < -fy / 2 + m or hi[0] > fx / 2 - m or hi[1] > fy / 2 - m:
                return False
            for j, p, psh in self.objects:
                if j == k:
                    continue
                reach = _radius(sh) + _radius(psh) + s.obstacles.gateway_max_m + s.near_max_m
                if float(np.linalg.norm(sh.center - psh.center)) > reach:
                    continue  # far beyond any gateway
                gap = _gap(sh, psh)
                if gap < s.spacing_m:
                    return False
                if o.kind != "hole" and p.kind != "hole" and not self.draw.clear("gateway_width", gap):
                    return False
            if any(_overlap(sh, infl) for _, infl, _ in self.robots):
                return False
        return True

    def robot_fits(self, pose: tuple[float, float, float]) -> bool:
        (fx, fy), cube_m = self.floor, self.body.cube_m
        infl_c = _square(*pose, cube_m + 2 * self.s.robot_margin_m)
        if (np.abs(infl_c) > [fx / 2, fy / 2]).any():
            return False
        infl = Shape(infl_c, infl_c.mean(axis=0))
        if any(_overlap(infl, sh) for _, _, sh in self.objects):
            return False
        return not any(_overlap(infl, cube) for _, _, cube in self.robots)

    def add_item(self, k: int, objs: list[ObjectSpec]) -> None:
        self.objects += [(k, o, object_shape(o)) for o in objs]

    def add_robot(self, pose: tuple[float, float, float], face_m: float) -> None:
        self.robot_face.append(face_m)
        cube_m = self.body.cube_m
        infl = _square(*pose, cube_m + 2 * self.s.robot_margin_m)
        cube = _square(*pose, cube_m)
        self.robots.append((pose, Shape(infl, infl.mean(axis=0)), Shape(cube, cube.mean(axis=0))))

    def yaw_for(self, it: _Item, look_rad: float | None) -> float:
        """A yaw for the item: random, or for a gateway its passage along ``look_rad`` (± 20°)."""
        if it.axis_rad is None or look_rad is None:
            return round(float(self.rng.uniform(-90.0, 90.0)), 1)
        return round(_wrap_deg(math.degrees(look_rad) + float(self.rng.uniform(-20.0, 20.0))), 1)

    def rounded(self, pose: tuple[float, float, float]) -> tuple[float, float, float]:
        return _r4(pose[0]), _r4(pose[1]), math.radians(round(_wrap_deg(math.degrees(pose[2])), 2))

    def d_face(self, near_m: float | None = None) -> float:
        lo = self.s.view_min_m + 0.02 if near_m is None else near_m
        return float(self.rng.uniform(lo, self.s.view_max_m - 0.05))

    def anchor(self, k: int, it: _Item) -> tuple[float, float, float]:
        """Put item ``k`` somewhere on the floor and a robot looking at it."""
        fx, fy = self.floor
        for _ in range(60):
            theta = float(self.rng.uniform(-math.pi, math.pi))
            x, y = (float(self.rng.uniform(-f / 2 + 0.2, f / 2 - 0.2)) for f in (fx, fy))
            objs = _moved(it, x, y, self.yaw_for(it, theta))
            if not self.item_fits(k, objs):
                continue
            # anchors stand back, leaving room in front of them for a second item
            d = self.d_face(0.3)
            pose = _camera_pose([object_shape(o) for o in objs], theta, d, self.body.cube_m)
            if pose is None:
                continue
            pose = self.rounded(pose)
            self.add_item(k, objs)
            if self.robot_fits(pose):
                self.add_robot(pose, d)
                return pose
            self.objects = self.objects[: -len(objs)]
        raise _Retry("no room for an anchor")

    def opposite(self, k: int, theta0: float) -> tuple[float, float, float]:
        """A robot looking at item ``k`` from the side opposite ``theta0`` (± 20°)."""
        shapes = [sh for j, _, sh in self.objects if j == k]
        for _ in range(30):
            theta = theta0 + math.pi + float(self.rng.uniform(-0.35, 0.35))
            d = self.d_face()
            pose = _camera_pose(shapes, theta, d, self.body.cube_m)
            if pose is not None:
                pose = self.rounded(pose)
                if self.robot_fits(pose):
                    self.add_robot(pose, d)
                    return pose
        raise _Retry("no room for an opposite robot")

    def in_view(self, k: int, it: _Item, half_fov: float) -> None:
        """Put item ``k`` inside the view of one of the robots, its nearest face within the view range."""
        s, cube_m = self.s, self.body.cube_m
        reach = _item_radius(it)
        for _ in range(200):
            r = int(self.rng.integers(len(self.robots)))
            (x, y, yaw), _, _ = self.robots[r]
            cam = np.array([x, y]) - cube_m / 2 * np.array([math.cos(yaw), math.sin(yaw)])
            # the item's centre may lie a little outside the view as long as part of it is inside
            look = yaw + math.pi + float(self.rng.uniform(-half_fov, half_fov)) * 1.3
            d_anchor = self.robot_face[r]
            if self.rng.random() < 0.7 and d_anchor - s.spacing_m - reach > s.view_min_m + 0.01:
                # in front of the robot's anchor: the only room a narrow view has
                rho = float(self.rng.uniform(s.view_min_m, d_anchor - s.spacing_m - reach)) + reach * 0.7
            else:
                rho = float(self.rng.uniform(s.view_min_m, s.view_max_m + reach))
            q = cam + rho * np.array([math.cos(look), math.sin(look)])
            objs = _moved(it, float(q[0]), float(q[1]), self.yaw_for(it, look))
            face = min(float(object_shape(o).signed_distance(cam[None])[0]) for o in objs)
            if s.view_min_m + 0.01 <= face <= s.view_max_m - 0.02 and self.item_fits(k, objs):
                self.add_item(k, objs)
                return
        raise _Retry("no room in view for an item")


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def _two_sided(layout: _Layout, views: list[_View], seen: np.ndarray, i: int) -> bool:
    """Whether two of the robots that see object ``i`` look at it from opposite sides."""
    c = layout.shapes[i].center
    bearings = [math.atan2(v.camera[1] - c[1], v.camera[0] - c[0]) for r, v in enumerate(views) if seen[r, i]]
    return any(abs(_wrap(a - b)) >= layout.s.opposite_rad for a in bearings for b in bearings)


# ----------------------------------------------------------------------------- the scene


def generate_scene(seed: int, robots: int | None = None, settings: ArenaSettings = ArenaSettings()) -> Scene:
    """A random arena (module docstring): the same seed and settings give the same scene.

    Parameters
    ----------
    seed : int
        Seeds everything drawn.
    robots : int, optional
        Number of robots; None draws ``robots_min..robots_max``.
    settings : ArenaSettings

    Returns
    -------
    Scene
        Named ``arena_<seed>``; its ``truth`` holds the generator's intent.

    Raises
    ------
    RuntimeError
        When ``settings.attempts`` layouts all failed (too many robots or items for the floor).
    """
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed: expected an integer >= 0, got {seed!r}")
    if robots is not None and (isinstance(robots, bool) or not isinstance(robots, int) or robots < 1):
        raise ValueError(f"robots: expected an integer >= 1, got {robots!r}")
    # the robot count has its own generator: --robots K with the K drawn gives the same arena
    drawn = int(np.random.default_rng([int(seed), 0x0B07]).integers(settings.robots_min, settings.robots_max + 1))
    k_robots = robots if robots is not None else drawn
    rng = np.random.default_rng([int(seed), 0x7A3E])
    reasons: dict[str, int] = {}
    for attempt in range(settings.attempts):
        try:
            scene = _attempt(int(seed), k_robots, settings, rng, want_sides=attempt < settings.attempts // 2)
        except _Retry as exc:
            key = str(exc).split(" for ")[0]
            reasons[key] = reasons.get(key, 0) + 1
            continue
        problems = audit(scene, settings)
        if problems:
            reasons["audit"] = reasons.get("audit", 0) + 1
            log.debug("seed %d attempt %d fails the audit: %s", seed, attempt, problems)
            continue
        log.debug("seed %d: arena after %d attempts", seed, attempt + 1)
        return scene
    raise RuntimeError(f"seed {seed}: no arena with {k_robots} robots in {settings.attempts} attempts ({reasons})")


def _attempt(seed: int, k_robots: int, s: ArenaSettings, rng: np.random.Generator, want_sides: bool) -> Scene:
    draw = _Draw(rng, s)
    floor = (round(float(rng.uniform(s.floor_min_m, s.floor_max_m)), 3),
             round(float(rng.uniform(s.floor_min_m, s.floor_max_m)), 3))
    most = min(s.items_max, max(s.items_min, s.items_per_robot * k_robots))
    n_items = int(rng.integers(s.items_min, most + 1))
    # robots first, each aimed at an anchor item; some look at an anchor from its far side. A view
    # holds one small item beside its anchor, which bounds the plan: the items left over are at
    # most as many as the robots
    plans = [(a, k_robots - a) for a in range(1, min(k_robots, n_items) + 1)
             if k_robots - a <= a and n_items - a <= k_robots]
    if not plans:
        raise _Retry("no plan for these robots and items")
    with_opposite = [p for p in plans if p[1] > 0]
    pool = with_opposite if want_sides and with_opposite else plans
    n_anchor, n_opp = pool[int(rng.integers(len(pool)))]
    counts: dict[str, int] = {}
    items = []
    for i in range(n_items):
        kinds = ITEMS if i < n_anchor else SMALL_ITEMS
        w = np.array([_WEIGHTS[ITEMS.index(k)] for k in kinds])
        kind = kinds[int(rng.choice(len(kinds), p=w / w.sum()))]
        counts[kind] = counts.get(kind, 0) + 1
        items.append(_draw_item(kind, f"{kind}{counts[kind]}", draw, small=i >= n_anchor))
    # names in the order drawn (a hole drawn as a trench too long for the floor is called a hole)
    items = [it if it.item == it.name.rstrip("0123456789") else _renamed(it, counts) for it in items]
    placer = _Placer(s, floor, rng)
    half_fov = ScannerGeometry.default("rear").camera.horizontal_fov_rad() / 2 - s.fov_margin_rad - math.radians(3)
    order = list(range(n_items))
    anchors: list[tuple[int, float]] = []
    poses: list[tuple[float, float, float]] = []
    for k in order[:n_anchor]:
        pose = placer.anchor(k, items[k])
        anchors.append((k, pose[2]))
        poses.append(pose)
    for j in rng.permutation(n_anchor)[:n_opp]:
        k, theta0 = anchors[int(j)]
        poses.append(placer.opposite(k, theta0))
    for k in order[n_anchor:]:
        placer.in_view(k, items[k], half_fov)
    objects = [o for _, o in sorted(((k, o) for k, o, _ in placer.objects), key=lambda p: p[0])]
    layout = _Layout(objects, s, floor)
    for pose in poses:
        layout.views.append(layout.view(*pose))
    seen = layout.seen(layout.views)
    cnt = seen.sum(axis=0)
    if (cnt < s.viewers_min).any() or (cnt > s.viewers_max).any():
        raise _Retry("an object seen by too few or too many robots")
    index = {o.name: i for i, o in enumerate(objects)}
    for it in items:
        g = [index[o.name] for o in it.objects]
        if not seen[:, g].all(axis=1).any():
            raise _Retry("a gateway no robot sees whole")
    robot_specs = tuple(
        RobotSpec(id=f"r{k + 1}", x_m=x, y_m=y, yaw_deg=round(math.degrees(yaw), 2), scanner="rear",
                  scanners=("rear",))
        for k, (x, y, yaw) in enumerate(poses)
    )
    sides = [_two_sided(layout, layout.views, seen, i) for i in range(len(objects))]
    if want_sides and len(objects) >= 2 and k_robots >= 2 and (all(sides) or not any(sides)):
        raise _Retry("views all from one side (or all from two)")
    seen_by = {o.name: [robot_specs[r].id for r in range(len(poses)) if seen[r, i]] for i, o in enumerate(objects)}
    scene = Scene(name=f"arena_{seed}", ambient=AMBIENT_LEVELS["office"],
                  floor_reflectivity=round(float(rng.uniform(0.4, 0.6)), 3), robots=robot_specs,
                  objects=tuple(objects), source=f"triscan-sim generate --seed {seed}",
                  floor_size_m=floor, floor_center_m=(0.0, 0.0))
    truth = _truth_table(scene, items, seen_by, sides, objects, seed, s)
    return replace(scene, truth=truth)


def _truth_table(scene: Scene, items: list[_Item], seen_by: dict[str, list[str]], sides: list[bool],
                 objects: list[ObjectSpec], seed: int, s: ArenaSettings) -> dict[str, Any]:
    true = {t.name: t for t in expected_obstacles(scene, s.obstacles)}
    side_of = {o.name: ("two sides" if sides[i] else "one side") for i, o in enumerate(objects)}
    table: dict[str, Any] = {
        "generator": "triscan.tools.arena_gen", "generator_seed": seed,
        "note": "per item: the threshold its size straddles (value and distance in mm), its true verdict, who sees it",
        "items": {},
    }
    for it in items:
        names = [o.name for o in it.objects]
        entry: dict[str, Any] = {"item": it.item, "objects": names}
        if it.item == "gateway":
            t = true[f"{names[0]}|{names[1]}"]
        else:
            t = true[names[0]]
        if it.intent.get("dimension") not in (None, "none"):
            intent = dict(it.intent)
            # the final value (positions are on a 0.1 mm grid): recompute from the truth
            value = _dimension_value(t, str(intent["dimension"]))
            intent["value_mm"] = round(value * 1e3, 3)
            intent["distance_mm"] = round(abs(value * 1e3 - float(intent["threshold_mm"])), 3)
            entry.update(intent)
        elif "surface" in it.intent:
            entry["surface"] = it.intent["surface"]
        entry["kind"] = t.kind
        entry["verdict"] = t.verdict
        if t.robots_needed is not None:
            entry["robots_needed"] = t.robots_needed
        entry["seen_by"] = sorted({r for n in names for r in seen_by[n]})
        entry["views"] = "two sides" if any(side_of[n] == "two sides" for n in names) else "one side"
        table["items"][it.name] = entry
    return table


def _dimension_value(t: TrueObstacle, dimension: str) -> float:
    if dimension == "height":
        return t.height_m
    if dimension == "step_depth":
        return float(t.depth_m if t.depth_m is not None else math.nan)
    return t.width_m  # pit_width, gateway_width


# ----------------------------------------------------------------------------- the audit


def audit(scene: Scene, settings: ArenaSettings = ArenaSettings()) -> list[str]:
    """Every way ``scene`` breaks the generator's rules (empty: none).

    Checks: the sizes that decide a verdict (raised heights and depths, steps' shorter sides
    against the step kind, pit widths, gaps between raised objects) at least ``near_min_m`` from
    every threshold of their dimension; each item's straddled size ``near_min_m..near_max_m`` from
    its threshold on the side it says; objects ``spacing_m`` apart unless one item; objects and
    robots (cube plus margin) on the floor; robots clear of objects, pits and each other; every
    object seen by ``viewers_min..viewers_max`` robots (as the ``[truth]`` table lists them).
    """
    s = settings
    problems: list[str] = []
    near = s.near_min_m - 1e-6
    true = expected_obstacles(scene, s.obstacles)
    by_name = {o.name: o for o in scene.objects}

    def check(dim: str, value: float, what: str) -> None:
        t, dist = nearest_threshold(s, dim, value)
        if dist < near:
            problems.append(f"{what}: {dim} {value * 1e3:.2f} mm is {dist * 1e3:.2f} mm from {t.name} "
                            f"({t.value_m * 1e3:.2f} mm)")

    for t in true:
        if t.family == "raised":
            check("height", t.height_m, t.name)
            if t.depth_m is not None:
                check("step_depth", t.depth_m, t.name)
            if by_name[t.name].kind != "ramp":
                check("step_side", t.width_m, t.name)
            if t.height_m < s.min_height_m:
                problems.append(f"{t.name}: height {t.height_m * 1e3:.1f} mm < {s.min_height_m * 1e3:.0f} mm")
        elif t.family == "pit":
            check("pit_width", t.width_m, t.name)
        else:
            check("gateway_width", t.width_m, t.name)
    # gaps just over gateway_max are no gateway, and must not be one by a hair either
    raised = [o for o in scene.objects if o.kind != "hole"]
    for i, a in enumerate(raised):
        for b in raised[i + 1:]:
            gap = shape_gap(object_shape(a), object_shape(b))[0]
            if gap > s.obstacles.gateway_max_m:
                check("gateway_width", gap, f"{a.name}|{b.name}")
    items = scene.truth.get("items", {}) if isinstance(scene.truth, dict) else {}
    group = {n: name for name, e in items.items() for n in e.get("objects", [])}
    for name, e in items.items():
        if e.get("dimension") in (None, "none"):
            continue
        d = float(e["value_mm"]) - float(e["threshold_mm"])
        if not (s.near_min_m * 1e3 - 1e-3 <= abs(d) <= s.near_max_m * 1e3 + 1e-3) or (d > 0) != (e["side"] == "above"):
            problems.append(f"{name}: {e['dimension']} {e['value_mm']} mm is not {s.near_min_m * 1e3:g}.."
                            f"{s.near_max_m * 1e3:g} mm {e['side']} {e['straddles']} ({e['threshold_mm']} mm)")
    objs = list(scene.objects)
    fx, fy = scene.floor_size_m
    cx, cy = scene.floor_center_m
    for i, a in enumerate(objs):
        sh = object_shape(a)
        pts = sh.corners if sh.radius_m is None else np.vstack([sh.center - sh.radius_m, sh.center + sh.radius_m])
        if (np.abs(pts[:, 0] - cx) > fx / 2).any() or (np.abs(pts[:, 1] - cy) > fy / 2).any():
            problems.append(f"{a.name}: off the floor")
        for b in objs[i + 1:]:
            same = a.name in group and group.get(a.name) == group.get(b.name)
            gap = shape_gap(sh, object_shape(b))[0]
            if (same and gap <= 0) or (not same and gap < s.spacing_m - 1e-6):
                problems.append(f"{a.name}, {b.name}: {gap * 1e3:.1f} mm apart")
    layout = _Layout(objs, s, (fx, fy), (cx, cy)) if objs else None
    views = []
    for r in scene.robots:
        if layout is None:
            break
        v = layout.view(r.x_m, r.y_m, r.yaw_rad)
        if not layout.robot_fits(v):
            problems.append(f"{r.id}: overlaps an object, a pit or a robot, or leaves the floor")
        layout.views.append(v)
        views.append(v)
    if layout is not None and views:
        seen = layout.seen(views)
        counts = seen.sum(axis=0)
        for i, o in enumerate(objs):
            if not s.viewers_min <= counts[i] <= s.viewers_max:
                problems.append(f"{o.name}: seen by {int(counts[i])} robots")
    return problems


# ----------------------------------------------------------------------------- TOML


def _toml_key(k: str) -> str:
    return k if k and all(c.isalnum() or c in "_-" for c in k) else json.dumps(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, float | np.floating):
        x = float(v)
        if math.isnan(x):
            return "nan"
        if math.isinf(x):
            return "inf" if x > 0 else "-inf"
        return repr(x)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(str(k))} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} {v!r} to TOML")


def _toml_table(path: str, table: dict[str, Any], out: list[str]) -> None:
    scalars = {k: v for k, v in table.items() if not isinstance(v, dict)}
    subs = {k: v for k, v in table.items() if isinstance(v, dict)}
    if scalars or not subs:
        out.append(f"[{path}]")
        out += [f"{_toml_key(str(k))} = {_toml_value(v)}" for k, v in scalars.items()]
        out.append("")
    for k, v in subs.items():
        _toml_table(f"{path}.{_toml_key(str(k))}", v, out)


def scene_to_toml(scene: Scene) -> str:
    """The scene as a scene file that :func:`~triscan.sim_scenes.scene.load_scene` reads back equal.

    Every field is written (floats in their shortest exact form), so loading the text gives a
    :class:`Scene` equal to ``scene`` except for ``source``. ``[truth]`` may hold nested tables,
    lists, strings, numbers and booleans.
    """
    out = [f"# {scene.name}: written by triscan.tools.arena_gen.scene_to_toml (format: docs/sim.md)", ""]
    if isinstance(scene.truth, dict) and "generator_seed" in scene.truth:
        out.insert(1, f"# regenerate: triscan-sim generate --seed {scene.truth['generator_seed']} "
                      f"--robots {len(scene.robots)}")
    out += ["[scene]", f"name = {_toml_value(scene.name)}", f"ambient = {_toml_value(float(scene.ambient))}",
            f"floor_reflectivity = {_toml_value(float(scene.floor_reflectivity))}",
            f"floor_size_m = {_toml_value([float(x) for x in scene.floor_size_m])}",
            f"floor_center_m = {_toml_value([float(x) for x in scene.floor_center_m])}", ""]
    for key, table in (("sensor", scene.sensor), ("laser", scene.laser)):
        if table:
            out.append(f"[{key}]")
            out += [f"{k} = {_toml_value(float(v))}" for k, v in table.items()]
            out.append("")
    for r in scene.robots:
        out += ["[[robots]]", f"id = {_toml_value(r.id)}", f"x_m = {_toml_value(float(r.x_m))}",
                f"y_m = {_toml_value(float(r.y_m))}", f"yaw_deg = {_toml_value(float(r.yaw_deg))}",
                f"scanner = {_toml_value(r.scanner)}"]
        if tuple(r.scanners) != (r.scanner,):
            out.append(f"scanners = {_toml_value(list(r.scanners))}")
        for k in ("baseline_mm", "tilt_deg", "laser_height_mm", "laser_power_mw"):
            v = getattr(r, k)
            if v is not None:
                out.append(f"{k} = {_toml_value(float(v))}")
        out.append("")
    for o in scene.objects:
        out += ["[[objects]]", f"kind = {_toml_value(o.kind)}", f"name = {_toml_value(o.name)}",
                f"x_m = {_toml_value(float(o.x_m))}", f"y_m = {_toml_value(float(o.y_m))}"]
        if o.z_m != 0.0:
            out.append(f"z_m = {_toml_value(float(o.z_m))}")
        out += [f"yaw_deg = {_toml_value(float(o.yaw_deg))}",
                f"size_m = {_toml_value([float(x) for x in o.size_m])}",
                f"reflectivity = {_toml_value(float(o.reflectivity))}", ""]
    if scene.truth:
        _toml_table("truth", dict(scene.truth), out)
    return "\n".join(out).rstrip("\n") + "\n"


# ----------------------------------------------------------------------------- the command line


def main(argv: list[str] | None = None) -> int:
    """``triscan-sim generate``: write a random arena's scene file."""
    p = argparse.ArgumentParser(
        prog="triscan-sim generate",
        description="Draw a random arena (docs/sim.md, 'Generated arenas'): a 1.5-2.5 m floor, 3-6 obstacles whose "
                    "sizes straddle the crossing thresholds by 5-20 mm, 2-4 robots with rear scanners that see them "
                    "from 100-500 mm. The same seed gives the same file.",
    )
    p.add_argument("--seed", type=int, required=True, help="seed (integer >= 0); the same seed gives the same scene")
    p.add_argument("--robots", type=int, default=None, metavar="K",
                   help="number of robots (default: drawn, 2-4)")
    p.add_argument("--out", type=Path, default=None, metavar="FILE",
                   help="write the scene file (TOML, metres and degrees) here; default: print it to stdout")
    add_log_level(p, "WARNING")
    examples(p, "triscan-sim generate --seed 7 --out arena7.toml")
    args = p.parse_args(argv)
    configure_logging(args.log_level)
    if args.seed < 0:
        p.error(f"--seed: expected an integer >= 0, got {args.seed}")
    if args.robots is not None and args.robots < 1:
        p.error(f"--robots: expected an integer >= 1, got {args.robots}")
    try:
        scene = generate_scene(args.seed, args.robots)
    except RuntimeError as exc:
        print(f"triscan-sim generate: {exc}", file=sys.stderr)
        return 1
    text = scene_to_toml(scene)
    if args.out is None:
        sys.stdout.write(text)
    else:
        args.out.write_text(text, encoding="utf-8")
        print(f"wrote {args.out}: {len(scene.objects)} objects, {len(scene.robots)} robots, "
              f"floor {scene.floor_size_m[0]:.3f} x {scene.floor_size_m[1]:.3f} m", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
