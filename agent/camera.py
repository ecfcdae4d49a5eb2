"""Camera sources: the interface the agent captures through, and its OpenCV implementation.

A :class:`CameraSource` delivers frames; the agent pairs a laser-ON frame with a laser-OFF frame.
The simulator implements the same interface (``triscan.sim_scenes``), so the agent cannot tell a
rendered camera from a real one.

Exposure is an :class:`Exposure`: an exposure time in microseconds and an analog gain (a
factor). :data:`NOMINAL_EXPOSURE_US` (one frame at 30 frames/s, 33 333 µs) is the exposure the
simulator's levels are tuned at. A sensor applies a new exposure a frame or more late
(``exposure_latency_frames``); each :class:`Frame` says the exposure it was taken with, where the
source knows it.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from triscan.protocol.errors import TriscanError

log = logging.getLogger(__name__)


class CameraError(TriscanError):
    """The camera could not be opened, or stopped delivering frames."""

    def __init__(self, source: str, message: str) -> None:
        super().__init__(f"camera {source}: {message}")
        self.source = source


#: one frame period at 30 frames/s, µs: the exposure the simulator's grey levels are tuned at
NOMINAL_EXPOSURE_US = 1e6 / 30.0


@dataclass(frozen=True)
class Exposure:
    """An exposure setting of a camera.

    Attributes
    ----------
    exposure_us : float
        Exposure (integration) time, microseconds, > 0.
    gain : float
        Analog gain, a factor (1 = unity), > 0.
    """

    exposure_us: float
    gain: float = 1.0

    def __post_init__(self) -> None:
        for name in ("exposure_us", "gain"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name}: expected a finite number > 0, got {v!r}")
            object.__setattr__(self, name, float(v))

    @property
    def relative(self) -> float:
        """Signal scale against :data:`NOMINAL_EXPOSURE_US` at gain 1 (exposure × gain, a factor)."""
        return self.exposure_us / NOMINAL_EXPOSURE_US * self.gain

    def frame_periods(self, frame_period_us: float = NOMINAL_EXPOSURE_US) -> int:
        """Whole frame periods a frame of this exposure takes (1 up to the period: a longer
        exposure stretches the frame); a part-per-million past whole periods is rounding."""
        return max(1, math.ceil(self.exposure_us / frame_period_us - 1e-6))


@dataclass(frozen=True, eq=False)
class Frame:
    """One captured frame.

    Parameters
    ----------
    image : ndarray, shape (H, W) or (H, W, 3), uint8
        Grey or BGR pixels.
    t_ns : int
        Capture time, nanoseconds (monotonic clock of the source).
    index : int
        Frame counter of the source (gaps mean dropped frames).
    exposure : Exposure or None
        The exposure the frame was taken with (None: the source does not know).
    """

    image: np.ndarray
    t_ns: int
    index: int
    exposure: Exposure | None = None


@runtime_checkable
class CameraSource(Protocol):
    """What the agent needs from a camera."""

    @property
    def width_px(self) -> int: ...

    @property
    def height_px(self) -> int: ...

    def grab(self) -> Frame:
        """Block until the next frame and return it; raise :class:`CameraError` if none comes."""
        ...

    def flush(self, n: int = 1) -> None:
        """Discard ``n`` stale frames (after the laser changed state)."""
        ...

    @property
    def exposure(self) -> Exposure | None:
        """The exposure last set (applied after ``exposure_latency_frames``); None: not controllable."""
        ...

    @property
    def exposure_latency_frames(self) -> int:
        """Frames that still come with the old exposure after :meth:`set_exposure` (0: the next one is new)."""
        ...

    def set_exposure(self, exposure: Exposure) -> Exposure:
        """Ask for ``exposure``; returns what the device will apply (clamped to its range).

        Raises :class:`CameraError` when the device has no exposure control.
        """
        ...

    def close(self) -> None: ...


class OpenCvCamera:
    """A :class:`CameraSource` over ``cv2.VideoCapture``: a device index, a device path, a video
    file or a GStreamer pipeline. Exposure, gain and white balance are locked where the device
    allows, because an ON/OFF difference is meaningless if they drift.

    Parameters
    ----------
    source : str
        ``"0"`` (device index), ``"/dev/video0"``, ``"clip.mp4"`` or a GStreamer pipeline.
    width_px, height_px : int or None
        Requested frame size.
    exposure : float or None
        Manual exposure in the driver's units (locks auto exposure when given).
    gain : float or None
        Manual gain in the driver's units.
    exposure_unit_us : float
        Microseconds per unit of ``CAP_PROP_EXPOSURE``: 100 for V4L2 (``exposure_time_absolute``
        counts 100 µs), which OpenCV's V4L2 backend passes through.
    exposure_latency_frames : int
        Frames a new exposure takes to apply (the OV7670 applies AEC registers at the next
        frame start, and V4L2 holds a frame or more in its buffers: 2 by default).

    Notes
    -----
    :meth:`set_exposure` switches auto exposure off (V4L2 ``AUTO_EXPOSURE`` 1 = manual) and sets
    ``CAP_PROP_EXPOSURE`` (in ``exposure_unit_us``) and ``CAP_PROP_GAIN`` (the driver's gain
    register scale is taken as 16 per unit of gain, the OV7670's ``GAIN`` register: 16 = 1×).
    A device that refuses is logged and the exposure reports None (not controllable).
    """

    #: driver units of CAP_PROP_GAIN per factor of gain (OV7670: GAIN register 16 = 1x)
    GAIN_UNITS = 16.0

    def __init__(
        self,
        source: str,
        width_px: int | None = None,
        height_px: int | None = None,
        exposure: float | None = None,
        gain: float | None = None,
        grab_timeout_s: float = 2.0,
        exposure_unit_us: float = 100.0,
        exposure_latency_frames: int = 2,
    ) -> None:
        import cv2

        if not (math.isfinite(exposure_unit_us) and exposure_unit_us > 0):
            raise ValueError(f"exposure_unit_us: expected a number > 0, got {exposure_unit_us!r}")
        if exposure_latency_frames < 0:
            raise ValueError(f"exposure_latency_frames: expected >= 0, got {exposure_latency_frames}")
        self._exposure_unit_us = float(exposure_unit_us)
        self._latency = int(exposure_latency_frames)
        self._exposure: Exposure | None = None  # the last asked
        self._in_force: Exposure | None = None  # the exposure of the frames read now
        #: (first frame index, exposure) of settings asked and not yet in force, oldest first
        self._pending: list[tuple[int, Exposure]] = []

        self._cv2 = cv2
        self.source = source
        self._grab_timeout_s = grab_timeout_s
        if source.isdigit():
            cap = cv2.VideoCapture(int(source))
        elif "!" in source:
            cap = cv2.VideoCapture(source, cv2.CAP_GSTREAMER)
        else:
            cap = cv2.VideoCapture(source)
        if not cap.isOpened():
            raise CameraError(source, "could not be opened (check the device index, path or pipeline)")
        self._cap = cap
        if width_px:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, width_px)
        if height_px:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height_px)
        self._lock_controls(exposure, gain)
        self._index = 0
        ok, img = cap.read()
        if not ok or img is None:
            raise CameraError(source, "opened but delivered no frame")
        self._first: np.ndarray | None = img

    def _lock_controls(self, exposure: float | None, gain: float | None) -> None:
        cv2, cap = self._cv2, self._cap
        # V4L2 semantics: AUTO_EXPOSURE 1 = manual, 3 = aperture priority; AUTO_WB 0 = off.
        for prop, value, what in (
            (cv2.CAP_PROP_AUTO_EXPOSURE, 1 if exposure is not None else None, "auto exposure off"),
            (cv2.CAP_PROP_EXPOSURE, exposure, "exposure"),
            (cv2.CAP_PROP_GAIN, gain, "gain"),
            (cv2.CAP_PROP_AUTO_WB, 0, "auto white balance off"),
        ):
            if value is None:
                continue
            if not cap.set(prop, float(value)):
                log.warning("camera %s: could not set %s (the device does not allow it)", self.source, what)

    @property
    def width_px(self) -> int:
        return int(self._cap.get(self._cv2.CAP_PROP_FRAME_WIDTH))

    @property
    def height_px(self) -> int:
        return int(self._cap.get(self._cv2.CAP_PROP_FRAME_HEIGHT))

    @property
    def exposure(self) -> Exposure | None:
        return self._exposure

    @property
    def exposure_latency_frames(self) -> int:
        return self._latency

    def set_exposure(self, exposure: Exposure) -> Exposure:
        cv2, cap = self._cv2, self._cap
        ok = cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1.0)
        ok = cap.set(cv2.CAP_PROP_EXPOSURE, exposure.exposure_us / self._exposure_unit_us) and ok
        ok = cap.set(cv2.CAP_PROP_GAIN, exposure.gain * self.GAIN_UNITS) and ok
        if not ok:
            self._exposure = None
            raise CameraError(self.source, "the device does not allow manual exposure and gain")
        got_us = float(cap.get(cv2.CAP_PROP_EXPOSURE)) * self._exposure_unit_us
        got_gain = float(cap.get(cv2.CAP_PROP_GAIN)) / self.GAIN_UNITS
        applied = Exposure(got_us if got_us > 0 else exposure.exposure_us, got_gain if got_gain > 0 else exposure.gain)
        self._exposure = applied
        self._pending.append((self._index + 1 + self._latency, applied))
        return applied

    def _frame_exposure(self, index: int) -> Exposure | None:
        """The exposure of frame ``index`` (frames are read in order: settings come into force)."""
        while self._pending and self._pending[0][0] <= index:
            self._in_force = self._pending.pop(0)[1]
        return self._in_force

    def grab(self) -> Frame:
        if self._first is not None:
            img, self._first = self._first, None
        else:
            deadline = time.monotonic() + self._grab_timeout_s
            while True:
                ok, img = self._cap.read()
                if ok and img is not None:
                    break
                if time.monotonic() > deadline:
                    raise CameraError(self.source, f"no frame for {self._grab_timeout_s:.1f} s (stopped?)")
                time.sleep(0.005)
        self._index += 1
        return Frame(img, time.monotonic_ns(), self._index, self._frame_exposure(self._index))

    def flush(self, n: int = 1) -> None:
        self._first = None
        for _ in range(n):
            self._cap.grab()
            self._index += 1

    def close(self) -> None:
        self._cap.release()

    def __enter__(self) -> OpenCvCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
