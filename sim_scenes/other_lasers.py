"""Other robots' lasers on their own clocks: what lights a camera's frame besides its own laser.

Every robot's laser is 650 nm, so a camera sees the lines of the robots around it. A
:class:`RobotLaser` is one robot's laser through time: its robot's pose, its joint angle and its
on/off timing are functions of the simulated time ``t_ns`` (a constant, a callable, the
simulated MCU of that robot, or a :class:`Blink` pattern), and :meth:`RobotLaser.source_at`
gives the :class:`~triscan.sim_scenes.render.LaserSource` a renderer lights its frame with at
that instant. :class:`~triscan.sim_scenes.camera.SimCamera` takes them (``other_lasers=``) and
asks each at every frame's time; :func:`scene_lasers` makes one per other robot of a scene.

This is the in-process form: every robot rendered in one process (tests, benchmarks, the fleet
scan); a world state shared by agent processes is another matter.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol

from triscan.agent.kinematics import RobotBody, base2map, cam2base
from triscan.sim_scenes.render import FRAME_PERIOD_S, LaserConfig, LaserSource, laser_config, laser_source
from triscan.sim_scenes.scene import Scene

log = logging.getLogger(__name__)

Pose2D = tuple[float, float, float]
"""(x_m, y_m, yaw_rad) of base_link in map."""


class LaserAt(Protocol):
    """Anything that says which laser lights the scene at a time (None: it is off)."""

    def source_at(self, t_ns: int) -> LaserSource | None: ...


class LaserWorldState(Protocol):
    """What a robot's simulated MCU says about its laser and joint (``SimFirmware`` provides it)."""

    def laser_on(self, scanner: str, t_ns: int) -> bool: ...

    def joint_rad(self, t_ns: int) -> float: ...


@dataclass(frozen=True)
class Blink:
    """A laser toggling on its own clock: on during ``[phase_ns + k·period_ns, … + on_ns)``.

    Attributes
    ----------
    period_ns : int
        Period of the pattern, ns (> 0).
    on_ns : int
        How long it is on in each period, ns (0 … period).
    phase_ns : int
        Time of one switch-on, ns.
    """

    period_ns: int
    on_ns: int
    phase_ns: int = 0

    def __post_init__(self) -> None:
        if not self.period_ns > 0:
            raise ValueError(f"period_ns: expected > 0, got {self.period_ns}")
        if not 0 <= self.on_ns <= self.period_ns:
            raise ValueError(f"on_ns: expected 0 .. period_ns ({self.period_ns}), got {self.on_ns}")

    @classmethod
    def frames(cls, on_frames: float, off_frames: float, phase_frames: float = 0.0,
               frame_period_s: float = FRAME_PERIOD_S, t0_ns: int = 0) -> Blink:
        """On for ``on_frames`` camera frames, off for ``off_frames``, switched on at ``t0_ns``
        plus ``phase_frames`` frames (a fraction shifts it within a frame)."""
        frame_ns = round(frame_period_s * 1e9)  # the simulated camera's integer frame period
        return cls(round((on_frames + off_frames) * frame_ns), round(on_frames * frame_ns),
                   t0_ns + round(phase_frames * frame_ns))

    def __call__(self, t_ns: int) -> bool:
        return (int(t_ns) - self.phase_ns) % self.period_ns < self.on_ns


def _at(value: Callable[[int], float] | float, t_ns: int) -> float:
    return float(value(t_ns)) if callable(value) else float(value)


class RobotLaser:
    """One robot's laser through time, lighting other robots' cameras.

    Parameters
    ----------
    scene : Scene
        The scene the robot stands in (its spec, its scanner geometry, the ``[laser]`` table).
    robot_id : str
    scanner : "front", "rear" or None
        None: the robot's default scanner.
    laser_on : bool, or callable ``t_ns -> bool | float``
        Whether the laser is on at ``t_ns``; a float 0 … 1 is the fraction of the frame it is on
        (it scales the power). Default: always on.
    joint_rad : float or callable ``t_ns -> float``
        Its bending-joint angle, rad (the front scanner has none: 0).
    pose : (x_m, y_m, yaw_rad), callable ``t_ns -> pose``, or None
        Its base_link in map; None: the scene's pose.
    power_mw : float, callable ``t_ns -> float``, or None
        Its power when on, mW; None: the laser's (scene, robot override).
    laser : LaserConfig, optional
        Replace the scene's laser settings for this robot.
    body : RobotBody
    """

    def __init__(
        self, scene: Scene, robot_id: str, scanner: str | None = None, *,
        laser_on: bool | Callable[[int], bool | float] = True, joint_rad: float | Callable[[int], float] = 0.0,
        pose: Pose2D | Callable[[int], Pose2D] | None = None, power_mw: float | Callable[[int], float] | None = None,
        laser: LaserConfig | None = None, body: RobotBody = RobotBody(),
    ) -> None:
        self.robot = scene.robot(robot_id)
        self.scanner = self.robot.scanner if scanner is None else scanner
        if self.scanner not in self.robot.scanners:
            raise ValueError(f"robot {robot_id}: expected a scanner in {list(self.robot.scanners)}, got {scanner!r}")
        self.geometry = self.robot.geometry(self.scanner)
        self.laser = laser if laser is not None else laser_config(scene, self.robot, self.scanner)
        self.body = body
        self.laser_on = laser_on
        self.joint = joint_rad
        self.pose = pose if pose is not None else (self.robot.x_m, self.robot.y_m, self.robot.yaw_rad)
        self.power_mw = power_mw
        self.name = f"{self.robot.id}/{self.scanner}"

    @classmethod
    def from_world_state(cls, scene: Scene, robot_id: str, world_state: LaserWorldState,
                         scanner: str | None = None, *, pose: Pose2D | Callable[[int], Pose2D] | None = None,
                         body: RobotBody = RobotBody()) -> RobotLaser:
        """The laser as that robot's simulated MCU switches it and moves its joint (its
        ``laser_on``, ``joint_rad`` and, when it has one, ``laser_power_mw``)."""
        spec = scene.robot(robot_id)
        sc = spec.scanner if scanner is None else scanner
        power_fn = getattr(world_state, "laser_power_mw", None)
        power: Callable[[int], float] | None = None
        if callable(power_fn):
            def power(t_ns: int) -> float:
                return float(power_fn(sc, t_ns))
        return cls(scene, robot_id, sc, laser_on=lambda t: world_state.laser_on(sc, t),
                   joint_rad=lambda t: world_state.joint_rad(t), pose=pose, power_mw=power, body=body)

    def on_fraction(self, t_ns: int) -> float:
        """How much of the frame at ``t_ns`` the laser is on, 0 … 1."""
        on = self.laser_on(t_ns) if callable(self.laser_on) else self.laser_on
        f = float(on)
        if not (math.isfinite(f) and 0.0 <= f <= 1.0):
            raise ValueError(f"{self.name}: laser_on: expected a bool or 0 .. 1, got {on!r}")
        return f

    def source_at(self, t_ns: int) -> LaserSource | None:
        """The laser lighting the scene at ``t_ns`` (None when it is off or at no power)."""
        f = self.on_fraction(t_ns)
        power = 0.0 if f <= 0.0 else self.laser.power_mw if self.power_mw is None else _at(self.power_mw, t_ns)
        if power <= 0.0:
            return None
        pose = self.pose(t_ns) if callable(self.pose) else self.pose
        joint = _at(self.joint, t_ns) if self.geometry.mount == "rear" else 0.0
        cam2map = base2map(*pose) @ cam2base(self.geometry, joint, self.body)
        return laser_source(self.geometry, cam2map, self.laser, robot_id=self.robot.id, name=self.name,
                            power_mw=power * f)


def sources_at(lasers: Iterable[LaserAt], t_ns: int) -> list[LaserSource]:
    """The lasers lighting the scene at ``t_ns`` (those that are on)."""
    return [s for las in lasers if (s := las.source_at(t_ns)) is not None]


def scene_lasers(scene: Scene, viewer_id: str, *, laser_on: bool | Callable[[int], bool | float] = True,
                 joint_rad: float | Callable[[int], float] = 0.0, scanners: Sequence[str] | None = None,
                 body: RobotBody = RobotBody()) -> list[RobotLaser]:
    """One :class:`RobotLaser` per other robot of the scene (not ``viewer_id``), each at its scene
    pose, with its default scanner (or each of ``scanners`` it carries), sharing one timing."""
    out: list[RobotLaser] = []
    for spec in scene.robots:
        if spec.id == viewer_id:
            continue
        for sc in (spec.scanner,) if scanners is None else [s for s in scanners if s in spec.scanners]:
            out.append(RobotLaser(scene, spec.id, sc, laser_on=laser_on, joint_rad=joint_rad, body=body))
    return out
