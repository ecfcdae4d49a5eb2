"""What the fusion service exports: ``fused.ply``, ``obstacles.json``, ``topview.png`` and the floor's
occupancy grid (``occupancy.pgm`` + ``occupancy.yaml``, the ROS map_server convention).

:func:`export_fused` draws on a :class:`~triscan.fusion.fuser.Fuser`'s public view of its map
(the fused voxels, the obstacle summary, the floor, the robots' corrected positions) and writes
the three files with :mod:`triscan.fusion.export` (the file formats). Every PLY vertex is a voxel
centroid with its ``robot`` (the lowest index of the robots that saw it), ``count`` and ``obstacle``
(:func:`label_points`).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from triscan.fusion.export import colors_by_label, write_obstacles_json, write_occupancy, write_ply, write_topview
from triscan.protocol import Obstacle

if TYPE_CHECKING:
    from triscan.fusion.fuser import Fuser

log = logging.getLogger(__name__)

#: what ``color_by`` may say
COLOR_BY = ("robot", "obstacle")


def export_fused(fuser: Fuser, out_dir: Path, color_by: str = "robot") -> dict[str, Path]:
    """Write ``fused.ply``, ``obstacles.json``, ``topview.png`` and ``occupancy.pgm``/``.yaml`` into ``out_dir``.

    Parameters
    ----------
    fuser : Fuser
        The map (its summary is brought up to date first).
    out_dir : pathlib.Path
        Created if needed.
    color_by : {"robot", "obstacle"}
        Colours of the PLY's vertices.

    Returns
    -------
    dict of str to pathlib.Path
        The paths by kind (``ply``, ``obstacles``, ``topview``, and ``occupancy``, ``occupancy_yaml``
        once a summary has a height grid).

    The occupancy grid is the floor as the evidence map knows it: free where the floor was seen
    (and nothing on it), occupied where something stands or the floor is missing, unknown
    elsewhere — including where rays passed but the floor itself was never seen. Its cells are the
    floor frame's; on a robot map the floor is level (within 1.5°), so they are ``map`` x, y.
    """
    if color_by not in COLOR_BY:
        raise ValueError(f"color_by: expected 'robot' or 'obstacle', got {color_by!r}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    c, n, m = fuser.fused()
    obstacles = fuser.obstacles()
    robot_index = m.first()
    obstacle_id = label_points(c, obstacles)
    colors = colors_by_label(obstacle_id if color_by == "obstacle" else robot_index)
    ids = fuser.robot_ids
    paths = {
        "ply": write_ply(out_dir / "fused.ply", c, colors, robot_index, ids,
                         extra={"count": n.astype(np.uint32), "obstacle": obstacle_id.astype(np.int32)},
                         comments=[f"triscan fused map, voxel {fuser.settings.voxel_m * 1e3:g} mm, frame map"]),
        "obstacles": write_obstacles_json(out_dir / "obstacles.json", obstacles, fuser.settings.fleet),
    }
    floor = fuser.floor()
    floor_z = 0.0 if floor is None else float(-floor.offset_m / floor.normal[2])
    positions, pos_ids = fuser.robot_positions()
    grid = fuser.grid()
    ground = None
    if grid is not None:
        origin = grid.map_xy(grid.origin[None, :])[0]
        ground = (grid.occupancy(), (float(origin[0]), float(origin[1])), grid.cell_m)
        paths["occupancy"], paths["occupancy_yaml"] = write_occupancy(out_dir / "occupancy.pgm", *ground)
    paths["topview"] = write_topview(out_dir / "topview.png", c, None, obstacles, floor_z,
                                     positions if len(positions) else None, pos_ids, ground=ground,
                                     tracks=fuser.robot_tracks())
    log.info("exported %d points, %d obstacles to %s", len(c), len(obstacles), out_dir)
    return paths


def label_points(points: npt.NDArray[np.float64], obstacles: list[Obstacle]) -> npt.NDArray[np.int32]:
    """Obstacle id of each point (N, 3) m inside an obstacle's footprint rectangle (0 for none), shape (N,).

    Gateways (free widths, not things) label nothing; where footprints overlap, the lower id wins.
    """
    out = np.zeros(len(points), dtype=np.int32)
    for ob in obstacles:
        if ob.kind == "gateway":
            continue
        heading = math.radians(ob.heading_deg)
        c, s = math.cos(heading), math.sin(heading)
        dx, dy = points[:, 0] - ob.x_m, points[:, 1] - ob.y_m
        across = dx * c + dy * s  # along the width direction
        along = -dx * s + dy * c
        inside = (np.abs(across) <= ob.width_mm / 2e3 + 0.005) & (np.abs(along) <= ob.length_mm / 2e3 + 0.005)
        out[inside & (out == 0)] = ob.id
    return out
