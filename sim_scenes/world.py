"""The scene's geometry: one triangle mesh (trimesh) with per-triangle reflectivity and object
index, and an Open3D ray caster built from it.

Objects sit on the floor (``z = 0`` in ``map``); a ``hole`` is a pit cut into the floor: the
floor rectangle minus the pit footprints (exact convex clipping, any yaw), plus the pit's walls
and bottom. Robots are solid 100 mm cubes (``RobotBody.cube_m``) with base_link under their
centre; a robot's own cube is left out of its own ray casts (its scanner face moves with the
bending joint and would otherwise cut into the static cube).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
import open3d as o3d
import trimesh

from triscan.agent.kinematics import RobotBody
from triscan.sim_scenes.scene import ObjectSpec, Scene

log = logging.getLogger(__name__)

_Tensor: Any = o3d.core.Tensor  # its stubs do not accept numpy arrays


def _concat(parts: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    return cast(trimesh.Trimesh, trimesh.util.concatenate(parts))

FLOOR_LABEL = "floor"


def _footprint(x_m: float, y_m: float, yaw_rad: float, sx: float, sy: float) -> np.ndarray:
    """Corners (4, 2) of a rectangle, counter-clockwise, metres."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    local = np.array([[-sx, -sy], [sx, -sy], [sx, sy], [-sx, sy]]) / 2.0
    R = np.array([[c, -s], [s, c]])
    return local @ R.T + np.array([x_m, y_m])


def _clip_halfplane(poly: np.ndarray, a: np.ndarray, b: np.ndarray, keep_left: bool) -> np.ndarray:
    """Sutherland–Hodgman clip of a convex polygon (N, 2) by the line a→b."""
    if len(poly) == 0:
        return poly
    d = b - a
    side = d[0] * (poly[:, 1] - a[1]) - d[1] * (poly[:, 0] - a[0])
    if not keep_left:
        side = -side
    out: list[np.ndarray] = []
    n = len(poly)
    for i in range(n):
        p, q = poly[i], poly[(i + 1) % n]
        sp, sq = side[i], side[(i + 1) % n]
        if sp >= 0:
            out.append(p)
        if (sp >= 0) != (sq >= 0):
            t = sp / (sp - sq)
            out.append(p + t * (q - p))
    return np.array(out) if out else np.zeros((0, 2))


def _subtract_convex(piece: np.ndarray, hole: np.ndarray) -> list[np.ndarray]:
    """Convex ``piece`` minus convex ``hole`` (both counter-clockwise) as convex pieces."""
    pieces: list[np.ndarray] = []
    rest = piece
    n = len(hole)
    for i in range(n):
        a, b = hole[i], hole[(i + 1) % n]
        outside = _clip_halfplane(rest, a, b, keep_left=False)
        if len(outside) >= 3 and _area(outside) > 1e-12:
            pieces.append(outside)
        rest = _clip_halfplane(rest, a, b, keep_left=True)
        if len(rest) < 3:
            break
    return pieces


def _area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _fan(poly: np.ndarray, z: float) -> trimesh.Trimesh:
    """A convex polygon (N, 2) at height z as a triangle fan, normal +z."""
    v = np.column_stack([poly, np.full(len(poly), z)])
    f = np.array([[0, i, i + 1] for i in range(1, len(poly) - 1)])
    return trimesh.Trimesh(v, f, process=False)


def _quad(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray, p3: np.ndarray) -> trimesh.Trimesh:
    return trimesh.Trimesh(np.array([p0, p1, p2, p3]), np.array([[0, 1, 2], [0, 2, 3]]), process=False)


def _pit(obj: ObjectSpec) -> trimesh.Trimesh:
    """Walls (facing inwards) and bottom of a pit."""
    sx, sy, depth = obj.size_m
    fp = _footprint(obj.x_m, obj.y_m, obj.yaw_rad, sx, sy)
    parts = [_fan(fp, -depth)]
    for i in range(4):
        a, b = fp[i], fp[(i + 1) % 4]
        # counter-clockwise footprint: the inside is on the left; order so the normal points inwards
        parts.append(_quad(np.r_[a, 0.0], np.r_[b, 0.0], np.r_[b, -depth], np.r_[a, -depth]))
    return _concat(parts)


def _ramp(sx: float, sy: float, sz: float) -> trimesh.Trimesh:
    """A wedge centred on its footprint, rising along local +x from 0 to ``sz``.

    Built face by face, wound outwards (a convex hull would need SciPy, which triscan does not
    depend on): bottom, the vertical face at +x, the slope, the two triangular sides.
    """
    x0, x1, y0, y1 = -sx / 2, sx / 2, -sy / 2, sy / 2
    v = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0], [x1, y0, sz], [x1, y1, sz]])
    f = np.array([[0, 2, 1], [0, 3, 2], [1, 2, 5], [1, 5, 4], [0, 4, 5], [0, 5, 3], [0, 1, 4], [3, 5, 2]])
    return trimesh.Trimesh(v, f, process=False)


def object_mesh(obj: ObjectSpec) -> trimesh.Trimesh:
    """The mesh of one solid object in map coordinates (holes: see the floor)."""
    sx, sy, sz = obj.size_m
    if obj.kind in ("box", "wall"):
        m = trimesh.creation.box(extents=(sx, sy, sz))
        m.apply_translation((0.0, 0.0, sz / 2))
    elif obj.kind == "cylinder":
        m = trimesh.creation.cylinder(radius=sx / 2, height=sz, sections=96)
        m.apply_translation((0.0, 0.0, sz / 2))
    elif obj.kind == "ramp":
        m = _ramp(sx, sy, sz)
    elif obj.kind == "hole":
        return _pit(obj)
    else:  # the loader rejects other kinds
        raise ValueError(f"object kind: expected one of box, cylinder, hole, ramp, wall, got {obj.kind!r}")
    c, s = math.cos(obj.yaw_rad), math.sin(obj.yaw_rad)
    T = np.array([[c, -s, 0, obj.x_m], [s, c, 0, obj.y_m], [0, 0, 1, obj.z_m], [0, 0, 0, 1.0]])
    m.apply_transform(T)
    return m


@dataclass(frozen=True, eq=False)
class Hits:
    """Result of casting N rays.

    Attributes
    ----------
    t_m : ndarray, shape (N,)
        Distance along the (unit) ray to the first hit, metres; inf where nothing is hit.
    triangle : ndarray, shape (N,)
        Index of the hit triangle in the world mesh, -1 where nothing is hit.
    normal : ndarray, shape (N, 3)
        Unit normal of the hit triangle (map frame), facing against the ray.
    reflectivity : ndarray, shape (N,)
        Albedo of the hit triangle, 0 where nothing is hit.
    object_id : ndarray, shape (N,)
        Index into ``World.labels``, -1 where nothing is hit.
    """

    t_m: np.ndarray
    triangle: np.ndarray
    normal: np.ndarray
    reflectivity: np.ndarray
    object_id: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return self.triangle >= 0


class RayCaster:
    """An Open3D ``RaycastingScene`` over (part of) the world mesh."""

    def __init__(self, world: World, keep: np.ndarray) -> None:
        self._tri = np.flatnonzero(keep).astype(np.int64)
        faces = world.mesh.faces[self._tri]
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            _Tensor(np.ascontiguousarray(world.mesh.vertices, dtype=np.float32)),
            _Tensor(np.ascontiguousarray(faces, dtype=np.uint32)),
        )
        self._normals = np.ascontiguousarray(world.mesh.face_normals[self._tri], dtype=np.float32)
        self._refl = world.reflectivity[self._tri].astype(np.float32)
        self._obj = world.object_index[self._tri]

    def cast_shading(self, origin: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, ...]:
        """The lean cast of the ambient image: from one ``origin`` (3,) along unit ``directions`` (N, 3).

        Returns
        -------
        hit : ndarray, shape (N,), bool
        reflectivity : ndarray, shape (N,), float32
        up : ndarray, shape (N,), float32
            z of the hit normal turned towards the ray's origin.
        cos_view : ndarray, shape (N,), float32
            |cos| of the angle between the ray and the normal.
        """
        d = np.asarray(directions, dtype=np.float32)
        rays = np.empty((len(d), 6), dtype=np.float32)
        rays[:, :3] = np.asarray(origin, dtype=np.float32)
        rays[:, 3:] = d
        ans = self.scene.cast_rays(_Tensor(rays), nthreads=0)
        prim = ans["primitive_ids"].numpy()
        hit = prim != o3d.t.geometry.RaycastingScene.INVALID_ID
        local = np.where(hit, prim, 0).astype(np.int64)
        n = self._normals[local]
        dot = np.einsum("ij,ij->i", n, d)
        up = np.where(dot > 0, -n[:, 2], n[:, 2])
        return hit, np.where(hit, self._refl[local], 0.0), up, np.abs(dot)

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """Cast rays from ``origins`` (N, 3) or (3,) along unit ``directions`` (N, 3), map frame, metres."""
        d = np.asarray(directions, dtype=np.float32)
        o = np.broadcast_to(np.asarray(origins, dtype=np.float32), d.shape)
        rays = _Tensor(np.ascontiguousarray(np.concatenate([o, d], axis=1)))
        ans = self.scene.cast_rays(rays, nthreads=0)
        t = ans["t_hit"].numpy()
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        hit = np.isfinite(t)
        local = np.where(hit, prim, 0)
        n = self._normals[local]
        flip = np.einsum("ij,ij->i", n, d) > 0
        n = np.where(flip[:, None], -n, n)
        tri = np.where(hit, self._tri[local], -1)
        refl = np.where(hit, self._refl[local], 0.0).astype(np.float32)
        obj = np.where(hit, self._obj[local], -1)
        return Hits(np.where(hit, t, np.inf), tri, n, refl, obj)


class World:
    """The scene as one mesh.

    Attributes
    ----------
    mesh : trimesh.Trimesh
        All triangles, map frame, metres.
    reflectivity : ndarray, shape (F,)
        Albedo per triangle.
    object_index : ndarray, shape (F,)
        Index into ``labels`` per triangle.
    labels : list of str
        ``"floor"``, the objects' names, ``"robot:<id>"``.
    """

    def __init__(self, scene: Scene, body: RobotBody = RobotBody()) -> None:
        self.scene = scene
        parts: list[tuple[trimesh.Trimesh, float, str]] = []
        pits = [o for o in scene.objects if o.kind == "hole"]
        fx, fy = scene.floor_size_m
        cx, cy = scene.floor_center_m
        pieces = [_footprint(cx, cy, 0.0, fx, fy)]
        for p in pits:
            hole = _footprint(p.x_m, p.y_m, p.yaw_rad, p.size_m[0], p.size_m[1])
            pieces = [q for piece in pieces for q in _subtract_convex(piece, hole)]
        floor = _concat([_fan(q, 0.0) for q in pieces])
        parts.append((floor, scene.floor_reflectivity, FLOOR_LABEL))
        for o in scene.objects:
            refl = scene.floor_reflectivity if o.kind == "hole" else o.reflectivity
            parts.append((object_mesh(o), refl, o.name))
        for r in scene.robots:
            cube = trimesh.creation.box(extents=(body.cube_m,) * 3)
            c, s = math.cos(r.yaw_rad), math.sin(r.yaw_rad)
            cube.apply_transform(
                np.array([[c, -s, 0, r.x_m], [s, c, 0, r.y_m], [0, 0, 1, body.cube_m / 2], [0, 0, 0, 1.0]])
            )
            parts.append((cube, 0.5, f"robot:{r.id}"))
        self.labels = [label for _, _, label in parts]
        self.mesh: trimesh.Trimesh = _concat([m for m, _, _ in parts])
        counts = [len(m.faces) for m, _, _ in parts]
        self.reflectivity = np.repeat([refl for _, refl, _ in parts], counts).astype(np.float64)
        self.object_index = np.repeat(np.arange(len(parts)), counts).astype(np.int64)
        self._casters: dict[str | None, RayCaster] = {}
        log.debug("world %s: %d triangles, %d parts", scene.name, len(self.mesh.faces), len(parts))

    def label_id(self, label: str) -> int:
        """Index of a label (``"floor"``, an object name, ``"robot:r1"``)."""
        return self.labels.index(label)

    def caster(self, exclude_robot: str | None = None) -> RayCaster:
        """A ray caster over the world, without the cube of ``exclude_robot`` (its own body)."""
        if exclude_robot not in self._casters:
            keep = np.ones(len(self.mesh.faces), dtype=np.bool_)
            if exclude_robot is not None:
                keep &= self.object_index != self.label_id(f"robot:{exclude_robot}")
            self._casters[exclude_robot] = RayCaster(self, keep)
        return self._casters[exclude_robot]

    def export_mesh(self, path: str | Path) -> Path:
        """Write the whole scene as one mesh (PLY, OBJ, STL, GLB by suffix), for ground truth.

        PLY files carry the per-face ``reflectivity`` and ``object_id`` as face properties and
        a grey face colour; other formats keep the grey colour only where they can.
        """
        path = Path(path)
        mesh = self.mesh.copy()
        grey = np.clip(self.reflectivity * 255.0, 0, 255).astype(np.uint8)
        rgba = np.column_stack([grey, grey, grey, np.full_like(grey, 255)])
        mesh.visual = trimesh.visual.ColorVisuals(mesh, face_colors=rgba)
        if path.suffix.lower() == ".ply":
            mesh.face_attributes["reflectivity"] = self.reflectivity.astype(np.float32)
            mesh.face_attributes["object_id"] = self.object_index.astype(np.int32)
            data = trimesh.exchange.ply.export_ply(mesh, encoding="binary", include_attributes=True)
            path.write_bytes(data)
        else:
            mesh.export(path)
        return path
