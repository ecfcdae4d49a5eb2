"""Outputs of the fusion service: the fused PLY cloud, ``obstacles.json`` and the top view PNG.

The PLY is written by us, binary little-endian: an ASCII header, then the vertices as one numpy
structured array. Every vertex carries ``x y z`` (float32, m, ``map`` frame), ``red green blue``
(uchar), ``robot`` (int32 index into the robot id table) and any extra per-vertex arrays the caller
gives (e.g. ``count``, ``obstacle``). The id table is a header comment,
``comment triscan robot_ids ["r01", "r02"]`` (JSON), so a viewer that ignores comments still
opens the file, and :func:`read_ply` gets the ids back. Open3D, trimesh and plyfile read it.

Every file is written to a temporary name in its folder and renamed, so a reader (or a crash)
never sees half a file.

matplotlib is imported by :func:`write_topview` only (Agg canvas, no pyplot state), so the
service does not pay for it unless it draws.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from triscan.protocol import OBSTACLES_FORMAT
from triscan.protocol.atomic import atomic_write
from triscan.protocol.checks import check_points
from triscan.protocol.errors import TriscanError

log = logging.getLogger(__name__)

#: header comment prefix that carries the robot id table
ROBOT_IDS_COMMENT = "triscan robot_ids "
#: colour of points that belong to no label (e.g. the floor when colouring by obstacle)
UNLABELLED_RGB = (150, 150, 150)

_NUMPY_TO_PLY = {
    np.dtype(np.int8): "char",
    np.dtype(np.uint8): "uchar",
    np.dtype(np.int16): "short",
    np.dtype(np.uint16): "ushort",
    np.dtype(np.int32): "int",
    np.dtype(np.uint32): "uint",
    np.dtype(np.float32): "float",
    np.dtype(np.float64): "double",
}
_PLY_TO_NUMPY = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_RESERVED = {"x", "y", "z", "red", "green", "blue", "robot"}
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


class PlyError(TriscanError):
    """A PLY file could not be read: not PLY, an unsupported layout, or truncated.

    Attributes
    ----------
    path : pathlib.Path
        The file.
    """

    def __init__(self, path: str | os.PathLike[str], reason: str) -> None:
        self.path = Path(path)
        super().__init__(f"PLY {self.path}: {reason}")


class HasToDict(Protocol):
    """What an obstacle summary offers (``triscan.fusion.obstacles.Obstacle``)."""

    def to_dict(self) -> dict[str, Any]: ...


ObstacleLike = Mapping[str, Any] | HasToDict


# ---------------------------------------------------------------------- colours
def palette(n: int) -> npt.NDArray[np.uint8]:
    """``n`` well-separated colours, shape (n, 3), uint8 RGB; colour ``i`` is the same for any ``n``.

    Hues step by the golden angle, saturation and value alternate over three levels, so
    neighbouring indices (robots 0, 1, 2 ...) differ strongly.
    """
    if n < 0:
        raise ValueError(f"expected n >= 0, got {n}")
    i = np.arange(n)
    h = (i * 0.618033988749895) % 1.0
    s = np.array([0.85, 0.65, 0.95])[i % 3]
    v = np.array([0.95, 0.80, 0.65])[(i // 3) % 3]
    k = np.floor(h * 6.0)
    f = h * 6.0 - k
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    k = k.astype(int) % 6
    r = np.choose(k, [v, q, p, p, t, v])
    g = np.choose(k, [t, v, v, q, p, p])
    b = np.choose(k, [p, p, t, v, v, q])
    return np.round(np.column_stack([r, g, b]) * 255).astype(np.uint8).reshape(n, 3)


def colors_by_label(
    labels: npt.ArrayLike, unlabelled_rgb: tuple[int, int, int] = UNLABELLED_RGB
) -> npt.NDArray[np.uint8]:
    """Colour each point by an integer label: a robot index, or an obstacle index.

    Parameters
    ----------
    labels : array_like, shape (N,), int
        Label per point; negative means none (drawn in ``unlabelled_rgb``).
    unlabelled_rgb : tuple of int
        RGB of unlabelled points.

    Returns
    -------
    numpy.ndarray, shape (N, 3), uint8
        RGB per point, from :func:`palette`.
    """
    lab = np.asarray(labels)
    if lab.ndim != 1 or not np.issubdtype(lab.dtype, np.integer):
        raise ValueError(f"expected integer labels of shape (N,), got {lab.dtype} {lab.shape}")
    out = np.empty((lab.size, 3), dtype=np.uint8)
    out[:] = unlabelled_rgb
    ok = lab >= 0
    if ok.any():
        out[ok] = palette(int(lab[ok].max()) + 1)[lab[ok]]
    return out


def colors_by_height(
    heights_m: npt.ArrayLike, lo_m: float | None = None, hi_m: float | None = None
) -> npt.NDArray[np.uint8]:
    """Blue (low) to red (high) ramp of heights, shape (N, 3), uint8; no matplotlib needed."""
    h = np.asarray(heights_m, dtype=np.float64).reshape(-1)
    finite = h[np.isfinite(h)]
    if lo_m is None:
        lo_m = float(finite.min()) if finite.size else 0.0
    if hi_m is None:
        hi_m = float(finite.max()) if finite.size else 1.0
    lo, hi = lo_m, hi_m
    u = np.clip((h - lo) / max(hi - lo, 1e-9), 0.0, 1.0)
    u = np.nan_to_num(u, nan=0.0)
    rgb = np.column_stack([u, 1.0 - np.abs(2.0 * u - 1.0), 1.0 - u])
    return np.round(rgb * 255).astype(np.uint8)


# ---------------------------------------------------------------------- PLY
@dataclass
class PlyCloud:
    """A point cloud read by :func:`read_ply`.

    Attributes
    ----------
    points : numpy.ndarray, shape (N, 3), float64
        Vertex positions, in the file's unit (m for triscan files).
    colors : numpy.ndarray, shape (N, 3), uint8, or None
        Vertex colours, when the file has ``red green blue``.
    robot_index : numpy.ndarray, shape (N,), int32, or None
        The ``robot`` vertex property, when present.
    robot_ids : list of str
        The robot id table from the header comment (empty for other writers' files).
    extras : dict of str to numpy.ndarray, each shape (N,)
        Every other vertex property.
    comments : list of str
        Header comments.
    """

    points: npt.NDArray[np.float64]
    colors: npt.NDArray[np.uint8] | None = None
    robot_index: npt.NDArray[np.int32] | None = None
    robot_ids: list[str] = field(default_factory=list)
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    comments: list[str] = field(default_factory=list)


def write_ply(
    path: str | os.PathLike[str],
    points: npt.ArrayLike,
    colors: npt.ArrayLike | None = None,
    robot_index: npt.ArrayLike | None = None,
    robot_ids: Sequence[str] = (),
    extra: Mapping[str, npt.ArrayLike] | None = None,
    comments: Sequence[str] = (),
) -> Path:
    """Write a binary little-endian PLY point cloud.

    Parameters
    ----------
    path : str or os.PathLike
        Output file (written atomically).
    points : array_like, shape (N, 3), float
        Positions, m, ``map`` frame; stored as float32.
    colors : array_like, shape (N, 3), uint8, optional
        RGB per point; by robot (:func:`colors_by_label` of ``robot_index``) when omitted and
        ``robot_index`` is given, else grey.
    robot_index : array_like, shape (N,), int, optional
        Index into ``robot_ids`` per point (``-1`` for none); stored as the ``robot`` property.
    robot_ids : sequence of str
        Robot id table, stored as the header comment ``triscan robot_ids [...]`` (JSON).
    extra : mapping of str to array_like, each shape (N,), optional
        More vertex properties (e.g. ``count`` uint32, ``obstacle`` int32, ``intensity``
        float32); int64, uint32 and uint64 are stored as int32 (Open3D's tensor reader skips
        ``uint``) and bool as uchar.
    comments : sequence of str
        More header comments (one line each).

    Returns
    -------
    pathlib.Path
        The file written.

    Raises
    ------
    ValueError
        On a wrong shape or dtype, an unknown robot index, or a bad property name.
    """
    path = Path(path)
    pts = check_points(points, finite=False)
    n = pts.shape[0]
    if not np.isfinite(pts).all():
        raise ValueError("expected finite points, got NaN or inf")
    rob = None
    if robot_index is not None:
        rob = np.asarray(robot_index)
        if rob.shape != (n,) or not np.issubdtype(rob.dtype, np.integer):
            raise ValueError(f"expected integer robot_index of shape ({n},), got {rob.dtype} {rob.shape}")
        if n and (rob.min() < -1 or (rob.max() >= len(robot_ids) and len(robot_ids) > 0)):
            raise ValueError(
                f"expected robot_index in -1..{len(robot_ids) - 1}, got range [{rob.min()}, {rob.max()}]"
            )
    if colors is None:
        col = colors_by_label(rob) if rob is not None else np.full((n, 3), 200, np.uint8)
    else:
        col = np.asarray(colors)
        if col.shape != (n, 3):
            raise ValueError(f"expected colors of shape ({n}, 3), got {col.shape}")
        if col.dtype != np.uint8:
            if np.issubdtype(col.dtype, np.integer) and (col.min(initial=0) < 0 or col.max(initial=0) > 255):
                raise ValueError(f"expected colors in 0..255, got range [{col.min()}, {col.max()}]")
            if not np.issubdtype(col.dtype, np.integer):
                raise ValueError(f"expected uint8 colors, got {col.dtype}")
            col = col.astype(np.uint8)
    for rid in robot_ids:
        if "\n" in rid or "\r" in rid:
            raise ValueError(f"expected robot ids without line breaks, got {rid!r}")
    for c in comments:
        if "\n" in c or "\r" in c:
            raise ValueError(f"expected one-line comments, got {c!r}")

    fields: list[tuple[str, np.dtype[Any]]] = [
        ("x", np.dtype("<f4")), ("y", np.dtype("<f4")), ("z", np.dtype("<f4")),
        ("red", np.dtype("u1")), ("green", np.dtype("u1")), ("blue", np.dtype("u1")),
    ]
    if rob is not None:
        fields.append(("robot", np.dtype("<i4")))
    extras: dict[str, np.ndarray] = {}
    for name, values in (extra or {}).items():
        if not _NAME.match(name) or name in _RESERVED:
            raise ValueError(f"expected an identifier not in {sorted(_RESERVED)} as property name, got {name!r}")
        arr = np.asarray(values)
        if arr.shape != (n,):
            raise ValueError(f"expected extra {name!r} of shape ({n},), got {arr.shape}")
        if arr.dtype == np.bool_:
            arr = arr.astype(np.uint8)
        elif arr.dtype in (np.int64, np.uint32, np.uint64):
            # Open3D's tensor reader skips "uint"; int32 is read by every reader
            if arr.size and (arr.min() < -(2**31) or arr.max() >= 2**31):
                raise ValueError(f"expected extra {name!r} within int32, got range "
                                 f"[{arr.min()}, {arr.max()}]")
            arr = arr.astype(np.int32)
        if arr.dtype not in _NUMPY_TO_PLY:
            raise ValueError(f"expected a numeric extra {name!r}, got dtype {arr.dtype}")
        extras[name] = arr
        fields.append((name, arr.dtype.newbyteorder("<")))

    vertex = np.empty(n, dtype=np.dtype(fields))
    vertex["x"], vertex["y"], vertex["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    vertex["red"], vertex["green"], vertex["blue"] = col[:, 0], col[:, 1], col[:, 2]
    if rob is not None:
        vertex["robot"] = rob
    for name, arr in extras.items():
        vertex[name] = arr

    lines = ["ply", "format binary_little_endian 1.0", "comment written by triscan"]
    lines += [f"comment {c}" for c in comments]
    if robot_ids:
        lines.append("comment " + ROBOT_IDS_COMMENT + json.dumps(list(robot_ids)))
    lines.append(f"element vertex {n}")
    for name, dt in fields:
        lines.append(f"property {_NUMPY_TO_PLY[dt.newbyteorder('=')]} {name}")
    lines.append("end_header")
    header = ("\n".join(lines) + "\n").encode("utf-8")
    with atomic_write(path) as f:
        f.write(header)
        f.write(vertex.tobytes())
    log.debug("wrote %s: %d vertices, %d B", path, n, len(header) + vertex.nbytes)
    return path


def read_ply(path: str | os.PathLike[str]) -> PlyCloud:
    """Read the vertices of a PLY point cloud (ours or another program's).

    Supports ``binary_little_endian``, ``binary_big_endian`` and ``ascii``, with the vertex
    element first or after elements of fixed-size properties; elements after the vertices
    (e.g. an empty ``face`` list) are ignored.

    Raises
    ------
    PlyError
        If the file is not PLY, has no ``x y z`` vertices, an unsupported layout, or fewer
        vertex bytes than its header announces.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise PlyError(path, f"cannot read ({exc.strerror})") from exc
    if not data.startswith(b"ply"):
        raise PlyError(path, "not a PLY file (no 'ply' magic)")
    end = data.find(b"end_header")
    if end < 0:
        raise PlyError(path, "no end_header")
    body_start = data.find(b"\n", end) + 1
    if body_start <= 0:
        raise PlyError(path, "nothing after end_header")
    header = data[:end].decode("utf-8", errors="replace").replace("\r", "").split("\n")

    fmt = None
    comments: list[str] = []
    elements: list[tuple[str, int, list[tuple[str, str, bool]]]] = []  # name, count, props
    for lineno, line in enumerate(header[1:], start=2):
        words = line.split()
        if not words:
            continue
        if words[0] == "format":
            fmt = words[1] if len(words) > 1 else None
        elif words[0] in ("comment", "obj_info"):
            comments.append(line.split(" ", 1)[1] if " " in line else "")
        elif words[0] == "element" and len(words) == 3:
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property" and elements:
            if words[1] == "list":
                elements[-1][2].append((words[-1], words[3], True))
            elif len(words) == 3 and words[1] in _PLY_TO_NUMPY:
                elements[-1][2].append((words[2], words[1], False))
            else:
                raise PlyError(path, f"header line {lineno}: unsupported property {line!r}")
        else:
            raise PlyError(path, f"header line {lineno}: unexpected {line!r}")
    if fmt not in ("binary_little_endian", "binary_big_endian", "ascii"):
        raise PlyError(path, f"unsupported format {fmt!r}")
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise PlyError(path, "no vertex element")

    order = "<" if fmt == "binary_little_endian" else ">"
    offset = body_start
    lines_before = 0
    vertex = None
    for name, count, props in elements:
        if any(is_list for _, _, is_list in props) and name != "vertex":
            if vertex is None:
                raise PlyError(path, f"element {name!r} with a list property before the vertices")
            break
        if any(is_list for _, _, is_list in props):
            raise PlyError(path, "list properties on vertices are not supported")
        dtype = np.dtype([(p, order + _PLY_TO_NUMPY[t]) for p, t, _ in props])
        if fmt == "ascii":
            if name != "vertex":
                lines_before += count
                continue
            text = data[body_start:].decode("ascii", errors="replace").split("\n")
            rows = text[lines_before : lines_before + count]
            if len(rows) < count or (count and not rows[-1].strip()):
                raise PlyError(path, f"truncated: expected {count} vertex lines")
            try:
                table = np.array([r.split()[: len(props)] for r in rows], dtype=np.float64)
            except ValueError as exc:
                raise PlyError(path, f"bad vertex line ({exc})") from exc
            if table.shape != (count, len(props)):
                raise PlyError(path, f"expected {len(props)} values per vertex line")
            vertex = np.empty(count, dtype=dtype)
            for j, (p, _, _) in enumerate(props):
                vertex[p] = table[:, j]
            break
        size = dtype.itemsize * count
        if offset + size > len(data):
            raise PlyError(
                path,
                f"truncated: element {name!r} needs {size} B at offset {offset}, "
                f"file has {len(data) - offset} B",
            )
        if name == "vertex":
            vertex = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
            break
        offset += size
    assert vertex is not None
    fields = vertex.dtype.names or ()
    if not {"x", "y", "z"} <= set(fields):
        raise PlyError(path, f"vertices without x, y, z (properties {list(fields)})")
    points = np.column_stack([vertex["x"], vertex["y"], vertex["z"]]).astype(np.float64)
    colors = None
    if {"red", "green", "blue"} <= set(fields):
        colors = np.column_stack([vertex["red"], vertex["green"], vertex["blue"]]).astype(np.uint8)
    robot = vertex["robot"].astype(np.int32) if "robot" in fields else None
    robot_ids: list[str] = []
    for c in comments:
        if c.startswith(ROBOT_IDS_COMMENT):
            try:
                robot_ids = [str(s) for s in json.loads(c[len(ROBOT_IDS_COMMENT):])]
            except json.JSONDecodeError as exc:
                raise PlyError(path, f"bad robot id table comment ({exc})") from exc
    skip = {"x", "y", "z", "red", "green", "blue", "robot"}
    extras = {f: vertex[f].astype(vertex[f].dtype.newbyteorder("=")) for f in fields if f not in skip}
    return PlyCloud(points, colors, robot, robot_ids, extras, comments)


# ---------------------------------------------------------------------- obstacles.json
def obstacle_dict(obstacle: ObstacleLike) -> dict[str, Any]:
    """The obstacles.json entry of one obstacle: a mapping as it is, or ``obstacle.to_dict()``."""
    if isinstance(obstacle, Mapping):
        return dict(obstacle)
    to_dict: Callable[[], dict[str, Any]] | None = getattr(obstacle, "to_json", None) or getattr(
        obstacle, "to_dict", None)
    if to_dict is None:
        raise ValueError(f"expected a mapping or an object with .to_json(), got {type(obstacle).__name__}")
    return dict(to_dict())


def _jsonable(value: Any) -> Any:
    """numpy scalars and arrays to Python, non-finite floats to None (JSON has no NaN)."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return [_jsonable(v) for v in value.tolist()]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def obstacles_document(obstacles: Iterable[ObstacleLike], fleet: str = "default", stamp_ns: int | None = None,
                       seq: int = 0, frame_id: str = "map") -> dict[str, Any]:
    """The ``obstacles.json`` document (format 2) with plain JSON values, ready for ``json.dumps``:
    ``{"format": 2, "fleet", "frame_id", "stamp_ns", "seq", "obstacles": [...]}`` (the wire
    ``ObstacleSummary``'s JSON form)."""
    return {"format": OBSTACLES_FORMAT, "fleet": fleet, "frame_id": frame_id,
            "stamp_ns": time.time_ns() if stamp_ns is None else int(stamp_ns), "seq": int(seq),
            "obstacles": [_jsonable(obstacle_dict(o)) for o in obstacles]}


def write_obstacles_json(path: str | os.PathLike[str], obstacles: Iterable[ObstacleLike], fleet: str = "default",
                         stamp_ns: int | None = None, seq: int = 0) -> Path:
    """Write ``obstacles.json`` (:func:`obstacles_document`) atomically.

    Parameters
    ----------
    path : str or os.PathLike
        Output file.
    obstacles : iterable of ``triscan.protocol.Obstacle`` or mappings
        Obstacle summaries. numpy values become plain JSON, NaN and inf become ``null``.
    fleet, stamp_ns, seq : str, int, int
        The summary's fleet, time (ns since the Unix epoch; now when None) and sequence number.
    """
    path = Path(path)
    text = json.dumps(obstacles_document(obstacles, fleet, stamp_ns, seq), indent=2, allow_nan=False) + "\n"
    with atomic_write(path) as f:
        f.write(text.encode("utf-8"))
    return path


# ---------------------------------------------------------------------- occupancy grid
#: PGM grey of each ROS occupancy value (map_server, trinary mode)
PGM_FREE, PGM_OCCUPIED, PGM_UNKNOWN = 254, 0, 205


def write_occupancy(path: str | os.PathLike[str], occupancy: npt.ArrayLike, origin_xy_m: Sequence[float],
                    resolution_m: float) -> tuple[Path, Path]:
    """Write an occupancy grid as ``<path>.pgm`` + ``<path>.yaml`` in the ROS map_server convention.

    Parameters
    ----------
    path : str or os.PathLike
        The PGM file (``occupancy.pgm``); the YAML beside it takes the same stem.
    occupancy : array_like, shape (nx, ny), int
        Per cell 0 (free), 100 (occupied) or -1 (unknown); cell (i, j) spans
        ``origin + [i, i + 1) * resolution`` in x and ``[j, j + 1)`` in y.
    origin_xy_m : sequence of 2 floats
        ``map`` position of cell (0, 0)'s lower-left corner, m.
    resolution_m : float
        Cell edge, m.

    Returns
    -------
    tuple of pathlib.Path
        The PGM and the YAML written (atomically). The PGM's first row is the grid's highest y,
        as map_server reads it; the YAML says ``mode: trinary``, ``negate: 0``.
    """
    occ = np.asarray(occupancy)
    if occ.ndim != 2:
        raise ValueError(f"expected occupancy of shape (nx, ny), got {occ.shape}")
    if not (math.isfinite(resolution_m) and resolution_m > 0):
        raise ValueError(f"expected resolution_m > 0, got {resolution_m!r}")
    img = np.full(occ.shape, PGM_UNKNOWN, dtype=np.uint8)
    img[occ == 0] = PGM_FREE
    img[occ >= 50] = PGM_OCCUPIED
    rows = np.ascontiguousarray(img.T[::-1])  # row 0 = highest y, column 0 = lowest x
    pgm = Path(path)
    header = f"P5\n# triscan floor occupancy, {resolution_m:g} m cells\n{rows.shape[1]} {rows.shape[0]}\n255\n"
    with atomic_write(pgm) as f:
        f.write(header.encode("ascii"))
        f.write(rows.tobytes())
    yaml = pgm.with_suffix(".yaml")
    text = (f"image: {pgm.name}\nmode: trinary\nresolution: {resolution_m:g}\n"
            f"origin: [{float(origin_xy_m[0]):.6f}, {float(origin_xy_m[1]):.6f}, 0.0]\n"
            "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n")
    with atomic_write(yaml) as f:
        f.write(text.encode("utf-8"))
    return pgm, yaml


def read_occupancy(path: str | os.PathLike[str]) -> tuple[npt.NDArray[np.int8], tuple[float, float], float]:
    """Read what :func:`write_occupancy` wrote: occupancy (nx, ny), origin (x, y) m, resolution m.

    Raises
    ------
    ValueError
        Naming the file, when the PGM or its YAML is missing or malformed.
    """
    pgm = Path(path)
    try:
        data = pgm.read_bytes()
        meta = dict(line.split(":", 1) for line in pgm.with_suffix(".yaml").read_text().splitlines() if ":" in line)
    except OSError as exc:
        raise ValueError(f"{pgm}: {exc}") from None
    fields_: list[bytes] = []
    pos = 0
    while len(fields_) < 4:
        while pos < len(data) and data[pos:pos + 1].isspace():
            pos += 1
        if data[pos:pos + 1] == b"#":
            pos = data.index(b"\n", pos) + 1
            continue
        end = pos
        while end < len(data) and not data[end:end + 1].isspace():
            end += 1
        fields_.append(data[pos:end])
        pos = end
    if fields_[0] != b"P5":
        raise ValueError(f"{pgm}: expected a binary PGM (P5), got {fields_[0]!r}")
    w, h = int(fields_[1]), int(fields_[2])
    body = data[pos + 1:pos + 1 + w * h]
    if len(body) != w * h:
        raise ValueError(f"{pgm}: truncated: expected {w * h} pixels, got {len(body)}")
    img = np.frombuffer(body, np.uint8).reshape(h, w)[::-1].T
    occ = np.full(img.shape, -1, dtype=np.int8)
    occ[img == PGM_FREE] = 0
    occ[img == PGM_OCCUPIED] = 100
    origin = [float(v) for v in meta["origin"].strip().strip("[]").split(",")[:2]]
    return occ, (origin[0], origin[1]), float(meta["resolution"])


# ---------------------------------------------------------------------- top view
def _label(ob: Mapping[str, Any]) -> str:
    kind = str(ob.get("kind", "obstacle"))
    h, w, n = ob.get("height_mm"), ob.get("width_mm"), ob.get("robots_needed")
    h_word = "depth" if kind in ("hole", "trench") else "h"
    parts = [f"{ob.get('id', '?')} {kind}"]
    dims_known = ob.get("dimensions") or {}
    dims = []
    sign = {"min": ">=", "max": "<=", "unknown": "?"}
    if h is not None:
        k = (dims_known.get("depth" if kind in ("hole", "trench") else "height") or {}).get("known", "measured")
        dims.append(f"{h_word} {sign.get(k, '')}{float(h):.0f} mm")
    if w is not None:
        k = (dims_known.get("width") or {}).get("known", "measured")
        dims.append(f"w {sign.get(k, '')}{float(w):.0f} mm")
    if dims:
        parts.append(", ".join(dims))
    verdict = ob.get("verdict")
    if verdict == "unknown":
        least = ob.get("robots_needed_min")
        parts.append("unknown" + (f" (>= {least} robots)" if least else ""))
    elif n is not None:
        parts.append(f"{verdict or 'robots'} {n}" if verdict else f"robots {n}")
    else:  # what no organism can do here: pass a gateway, span a pit, or climb the rest
        parts.append({"gateway": "impassable", "hole": "too wide to cross", "trench": "too wide to cross"}.get(
            kind, "cannot be climbed: go round"))
    return "\n".join(parts)


def _heading_rad(ob: Mapping[str, Any]) -> float:
    """Direction along which ``width_mm`` is measured: ``heading_rad``, or ``heading_deg``."""
    if ob.get("heading_rad") is not None:
        return float(ob["heading_rad"])
    if ob.get("heading_deg") is not None:
        return math.radians(float(ob["heading_deg"]))
    return 0.0


def _footprint(x_m: float, y_m: float, width_m: float, length_m: float,
               heading_rad: float) -> npt.NDArray[np.float64]:
    """Corners, shape (4, 2), m, of a rectangle: ``width_m`` along the heading, ``length_m`` across."""
    u = np.array([math.cos(heading_rad), math.sin(heading_rad)]) * width_m / 2.0
    v = np.array([-math.sin(heading_rad), math.cos(heading_rad)]) * length_m / 2.0
    return np.array([-u - v, u - v, u + v, -u + v]) + np.array([x_m, y_m])


def write_topview(
    path: str | os.PathLike[str],
    centroids: npt.ArrayLike,
    heights: npt.ArrayLike | None,
    obstacles: Iterable[ObstacleLike] = (),
    floor_z: float = 0.0,
    robot_positions: npt.ArrayLike | None = None,
    robot_ids: Sequence[str] = (),
    title: str = "triscan fused map (top view)",
    dpi: int = 150,
    ground: tuple[npt.ArrayLike, Sequence[float], float] | None = None,
    tracks: Mapping[str, npt.ArrayLike] | None = None,
) -> Path:
    """Draw the map from above as a PNG: height colour-coded, obstacles outlined and labelled.

    Parameters
    ----------
    path : str or os.PathLike
        Output PNG (written atomically).
    centroids : array_like, shape (M, 3), float
        Voxel centroids (or any points), m, ``map`` frame.
    heights : array_like, shape (M,), float, or None
        Height above the floor per point, m; ``centroids[:, 2] - floor_z`` when None.
    obstacles : iterable of mapping or object with ``to_dict()``
        Obstacle summaries: each drawn at ``(x_m, y_m)``, as a rectangle with ``width_mm``
        along the summary's heading (``heading_rad`` or ``heading_deg``, the direction a robot
        crosses it; ``x`` when absent) and ``length_mm`` across, or as the polygon
        ``footprint_m`` [[x, y], ...] when it has that), labelled with its height (depth for
        holes and trenches), width and robots needed.
    floor_z : float
        Floor height in ``map``, m.
    robot_positions : array_like, shape (R, 2) or (R, 3), optional
        Robot positions, m, drawn as triangles and labelled with ``robot_ids``.
    robot_ids : sequence of str
        Labels for ``robot_positions``.
    title : str
        Figure title.
    dpi : int
        Resolution.
    ground : tuple, optional
        ``(occupancy (nx, ny), origin_xy_m, resolution_m)`` as :func:`write_occupancy` takes them:
        ground never seen is shaded grey, floor seen white, occupied cells (raised or pit) pale red.
    tracks : mapping of str to array_like, shape (S, 2) or (S, 3), optional
        Each robot's stops in order, m (:meth:`~triscan.fusion.fuser.Fuser.robot_tracks`): a robot
        that stood in more than one place has its path drawn, stop to stop.

    Returns
    -------
    pathlib.Path
        The file written.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Polygon

    path = Path(path)
    pts = check_points(centroids, "centroids", finite=False)
    if heights is None:
        h = pts[:, 2] - floor_z
    else:
        h = np.asarray(heights, dtype=np.float64)
        if h.shape != (pts.shape[0],):
            raise ValueError(f"expected heights of shape ({pts.shape[0]},), got {h.shape}")
    robots = None
    if robot_positions is not None:
        robots = np.asarray(robot_positions, dtype=np.float64)
        if robots.ndim != 2 or robots.shape[1] not in (2, 3):
            raise ValueError(f"expected robot_positions of shape (R, 2) or (R, 3), got {robots.shape}")
    obs = [obstacle_dict(o) for o in obstacles]

    fig = Figure(figsize=(9, 8), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    if ground is not None:
        occ = np.asarray(ground[0])
        (gx, gy), res = ground[1], float(ground[2])
        shade = np.full((*occ.shape, 4), (0.55, 0.55, 0.55, 0.45))  # unknown
        shade[occ == 0] = (1.0, 1.0, 1.0, 0.0)
        shade[occ >= 50] = (0.95, 0.6, 0.6, 0.5)
        ax.imshow(np.transpose(shade, (1, 0, 2)), origin="lower", interpolation="nearest",
                  extent=(gx, gx + occ.shape[0] * res, gy, gy + occ.shape[1] * res), zorder=0)
        ax.plot([], [], "s", color=(0.55, 0.55, 0.55), alpha=0.6, label="never seen")
    if pts.shape[0]:
        order = np.argsort(h)  # highest on top
        h_mm = h[order] * 1000.0
        lo, hi = np.percentile(h_mm, [1, 99]) if h_mm.size > 10 else (h_mm.min(), h_mm.max())
        span = max(abs(lo), abs(hi), 1.0)
        sc = ax.scatter(
            pts[order, 0], pts[order, 1], c=h_mm, s=1.0, marker="s", linewidths=0,
            cmap="RdYlBu_r", vmin=min(lo, -0.1 * span), vmax=max(hi, 0.1 * span), rasterized=True,
        )
        fig.colorbar(sc, ax=ax, label="height above floor (mm)", shrink=0.8)
    for ob in obs:
        x, y = ob.get("x_m"), ob.get("y_m")
        if x is None or y is None:
            continue
        footprint = ob.get("footprint_m")
        if footprint is not None and len(footprint) >= 3:
            corners = np.asarray(footprint, dtype=np.float64)[:, :2]
        else:
            w = float(ob.get("width_mm") or 0.0) / 1000.0
            ln = float(ob.get("length_mm") or 0.0) / 1000.0
            corners = _footprint(float(x), float(y), w, ln, _heading_rad(ob))
        kind = str(ob.get("kind", "obstacle"))
        colour = "tab:purple" if kind in ("hole", "trench") else (
            "tab:green" if kind == "gateway" else "black")
        ax.add_patch(Polygon(corners, closed=True, fill=False, edgecolor=colour, linewidth=1.5))
        ax.plot([x], [y], marker="+", color=colour, markersize=8)
        ax.annotate(
            _label(ob), (x, y), xytext=(6, 6), textcoords="offset points", fontsize=7,
            color=colour, bbox={"boxstyle": "round,pad=0.2", "fc": "white", "alpha": 0.75, "lw": 0},
        )
    drove = False
    for rid, track in (tracks or {}).items():
        t = np.asarray(track, dtype=np.float64)
        if t.ndim != 2 or t.shape[1] not in (2, 3):
            raise ValueError(f"expected the track of {rid} of shape (S, 2) or (S, 3), got {t.shape}")
        if len(t) < 2:
            continue
        ax.plot(t[:, 0], t[:, 1], "--", color="tab:red", linewidth=1.0, alpha=0.8,
                label=None if drove else "paths driven (stop to stop)")
        ax.plot(t[:, 0], t[:, 1], ".", color="tab:red", markersize=3)
        drove = True
    if robots is not None:
        ax.plot(robots[:, 0], robots[:, 1], "^", color="tab:red", markersize=7, label="robots")
        for i, (rx, ry) in enumerate(robots[:, :2]):
            if i < len(robot_ids):
                ax.annotate(robot_ids[i], (rx, ry), xytext=(4, -10), textcoords="offset points",
                            fontsize=7, color="tab:red")
    if robots is not None or ground is not None or drove:
        ax.legend(loc="upper right", fontsize=8)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    ax.grid(True, linewidth=0.3, alpha=0.5)
    with atomic_write(path) as f:
        fig.savefig(f, format="png", dpi=dpi)
    return path
