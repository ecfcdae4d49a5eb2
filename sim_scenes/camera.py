"""A simulated camera: the renderer behind the agent's :class:`~triscan.agent.camera.CameraSource`.

Frames come at a simulated 30 fps clock: each :meth:`SimCamera.grab` advances ``t_ns`` by one
frame period and renders what the camera sees at that instant, asking the world state (the
simulated MCU) whether the laser is on and where the bending joint is. With ``realtime=True``
grabs are paced to the wall clock as a real camera would be. Other robots' lasers
(``other_lasers``, :mod:`triscan.sim_scenes.other_lasers`) light the frame as they are at its time.

Exposure, as an OV7670 does it (``docs/sim.md``): :meth:`SimCamera.set_exposure` takes effect
``exposure_latency_frames`` frames late (1 by default: the frame already integrating keeps the
old setting); an exposure longer than the frame period stretches the frame to whole periods
(dummy lines: the frame rate falls), so a long exposure costs time; exposure and gain are
clamped to :data:`EXPOSURE_RANGE_US` and :data:`GAIN_RANGE`. Every frame carries the exposure
it was taken with.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from typing import Protocol

from triscan.agent.camera import NOMINAL_EXPOSURE_US, Exposure, Frame
from triscan.sim_scenes.other_lasers import LaserAt, sources_at
from triscan.sim_scenes.render import FRAME_PERIOD_S, Renderer, Truth

log = logging.getLogger(__name__)

#: the simulated sensor's exposure range, µs: one row time of the OV7670 at 30 frames/s
#: (≈ 65 µs) to 16 nominal frames (the frame is stretched to fit)
EXPOSURE_RANGE_US = (65.0, 16 * NOMINAL_EXPOSURE_US)
#: the simulated sensor's analog gain range (the OV7670's AGC: 1x .. 16x)
GAIN_RANGE = (1.0, 16.0)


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
    exposure_latency_frames : int
        Frames that still come with the old exposure after :meth:`set_exposure` (0 .. 4).
    """

    def __init__(
        self, renderer: Renderer, world_state: WorldState, *,
        pose_fn: Callable[[int], tuple[float, float, float]] | None = None,
        fps: float = 1.0 / FRAME_PERIOD_S, realtime: bool = False, t0_ns: int = 0, color: str = "grey",
        other_lasers: Sequence[LaserAt] = (),
        exposure_latency_frames: int = 1,
    ) -> None:
        if not fps > 0:
            raise ValueError(f"fps: expected > 0, got {fps}")
        if not 0 <= exposure_latency_frames <= 4:
            raise ValueError(f"exposure_latency_frames: expected 0 .. 4, got {exposure_latency_frames}")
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
        self._latency = int(exposure_latency_frames)
        sensor = getattr(renderer, "sensor", None)  # a stand-in replaying frames has none: no control
        self._controllable = sensor is not None
        self._exposure = Exposure(sensor.exposure * NOMINAL_EXPOSURE_US, sensor.gain) if sensor is not None else \
            Exposure(NOMINAL_EXPOSURE_US)
        self._requested = self._exposure
        #: frames the sensor has read out (grabbed, flushed, or passed unseen)
        self.frames_elapsed = 0
        #: (first frame number, exposure) of settings not yet in force, oldest first
        self._pending: list[tuple[int, Exposure]] = []
        #: total time the frames took, in nominal frame periods (long exposures stretch frames)
        self.frame_periods = 0

    # --- exposure --------------------------------------------------------------------------

    @property
    def exposure(self) -> Exposure | None:
        """The exposure last asked for (in force after the latency); None for a renderer without a sensor."""
        return self._requested if self._controllable else None

    @property
    def exposure_latency_frames(self) -> int:
        return self._latency

    def set_exposure(self, exposure: Exposure) -> Exposure:
        """Ask for ``exposure`` from the frame ``exposure_latency_frames`` after the next; clamped."""
        if not self._controllable:
            from triscan.agent.camera import CameraError

            raise CameraError("sim", "this renderer replays frames: no exposure control")
        lo, hi = EXPOSURE_RANGE_US
        glo, ghi = GAIN_RANGE
        applied = Exposure(min(max(exposure.exposure_us, lo), hi), min(max(exposure.gain, glo), ghi))
        self._pending.append((self.frames_elapsed + self._latency, applied))
        self._requested = applied
        return applied

    def next_exposure(self) -> Exposure:
        """The exposure the next frame is taken with (settings whose latency has passed are in force)."""
        while self._pending and self._pending[0][0] <= self.frames_elapsed:
            self._exposure = self._pending.pop(0)[1]
        return self._exposure

    def frame_periods_of(self, exposure: Exposure) -> int:
        """Whole frame periods a frame of ``exposure`` takes (1 up to the frame period)."""
        return exposure.frame_periods(self.period_ns / 1e3)

    def pass_frames(self, n: int) -> None:
        """``n`` frames went by unseen (a camera on a wall clock calls this for frames it skipped)."""
        for _ in range(max(0, int(n))):
            self.frame_periods += self.frame_periods_of(self.next_exposure())
            self.frames_elapsed += 1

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
        exposure = self.next_exposure()
        others = sources_at(self.other_lasers, t)
        if self._controllable:
            image, truth = self.renderer.render_frame(joint, on, pose=pose, power_mw=power, color=self.color,
                                                      others=others,
                                                      exposure=exposure.exposure_us / NOMINAL_EXPOSURE_US,
                                                      gain=exposure.gain)
        else:
            image, truth = self.renderer.render_frame(joint, on, pose=pose, power_mw=power, color=self.color,
                                                      others=others)
        self.last_truth = truth if on else None
        self.last_others = getattr(truth, "others", ())  # a stand-in renderer may give no truth
        self.index += 1
        periods = self.frame_periods_of(exposure)
        self.frame_periods += periods
        self.frames_elapsed += 1
        self.t_ns += periods * self.period_ns
        return Frame(image, t, self.index, exposure if self._controllable else None)

    def flush(self, n: int = 1) -> None:
        """Skip ``n`` frames (the simulated clock advances; nothing is rendered)."""
        for _ in range(max(0, int(n))):
            periods = self.frame_periods_of(self.next_exposure())
            self.frame_periods += periods
            self.frames_elapsed += 1
            self.t_ns += periods * self.period_ns
            self.index += 1

    def close(self) -> None:
        self._closed = True

    def __enter__(self) -> SimCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
