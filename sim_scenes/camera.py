"""A simulated camera: the renderer behind the agent's :class:`~triscan.agent.camera.CameraSource`.

Frames come at a simulated 30 fps clock: each :meth:`SimCamera.grab` advances ``t_ns`` by one
frame period and renders what the camera sees at that instant, asking the world state (the
simulated MCU) whether the laser is on and where the bending joint is. With ``realtime=True``
grabs are paced to the wall clock as a real camera would be. Other robots' lasers
(``other_lasers``, :mod:`triscan.sim_scenes.other_lasers`) light the frame as they are at its time.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from typing import Protocol

from triscan.agent.camera import Frame
from triscan.sim_scenes.other_lasers import LaserAt, sources_at
from triscan.sim_scenes.render import FRAME_PERIOD_S, Renderer, Truth

log = logging.getLogger(__name__)


class WorldState(Protocol):
    """What the camera asks the simulated world at a time ``t_ns`` (the simulated MCU provides it)."""

    def laser_on(self, scanner: str, t_ns: int) -> bool: ...

    def joint_rad(self, t_ns: int) -> float: ...


class SimCamera:
    """A :class:`~triscan.agent.camera.CameraSource` rendering a robot's scanner camera.

    Parameters
    ----------
    renderer : Renderer
        The robot and scanner to render.
    world_state : WorldState
        ``laser_on(scanner, t_ns) -> bool``, ``joint_rad(t_ns) -> float`` and optionally
        ``laser_power_mw(scanner, t_ns) -> float``.
    pose_fn : callable, optional
        ``pose_fn(t_ns) -> (x_m, y_m, yaw_rad)``, the robot's pose in map (motion); None: the
        scene's pose.
    fps : float
        Frame rate of the simulated clock.
    realtime : bool
        Sleep so grabs come no faster than ``fps`` on the wall clock.
    t0_ns : int
        Time of the first frame.
    color : "grey" or "bgr"
    other_lasers : sequence of LaserAt
        Other robots' lasers (e.g. :class:`~triscan.sim_scenes.other_lasers.RobotLaser`), each asked
        ``source_at(t_ns)`` at every frame; ``last_others`` holds where their lines fell.
    """

    def __init__(
        self, renderer: Renderer, world_state: WorldState, *,
        pose_fn: Callable[[int], tuple[float, float, float]] | None = None,
        fps: float = 1.0 / FRAME_PERIOD_S, realtime: bool = False, t0_ns: int = 0, color: str = "grey",
        other_lasers: Sequence[LaserAt] = (),
    ) -> None:
        if not fps > 0:
            raise ValueError(f"fps: expected > 0, got {fps}")
        self.renderer = renderer
        self.world_state = world_state
        self.pose_fn = pose_fn
        self.period_ns = round(1e9 / fps)
        self.realtime = realtime
        self.color = color
        self.t_ns = int(t0_ns)
        self.index = 0
        self.last_truth: Truth | None = None
        self.other_lasers: list[LaserAt] = list(other_lasers)
        self.last_others: tuple[Truth, ...] = ()
        self._wall_next: float | None = None
        self._closed = False

    @property
    def width_px(self) -> int:
        return self.renderer.width_px

    @property
    def height_px(self) -> int:
        return self.renderer.height_px

    def _pace(self) -> None:
        if not self.realtime:
            return
        now = time.monotonic()
        if self._wall_next is not None and now < self._wall_next:
            time.sleep(self._wall_next - now)
        self._wall_next = max(now, self._wall_next or now) + self.period_ns / 1e9

    def grab(self) -> Frame:
        """Render the frame at the current simulated time and advance the clock one period."""
        from triscan.agent.camera import CameraError

        if self._closed:
            raise CameraError("sim", "closed")
        self._pace()
        t = self.t_ns
        scanner = self.renderer.scanner
        on = bool(self.world_state.laser_on(scanner, t))
        power = None
        power_fn = getattr(self.world_state, "laser_power_mw", None)
        if on and callable(power_fn):
            power = float(power_fn(scanner, t))
        joint = float(self.world_state.joint_rad(t)) if scanner == "rear" else 0.0
        pose = self.pose_fn(t) if self.pose_fn is not None else None
        image, truth = self.renderer.render_frame(joint, on, pose=pose, power_mw=power, color=self.color,
                                                  others=sources_at(self.other_lasers, t))
        self.last_truth = truth if on else None
        self.last_others = getattr(truth, "others", ())  # a stand-in renderer may give no truth
        self.index += 1
        self.t_ns += self.period_ns
        return Frame(image, t, self.index)

    def flush(self, n: int = 1) -> None:
        """Skip ``n`` frames (the simulated clock advances; nothing is rendered)."""
        self.t_ns += max(0, int(n)) * self.period_ns
        self.index += max(0, int(n))

    def close(self) -> None:
        self._closed = True

    def __enter__(self) -> SimCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
