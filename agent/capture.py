"""One laser ON/OFF frame pair from a camera: the order of its frames, the laser's switching and
each frame's exposure.

A pair is ``[OFF before] laser ON, flush, ON, laser OFF, flush, OFF``: the frame exposed while
the laser switched is flushed (``flush_frames``), and a new exposure reaches the sensor
``exposure_latency_frames`` after the next frame (a change waits that out before the frame that
needs it). A frame longer than the frame period stretches the frame (the sensor adds lines), so a
long exposure costs whole frame periods in **every** frame it is in force for — the flushed ones
too. With ``short_flush`` the flushed frames are asked at most one frame period (the pair's
exposure time cut to the period, its gain kept) where that takes fewer periods: the register is
written ``latency`` frames ahead of each frame, so the ON and OFF frames keep the pair's exposure
and the frames thrown away cost one period each. After the OFF frame the next ``latency`` frames
are asked short too (the next pair's flush after laser ON). On the rear sweep over far floor in
office light (2–4-period frames on the farthest steps) this takes 22 of the 44 frame periods
exposure control added to a −30…30° sweep (``triscan-bench accuracy``, docs/optics.md).

:func:`exposure_writes` is the schedule (pure); :func:`capture_pair` runs it on a camera, the
laser behind a callable. The agent (:mod:`triscan.agent.node`) and the exposure benchmark
(:mod:`triscan.tools.bench_exposure`) take their pairs through it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from triscan.agent.camera import NOMINAL_EXPOSURE_US, CameraSource, Exposure, Frame

__all__ = ["PairFrames", "capture_pair", "exposure_writes", "flush_exposure", "pair_kinds"]

#: what a step of a pair is: a frame kept ("off0", "on", "off"), a frame flushed, a laser switch
Kind = str
KEPT = frozenset({"off0", "on", "off"})
SWITCHES = frozenset({"laser_on", "laser_off"})


def _frames(kinds: Sequence[Kind]) -> list[Kind]:
    """The frames of a pair's steps (the laser switches left out), in order."""
    return [k for k in kinds if k not in SWITCHES]


@dataclass(frozen=True)
class PairFrames:
    """The frames of one pair and what they cost.

    Attributes
    ----------
    on, off : Frame
        The laser-ON and laser-OFF frames.
    off_before : Frame or None
        A laser-OFF frame taken before the ON frame (``off_before``), else None.
    frames : int
        Frames read out for the pair (kept and flushed).
    wait_frames : int
        Frames flushed beyond ``flush_frames`` to wait out an exposure change's latency.
    exposure : Exposure or None
        The exposure asked for the kept frames, as the camera clamped it (None: not controlled).
    short_flush : bool
        Whether the flushed frames were asked short.
    on_ns : int
        Wall clock (``time.time_ns``) just after the ON frame came.
    laser_off_ns : int
        Wall clock (``time.time_ns``) when the laser was switched off after the ON frame.
    """

    on: Frame
    off: Frame
    off_before: Frame | None
    frames: int
    wait_frames: int
    exposure: Exposure | None
    short_flush: bool
    on_ns: int
    laser_off_ns: int


def pair_kinds(flush_frames: int, wait_frames: int = 0, off_before: bool = False,
               laser_on: bool = False) -> list[Kind]:
    """The steps of a pair, in order: ``"laser_on"``, ``"laser_off"``, ``"flush"``, ``"off0"``,
    ``"on"``, ``"off"``.

    ``wait_frames`` more frames are flushed before the first kept frame (an exposure change's
    latency); ``laser_on`` says the laser is still on from before (an ``off_before`` frame then
    needs it switched off and a flush first).
    """
    kinds: list[Kind] = []
    if off_before:
        if laser_on:
            kinds += ["laser_off"] + ["flush"] * flush_frames
        kinds += ["flush"] * wait_frames + ["off0", "laser_on"] + ["flush"] * flush_frames
    else:
        kinds += ["laser_on"] + ["flush"] * (flush_frames + wait_frames)
    kinds += ["on", "laser_off"] + ["flush"] * flush_frames + ["off"]
    return kinds


def flush_exposure(exposure: Exposure, frame_period_us: float = NOMINAL_EXPOSURE_US) -> Exposure:
    """The exposure of a flushed frame: ``exposure``'s time cut to one frame period, its gain kept
    (a flushed frame then costs one period; the gain kept leaves the analog chain as it was)."""
    return Exposure(min(exposure.exposure_us, frame_period_us), exposure.gain)


def exposure_writes(kinds: Sequence[Kind], latency: int, kept: Exposure, flushed: Exposure,
                    last_asked: Exposure | None) -> list[Exposure | None]:
    """The exposure to ask before each frame of a pair (None: nothing to ask), a pure schedule.

    Parameters
    ----------
    kinds : sequence of str
        The pair's steps (:func:`pair_kinds`); laser switches are not frames.
    latency : int
        The camera's ``exposure_latency_frames``: asked before frame ``i``, an exposure is in
        force from frame ``i + latency``.
    kept, flushed : Exposure
        The exposure of the kept frames and of the flushed ones (the same: no short flush).
    last_asked : Exposure or None
        What was asked last (before the pair); nothing is asked again while it holds.

    Returns
    -------
    list of (Exposure or None), one per frame of ``kinds``
        Before frame ``i``, the exposure wanted at frame ``i + latency`` (the frames after the
        pair, the next pair's flush, are wanted ``flushed``).
    """
    frames = _frames(kinds)
    want = [kept if k in KEPT else flushed for k in frames] + [flushed] * max(0, latency)
    out: list[Exposure | None] = []
    asked = last_asked
    for i in range(len(frames)):
        target = want[i + latency]
        out.append(None if target == asked else target)
        asked = target
    return out


def _short_pays(exposure: Exposure, frame_period_us: float, flush_frames: int, latency: int) -> bool:
    """Whether short flushed frames take fewer periods than flushed frames at ``exposure``.

    Short, a pair takes ``max(flush, latency) + flush`` one-period frames besides its two kept
    ones (the pair's exposure is asked anew each time, after the short frames); at its exposure,
    ``2 · flush`` frames of ``p`` periods each (a camera with a latency of 3 frames and a
    2-period exposure gains nothing).
    """
    return max(flush_frames, latency) + flush_frames < 2 * flush_frames * exposure.frame_periods(frame_period_us)


def _first_kept(kinds: Sequence[Kind]) -> int:
    """Index (counting frames only) of the first kept frame."""
    return next(i for i, k in enumerate(_frames(kinds)) if k in KEPT)


def capture_pair(cam: CameraSource, laser: Callable[[bool], None], *, flush_frames: int = 1,
                 exposure: Exposure | None = None, short_flush: bool = True,
                 frame_period_us: float = NOMINAL_EXPOSURE_US, off_before: bool = False,
                 laser_on: bool = False, before_on: Callable[[], object] | None = None,
                 after_on: Callable[[], object] | None = None) -> PairFrames:
    """Take one ON/OFF pair from ``cam``, switching the laser with ``laser(on)``.

    Parameters
    ----------
    cam : CameraSource
        The camera (its ``set_exposure`` is called only when ``exposure`` is given).
    laser : callable
        Switches the scanner's laser on (True) or off (False).
    flush_frames : int
        Frames flushed after each laser switch.
    exposure : Exposure or None
        The exposure wanted for the pair's kept frames (None: the camera's as it is).
    short_flush : bool
        Ask the flushed frames at most one frame period when ``exposure`` is longer.
    frame_period_us : float
        The camera's frame period, µs.
    off_before : bool
        Take a laser-OFF frame before the ON frame too (both sides of a moving robot's pair).
    laser_on : bool
        The laser is on now (an ``off_before`` frame switches it off first).
    before_on : callable or None
        Called just before the laser is switched on (a time slot's wait).
    after_on : callable or None
        Called just after the ON frame came, before the laser is switched off.

    Returns
    -------
    PairFrames
    """
    latency = max(0, int(cam.exposure_latency_frames)) if exposure is not None else 0
    wait = 0
    kept = flushed = exposure
    if exposure is not None:
        before = cam.exposure
        if before != exposure:  # asked now, in force from the frame ``latency`` on (the camera clamps it)
            kept = cam.set_exposure(exposure)
        if before != kept:  # the frames before it cannot have it: the first kept one waits if need be
            wait = max(0, latency - _first_kept(pair_kinds(flush_frames, 0, off_before, laser_on)))
        if short_flush and kept is not None and _short_pays(kept, frame_period_us, flush_frames, latency):
            flushed = flush_exposure(kept, frame_period_us)
        else:
            flushed = kept
    kinds = pair_kinds(flush_frames, wait, off_before, laser_on)
    writes: list[Exposure | None] = []
    if kept is not None and flushed is not None:
        writes = exposure_writes(kinds, latency, kept, flushed, cam.exposure)
    frames: dict[str, Frame] = {}
    on_ns = laser_off_ns = 0
    i = 0
    for kind in kinds:
        if kind == "laser_on":
            if before_on is not None:
                before_on()
            laser(True)
            continue
        if kind == "laser_off":
            laser(False)
            laser_off_ns = time.time_ns()
            continue
        ask = writes[i] if writes else None
        if ask is not None:
            cam.set_exposure(ask)
        i += 1
        if kind == "flush":
            cam.flush(1)
        else:
            frames[kind] = cam.grab()
            if kind == "on":
                on_ns = time.time_ns()
                if after_on is not None:
                    after_on()
    return PairFrames(on=frames["on"], off=frames["off"], off_before=frames.get("off0"), frames=i,
                      wait_frames=wait, exposure=kept, short_flush=flushed != kept, on_ns=on_ns,
                      laser_off_ns=laser_off_ns)
