"""``triscan-agent``: the robot node.

It captures laser-ON / laser-OFF frame pairs, extracts the line, sweeps the rear scanner with
the bending joint (the front scanner gives single shots), turns every pair into a
:class:`~triscan.protocol.Profile` in ``base_link`` and publishes it on Zenoh; it declares a
liveliness token, publishes :class:`~triscan.protocol.RobotStatus` at 1 Hz and answers command
queryables under ``triscan/<fleet>/robot/<robot>/cmd/``:

=====================  ==========================================  ============================
key (after ``cmd/``)   parameters                                  reply (JSON)
=====================  ==========================================  ============================
``sweep/start``        ``sweep=FROM:TO:STEP`` (deg), ``scanner=``  ``{"queued": true, ...}``
``sweep/stop``                                                     ``{"stopping": true}``
``shot``               ``scanner=``                                ``{"queued": true}``
``laser``              ``scanner=``, ``power_mw=``                 ``{"power_mw": ...}``
``drive``              ``v_m_s=``, ``omega_rad_s=`` (0, 0 = stop)  ``{"ok": true}``
``goto``               ``x_m=``, ``y_m=`` in odom, ``yaw_rad=`` or  ``{"queued": true, "goal"}``
                       ``yaw_deg=`` (optional), ``speed_m_s=``
``stop``                                                           ``{"stopped": true}``
``laser_slot``         ``slot=``, ``slots=`` (1: none),             ``{"slot", "slots",
                       ``slot_frames=``                            "slot_frames"}``
``status``                                                         the RobotStatus fields, and
                                                                   ``motion`` (the goto's state)
=====================  ==========================================  ============================

``goto`` drives to a pose in the agent's ``odom`` frame — the frame of every Profile's pose
(:mod:`triscan.agent.motion`: turn, drive, turn; it ends ``arrived``, or ``bumped`` / ``fell`` on
the firmware's BUMP / FALL fault, or ``timeout``); a new goto, ``drive`` or ``stop`` replaces it.
``stop`` halts the tracks and the sweep at once. Sweeps run while it drives: each Profile carries
the odometry pose read right after its frame pair.

Nothing scanned is lost: while no subscriber matches the profile key, profiles go to a
bounded on-disk spool, sent in order once one appears (:mod:`triscan.agent.outbox`).

The MCU link retries every command (:class:`~triscan.agent.mcu.SerialMcuLink`); when the
firmware restarts under it (the link counts the BOOT notice in ``counters.resets``) the node
re-applies what the firmware forgot — laser powers and states, the joint target — and captures
the interrupted frame pair again, so a reset costs time, never a wrong or missing profile.

The agent's other parts: its settings and their file (:mod:`triscan.agent.settings`), the scan
heads and the stripe → Profile arrays (:mod:`triscan.agent.heads`), the pose maths
(:mod:`triscan.agent.odometry`), the goto controller (:mod:`triscan.agent.motion`) and the
command line (:mod:`triscan.agent.cli`; ``python -m triscan.agent.node`` runs it too).
Commands are dispatched from :data:`COMMANDS`.
"""

from __future__ import annotations

import json
import logging
import math
import os
import queue
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from triscan.agent.camera import NOMINAL_EXPOSURE_US, CameraError, Exposure, Frame
from triscan.agent.capture import capture_pair as capture_frames
from triscan.agent.exposure import ExposureController, pair_levels
from triscan.agent.heads import ScanHead, profile_arrays, ray_origins
from triscan.agent.kinematics import RobotBody
from triscan.agent.link import RobotLink
from triscan.agent.mcu import LinkError, LinkTimeout, McuLink
from triscan.agent.mcu_protocol import Fault
from triscan.agent.motion import Goal, GotoSettings, control, time_limit_s
from triscan.agent.odometry import compose, covariance6, interpolate, rebase
from triscan.agent.settings import AgentSettings
from triscan.agent.stripe import Stripe, StripeTracker
from triscan.agent.stripe_lookback import LookBack
from triscan.agent.sweep import SweepPlan
from triscan.protocol import Pose, Profile, RobotStatus, SweepDone, encode, keys
from triscan.protocol.errors import TriscanError
from triscan.protocol.slots import SlotPlan

log = logging.getLogger(__name__)

#: the joint's settling is awaited in slices this long, so a firmware reset is noticed, s
_JOINT_WAIT_SLICE_S = 0.25


@dataclass
class Counters:
    """Counters for RobotStatus."""

    frames: int = 0
    frames_dropped: int = 0
    profiles: int = 0
    sweeps: int = 0
    capture_errors: int = 0
    mcu_resets: int = 0
    recaptures: int = 0
    #: exposure changes asked of the cameras, frames flushed beyond ``flush_frames`` to wait for
    #: them, and pairs taken again because their two frames had different exposures
    exposure_changes: int = 0
    exposure_wait_frames: int = 0
    exposure_recaptures: int = 0
    #: pairs whose line was found in the band around the tracked line, pairs searched in full
    #: although a track existed, and columns of the published Profiles where two lines competed
    #: (no point there); pairs held back because their line competed with another where the track
    #: had no prior, and the columns of theirs a later pair decided (agent/stripe_lookback.py)
    stripe_tracked: int = 0
    stripe_full: int = 0
    competing_columns: int = 0
    stripe_held: int = 0
    stripe_decided_later: int = 0
    #: pairs whose ON frame ended too late in the robot's laser slot, and the time spent waiting for slots, s
    slot_overruns: int = 0
    slot_wait_s: float = 0.0
    pair_times: deque[float] = field(default_factory=lambda: deque(maxlen=64))
    #: OFF frame captured → profile handed to Zenoh (or the spool), s
    publish_latency_s: deque[float] = field(default_factory=lambda: deque(maxlen=4096))
    last_errors: deque[str] = field(default_factory=lambda: deque(maxlen=5))


@dataclass(frozen=True)
class _Capture:
    """A frame pair and what its Profile needs besides the line: pose, joint, exposure, times."""

    head: ScanHead
    on: np.ndarray
    off: np.ndarray
    t_ns: int
    joint_rad: float
    sweep_id: int
    pose: Pose
    pose_covariance: Any
    exposure: Exposure | None
    started: float  # time.perf_counter() when the pair's capture began


# ----------------------------------------------------------------------------- the node


class Agent:
    """The robot node: owns the MCU link, the scan heads, the Zenoh session and the outbox."""

    def __init__(
        self,
        settings: AgentSettings,
        session: Any,
        mcu: McuLink,
        heads: dict[str, ScanHead],
        body: RobotBody | None = None,
        *,
        endpoint: str = "",
    ) -> None:
        import zenoh

        from triscan.protocol.session import declare_alive

        self.settings = settings
        self.session = session
        self.mcu = mcu
        self.heads = heads
        self.body = body or RobotBody()
        self.boot_id = int.from_bytes(os.urandom(8), "little") >> 1
        self.counters = Counters()
        self._seq = 0
        self._sweep_id = 0
        self._jobs: queue.Queue[tuple[str, dict[str, str]]] = queue.Queue()
        self._stop = threading.Event()
        self._abort_sweep = threading.Event()
        self._laser_state: dict[str, bool] = dict.fromkeys(heads, False)
        self._laser_power_mw: dict[str, float] = {}
        if settings.laser_power_mw is not None:
            self._laser_power_mw = dict.fromkeys(heads, float(settings.laser_power_mw))
        self._joint_rad = 0.0
        self._joint_target_rad: float | None = None
        self._mcu_lock = threading.RLock()
        self._resets_seen = mcu.counters.resets
        self._reset_epoch = 0
        self._odom_offset = (0.0, 0.0, 0.0)  # keeps the pose continuous across MCU resets
        self._last_pose: tuple[float, float, float] | None = None
        self._captured_at = 0.0
        #: per scanner: the exposure control (cameras with exposure control only), the last pair's exposure
        self._exposure_ctl: dict[str, ExposureController] = {}
        self._pair_asked: dict[str, Exposure] = {}  # per scanner: the exposure the last pair asked
        self._trackers: dict[str, StripeTracker] = {}
        self._tracked_exposure: dict[str, object] = {}
        self._pair_exposure: dict[str, Exposure | None] = {}
        if settings.exposure_control:
            for name, head in heads.items():
                start = getattr(head.camera, "exposure", None)
                if isinstance(start, Exposure):
                    self._exposure_ctl[name] = ExposureController(settings.exposure_settings(), start)
                    self._pair_asked[name] = start
        s = settings
        spool_dir = Path(s.spool_dir) / s.robot_id
        self.link = RobotLink(session, s.fleet, s.robot_id, self.boot_id, spool_dir,
                              spool_max_bytes=s.spool_max_bytes, resend_keep=s.resend_keep, reoffer_s=s.reoffer_s,
                              site=s.site)
        self.router = self.link.router
        self.outbox = self.link.outbox
        self._profile_key = self.link.profile_key
        self._status_pub = session.declare_publisher(keys.status_key(s.fleet, s.robot_id))
        self._queryable = session.declare_queryable(keys.cmd_key(s.fleet, s.robot_id), self._on_query)
        # the liveliness token last: whoever sees the robot alive can command it at once
        self._token = declare_alive(session, s.fleet, s.robot_id)
        self._zenoh = zenoh
        self._status_thread = threading.Thread(target=self._status_loop, name="status", daemon=True)
        self._status_thread.start()
        #: where the session looks for the fleet (for the "nobody listens" warning)
        self.endpoint = endpoint or "the Zenoh config's endpoints"
        self.unmatched_warnings = 0
        self._match_thread = threading.Thread(target=self._match_loop, name="matching", daemon=True)
        self._match_thread.start()
        self._goto = GotoSettings()
        self._goal: Goal | None = None
        self._driving = False  # a drive command set the tracks moving
        self._slots = SlotPlan(*(settings.laser_slot or (0, 1)), slot_frames=settings.slot_frames)
        self._goal_id = 0
        self._motion: dict[str, Any] = {"state": "idle", "goal": None, "goal_id": 0}
        self._motion_wake = threading.Event()
        self._motion_thread = threading.Thread(target=self._motion_loop, name="motion", daemon=True)
        self._motion_thread.start()
        log.info("agent %s (fleet %s, boot %x) up: scanners %s", s.robot_id, s.fleet, self.boot_id,
                 ", ".join(heads))

    # -- publishing

    def _listening(self) -> bool:
        return self.link.listening()

    # -- the MCU, with recovery from firmware resets

    def _mcu_call(self, fn: Any, *args: Any) -> Any:
        """Call ``fn(*args)`` on the link; after a firmware reset, re-apply state (and retry once)."""
        with self._mcu_lock:
            for attempt in range(2):
                try:
                    result = fn(*args)
                except LinkError:
                    if attempt or not self._check_reset():
                        raise
                    continue
                self._check_reset()
                return result
        raise AssertionError("unreachable")  # pragma: no cover

    def _check_reset(self) -> bool:
        """Re-apply the state a restarted firmware forgot; True if it had restarted."""
        resets = self.mcu.counters.resets
        if resets == self._resets_seen:
            return False
        while resets != self._resets_seen:
            self.counters.mcu_resets += resets - self._resets_seen
            self._resets_seen = resets
            self._reset_epoch += 1
            boot = getattr(self.mcu, "last_boot", None)
            self._error(f"MCU restarted ({getattr(getattr(boot, 'reason', None), 'name', 'unknown reason')}): "
                        "re-applying laser and joint state")
            with self._mcu_lock:
                for scanner, power in self._laser_power_mw.items():
                    self.mcu.set_laser(scanner, self._laser_state.get(scanner, False), power)
                for scanner, on in self._laser_state.items():
                    if scanner not in self._laser_power_mw:
                        self.mcu.set_laser(scanner, on)
                if self._joint_target_rad is not None:
                    self.mcu.set_joint(self._joint_target_rad)
                if self._last_pose is not None:
                    self._rebase_odometry(self.mcu.read_odometry())
            resets = self.mcu.counters.resets
        return True

    def _rebase_odometry(self, odo: Any) -> None:
        """Choose the offset so the first pose after a reset equals the last one before it."""
        assert self._last_pose is not None
        self._odom_offset = rebase(self._last_pose, (odo.x_m, odo.y_m, odo.yaw_rad))

    def _pose(self, odo: Any) -> tuple[float, float, float]:
        """Odometry in the agent's continuous odom frame (offset ∘ firmware odometry)."""
        pose = compose(self._odom_offset, (odo.x_m, odo.y_m, odo.yaw_rad))
        self._last_pose = pose
        return pose

    def _wait_for_slot(self) -> tuple[int, int] | None:
        """With a laser schedule, sleep until this robot's next slot starts; its window (wall clock ns)."""
        plan = self._slots
        if not plan.scheduled:
            return None
        start = plan.next_start_ns(time.time_ns())
        wait_s = (start - time.time_ns()) / 1e9
        if wait_s > 0:
            self._stop.wait(wait_s)
        self.counters.slot_wait_s += max(0.0, wait_s)
        return plan.window_ns(start)

    def _tracks_turning(self) -> bool:
        """Whether the agent has the tracks moving (a ``drive`` not stopped, or a goto on its way)."""
        return self._driving or self._goal is not None

    def _read_odometry(self) -> tuple[int, Any]:
        """READ_ODOMETRY and when it was read (the middle of the round trip, host monotonic ns)."""
        t0 = time.monotonic_ns()
        odo = self._mcu_call(self.mcu.read_odometry)
        return (t0 + time.monotonic_ns()) // 2, odo

    def _pose_at(self, t_ns: int, before: tuple[int, Any] | None, after: tuple[int, Any]) -> tuple[float, float, float]:
        """The odom pose at ``t_ns`` (host monotonic): ``after``'s, or, read on both sides of it while
        driving, the two interpolated to it (a frame pair takes 2–3 frame periods: at 50 mm/s the
        pose read after it is 3–5 mm past where the ON frame was exposed; docs/agent.md)."""
        if before is None:
            return self._pose(after[1])
        (ta, a), (tb, b) = before, after
        pa = self._pose(a)
        pb = self._pose(b)  # the last pose stays the latest (resets rebase on it)
        return interpolate(pa, pb, 1.0 if tb <= ta else min(1.0, max(0.0, (t_ns - ta) / (tb - ta))))

    def _move_joint(self, target_rad: float, settle_s: float, timeout_s: float = 2.0) -> float:
        """Move the joint and wait until it settled; returns the encoder reading, rad.

        The wait runs in slices of :data:`_JOINT_WAIT_SLICE_S` so that a firmware reset (the
        joint then holds where it was) is noticed and the target re-commanded within a slice.
        """
        self._joint_target_rad = target_rad
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            try:
                measured: float = self._mcu_call(self.mcu.move_joint, target_rad, settle_s,
                                                 max(0.01, min(_JOINT_WAIT_SLICE_S, remaining)))
                return measured
            except LinkTimeout as exc:
                if exc.command != "MOVE_JOINT" or time.monotonic() >= deadline:
                    raise

    # -- capture

    def _laser(self, scanner: str, on: bool) -> None:
        self._laser_state[scanner] = on
        power = self._laser_power_mw.get(scanner)
        if power is None:
            self._mcu_call(self.mcu.set_laser, scanner, on)
        else:
            self._mcu_call(self.mcu.set_laser, scanner, on, power)

    def _asked_exposure(self, head: ScanHead) -> Exposure | None:
        """The exposure the control chose for the next pair (None: no control on this scanner)."""
        ctl = self._exposure_ctl.get(head.scanner)
        return None if ctl is None else ctl.current

    def capture_pair(self, head: ScanHead) -> tuple[np.ndarray, np.ndarray, int, int]:
        """Grab a laser-ON and a laser-OFF frame; returns (on, off, capture time ns of ON (wall clock),
        the ON frame's time on the camera's monotonic clock, ns).

        With exposure control the exposure chosen for the pair is asked first, and the flushed
        frames are asked short (:mod:`triscan.agent.capture`); a pair whose frames came with
        different exposures (a camera later than it says) is taken again.
        """
        cam = head.camera
        both = self.settings.off_both_sides and self._tracks_turning()
        window: tuple[int, int] | None = None

        def slot() -> None:
            nonlocal window
            window = self._wait_for_slot()

        ctl = self._exposure_ctl.get(head.scanner)
        for attempt in range(3):
            asked = self._asked_exposure(head)
            if ctl is not None and asked != self._pair_asked.get(head.scanner):
                self.counters.exposure_changes += 1
            pair = capture_frames(cam, lambda on: self._laser(head.scanner, on),
                                  flush_frames=self.settings.flush_frames, exposure=asked,
                                  short_flush=self.settings.exposure_short_flush,
                                  frame_period_us=ctl.settings.frame_period_us if ctl is not None else
                                  NOMINAL_EXPOSURE_US,
                                  off_before=both, laser_on=self._laser_state.get(head.scanner, False),
                                  before_on=slot)
            if ctl is not None and pair.exposure is not None:
                ctl.current = pair.exposure
                self._pair_asked[head.scanner] = pair.exposure
            on, off, off_before = pair.on, pair.off, pair.off_before
            t_on_ns = pair.on_ns
            if window is not None and pair.laser_off_ns + self._slots.slot_ns // self._slots.slot_frames > window[1]:
                self.counters.slot_overruns += 1  # the laser may still light the next robot's slot
                log.warning("laser slot overrun: the ON frame came %.0f ms late in the slot (slot %d of %d, "
                            "%d frames)", (pair.laser_off_ns - window[0]) / 1e6, self._slots.slot,
                            self._slots.slots, self._slots.slot_frames)
            self.counters.exposure_wait_frames += pair.wait_frames
            gap = off.index - on.index - 1 - self.settings.flush_frames
            if gap > 0:
                self.counters.frames_dropped += gap
            self.counters.frames += pair.frames
            same = on.exposure == off.exposure and (off_before is None or off_before.exposure == on.exposure)
            if same or attempt == 2:
                if off_before is not None and off_before.image.shape == off.image.shape:
                    off = replace(off, image=np.maximum(off_before.image, off.image))
                break
            self.counters.exposure_recaptures += 1
            log.warning("frame pair with two exposures (%s, %s): capturing it again", on.exposure, off.exposure)
        self._pair_exposure[head.scanner] = self._frame_exposure(head, on)
        self._captured_at = time.perf_counter()
        return on.image, off.image, t_on_ns, on.t_ns

    def _frame_exposure(self, head: ScanHead, frame: Frame) -> Exposure | None:
        """What the ON frame was exposed with: the frame's word, else the camera's setting (if controllable)."""
        if isinstance(frame.exposure, Exposure):
            return frame.exposure
        setting = getattr(head.camera, "exposure", None)
        return setting if isinstance(setting, Exposure) else None

    def _feed_exposure(self, head: ScanHead, on: np.ndarray, off: np.ndarray, stripe: Stripe) -> None:
        """Tell the exposure control what this pair showed (it chooses the next pair's exposure)."""
        ctl = self._exposure_ctl.get(head.scanner)
        if ctl is not None:
            ctl.update(pair_levels(on, off, stripe.centers, stripe.peak, stripe.threshold,
                                   ctl.settings.ambient_quantile))

    def _tracker(self, scanner: str) -> StripeTracker:
        """The scanner's line tracker (one per scanner; a sweep starts it afresh)."""
        tracker = self._trackers.get(scanner)
        if tracker is None:
            tracker = self._trackers[scanner] = StripeTracker(self.settings.stripe)
        return tracker

    def capture_profile(self, head: ScanHead, joint_rad: float, sweep_id: int) -> Profile:
        """One frame pair → one Profile at the measured joint angle and odometry pose, with its ray origins.

        A pair during which the MCU restarted (its lasers went off) is captured again, after
        the state was re-applied.
        """
        cap = self._capture(head, joint_rad, sweep_id)
        stripe = self._tracker(head.scanner).extract(cap.on, cap.off)
        self._extracted(cap, stripe)
        return self._profile_of(cap, stripe)

    def _extracted(self, cap: _Capture, stripe: Stripe) -> None:
        """A pair's line is found: its exposure tells the next pair's, its time the frame rate."""
        self._feed_exposure(cap.head, cap.on, cap.off, stripe)
        self.counters.pair_times.append(time.perf_counter() - cap.started)

    def _capture(self, head: ScanHead, joint_rad: float, sweep_id: int) -> _Capture:
        """A frame pair and what its Profile needs besides the line (:meth:`capture_profile`)."""
        t0 = time.perf_counter()
        for attempt in range(3):
            epoch = self._reset_epoch
            before = self._read_odometry() if self._tracks_turning() else None
            on, off, t_ns, on_mono_ns = self.capture_pair(head)
            after = self._read_odometry()
            odo = after[1]
            if epoch == self._reset_epoch:
                break
            self.counters.recaptures += 1
            log.warning("the MCU restarted during a frame pair: capturing it again (attempt %d)", attempt + 2)
            if head.scanner == "rear" and self._joint_target_rad is not None:
                self._move_joint(self._joint_target_rad, self.settings.sweep.settle_s)
        x_m, y_m, yaw_rad = self._pose_at(on_mono_ns, before, after)
        exposure = self._pair_exposure.get(head.scanner)
        if exposure != self._tracked_exposure.get(head.scanner):  # a new exposure: a new noise level
            self._tracker(head.scanner).forget_noise()
            self._tracked_exposure[head.scanner] = exposure
        joint_rad = self.body.clip_joint(joint_rad)  # a reading at the stop may be a hair past it
        return _Capture(head, on, off, t_ns, joint_rad, sweep_id, Pose(x_m=x_m, y_m=y_m, yaw_rad=yaw_rad),
                        covariance6(odo.covariance), exposure, t0)

    def _profile_of(self, cap: _Capture, stripe: Stripe) -> Profile:
        """The Profile of a captured pair with its line; takes the next sequence number."""
        head, joint_rad = cap.head, cap.joint_rad
        self.counters.competing_columns += stripe.n_competing
        T = head.cam2base(joint_rad, self.body)
        points, intensity, quality = profile_arrays(stripe, head, joint_rad, self.body, T)
        camera_origin, laser_origin = ray_origins(head, joint_rad, self.body, T)
        profile = Profile(
            robot_id=self.settings.robot_id,
            boot_id=self.boot_id,
            seq=self._seq,
            sweep_id=cap.sweep_id,
            capture_time_ns=cap.t_ns,
            joint_rad=joint_rad,
            scanner=head.scanner,
            points=points,
            intensity=intensity,
            quality=quality,
            pose=cap.pose,
            pose_covariance=cap.pose_covariance,
            calibration_id=head.calibration_id,
            camera_origin_m=camera_origin,
            laser_origin_m=laser_origin,
            exposure_us=None if cap.exposure is None else cap.exposure.exposure_us,
            gain=None if cap.exposure is None else cap.exposure.gain,
        )
        self._seq += 1
        return profile

    def publish_profile(self, profile: Profile) -> None:
        """Hand a Profile to the outbox (published now, or spooled while nobody listens)."""
        self.link.publish_profile(profile)
        self.counters.profiles += 1
        if self._captured_at:
            self.counters.publish_latency_s.append(time.perf_counter() - self._captured_at)

    def run_sweep(self, scanner: str, plan: SweepPlan | None = None) -> SweepDone:
        """Sweep ``scanner`` (rear: the joint plan; front: a single shot), publishing as captured."""
        head = self.heads[scanner]
        plan = plan or self.settings.sweep
        angles = plan.angles_rad(self.body) if scanner == "rear" else np.array([0.0])
        self._sweep_id += 1
        sweep_id = self._sweep_id
        first_seq, n_points, n = self._seq, 0, 0
        start_ns, t0 = time.time_ns(), time.monotonic()
        dropped0 = self.counters.frames_dropped
        joint_start = joint_end = 0.0
        self._abort_sweep.clear()
        tracker = self._tracker(scanner)
        tracker.reset()  # the line of the last sweep says nothing of this one's first pair
        tracked0, fallbacks0 = tracker.tracked, tracker.fallbacks + tracker.refreshes
        # a pair whose line competed with another robot's where the track had no prior waits for a later one
        lookback: LookBack[_Capture] = LookBack(tracker)

        def publish(ready: list[tuple[Stripe, _Capture]]) -> None:
            nonlocal n, n_points
            for stripe, cap in ready:
                profile = self._profile_of(cap, stripe)
                self.publish_profile(profile)
                n += 1
                n_points += profile.n_points
        ctl = self._exposure_ctl.get(scanner)
        if ctl is not None and scanner == "rear":  # a sweep starts near: a full frame at unity gain
            ctl.reset(Exposure(ctl.settings.free_signal, 1.0))
        log.info("sweep %d on %s: %s (%d steps)", sweep_id, scanner,
                 plan if scanner == "rear" else "single shot", len(angles))
        try:
            for i, q in enumerate(angles):
                if self._stop.is_set() or self._abort_sweep.is_set():
                    log.info("sweep %d stopped after %d of %d steps", sweep_id, i, len(angles))
                    break
                if scanner == "rear":
                    measured = self._move_joint(float(q) + head.joint_offset_rad, plan.settle_s)
                    joint = measured - head.joint_offset_rad
                    self._joint_rad = joint
                else:
                    joint = 0.0
                if i == 0:
                    joint_start = joint
                joint_end = joint
                try:
                    cap = self._capture(head, float(np.clip(joint, self.body.joint_min_rad,
                                                            self.body.joint_max_rad)), sweep_id)
                except CameraError as exc:
                    self._error(f"capture failed at step {i}: {exc}")
                    raise
                stripe, ready = lookback.push(cap.on, cap.off, cap)
                self._extracted(cap, stripe)
                publish(ready)
                if (i + 1) % 10 == 0 or i + 1 == len(angles):
                    log.info("sweep %d: %d/%d profiles (%d points)", sweep_id, i + 1, len(angles), n_points)
        finally:  # pairs still held are published as they are, whatever ended the sweep: nothing captured is lost
            publish(lookback.flush())
        self.counters.stripe_tracked += tracker.tracked - tracked0
        self.counters.stripe_held += lookback.held_pairs
        self.counters.stripe_decided_later += lookback.decided_columns
        self.counters.stripe_full += tracker.fallbacks + tracker.refreshes - fallbacks0
        done = SweepDone(
            robot_id=self.settings.robot_id, boot_id=self.boot_id, sweep_id=sweep_id,
            scanner=scanner,
            first_seq=first_seq, last_seq=max(first_seq, self._seq - 1), profiles=n, points=n_points,
            frames_dropped=self.counters.frames_dropped - dropped0, start_time_ns=start_ns,
            duration_s=time.monotonic() - t0, joint_start_rad=joint_start, joint_end_rad=joint_end,
        )
        self.publish_sweep_done(done)
        return done

    def publish_sweep_done(self, done: SweepDone) -> None:
        """Hand a SweepDone to the outbox (to every region of a site: each accounts for its sequence numbers)."""
        self.link.publish_sweep(done)
        self.counters.sweeps += 1

    def park(self) -> None:
        """Laser off and joint to zero (best effort: errors are logged)."""
        for scanner in self.heads:
            try:
                self._laser(scanner, False)
            except (LinkError, OSError) as exc:
                log.warning("could not switch the %s laser off: %s", scanner, exc)
        if "rear" in self.heads:
            try:
                self._move_joint(self.heads["rear"].joint_offset_rad, 0.0)
                self._joint_rad = 0.0
            except (LinkError, OSError) as exc:
                log.warning("could not park the joint: %s", exc)

    # -- status and commands

    def status(self) -> RobotStatus:
        times = list(self.counters.pair_times)
        rate = len(times) / sum(times) if times and sum(times) > 0 else 0.0
        battery_v, temperature_c = 0.0, 25.0
        try:
            st = self._mcu_call(self.mcu.read_status)
            battery_v, temperature_c = st.battery_v, st.temperature_c
        except (LinkError, OSError) as exc:
            self._error(f"status read failed: {exc}")
        errors = tuple(self.counters.last_errors)
        link = self.link_summary()
        if link:
            errors = (*errors, link)
        return RobotStatus(
            robot_id=self.settings.robot_id, boot_id=self.boot_id, time_ns=time.time_ns(),
            frame_rate_hz=rate, frames_dropped=self.counters.frames_dropped,
            profiles_sent=self.counters.profiles, laser_on=any(self._laser_state.values()),
            joint_rad=float(np.clip(self._joint_rad, -math.pi / 2, math.pi / 2)),
            battery_v=max(0.0, battery_v), battery_fraction=float(np.clip((battery_v - 6.0) / 2.4, 0, 1)),
            temperature_c=temperature_c, last_errors=errors,
        )

    def link_counters(self) -> dict[str, int]:
        """The MCU link's counters (retries, timeouts, crc_errors, resyncs, resets ...) and the spool's."""
        c = self.mcu.counters
        out = {f.name: int(getattr(c, f.name)) for f in fields(c)}
        sp = self.outbox.spool.stats
        out.update(spool_entries=len(self.outbox.spool), spool_dropped_oldest=sp.dropped_oldest,
                   spool_dropped_unwritable=sp.dropped_unwritable, spool_write_errors=sp.write_errors,
                   recaptures=self.counters.recaptures)
        return out

    def link_summary(self) -> str:
        """``"link PORT: retries 2, timeouts 2, crc_errors 1, resyncs 3, resets 1, ..."``, or ``""`` if clean.

        RobotStatus has no fields for link health, so it travels as the last ``last_errors`` entry.
        """
        c = self.link_counters()
        shown = ("retries", "timeouts", "nacks", "crc_errors", "resyncs", "bytes_skipped", "stale_replies",
                 "resets", "spool_dropped_oldest", "spool_dropped_unwritable", "spool_write_errors")
        if not any(c[k] for k in shown):
            return ""
        port = getattr(self.mcu, "port", "mcu")
        return f"link {port}: " + ", ".join(f"{k} {c[k]}" for k in shown)

    def _error(self, text: str) -> None:
        log.error("%s", text)
        self.counters.capture_errors += 1
        self.counters.last_errors.append(text[:500])

    def _match_loop(self) -> None:
        """Warn once per episode when no subscriber has matched the Profiles for ``unmatched_warn_s``."""
        limit = self.settings.unmatched_warn_s
        since = time.monotonic()
        warned = False
        while not self._stop.wait(min(1.0, limit / 4)):
            if self._listening():
                if warned:
                    log.info("a subscriber matches the Profiles on %s again", self._profile_key)
                since, warned = time.monotonic(), False
                continue
            if not warned and time.monotonic() - since >= limit:
                warned = True
                self.unmatched_warnings += 1
                log.warning("no subscriber has matched the Profiles on %s for %.0f s (fleet %r, Zenoh via %s): "
                            "is the fusion service running with fleet %r and reachable there? Profiles wait in "
                            "the spool %s", self._profile_key, limit, self.settings.fleet, self.endpoint,
                            self.settings.fleet, self.outbox.spool.directory)

    def _status_loop(self) -> None:
        while not self._stop.wait(self.settings.status_period_s):
            try:
                self._status_pub.put(encode(self.status()))
            except Exception as exc:
                log.warning("status not published: %s", exc)

    def _on_query(self, query: Any) -> None:
        key = str(query.key_expr)
        prefix = keys.cmd_key(self.settings.fleet, self.settings.robot_id)[: -len("**")]
        command = key[len(prefix):].strip("/") if key.startswith(prefix) else key
        params = {str(k): str(v) for k, v in dict(query.parameters).items()}
        try:
            reply = self.command(command, params)
            query.reply(key, json.dumps(reply))
        except (ValueError, TriscanError, KeyError) as exc:
            log.warning("command %s rejected: %s", command, exc)
            query.reply_err(json.dumps({"error": str(exc)}))

    def command(self, command: str, params: dict[str, str]) -> dict[str, Any]:
        """Execute a command (from a queryable, :data:`COMMANDS`); raises ValueError for bad ones."""
        handler = COMMANDS.get(command)
        if handler is None:
            raise ValueError(f"unknown command {command!r}: expected one of {', '.join(COMMANDS)}")
        return handler(self, params)

    def _scanner_of(self, params: dict[str, str]) -> str:
        scanner = params.get("scanner", next(iter(self.heads)))
        self._check_scanner(scanner)
        return scanner

    def _cmd_sweep_start(self, params: dict[str, str]) -> dict[str, Any]:
        scanner = self._scanner_of(params)
        plan = SweepPlan.parse(params["sweep"], self.settings.sweep.settle_s) if "sweep" in params else None
        if plan is not None:
            plan.angles_rad(self.body)
        self._jobs.put(("sweep", {"scanner": scanner, "sweep": params.get("sweep", "")}))
        return {"queued": True, "scanner": scanner, "sweep": str(plan or self.settings.sweep)}

    def _cmd_sweep_stop(self, params: dict[str, str]) -> dict[str, Any]:
        self._abort_sweep.set()
        return {"stopping": True}

    def _cmd_shot(self, params: dict[str, str]) -> dict[str, Any]:
        scanner = self._scanner_of(params)
        self._jobs.put(("shot", {"scanner": scanner}))
        return {"queued": True, "scanner": scanner}

    def _cmd_laser(self, params: dict[str, str]) -> dict[str, Any]:
        scanner = self._scanner_of(params)
        power = float(params["power_mw"])
        if not (math.isfinite(power) and 0 <= power <= 5):
            raise ValueError(f"power_mw: expected 0..5 mW, got {params['power_mw']}")
        self._laser_power_mw[scanner] = power
        self._mcu_call(self.mcu.set_laser, scanner, self._laser_state.get(scanner, False), power)
        return {"scanner": scanner, "power_mw": power}

    def _cmd_drive(self, params: dict[str, str]) -> dict[str, Any]:
        v, w = float(params.get("v_m_s", 0)), float(params.get("omega_rad_s", 0))
        if not (math.isfinite(v) and math.isfinite(w)):
            raise ValueError(f"drive: expected finite v_m_s and omega_rad_s, got {v}, {w}")
        self._end_goto("stopped")
        self._driving = not (v == 0 and w == 0)
        if v == 0 and w == 0:
            self._mcu_call(self.mcu.stop)
        else:
            self._mcu_call(self.mcu.drive, v, w)
        return {"ok": True, "v_m_s": v, "omega_rad_s": w}

    def _cmd_goto(self, params: dict[str, str]) -> dict[str, Any]:
        return self._start_goto(Goal.parse(params), params)

    def _cmd_stop(self, params: dict[str, str]) -> dict[str, Any]:
        self._abort_sweep.set()
        self._end_goto("stopped")
        self._driving = False
        self._mcu_call(self.mcu.stop)
        return {"stopped": True}

    def _cmd_status(self, params: dict[str, str]) -> dict[str, Any]:
        st = self.status()
        reply = {f.name: getattr(st, f.name) if f.name != "last_errors" else list(st.last_errors) for f in fields(st)}
        reply["link"] = self.link_counters()
        reply["spooled"] = len(self.outbox.spool)
        reply["resent"] = self.outbox.resent
        reply["motion"] = self.motion()
        return reply

    def _cmd_laser_slot(self, params: dict[str, str]) -> dict[str, Any]:
        def number(name: str, default: int) -> int:
            try:
                return int(params.get(name, default))
            except ValueError:
                raise ValueError(f"laser_slot: {name}: expected an integer, got {params[name]!r}") from None

        plan = SlotPlan(number("slot", 0), number("slots", 1), number("slot_frames", self._slots.slot_frames),
                        self._slots.frame_period_s)
        self._slots = plan
        log.info("laser slot %d of %d (%d frames each)", plan.slot, plan.slots, plan.slot_frames)
        return {"slot": plan.slot, "slots": plan.slots, "slot_frames": plan.slot_frames}

    def _cmd_resend(self, params: dict[str, str]) -> dict[str, Any]:
        return self.link.resend_command(params)

    # -- driving to a goal (cmd/goto)

    def motion(self) -> dict[str, Any]:
        """The goto's state: ``state`` (:data:`~triscan.agent.motion.STATES`), ``goal``, ``goal_id``,
        ``pose`` (odom, when known), ``distance_m`` left, ``reason`` of how it ended."""
        with self._mcu_lock:
            return dict(self._motion)

    def _start_goto(self, goal: Goal, params: dict[str, str]) -> dict[str, Any]:
        speed = self._goto.speed_m_s
        if "speed_m_s" in params:
            speed = float(params["speed_m_s"])
            if not (math.isfinite(speed) and 0 < speed <= 0.2):
                raise ValueError(f"goto: speed_m_s: expected 0 < speed <= 0.2 m/s, got {params['speed_m_s']}")
        with self._mcu_lock:
            self._goal_id += 1
            self._goal = goal
            self._driving = False  # the goto drives now
            self._goto = replace(self._goto, speed_m_s=speed)
            self._motion = {"state": "turning", "goal": goal.as_dict(), "goal_id": self._goal_id, "reason": ""}
        self._motion_wake.set()
        log.info("goto %d: (%.3f, %.3f) m%s in odom at %.0f mm/s", self._goal_id, goal.x_m, goal.y_m,
                 "" if goal.yaw_rad is None else f", yaw {math.degrees(goal.yaw_rad):.1f} deg", speed * 1e3)
        return {"queued": True, "goal": goal.as_dict(), "goal_id": self._goal_id, "frame_id": "odom"}

    def _end_goto(self, state: str, reason: str = "") -> None:
        with self._mcu_lock:
            if self._goal is not None:
                self._goal = None
                self._motion = {**self._motion, "state": state, "reason": reason}

    def _motion_loop(self) -> None:
        """Drive to the current goal on odometry, one control step per period, until it ends."""
        started = 0.0
        limit = 0.0
        goal_id = 0
        while not self._stop.is_set():
            with self._mcu_lock:
                goal, gid = self._goal, self._goal_id
            if goal is None:
                self._motion_wake.wait(0.2)
                self._motion_wake.clear()
                continue
            try:
                odo = self._mcu_call(self.mcu.read_odometry)
                pose = self._pose(odo)
                if gid != goal_id:  # a new goal: its clock starts now
                    goal_id, started, limit = gid, time.monotonic(), time_limit_s(pose, goal, self._goto)
                faults = self._mcu_call(self.mcu.read_status).faults
                v, w, state = control(pose, goal, self._goto)
                dist = math.hypot(goal.x_m - pose[0], goal.y_m - pose[1])
                ended = ""
                if faults & Fault.FALL:
                    ended, reason = "fell", "the firmware reports FALL"
                elif faults & Fault.BUMP:
                    ended, reason = "bumped", "the firmware reports BUMP"
                elif state == "arrived":
                    ended, reason = "arrived", ""
                elif time.monotonic() - started > limit:
                    ended, reason = "timeout", f"not there after {limit:.0f} s"
                with self._mcu_lock:
                    if self._goal is not goal:
                        continue  # replaced or stopped meanwhile: the new command rules
                    self._motion.update(pose=list(pose), distance_m=dist, state=ended or state)
                    if ended:
                        self._mcu_call(self.mcu.stop)
                        self._goal = None
                        self._motion["reason"] = reason
                        log.log(logging.INFO if ended == "arrived" else logging.WARNING, "goto %d %s at (%.3f, %.3f)"
                                " m, %.1f mm from the goal%s", gid, ended, pose[0], pose[1], dist * 1e3,
                                f": {reason}" if reason else "")
                        continue
                    self._mcu_call(self.mcu.drive, v, w)
            except (LinkError, OSError) as exc:
                self._error(f"goto {gid} failed: {exc}")
                self._end_goto("failed", str(exc))
                try:
                    self._mcu_call(self.mcu.stop)
                except (LinkError, OSError):
                    pass
                continue
            self._stop.wait(self._goto.period_s)

    def _check_scanner(self, scanner: str) -> None:
        if scanner not in self.heads:
            raise ValueError(f"scanner: expected one of {sorted(self.heads)}, got {scanner!r}")

    # -- main loop

    def run(self, once: bool) -> int:
        """Serve commands; with ``once``, run one sweep of every scanner and return."""
        if once:
            for scanner in self.heads:
                if self._stop.is_set():
                    break
                self.run_sweep(scanner)
            return 0
        while not self._stop.is_set():
            try:
                job, params = self._jobs.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                if job == "sweep":
                    plan = SweepPlan.parse(params["sweep"], self.settings.sweep.settle_s) if params["sweep"] else None
                    self.run_sweep(params["scanner"], plan)
                elif job == "shot":
                    head = self.heads[params["scanner"]]
                    self._tracker(head.scanner).reset()  # a single shot: no track to follow
                    self.publish_profile(self.capture_profile(head, self._joint_rad if head.scanner == "rear"
                                                              else 0.0, 0))
            except (LinkError, ValueError) as exc:
                self._error(f"{job} failed: {exc}")
        return 0

    def stop(self) -> None:
        self._stop.set()
        self._abort_sweep.set()

    def close(self, drain_s: float = 5.0) -> None:
        """Park, deliver what can be delivered, wait for the service's acknowledgements (up to
        ``ack_wait_s``), keep the rest on disk, undeclare everything."""
        self._stop.set()
        self._motion_thread.join(timeout=2.0)
        if self._goal is not None:
            self._end_goto("stopped", "the agent closed")
            try:
                self._mcu_call(self.mcu.stop)
            except (LinkError, OSError) as exc:
                log.warning("could not stop the tracks: %s", exc)
        self.park()
        self.link.deliver(drain_s, self.settings.ack_wait_s)
        self.link.close()
        self._status_thread.join(timeout=2.0)
        self._match_thread.join(timeout=2.0)
        for entity in (self._token, self._queryable, self._status_pub):
            try:
                entity.undeclare()
            except Exception as exc:
                log.debug("undeclare: %s", exc)


#: the command queryables (``cmd/<key>``, the module docstring's table) and their handlers
COMMANDS: dict[str, Callable[[Agent, dict[str, str]], dict[str, Any]]] = {
    "sweep/start": Agent._cmd_sweep_start,
    "sweep/stop": Agent._cmd_sweep_stop,
    "shot": Agent._cmd_shot,
    "laser": Agent._cmd_laser,
    "drive": Agent._cmd_drive,
    "goto": Agent._cmd_goto,
    "stop": Agent._cmd_stop,
    "laser_slot": Agent._cmd_laser_slot,
    "status": Agent._cmd_status,
    "resend": Agent._cmd_resend,
}


def main(argv: list[str] | None = None) -> int:
    """The ``triscan-agent`` CLI (:func:`triscan.agent.cli.main`), where its entry point used to be:
    a ``triscan-agent`` script installed before the CLI moved still runs."""
    from triscan.agent.cli import main as cli_main

    return cli_main(argv)


if __name__ == "__main__":  # python -m triscan.agent.node: the CLI
    sys.exit(main())
