"""Settings of the fusion service (``fusion.toml``) and the obstacle defaults of a robot-scanned map.

:class:`FusionSettings` is what a :class:`~triscan.fusion.fuser.Fuser`, the service and the
replay are configured with; :meth:`FusionSettings.from_toml` reads ``fusion.toml`` (tables
``[fusion]``, ``[obstacles]``, ``[crossing]``) and refuses unknown tables and keys.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from triscan.fusion.align import FleetAlignSettings
from triscan.fusion.carving import CarveSettings
from triscan.fusion.crossing import CrossingSettings
from triscan.fusion.floor import FloorSettings
from triscan.fusion.obstacles import ObstacleSettings
from triscan.protocol.errors import TriscanError

#: The map's floor: robots stand on it, so their odometry puts it level at z = 0; a plane tilted
#: more than this is a step top and a floor seen together, not the floor.
LEVEL_FLOOR = FloorSettings(max_tilt_rad=math.radians(1.5))

#: The range of every number in ``[fusion]`` (inclusive): what the service accepts. A value out
#: of its range is an error naming the key, the range and the file (issue 11: ``max_robots=1000``
#: was once accepted though the map held 64, ``checkpoint_period_s=0`` wrote 16,483 checkpoints in
#: 10 s, ``resend_attempts=-1`` was taken).
FUSION_RANGES: dict[str, tuple[float, float]] = {
    "voxel_m": (0.001, 0.05),
    "max_robots": (1, 100_000),
    "align_max_dist_m": (0.001, 1.0),
    "align_refine_dist_m": (0.0005, 0.5),
    "align_min_height_m": (0.0, 0.5),
    "align_max_shift_m": (0.0, 1.0),
    "align_max_yaw_rad": (0.0, math.pi / 4),
    "align_max_rmse_m": (1e-5, 0.1),
    "align_min_overlap": (1, 10_000_000),
    "align_prior_xy_m": (1e-6, 1.0),
    "align_prior_yaw_rad": (1e-6, 1.0),
    "align_min_period_s": (0.0, 3600.0),
    "resend_after_s": (0.05, 600.0),
    "resend_attempts": (0, 100),
    "summary_period_s": (0.01, 60.0),
    "checkpoint_period_s": (0.1, 86_400.0),
    "floor_refit_growth": (0.0, 100.0),
    "floor_fit_voxels": (100, 100_000_000),
    "clock_tolerance_s": (0.001, 86_400.0),
    "laser_conflict_m": (0.0, 100.0),
    "explore_rounds": (1, 10_000),
    "explore_budget_m": (0.0, 100_000.0),
    "explore_speed_m_s": (0.001, 0.2),
}
_INTS = {"max_robots", "align_min_overlap", "resend_attempts", "floor_fit_voxels", "explore_rounds"}
_BOOLS = {"align", "carve_rays", "floor_gaps", "incremental_summaries", "laser_slots", "explore"}

#: Obstacle settings for a map scanned by robots (``[obstacles]`` keys override them): the floor
#: is level.
ROBOT_MAP_OBSTACLES: dict[str, Any] = {"floor": LEVEL_FLOOR}


@dataclass(frozen=True)
class FusionSettings:
    """Settings of the fusion service (``fusion.toml``: tables ``[fusion]``, ``[obstacles]``,
    ``[crossing]``; lengths in metres, angles in radians, times in seconds as the names say).

    Attributes
    ----------
    fleet : str
        Fleet name (key expressions ``triscan/<fleet>/...``).
    voxel_m : float
        Voxel edge of the map, m.
    max_robots : int
        Robots the map takes at most: a sanity cap against runaway robot ids, not a technical
        limit (a voxel's robots are a sparse list, :class:`~triscan.fusion.membership.VoxelRobots`).
    align : bool
        Estimate a per-robot correction (False: trust odometry).
    align_max_dist_m : float
        Correspondence distance of the coarse alignment pass, m (above the odometry error).
    align_refine_dist_m : float
        Correspondence distance of the fine pass, m; its RMS residual is gated.
    align_min_height_m : float
        Voxels at least this high above z = 0 take part in the alignment, m.
    align_max_shift_m, align_max_yaw_rad : float
        Largest plausible correction: shift of the robot's view centre (m) and yaw (rad).
    align_max_rmse_m : float
        Largest RMS point-to-plane residual of the fine pass, m.
    align_min_overlap : int
        Matched surface voxels two robots' views need for their overlap to count.
    align_prior_xy_m, align_prior_yaw_rad : float
        1-σ odometry error assumed for a robot whose poses carry no covariance (all zeros), m and
        rad; a robot that reports one is held by its own.
    align_min_period_s : float
        Shortest time between two background alignments, s (sweeps that end meanwhile are
        aligned together at the next one; exports and replays align at once).
    resend_after_s : float
        How long after a SweepDone its Profiles are checked for gaps, and between two requests to the
        robot (``cmd/resend``) for the missing ones, s.
    laser_slots : bool
        Give the live robots laser time slots (:func:`triscan.protocol.slots.assign_slots` on their
        corrected poses, sent as ``cmd/laser_slot`` whenever a robot's slot changes): robots whose
        lines could fall in each other's view never light at once. Off by default (each robot then
        captures at its own pace; slots cost pairs per second, ``triscan-bench slots``).
    laser_conflict_m : float
        Robots closer than this get different slots, m.
    explore : bool
        Send the live robots to look where verdicts are undecided (:mod:`triscan.fusion.explorer`:
        a first sweep each, then rounds of goto and sweep), until every verdict is decided or the
        budget is spent. Off by default: robots are then commanded by whoever runs them.
    explore_rounds : int
        Rounds of the exploration at most.
    explore_budget_m : float
        Distance the robots may drive in all while exploring, m.
    explore_speed_m_s : float
        The speed asked of the robots' goto while exploring, m/s.
    resend_attempts : int
        Requests for a sweep's missing Profiles before they are counted lost.
    summary_period_s : float
        Shortest time between two obstacle summaries, s (they are recomputed when the map changed).
    checkpoint_period_s : float
        Time between checkpoints to ``--state``, s.
    floor_refit_growth : float
        The summary's floor plane is refitted when the map grew (or shrank) by this fraction of
        its voxels since the last fit, or when corrections changed.
    floor_fit_voxels : int
        The floor is fitted to at most this many voxels (an even subsample of the map).
    carve_rays : bool
        Carve free space along every Profile's camera and laser rays (False: hits only, nothing is
        ever known free — every verdict that needs free space stays unknown).
    floor_gaps : bool
        Count the gaps in each laser line's floor (:func:`triscan.fusion.carving.floor_gaps`): weak
        evidence of a missing floor that extends a pit the rays proved, raising only the lower end
        of its width (False: pits rest on the rays alone). Needs ``carve_rays``.
    incremental_summaries : bool
        Reuse the measurement of a region whose evidence did not change since the last summary
        (:mod:`triscan.fusion.incremental`; the same summary as a full recompute, cheaper). False:
        every summary measures every region.
    clock_tolerance_s : float
        How far a robot's clock may be from the base station's before the service warns, s
        (estimated from live Profiles: :mod:`triscan.fusion.clock`; ``docs/fusion.md``, "Clocks").
    obstacles : ObstacleSettings
        Segmentation and crossing settings (tables ``[obstacles]``, ``[crossing]``).
    """

    fleet: str = "default"
    voxel_m: float = 0.005
    max_robots: int = 1000
    align: bool = True
    align_max_dist_m: float = 0.05
    align_refine_dist_m: float = 0.010
    align_min_height_m: float = 0.010
    align_max_shift_m: float = 0.025
    align_max_yaw_rad: float = math.radians(3.0)
    align_max_rmse_m: float = 0.004
    align_min_overlap: int = FleetAlignSettings.min_correspondences
    align_prior_xy_m: float = FleetAlignSettings.prior_xy_m
    align_prior_yaw_rad: float = FleetAlignSettings.prior_yaw_rad
    align_min_period_s: float = 5.0
    resend_after_s: float = 1.0
    laser_slots: bool = False
    laser_conflict_m: float = 2.0
    explore: bool = False
    explore_rounds: int = 30
    explore_budget_m: float = 20.0
    explore_speed_m_s: float = 0.02
    resend_attempts: int = 3
    summary_period_s: float = 0.05
    checkpoint_period_s: float = 10.0
    floor_refit_growth: float = 0.5
    floor_fit_voxels: int = 10_000
    carve_rays: bool = True
    floor_gaps: bool = True
    incremental_summaries: bool = True
    clock_tolerance_s: float = 0.1
    obstacles: ObstacleSettings = field(default_factory=lambda: ObstacleSettings(**ROBOT_MAP_OBSTACLES))

    def __post_init__(self) -> None:
        from triscan.protocol.keys import check_name
        from triscan.protocol.settings_file import check_range

        check_name(self.fleet, "fleet")
        for name in _BOOLS:
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: expected true or false, got {getattr(self, name)!r}")
        for name, (lo, hi) in FUSION_RANGES.items():
            check_range(name, getattr(self, name), lo, hi, integer=name in _INTS)

    @property
    def carve(self) -> CarveSettings:
        """How rays are carved: on the height grid's cells (``[obstacles] cell_m``)."""
        c = self.obstacles.cell_m
        return CarveSettings(cell_m=c, step_m=c, ray_spacing_m=c)

    @classmethod
    def from_toml(cls, path: Path | None, **overrides: Any) -> FusionSettings:
        """Load ``fusion.toml``; unknown tables or keys are errors naming the file and key."""
        data: dict[str, Any] = {}
        if path is not None:
            try:
                data = tomllib.loads(Path(path).read_text())
            except (OSError, tomllib.TOMLDecodeError) as exc:
                raise ValueError(f"{path}: {exc}") from None
        return cls.from_tables(path, data, **overrides)

    @classmethod
    def from_tables(cls, path: Path | None, data: dict[str, Any], **overrides: Any) -> FusionSettings:
        """The settings of ``fusion.toml``'s tables already read (``path`` names the file in errors).

        The CLIs read the file once with :func:`~triscan.protocol.settings_file.split_config`,
        which takes the ``[zenoh]`` table out; what remains comes here.
        """
        bad = set(data) - {"fusion", "obstacles", "crossing"}
        if bad:
            raise ValueError(f"{path}: unknown table(s) {sorted(bad)}: expected [fusion], [obstacles], [crossing]")
        top = {f.name for f in fields(cls)} - {"obstacles"}
        fus = dict(data.get("fusion", {}))
        if set(fus) - top:
            raise ValueError(f"{path}: unknown key(s) in [fusion]: {sorted(set(fus) - top)}; expected {sorted(top)}")
        obs_names = {f.name for f in fields(ObstacleSettings)} - {"crossing", "floor"}
        obs = dict(data.get("obstacles", {}))
        if set(obs) - obs_names:
            raise ValueError(f"{path}: unknown key(s) in [obstacles]: {sorted(set(obs) - obs_names)}")
        try:
            crossing = CrossingSettings.from_mapping(data.get("crossing", {}))
            fus.update({k: v for k, v in overrides.items() if v is not None})
            voxel = float(fus.get("voxel_m", cls.voxel_m))
            obstacles = ObstacleSettings(crossing=crossing, voxel_m=voxel,
                                         **{**ROBOT_MAP_OBSTACLES, "cell_m": max(0.010, voxel), **obs})
            return cls(obstacles=obstacles, **fus)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{path or 'settings'}: {exc}") from None
        except TriscanError as exc:  # a fleet name that is no key chunk
            raise ValueError(f"{path or 'settings'}: [fusion] {exc}") from None
