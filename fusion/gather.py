"""A site's map from its regions' services: one query they all answer, and one entry per obstacle.

Each regional service (``triscan-fusion --site site.toml --region NAME``) summarises what it got:
its region and the site's margin around it, where Profiles that straddle a boundary reach both
sides. ``triscan-fusion export`` asks ``triscan/<fleet>/fusion/export/**`` once — every service
answers, the whole fleet's on ``fusion/export``, each region's on ``fusion/export/<region>`` — and
collects every reply (:func:`gather_exports`). Each regional archive carries its region
(``region.json``: the site's name and margin, the region's polygon), so the gatherer needs no site
file of its own.

:func:`merge_obstacles` makes one list of the regions' entries. An obstacle within the margin of a
boundary is seen by the services on both sides; the entry kept is the one whose centre lies deepest
inside its own service's region (the owner saw everything around it: every Profile with evidence in
a region reaches that region's service), and an entry of another service that covers the same
obstacle (same family — raised, pit or gateway — and centres within half the larger footprint) is
dropped. An entry no other service reported is kept if its centre lies within its service's
region and margin — dropping an obstacle is the unsafe mistake — and dropped beyond: there
another region's service got every Profile that showed it, and knows every robot near it (a
robot's Profiles reach every region within the margin of where it stands), where this service
may take a robot it never heard of for an obstacle. :func:`write_site_export` writes each region's files into
``DIR/<region>/`` and the merged ``DIR/obstacles.json``. :class:`SiteSummary` does the same live, from
the summaries each regional service publishes on ``fusion/obstacles/<region>``.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from triscan.protocol import Obstacle, ObstacleSummary, decode, keys
from triscan.protocol.atomic import atomic_write
from triscan.protocol.errors import TriscanError
from triscan.protocol.site import Region, Site, check_polygon

log = logging.getLogger(__name__)

#: the export archive's kind of the region file, and its name
REGION_KIND = "region"
REGION_FILE = "region.json"
#: centres of one obstacle's entries from two services lie at least this close, m (beside half its footprint)
MATCH_M = 0.03
#: the families whose entries can be one obstacle (a partial view may call a step an obstacle)
FAMILY = {"obstacle": "raised", "wall": "raised", "step": "raised", "hole": "pit", "trench": "pit",
          "gateway": "gateway"}


def write_region_file(folder: Path, site: Any, region: str) -> Path:
    """``folder/region.json``: the site's name and margin and the region's polygon (for a site-wide merge)."""
    r = site.region(region)
    doc = {"format": 1, "site": site.name, "region": r.name, "margin_m": site.margin_m,
           "polygon_m": r.polygon_m.tolist(), "regions": list(site.names)}
    Path(folder).mkdir(parents=True, exist_ok=True)
    path = Path(folder) / REGION_FILE
    with atomic_write(path) as f:
        f.write((json.dumps(doc, indent=2) + "\n").encode())
    return path


@dataclass(frozen=True)
class RegionPart:
    """One service's answer: its region (None: the whole fleet's service) and its obstacle entries.

    Attributes
    ----------
    name : str
        The region's name, ``""`` for the whole fleet's service.
    region : Region or None
    obstacles : tuple of Obstacle
    site : str
        The site's name (``""`` without one).
    regions : tuple of str
        Every region of its site, as the service knows it (to tell a missing answer).
    files : dict of str to Path
        Its export's files (kind → path), where they were written.
    margin_m : float
        How far past its region it took Profiles, m (its site's margin).
    """

    name: str
    region: Region | None
    obstacles: tuple[Obstacle, ...]
    site: str = ""
    regions: tuple[str, ...] = ()
    files: dict[str, Path] | None = None
    margin_m: float = math.inf

    @classmethod
    def from_files(cls, files: dict[str, Path]) -> RegionPart:
        """The part of an unpacked export (``obstacles.json`` and, from a regional service, ``region.json``)."""
        doc = json.loads(Path(files["obstacles"]).read_text())
        obstacles = tuple(Obstacle.from_json(e) for e in doc.get("obstacles", []))
        if REGION_KIND not in files:
            return cls("", None, obstacles, files=files)
        reg = json.loads(Path(files[REGION_KIND]).read_text())
        name = keys.check_name(reg.get("region"), "region")
        region = Region(name, check_polygon(f"{files[REGION_KIND]} polygon_m", reg.get("polygon_m")))
        margin = float(reg.get("margin_m", math.inf))
        return cls(name, region, obstacles, str(reg.get("site", "")), tuple(reg.get("regions", ())), files, margin)


def _extent_m(o: Obstacle) -> float:
    """The larger side of an entry's footprint, m (what is known of it: a bound counts as its value)."""
    sides = [v for v in (o.width_mm, o.length_mm) if math.isfinite(v)]
    return max(sides, default=0.0) / 1e3


def same_obstacle(a: Obstacle, b: Obstacle, match_m: float = MATCH_M) -> bool:
    """Whether two services' entries describe one obstacle: the same family and centres within
    ``match_m`` or half the larger footprint."""
    fa, fb = FAMILY.get(a.kind, a.kind), FAMILY.get(b.kind, b.kind)
    if fa != fb:
        return False
    d = math.hypot(a.x_m - b.x_m, a.y_m - b.y_m)
    return d <= max(match_m, 0.5 * max(_extent_m(a), _extent_m(b)))


def merge_obstacles(parts: Sequence[RegionPart], match_m: float = MATCH_M) -> list[Obstacle]:
    """One entry per obstacle of the site, from the regions' entries (this module's docstring).

    Returns the entries kept, renumbered 1.. in order of x, then y (m); their other fields are the
    owning service's. With one part (one service) its entries come back as they were, renumbered.
    """
    cands: list[tuple[float, int, Obstacle]] = []
    for k, part in enumerate(parts):
        if not part.obstacles:
            continue
        xy = np.array([[o.x_m, o.y_m] for o in part.obstacles])
        depth = part.region.depth_m(xy) if part.region is not None else np.full(len(xy), np.inf)
        cands += [(float(d), k, o) for d, o in zip(depth, part.obstacles, strict=True)]
    cands.sort(key=lambda c: (-c[0], c[1], c[2].id))  # deepest inside its own region first
    kept: list[tuple[int, Obstacle]] = []
    for d, k, o in cands:
        twin = next((ko for kk, ko in kept if kk != k and same_obstacle(o, ko, match_m)), None)
        if twin is not None:
            log.debug("region %s's %s %d at (%.3f, %.3f) is the same as an entry kept at (%.3f, %.3f)",
                      parts[k].name, o.kind, o.id, o.x_m, o.y_m, twin.x_m, twin.y_m)
            continue
        if d < -parts[k].margin_m:
            log.debug("region %s's %s at (%.3f, %.3f) lies %.0f mm outside it, past its margin: dropped",
                      parts[k].name, o.kind, o.x_m, o.y_m, -1e3 * d)
            continue
        if d < 0:
            log.info("region %s's %s at (%.3f, %.3f) lies %.0f mm outside it and no other service reported it: "
                     "kept", parts[k].name, o.kind, o.x_m, o.y_m, -1e3 * d)
        kept.append((k, o))
    out = sorted((o for _, o in kept), key=lambda o: (round(o.x_m, 6), round(o.y_m, 6), o.kind))
    return [replace(o, id=i + 1) for i, o in enumerate(out)]


def missing_regions(parts: Iterable[RegionPart]) -> list[str]:
    """Regions some service names in its site that no answer came from."""
    parts = list(parts)
    named = {r for p in parts for r in p.regions}
    return sorted(named - {p.name for p in parts if p.region is not None})


def gather_exports(session: Any, fleet: str, params: str, timeout_s: float, expect: Iterable[str] = (),
                   retry_s: float = 0.2) -> list[tuple[str, bytes]]:
    """Ask ``triscan/<fleet>/fusion/export/**`` and collect every service's answer: (reply key, archive).

    One query reaches every service of the fleet — the whole fleet's on ``fusion/export``, each
    region's on ``fusion/export/<region>`` — and every reply is kept (no consolidation); with
    ``expect`` (a site's regions) the query is ``fusion/export/*``, the regions only. A query that
    no service answered, or that lacks a region of ``expect`` or of a site an answer names, is asked
    again every ``retry_s`` until ``timeout_s``: a service's queryable reaches the other routers a
    moment after it is declared.

    Raises
    ------
    ValueError
        A service refused (its error's text).
    """
    import zenoh

    want = set(expect)
    wildcard = "*" if want else "**"
    selector = f"{keys.ROOT}/{keys.check_name(fleet, 'fleet')}/fusion/export/{wildcard}" + (f"?{params}" if params
                                                                                          else "")
    deadline = time.monotonic() + timeout_s
    best: list[tuple[str, bytes]] = []
    while True:
        got: dict[str, bytes] = {}
        left = max(0.1, deadline - time.monotonic())
        for reply in session.get(selector, target=zenoh.QueryTarget.ALL,
                                 consolidation=zenoh.ConsolidationMode.NONE, timeout=left):
            if reply.ok is None:
                raise ValueError(f"a service refused: {reply.err.payload.to_bytes().decode(errors='replace')}")
            got[str(reply.ok.key_expr)] = reply.ok.payload.to_bytes()
        if len(got) > len(best):
            best = sorted(got.items())
        regions = {k.rsplit("/", 1)[-1] for k in got if not k.endswith("/fusion/export")}
        if got and want <= regions:
            return sorted(got.items())
        if time.monotonic() + retry_s > deadline:
            return best
        time.sleep(retry_s)


def site_document(obstacles: Sequence[Obstacle], fleet: str, parts: Sequence[RegionPart]) -> dict[str, Any]:
    """The merged ``obstacles.json`` (format 2) with the site's regions that answered."""
    from triscan.fusion.export import obstacles_document

    doc = obstacles_document([o.to_json() for o in obstacles], fleet)
    doc["site"] = next((p.site for p in parts if p.site), "")
    doc["regions"] = sorted(p.name for p in parts if p.region is not None)
    return doc


def owned_points(parts: Sequence[RegionPart], k: int, points_m: np.ndarray) -> np.ndarray:
    """Which of part ``k``'s points (N, 3) m are its own: in its region, or nearest to it when in no region, (N,)."""
    depth = np.stack([p.region.depth_m(points_m[:, :2]) if p.region is not None else np.full(len(points_m), -np.inf)
                      for p in parts])
    return np.argmax(depth, axis=0) == k


def merge_clouds(parts: Sequence[RegionPart], path: Path) -> Path | None:
    """The site's ``fused.ply``: each region's voxels inside its own region (the voxels lie on one lattice
    in ``map``, so the pieces join without overlap), one robot table, coloured by robot. None without clouds."""
    from triscan.fusion.export import colors_by_label, read_ply, write_ply

    pieces = []
    for k, part in enumerate(parts):
        ply = (part.files or {}).get("ply")
        if part.region is None or ply is None:
            continue
        cloud = read_ply(ply)
        keep = owned_points(parts, k, cloud.points)
        ids = np.asarray(cloud.robot_ids if cloud.robot_ids else [""], dtype=object)
        index = cloud.robot_index if cloud.robot_index is not None else np.full(len(cloud.points), -1, np.int32)
        robots = np.where(index[keep] >= 0, ids[np.clip(index[keep], 0, len(ids) - 1)], "")
        count = cloud.extras.get("count", np.ones(len(cloud.points)))[keep]
        pieces.append((cloud.points[keep], robots, count))
    if not pieces:
        return None
    table = sorted({str(r) for _, robots, _ in pieces for r in robots if r})
    lookup = {r: i for i, r in enumerate(table)}
    points = np.concatenate([p for p, _, _ in pieces])
    index = np.concatenate([np.array([lookup.get(str(r), -1) for r in robots], dtype=np.int32)
                            for _, robots, _ in pieces])
    counts = np.concatenate([c for _, _, c in pieces]).astype(np.uint32)
    return write_ply(path, points, colors_by_label(index), index, table, extra={"count": counts},
                     comments=[f"triscan site map of {len(pieces)} regions, frame map"])


def write_site_export(parts: Sequence[RegionPart], fleet: str, out_dir: Path) -> dict[str, Path]:
    """The merged ``obstacles.json`` and ``fused.ply`` in ``out_dir`` (each region's own files are in
    ``out_dir/<region>/``)."""
    merged = merge_obstacles(parts)
    path = Path(out_dir) / "obstacles.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as f:
        f.write((json.dumps(site_document(merged, fleet, parts), indent=2, allow_nan=False) + "\n").encode())
    out = {"obstacles": path}
    cloud = merge_clouds(parts, Path(out_dir) / "fused.ply")
    if cloud is not None:
        out["ply"] = cloud
    return out


class SiteSummary:
    """The site's obstacles live: each region's latest ObstacleSummary (``fusion/obstacles/<region>``), merged.

    Parameters
    ----------
    site : Site
        The site's regions (its file: the gatherer needs the polygons to tell whose an entry is).
    on_change : callable(list of Obstacle), optional
        Called with the merged list after each region's new summary (from Zenoh's callback thread).
    """

    def __init__(self, site: Site, on_change: Callable[[list[Obstacle]], None] | None = None) -> None:
        self.site = site
        self.on_change = on_change
        self._latest: dict[str, ObstacleSummary] = {}
        self._lock = threading.Lock()
        self.rejected = 0

    def update(self, region: str, summary: ObstacleSummary) -> list[Obstacle]:
        """Take ``region``'s new summary (an older ``seq`` than the one held is ignored); the merged list."""
        r = self.site.region(region)
        with self._lock:
            held = self._latest.get(r.name)
            if held is None or summary.seq > held.seq or summary.time_ns > held.time_ns:
                self._latest[r.name] = summary
        merged = self.merged()
        if self.on_change is not None:
            self.on_change(merged)
        return merged

    @property
    def regions(self) -> tuple[str, ...]:
        """The regions a summary came from, in the site's order."""
        with self._lock:
            return tuple(n for n in self.site.names if n in self._latest)

    def merged(self) -> list[Obstacle]:
        """One entry per obstacle over the regions heard from (:func:`merge_obstacles`)."""
        with self._lock:
            parts = [RegionPart(n, self.site.region(n), tuple(self._latest[n].obstacles), self.site.name,
                                self.site.names, margin_m=self.site.margin_m)
                     for n in self.site.names if n in self._latest]
        return merge_obstacles(parts)

    def subscribe(self, session: Any, fleet: str) -> Any:
        """Subscribe ``session`` to every region's ``fusion/obstacles/<region>``; returns the subscriber."""
        def on_sample(sample: Any) -> None:
            try:
                parts = keys.parse_key(str(sample.key_expr))
                msg = decode(sample.payload.to_bytes())
                if not isinstance(msg, ObstacleSummary) or not parts.regions:
                    raise TriscanError(f"expected a regional ObstacleSummary, got {type(msg).__name__}")
                self.update(parts.regions[0], msg)
            except (TriscanError, ValueError) as exc:
                self.rejected += 1
                log.warning("site summary: %s ignored: %s", sample.key_expr, exc)

        return session.declare_subscriber(f"{keys.ROOT}/{keys.check_name(fleet, 'fleet')}/fusion/obstacles/*",
                                          on_sample)
