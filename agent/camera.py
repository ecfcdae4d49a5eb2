"""Camera sources: the interface the agent captures through, and its OpenCV implementation.

A :class:`CameraSource` delivers frames; the agent pairs a laser-ON frame with a laser-OFF frame.
The simulator implements the same interface (``triscan.sim_scenes``), so the agent cannot tell a
rendered camera from a real one.
"""

from __future__ import annotations

import logging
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
    """

    image: np.ndarray
    t_ns: int
    index: int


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
    """

    def __init__(
        self,
        source: str,
        width_px: int | None = None,
        height_px: int | None = None,
        exposure: float | None = None,
        gain: float | None = None,
        grab_timeout_s: float = 2.0,
    ) -> None:
        import cv2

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
        return Frame(img, time.monotonic_ns(), self._index)

    def flush(self, n: int = 1) -> None:
        self._first = None
        for _ in range(n):
            self._cap.grab()

    def close(self) -> None:
        self._cap.release()

    def __enter__(self) -> OpenCvCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
