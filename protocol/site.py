"""A site split into regions, one fusion service each: the site file and where a Profile belongs.

A site larger than one base station's reach is cut into *regions* of the ``map`` frame (the one
frame every robot and service shares, ``docs/sites.md``). Each region is an axis-aligned tile or a
simple polygon; one fusion service runs per region (``triscan-fusion --site site.toml --region
NAME``) and takes the Profiles that fall in its region grown by the site's ``margin_m``, so an
obstacle that straddles a boundary is seen whole by the services on both sides. The agent reads
the same file (``triscan-agent --site site.toml``) and writes the regions a Profile concerns into
its key after the per-robot prefix (:func:`triscan.protocol.keys.region_key`), so Zenoh routes each
Profile only to the services that need it.

The site file (TOML)::

    [site]
    name = "hall"        # optional, for messages
    margin_m = 0.3       # how far past its region each service takes Profiles, m

    [regions.west]       # a tile: x_min, y_min, x_max, y_max in map, m
    tile_m = [-3.0, -2.0, -1.0, 2.0]

    [regions.middle]     # or a polygon: its corners in order, m
    polygon_m = [[-1.0, -2.0], [1.0, -2.0], [1.0, 2.0], [-1.0, 2.0]]

Region names are key chunks (:func:`~triscan.protocol.keys.check_name`). Regions must not
overlap (tiles are checked; polygons by their corners and edges). Ground outside every region
belongs to the nearest one, so no Profile is ever routed nowhere.

Pure geometry on numpy arrays (no Zenoh, no files but :func:`load_site`).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from triscan.protocol.checks import check_finite, check_points
from triscan.protocol.errors import KeyExprError
from triscan.protocol.keys import MAX_KEY_REGIONS, check_name

#: the margin when the site file names none, m: a robot's reach (its rear scanner sees ~0.5 m) and
#: more than half the largest obstacle of a 100 mm robot's world
DEFAULT_MARGIN_M = 0.3
#: most regions one site holds (each is one fusion service; a Profile's key names the ones it concerns)
MAX_REGIONS = MAX_KEY_REGIONS


def _edges(poly: npt.NDArray[np.float64]) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """The polygon's edges as start points (K, 2) and end points (K, 2)."""
    return poly, np.roll(poly, -1, axis=0)


def inside_polygon(poly: npt.NDArray[np.float64], xy: npt.NDArray[np.float64]) -> npt.NDArray[np.bool_]:
    """Whether points ``xy`` (N, 2), m, lie inside the simple polygon ``poly`` (K, 2) (even-odd rule), (N,)."""
    a, b = _edges(poly)
    x, y = xy[:, 0:1], xy[:, 1:2]
    crosses = (a[:, 1] > y) != (b[:, 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return (np.count_nonzero(crosses & (x < x_at), axis=1) % 2) == 1


def distance_to_edges(poly: npt.NDArray[np.float64], xy: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Distance of points ``xy`` (N, 2) to the polygon's boundary, m, (N,)."""
    a, b = _edges(poly)
    ab = b - a  # (K, 2)
    ap = xy[:, None, :] - a[None, :, :]  # (N, K, 2)
    t = np.clip(np.einsum("nkd,kd->nk", ap, ab) / np.maximum(np.einsum("kd,kd->k", ab, ab), 1e-18), 0.0, 1.0)
    nearest = a[None] + t[..., None] * ab[None]
    return np.sqrt(((xy[:, None, :] - nearest) ** 2).sum(axis=2)).min(axis=1)


def _segments_cross(p: npt.NDArray[np.float64], q: npt.NDArray[np.float64]) -> bool:
    """Whether an edge of polygon ``p`` properly crosses an edge of polygon ``q``."""
    a, b = _edges(p)
    c, d = _edges(q)

    def orient(u: npt.NDArray[np.float64], v: npt.NDArray[np.float64], w: npt.NDArray[np.float64]) -> Any:
        return (v[..., 0] - u[..., 0]) * (w[..., 1] - u[..., 1]) - (v[..., 1] - u[..., 1]) * (w[..., 0] - u[..., 0])

    A, B, C, D = a[:, None], b[:, None], c[None], d[None]
    o1, o2 = orient(A, B, C), orient(A, B, D)
    o3, o4 = orient(C, D, A), orient(C, D, B)
    eps = 1e-12
    return bool(np.any((o1 * o2 < -eps) & (o3 * o4 < -eps)))


def polygon_gap(p: npt.NDArray[np.float64], q: npt.NDArray[np.float64]) -> float:
    """The distance between two simple polygons (K, 2) and (M, 2), m: 0 where they overlap or touch."""
    if _segments_cross(p, q) or inside_polygon(q, p).any() or inside_polygon(p, q).any():
        return 0.0
    return float(min(distance_to_edges(q, p).min(), distance_to_edges(p, q).min()))


@dataclass(frozen=True, eq=False)
class Region:
    """One region of a site: a simple polygon in ``map`` (a tile is a 4-corner one).

    Attributes
    ----------
    name : str
        Its name, a key chunk: the ``--region`` of its fusion service.
    polygon_m : ndarray, shape (K, 2)
        Its corners in order, m, ``map`` frame (K >= 3).
    """

    name: str
    polygon_m: npt.NDArray[np.float64]

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Region) and other.name == self.name and np.array_equal(other.polygon_m,
                                                                                        self.polygon_m)

    def __hash__(self) -> int:
        return hash((self.name, self.polygon_m.tobytes()))

    def contains(self, xy: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """Whether points ``xy`` (N, 2), m, lie inside the region, (N,)."""
        return inside_polygon(self.polygon_m, np.asarray(xy, dtype=np.float64).reshape(-1, 2))

    def depth_m(self, xy: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Signed distance of points ``xy`` (N, 2) to the region's boundary, m, (N,): > 0 inside, < 0 outside."""
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        d = distance_to_edges(self.polygon_m, p)
        return np.where(self.contains(p), d, -d)

    def gap_m(self, polygon_m: npt.NDArray[np.float64]) -> float:
        """Distance from the region to another polygon (K, 2), m (0 where they overlap)."""
        return polygon_gap(self.polygon_m, polygon_m)

    @property
    def bounds_m(self) -> tuple[float, float, float, float]:
        """``(x_min, y_min, x_max, y_max)`` of its corners, m."""
        lo, hi = self.polygon_m.min(axis=0), self.polygon_m.max(axis=0)
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def check_polygon(name: str, corners: object) -> npt.NDArray[np.float64]:
    """A region's corners as an (K, 2) float array, K >= 3, finite, with a non-zero area; ValueError naming it."""
    try:
        poly = np.asarray(corners, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a list of [x, y] corners in m, got {corners!r}") from None
    if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3:
        raise ValueError(f"{name}: expected at least 3 [x, y] corners, shape (K, 2), got shape {poly.shape}")
    if not np.isfinite(poly).all():
        raise ValueError(f"{name}: expected finite corners, got {corners!r}")
    x, y = poly[:, 0], poly[:, 1]
    area = 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    if abs(area) < 1e-6:
        raise ValueError(f"{name}: expected a polygon with an area, got one of {abs(area):.2g} m^2")
    return poly


def tile_polygon(name: str, tile: object) -> npt.NDArray[np.float64]:
    """``[x_min, y_min, x_max, y_max]`` (m) as the tile's 4 corners (4, 2); ValueError naming it."""
    if not isinstance(tile, (list, tuple)) or len(tile) != 4:
        raise ValueError(f"{name}: expected [x_min, y_min, x_max, y_max] in m, got {tile!r}")
    x0, y0, x1, y1 = (check_finite(f"{name}[{i}]", v) for i, v in enumerate(tile))
    if not (x0 < x1 and y0 < y1):
        raise ValueError(f"{name}: expected x_min < x_max and y_min < y_max, got {list(tile)}")
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


@dataclass(frozen=True)
class Site:
    """The regions of a site and its margin.

    Attributes
    ----------
    regions : tuple of Region
        In the file's order; names unique.
    margin_m : float
        How far past its region a service takes Profiles (and answers for obstacles), m, >= 0.
    name : str
        For messages.
    """

    regions: tuple[Region, ...]
    margin_m: float = DEFAULT_MARGIN_M
    name: str = "site"

    def __post_init__(self) -> None:
        if not self.regions:
            raise ValueError(f"site {self.name!r}: expected at least one region, got none")
        if len(self.regions) > MAX_REGIONS:
            raise ValueError(f"site {self.name!r}: expected at most {MAX_REGIONS} regions, got {len(self.regions)}")
        names = [r.name for r in self.regions]
        if len(set(names)) != len(names):
            raise ValueError(f"site {self.name!r}: region names must be unique, got {names}")
        if not (math.isfinite(self.margin_m) and self.margin_m >= 0):
            raise ValueError(f"site {self.name!r}: margin_m: expected a number >= 0, got {self.margin_m!r}")
        for i, a in enumerate(self.regions):
            for b in self.regions[i + 1:]:
                if _overlap(a.polygon_m, b.polygon_m):
                    raise ValueError(f"site {self.name!r}: regions {a.name!r} and {b.name!r} overlap: every point "
                                     "of the map belongs to one region")

    @property
    def names(self) -> tuple[str, ...]:
        """The region names, in the file's order."""
        return tuple(r.name for r in self.regions)

    def region(self, name: str) -> Region:
        """The region called ``name``; ValueError naming the ones there are."""
        for r in self.regions:
            if r.name == name:
                return r
        raise ValueError(f"region: expected one of {', '.join(self.names)} (site {self.name!r}), got {name!r}")

    def owner(self, xy: npt.ArrayLike) -> list[str]:
        """The region each point ``xy`` (N, 2), m, belongs to: the one containing it, else the nearest."""
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        depth = np.stack([r.depth_m(p) for r in self.regions])  # (R, N)
        return [self.regions[i].name for i in np.argmax(depth, axis=0)]

    def regions_for(self, points_m: npt.ArrayLike, margin_m: float | None = None) -> tuple[str, ...]:
        """The regions that need a Profile: those within ``margin_m`` of the box around its points.

        Parameters
        ----------
        points_m : array_like, shape (N, 2) or (N, 3)
            Where the Profile's evidence lies in ``map``, m: its points *and* its rays' origins (the
            camera and the laser), for the free space the rays crossed between them is evidence too.
        margin_m : float, optional
            The site's margin by default.

        Returns
        -------
        tuple of str
            Region names in the site's order; never empty (a Profile beyond every region's margin
            goes to the nearest region). The box around the points is a superset of the
            segments from the origins to the points, so no service misses a ray it needed.
        """
        p = np.asarray(points_m, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] not in (2, 3) or not len(p):
            raise ValueError(f"points_m: expected shape (N, 2) or (N, 3) with N >= 1, got {p.shape}")
        m = self.margin_m if margin_m is None else float(margin_m)
        lo, hi = p[:, :2].min(axis=0) - 1e-6, p[:, :2].max(axis=0) + 1e-6  # never a degenerate box
        box = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
        gaps = [polygon_gap(r.polygon_m, box) for r in self.regions]
        near = tuple(r.name for r, g in zip(self.regions, gaps, strict=True) if g <= m)
        if near:
            return near
        return (self.regions[int(np.argmin(gaps))].name,)


def _overlap(p: npt.NDArray[np.float64], q: npt.NDArray[np.float64]) -> bool:
    """Whether two polygons share an area (touching along an edge is allowed)."""
    if _segments_cross(p, q):
        return True
    # a corner strictly inside the other (not on its edge), or one inside the other
    for a, b in ((p, q), (q, p)):
        ins = inside_polygon(b, a) & (distance_to_edges(b, a) > 1e-9)
        if ins.any():
            return True
    return bool(inside_polygon(q, p.mean(axis=0, keepdims=True))[0] or inside_polygon(p, q.mean(axis=0,
                                                                                          keepdims=True))[0])


def site_from_tables(data: Mapping[str, Any], source: str = "site") -> Site:
    """The site of a parsed site file's tables (``[site]``, ``[regions.<name>]``); ValueError naming the key."""
    unknown = set(data) - {"site", "regions"}
    if unknown:
        raise ValueError(f"{source}: unknown tables {sorted(unknown)} (expected [site] and [regions.<name>])")
    head = data.get("site", {})
    if not isinstance(head, Mapping) or set(head) - {"name", "margin_m"}:
        got = dict(head) if isinstance(head, Mapping) else head
        raise ValueError(f"{source}: [site] takes name and margin_m, got {got!r}")
    margin = check_finite(f"{source}: [site] margin_m", head.get("margin_m", DEFAULT_MARGIN_M))
    if margin < 0:
        raise ValueError(f"{source}: [site] margin_m: expected a number >= 0, got {margin}")
    name = str(head.get("name", Path(source).stem))
    tables = data.get("regions", {})
    if not isinstance(tables, Mapping) or not tables:
        raise ValueError(f"{source}: expected [regions.<name>] tables, each with tile_m or polygon_m, got none")
    regions = []
    for rname, table in tables.items():
        where = f"{source}: [regions.{rname}]"
        try:
            check_name(rname, "region name")
        except KeyExprError as exc:
            raise ValueError(f"{where}: {exc}") from None
        if not isinstance(table, Mapping) or len(set(table) & {"tile_m", "polygon_m"}) != 1 \
                or set(table) - {"tile_m", "polygon_m"}:
            raise ValueError(f"{where}: expected exactly one of tile_m = [x_min, y_min, x_max, y_max] or "
                             f"polygon_m = [[x, y], ...], got {dict(table) if isinstance(table, Mapping) else table!r}")
        poly = tile_polygon(f"{where} tile_m", table["tile_m"]) if "tile_m" in table \
            else check_polygon(f"{where} polygon_m", table["polygon_m"])
        regions.append(Region(rname, poly))
    try:
        return Site(tuple(regions), margin, name)
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from None


def load_site(path: str | Path) -> Site:
    """Read a site file (TOML, this module's docstring); ValueError naming the file and what is wrong."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the site file ({exc.strerror or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from None
    return site_from_tables(data, str(path))


def tiles_along_x(names: Iterable[str], x_edges_m: Iterable[float], y_min_m: float, y_max_m: float,
                  margin_m: float = DEFAULT_MARGIN_M) -> Site:
    """A site of tiles side by side along x: region ``names[i]`` spans ``x_edges_m[i] .. x_edges_m[i + 1]``."""
    names, edges = list(names), [float(x) for x in x_edges_m]
    if len(edges) != len(names) + 1:
        raise ValueError(f"x_edges_m: expected {len(names) + 1} edges for {len(names)} regions, got {len(edges)}")
    return Site(tuple(Region(n, tile_polygon(n, [edges[i], y_min_m, edges[i + 1], y_max_m]))
                      for i, n in enumerate(names)), margin_m)


def site_to_toml(site: Site) -> str:
    """The site as a site file (polygons as ``polygon_m``), read back by :func:`load_site`."""
    lines = ["[site]", f"name = \"{site.name}\"", f"margin_m = {site.margin_m!r}", ""]
    for r in site.regions:
        corners = ", ".join(f"[{x!r}, {y!r}]" for x, y in r.polygon_m.tolist())
        lines += [f"[regions.{r.name}]", f"polygon_m = [{corners}]", ""]
    return "\n".join(lines)


def evidence_points(points_map: npt.ArrayLike, origins_map: npt.ArrayLike | None = None) -> npt.NDArray[np.float64]:
    """A Profile's points (N, 3) and its rays' origins (M, 3) in ``map``, m, as one (N + M, 3) array."""
    p = check_points(points_map, "points_map", finite=True)
    if origins_map is None:
        return p
    return np.vstack([p, check_points(origins_map, "origins_map", finite=True)])
