"""``triscan-fusion``: the base station's fusion service, its export and its replay.

``triscan-fusion [--fleet NAME] [--listen tcp/0.0.0.0:7447] [--config fusion.toml] [--state DIR]``
opens its own Zenoh router on the listen endpoint (agents connect to it), subscribes to every
robot of the fleet, tracks presence by liveliness, drops duplicates, counts and logs rejected
messages, fuses the profiles (:class:`~triscan.fusion.fuser.Fuser`), publishes obstacle
summaries on ``triscan/<fleet>/fusion/obstacles`` when they change and a FusionStatus each
second, with it the fused cloud as ROS 2 ``sensor_msgs/msg/PointCloud2`` (CDR) on
``triscan/<fleet>/fusion/points`` when the map changed, answers ``triscan/<fleet>/fusion/cloud``
(the fused cloud as binary PLY bytes) and ``triscan/<fleet>/fusion/export`` (the export's files
as one zip archive), checkpoints the map to ``--state`` and restores it on restart, records the
incoming stream to MCAP (``--record``), and on shutdown exports ``fused.ply``, ``obstacles.json``
and ``topview.png`` to ``--out``.
``--view [PORT]`` also serves the live view in a browser (:mod:`~triscan.fusion.liveview`, the
``view`` extra) on 127.0.0.1 unless ``--view-bind`` says otherwise.

With ``--site site.toml --region NAME`` it is one region's service of a site of several
(``docs/sites.md``): it subscribes only to the keys naming its region, acknowledges on
``fusion/ack/<robot>/<region>`` and publishes and answers under ``fusion/<topic>/<region>``.

``triscan-fusion export --out DIR [--state DIR]`` exports a checkpoint (or, over Zenoh, gathers every
service of the fleet with one query on ``fusion/export/**``: :mod:`~triscan.fusion.gather`);
``triscan-fusion export [--recording FILE | --state DIR] --mcap FILE --rosbag DIR`` writes the map (or a
recording's whole run) for Foxglove and ROS 2;
``triscan-fusion replay FILE [--out DIR]`` runs a recording through the same fusion.
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing
import os
import queue
import signal
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

from triscan.fusion import carve_kernel
from triscan.fusion.clock import ClockWatch
from triscan.fusion.fuser import Fuser
from triscan.fusion.obstacles import warm_up
from triscan.fusion.settings import FusionSettings
from triscan.fusion.voxelmap import CheckpointError
from triscan.protocol import FusionAck, FusionStatus, Obstacle, ObstacleSummary, Profile, SweepDone, encode, keys
from triscan.protocol.cli import add_log_level, configure_logging, examples
from triscan.protocol.errors import TriscanError
from triscan.protocol.limits import Limits
from triscan.protocol.receiver import Receiver
from triscan.protocol.settings_file import split_config

log = logging.getLogger(__name__)


@dataclass
class LatencyStats:
    """Arrival → updated summary latencies, seconds (the last 100,000)."""

    samples: deque[float] = field(default_factory=lambda: deque(maxlen=100_000))

    def percentile_ms(self, q: float) -> float:
        """The ``q``-th percentile (0..100) of the latencies, ms; NaN without samples."""
        if not self.samples:
            return float("nan")
        s = sorted(self.samples)
        return 1e3 * s[min(len(s) - 1, round(q / 100 * (len(s) - 1)))]


SummaryCallback = Callable[[list[Obstacle]], None]
#: how often the status is published, and the fused cloud as PointCloud2 (``fusion/points``) when the map
#: changed, s
ROS_CLOUD_PERIOD_S = 1.0


#: how much lower the alignment worker's scheduling priority is than the service's and the summary worker's
#: (``nice``): an alignment at 100 robots is seconds of one core's time, a correction of drift that can wait
ALIGN_NICE = 19


def exit_with_parent(parent_pid: int, period_s: float = 0.5, nice: int = 0) -> None:
    """In a worker process: exit as soon as ``parent_pid`` is gone (a kill -9 of the service).

    ``nice``: lower the worker's scheduling priority by this much (``os.nice``; where there is none,
    nothing): ingest, which accepts data, goes first when the cores are all busy.

    A spawned pool worker holds both ends of its task pipe, so it never sees the parent's end
    close and would live on, re-parented to PID 1 (≈ 300 MB with Open3D loaded); a daemon
    thread polls the parent's id instead (a dead parent's children get a new one).
    """

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(period_s)
        os._exit(0)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()
    if nice and hasattr(os, "nice"):
        try:
            os.nice(nice)
        except OSError as exc:
            log.warning("worker priority not lowered: %s", exc)


class FusionEngine:
    """Ordered ingest of encoded messages into a Fuser, alignment and summary upkeep; no Zenoh.

    ``submit(key, payload)`` may be called from any thread (a Zenoh callback); a single worker
    thread decodes, checks (:class:`~triscan.protocol.receiver.Receiver`: malformed messages are
    counted and logged, never raised), records (``recorder``) and applies messages in arrival
    order. An align thread runs :meth:`Fuser.realign` when sweeps ended or maps changed after
    one did, at most every ``align_min_period_s``, its work in a one-worker process pool. With ``on_summary`` a
    summary thread recomputes the obstacle summary whenever the map changed (at most every
    ``summary_period_s``) and hands it to ``on_summary``; it also records the latency from each
    Profile's arrival to the summary that includes it. With ``summaries_in_background`` (the
    default) the summary — the merge of the robots' maps, the floor and the segmentation — runs in a
    one-worker process pool of its own, on the other core, its arrays through shared memory
    (:mod:`~triscan.fusion.summaryworker`). The replay,
    the benchmark and the service share this class.
    """

    def __init__(self, fuser: Fuser, recorder: Any | None = None, *, on_summary: SummaryCallback | None = None,
                 align_in_background: bool = True, summaries_in_background: bool = True, queue_size: int = 100_000,
                 admit: Callable[[str], bool] | None = None, wal: Any | None = None,
                 clock: ClockWatch | None = None) -> None:
        self.fuser = fuser
        self.recorder = recorder
        #: the write-ahead log (:class:`~triscan.fusion.wal.WriteAheadLog`): every accepted message
        #: is written there before it is applied; None: accepted means in memory only
        self.wal = wal
        self.wal_errors = 0
        self._apply_lock = threading.Lock()
        self._current: tuple[str, bytes] = ("", b"")
        self.receiver = Receiver(None, "triscan/**", self._on_message, admit=admit, limits=Limits())
        self.latency = LatencyStats()
        self._queue: queue.Queue[tuple[str, bytes, float, int] | None] = queue.Queue(maxsize=queue_size)
        #: the robots' clocks against this one, from live Profiles (None: not watched, e.g. a replay)
        self.clock = clock
        self._received_ns = 0
        self._pending_arrivals: list[float] = []
        self._lock = threading.Lock()
        self._idle = threading.Condition()
        self._in_flight = 0
        self._arrival = 0.0
        self._align_event = threading.Event()
        self._closing = threading.Event()
        self._on_summary = on_summary
        if fuser.settings.carve_rays:
            carve_kernel.warm_up()  # compiled or loaded now, not at the first Profile
        self._threads = [threading.Thread(target=self._work, name="fusion-ingest", daemon=True)]
        self._align_pool: ProcessPoolExecutor | None = None
        if align_in_background:
            # Open3D holds the GIL: alignment in a thread would stall ingest and summaries for seconds
            # at a lower priority than ingest and the summaries: at 100 robots it took a core for seconds
            self._align_pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                                                   initializer=exit_with_parent,
                                                   initargs=(os.getpid(), 0.5, ALIGN_NICE))
            fuser.align_executor = self._align_pool
            self._threads.append(threading.Thread(target=self._align_loop, name="fusion-align", daemon=True))
        self._summary_pool: ProcessPoolExecutor | None = None
        self._summary_ready: Any = None
        if on_summary is not None:
            if summaries_in_background:
                # the summary on a core of its own: ingest keeps the interpreter (the robots' voxels go to
                # the worker through shared memory, which merges them; its cache of region measurements
                # lives there)
                self._summary_pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                                                         initializer=exit_with_parent, initargs=(os.getpid(),))
                fuser.summary_executor = self._summary_pool
                # start it now, and load what its first summary would load (Open3D), not at the first summary
                self._summary_ready = self._summary_pool.submit(warm_up)
            self._threads.append(threading.Thread(target=self._summary_loop, name="fusion-summary", daemon=True))
        for t in self._threads:
            t.start()

    def submit(self, key: str, payload: bytes, arrival: float | None = None) -> None:
        """Queue one encoded message received on ``key`` (blocks while the queue is full).

        ``arrival`` is its arrival time on the ``time.monotonic()`` clock (now by default); the
        wall clock at this call is its receive time for the clock watch.
        """
        received_ns = time.time_ns()
        with self._idle:
            self._in_flight += 1
        self._queue.put((key, payload, time.monotonic() if arrival is None else arrival, received_ns))

    def _work(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            key, payload, arrival, self._received_ns = item
            try:
                if self.recorder is not None:
                    try:
                        self.recorder.append(key, payload)
                    except Exception as exc:
                        log.error("recording failed: %s", exc)
                self._arrival = arrival
                with self._apply_lock:
                    self._current = (key, payload)
                    self.receiver.handle(key, payload)
            finally:
                with self._idle:
                    self._in_flight -= 1
                    if self._in_flight == 0:
                        self._idle.notify_all()

    def _on_message(self, parts: Any, msg: Any) -> None:
        if self.wal is not None and isinstance(msg, (Profile, SweepDone)):
            try:
                self.wal.append(*self._current)  # durable (a kill -9 keeps it) before it changes the map
            except OSError as exc:
                self.wal_errors += 1
                if self.wal_errors <= 10 or self.wal_errors % 1000 == 0:
                    log.error("write-ahead log: %s; message on %s refused (%d so far)", exc.strerror or exc,
                              self._current[0], self.wal_errors)
                return
        if isinstance(msg, Profile):
            if self.fuser.ingest(msg):
                with self._lock:
                    self._pending_arrivals.append(self._arrival)
                if self.clock is not None:  # new Profiles only: a duplicate says nothing of the clock
                    said = self.clock.observe(msg.robot_id, msg.capture_time_ns, self._received_ns)
                    if said is not None:
                        (log.warning if said[0] else log.info)("%s", said[1])
        elif isinstance(msg, SweepDone):
            self.fuser.end_sweep(msg)
            self._align_event.set()

    def _align_loop(self) -> None:
        while not self._closing.is_set():
            # a sweep ended, or maps changed after one did (a SweepDone may overtake its robot's last
            # Profiles: they travel on another key)
            if not (self._align_event.wait(0.2) or self.fuser.alignment_stale()):
                continue
            self._align_event.clear()
            t0 = time.monotonic()
            try:
                self.fuser.realign()
            except Exception:
                log.exception("alignment failed")
            # sweeps that end meanwhile wait for the next round: alignment is costly, odometry slow to drift
            self._closing.wait(max(0.0, self.fuser.settings.align_min_period_s - (time.monotonic() - t0)))

    def _summary_loop(self) -> None:
        assert self._on_summary is not None
        period = self.fuser.settings.summary_period_s
        last = -1
        started = time.monotonic()
        # One summary per period, counted from the start of the last one (not from its end): a
        # profile then waits at most for the summary in progress and the next one.
        while not self._closing.wait(max(0.0, period - (time.monotonic() - started))):
            if self.fuser.version == last:
                started = time.monotonic()
                continue
            started = time.monotonic()
            last = self.fuser.version
            try:
                self._on_summary(self.update_summary())
            except Exception:
                log.exception("summary failed")

    def checkpoint(self, state_dir: Path) -> Path:
        """Checkpoint the map, then delete the write-ahead log it holds; returns ``state.json``'s path.

        The log is rotated while no message is being applied, so the closed segments hold only
        applied messages, all of them in the checkpoint taken next.
        """
        if self.wal is None:
            return self.fuser.checkpoint(state_dir, self.rejects_by_field())
        with self._apply_lock:
            closed = self.wal.rotate()
        path = self.fuser.checkpoint(state_dir, self.rejects_by_field())
        self.wal.drop_through(closed)
        return path

    def align_now(self) -> None:
        """Run the alignment in the caller's thread if it is out of date (replays, exports)."""
        if self.fuser.alignment_stale():
            self.fuser.realign()

    def wait_ready(self, timeout_s: float) -> bool:
        """Wait until the summary worker has started (about a second after the engine: it imports the
        fusion's modules); True at once without one, False on timeout or a worker that failed to start."""
        if self._summary_ready is None:
            return True
        try:
            self._summary_ready.result(timeout=timeout_s)
            return True
        except Exception:  # a timeout, or a worker that could not start (summaries then run here)
            return False

    def wait_idle(self, timeout_s: float) -> bool:
        """Wait until every submitted message has been applied; False on timeout."""
        with self._idle:
            return self._idle.wait_for(lambda: self._in_flight == 0, timeout_s)

    def update_summary(self) -> list[Obstacle]:
        """Recompute the summary if the map changed; records arrival → summary latencies."""
        with self._lock:
            arrivals, self._pending_arrivals = self._pending_arrivals, []
        obstacles = self.fuser.obstacles()
        now = time.monotonic()
        self.latency.samples.extend(now - a for a in arrivals)
        return obstacles

    def rejects_by_field(self) -> dict[str, int]:
        """Every reject since the map began (the restored checkpoint's and this run's), by field."""
        out = dict(self.fuser.restored_rejects)  # (unplaceable Profiles are the fuser's own counter)
        st = self.receiver.stats()
        for k, v in {**st.by_field, "handler": st.handler_errors, "write_ahead_log": self.wal_errors}.items():
            out[k] = out.get(k, 0) + v
        return {k: v for k, v in out.items() if v}

    def rejected(self) -> int:
        """Messages refused: undecodable, off-key or past a limit (Receiver), failing in the handler,
        unplaceable, or not written to the write-ahead log (a full disk)."""
        st = self.receiver.stats()
        before = sum(self.fuser.restored_rejects.values())  # counted before the restart
        return before + st.rejected + st.handler_errors + self.fuser.counters.rejected + self.wal_errors

    def close(self) -> None:
        """Apply what is queued, stop the threads and close the recorder."""
        self._queue.put(None)
        self._closing.set()
        for t in self._threads:
            t.join(timeout=60)
        if self._align_pool is not None:
            self.fuser.align_executor = None
            self._align_pool.shutdown(wait=True, cancel_futures=True)
        if self._summary_pool is not None:
            self.fuser.summary_executor = None
            self._summary_pool.shutdown(wait=True, cancel_futures=True)
            self.fuser.close_summary_blocks()
        if self.recorder is not None:
            self.recorder.close()


class FusionService:
    """The Zenoh side: subscriptions, liveliness, queryables, publications, checkpoints.

    Parameters
    ----------
    fuser : Fuser
        The map (fresh or restored).
    session : zenoh.Session
        An open session (the service's router); closed by the caller.
    settings : FusionSettings
        Fleet, periods.
    state_dir : pathlib.Path, optional
        Checkpoint here every ``checkpoint_period_s`` and on :meth:`close`.
    out_dir : pathlib.Path, optional
        Default directory of the ``fusion/export`` queryable.
    recorder : Recorder, optional
        Records every incoming message (MCAP).
    roster : RosterWatch, optional
        The fleet's roster (secured service): messages of robots off it are refused and counted
        in ``profiles_rejected``, and no command is sent to them, from the moment it changes.
    view : LiveView, optional
        A started live view (:mod:`~triscan.fusion.liveview`): every summary is handed to it
        (it only stores it; its own thread draws). Closed by the caller.
    site : Site, optional
        The site this service is one region of (``docs/sites.md``), with ``region``: it takes only the
        Profiles whose keys name its region, acknowledges on ``fusion/ack/<robot>/<region>``,
        publishes and answers under ``fusion/<topic>/<region>``, and asks the robots which of the
        sequence numbers it did not get went to other regions. None: the service of the whole fleet.
    region : str, optional
        Its region's name in ``site``.
    """

    def __init__(self, fuser: Fuser, session: Any, settings: FusionSettings, state_dir: Path | None = None,
                 out_dir: Path | None = None, recorder: Any | None = None, roster: Any | None = None,
                 view: Any | None = None, site: Any | None = None, region: str | None = None) -> None:
        from triscan.protocol.session import data_publisher, watch_alive

        self.fuser = fuser
        self.session = session
        self.settings = settings
        self.state_dir = state_dir
        self.out_dir = out_dir
        fleet = settings.fleet
        if (site is None) != (region is None):
            raise ValueError("a regional service needs both its site and its region's name (--site and --region)")
        self.site = site
        self.region = None if site is None else site.region(region).name
        self._stop = threading.Event()
        self._started = time.monotonic()
        self._alive: set[str] = set()
        self._alive_lock = threading.Lock()
        self._summary_seq = 0
        self._last_published: list[dict[str, Any]] | None = None
        self._obstacles_pub = data_publisher(session, self.key("obstacles"))
        self._status_pub = session.declare_publisher(self.key("status"))
        #: the fused cloud as ROS 2 PointCloud2 (CDR) for zenoh-bridge-ros2dds: key = the ROS topic without
        #: its leading slash (docs/recordings.md)
        self._points_pub = session.declare_publisher(self.key("points"))
        self._points_version = -1
        self._points_ts: Any = None
        self.roster = roster
        self.view = view
        #: why the last checkpoint failed, or None; and how many failed since start
        self.checkpoint_error: str | None = None
        self.checkpoint_failures = 0
        wal = None
        if state_dir is not None:
            from triscan.fusion.wal import WriteAheadLog

            recover(fuser, Path(state_dir))
            wal = WriteAheadLog(Path(state_dir) / WAL_DIR)
        self.engine = FusionEngine(fuser, recorder, on_summary=self._publish_summary,
                                   admit=None if roster is None else roster.admits, wal=wal,
                                   clock=ClockWatch(settings.clock_tolerance_s))
        # robot/*/profile/** (every key, with regions or without), or a region's: robot/*/profile/**/<region>/**
        self._subs = [
            session.declare_subscriber(keys.region_subscription(fleet, "profile", self.region), self._on_sample),
            session.declare_subscriber(keys.region_subscription(fleet, "sweep", self.region), self._on_sample),
        ]
        self._alive_sub = watch_alive(session, fleet, self._on_alive)
        # agents that see it wait for this service's acknowledgements before they let go of their data
        self._token = session.liveliness().declare_token(keys.fusion_key(fleet, "alive"))
        self._queryables = [
            session.declare_queryable(self.key("cloud"), self._on_cloud_query),
            session.declare_queryable(self.key("export"), self._on_export_query),
        ]
        self._acked: dict[tuple[str, int], tuple[int, int]] = {}
        self._ack_pubs: dict[str, Any] = {}
        self._threads = [threading.Thread(target=self._status_loop, name="fusion-status", daemon=True),
                         threading.Thread(target=self._resend_loop, name="fusion-resend", daemon=True),
                         threading.Thread(target=self._ack_loop, name="fusion-ack", daemon=True)]
        if state_dir is not None:
            self._threads.append(threading.Thread(target=self._checkpoint_loop, name="fusion-checkpoint",
                                                  daemon=True))
        #: the laser slot each robot last accepted (``cmd/laser_slot``)
        self.slots_sent: dict[str, tuple[int, int]] = {}
        if settings.laser_slots:
            self._threads.append(threading.Thread(target=self._slots_loop, name="fusion-slots", daemon=True))
        #: the explorer (``--explore``): robots sent to look; None when off
        self.explorer: Any = None
        if settings.explore:
            from triscan.fusion.explorer import Explorer, ExplorerSettings, ZenohRobotLink

            limits = ExplorerSettings(rounds=settings.explore_rounds, budget_m=settings.explore_budget_m,
                                      speed_m_s=settings.explore_speed_m_s)
            self.explorer = Explorer(fuser, self.engine, ZenohRobotLink(session, fleet), lambda: self.robots_alive,
                                     limits)
            self._queryables.append(session.declare_queryable(self.key("explore"), self._on_explore_query))
            self._threads.append(threading.Thread(target=self._explore, name="fusion-explore", daemon=True))
        for t in self._threads:
            t.start()
        log.info("fusion service for fleet %r up%s", fleet, "" if site is None else
                 f" (region {self.region!r} of site {site.name!r}, margin {site.margin_m:g} m)")

    def key(self, topic: str) -> str:
        """``triscan/<fleet>/fusion/<topic>``, a regional service's with its region after it."""
        return keys.regional_fusion_key(self.settings.fleet, topic, self.region)

    def _on_sample(self, sample: Any) -> None:
        self.engine.submit(str(sample.key_expr), sample.payload.to_bytes())

    def _on_alive(self, robot: str, alive: bool) -> None:
        with self._alive_lock:
            (self._alive.add if alive else self._alive.discard)(robot)
        self.fuser.set_alive(robot, alive)

    @property
    def robots_alive(self) -> tuple[str, ...]:
        """Robots whose liveliness token is present, sorted."""
        with self._alive_lock:
            return tuple(sorted(self._alive))

    def _publish_summary(self, obstacles: list[Obstacle]) -> None:
        if self.view is not None:
            self.view.update(obstacles)  # the map changed: a new frame (stored only; drawn by the view's thread)
        dicts = [o.to_json() for o in obstacles]
        if dicts == self._last_published:
            return
        self._last_published = dicts
        self._summary_seq += 1
        msg = ObstacleSummary(fleet=self.settings.fleet, seq=self._summary_seq, time_ns=time.time_ns(),
                              obstacles=tuple(obstacles))
        self._obstacles_pub.put(encode(msg))
        log.info("obstacles: %d (summary %d)", len(obstacles), self._summary_seq)

    def _publish_points(self) -> None:
        """The fused cloud as ``sensor_msgs/msg/PointCloud2`` CDR on ``fusion/points`` if the map changed
        since the last time (called each second)."""
        version = self.fuser.version
        if version == self._points_version:
            return
        try:
            if not self._points_pub.matching_status.matching:
                return  # nobody listens: no merge, no message (a listener that comes gets the map then)
        except Exception:  # a closing session
            return
        self._points_version = version
        try:
            from triscan.fusion.runexport import fused_cloud_cdr, typestore

            if self._points_ts is None:
                self._points_ts = typestore()
            # the map as the last summary merged it (at most a summary period old): no merge of its own
            self._points_pub.put(fused_cloud_cdr(self.fuser, time.time_ns(), self._points_ts,
                                                 self.fuser.last_fused()))
        except Exception as exc:  # a closing session; rosbags missing
            log.warning("fused cloud not published on %s: %s", keys.fusion_key(self.settings.fleet, "points"), exc)

    def status(self) -> FusionStatus:
        """The service's FusionStatus now."""
        c = self.fuser.counters
        return FusionStatus(
            fleet=self.settings.fleet, time_ns=time.time_ns(), uptime_s=time.monotonic() - self._started,
            robots_alive=self.robots_alive, profiles_accepted=c.profiles,
            profiles_rejected=self.engine.rejected(), profiles_duplicate=c.duplicates, points_received=c.points,
            # as the last summary found them (its loop runs whenever the map changed): a status each
            # second costs no merge and no summary of its own
            voxels=len(merged[0]) if (merged := self.fuser.last_fused()) is not None else 0,
            obstacles=len(self.fuser.last_summary()),
            state_errors=min(0xFFFF_FFFF, self.checkpoint_failures + self.engine.wal_errors),
        )

    def _status_loop(self) -> None:
        while not self._stop.wait(ROS_CLOUD_PERIOD_S):
            try:
                self._status_pub.put(encode(self.status()))
            except Exception as exc:
                log.warning("status not published: %s", exc)
            self._publish_points()

    def _ack_loop(self, period_s: float = 0.2, repeat_s: float = 1.0) -> None:
        """Acknowledge what the map holds (written to the log first, with ``--state``): a FusionAck
        per robot and boot when it changed, at most every ``period_s``, and again every ``repeat_s``
        (an acknowledgement lost on the way, or a robot that came back, is answered all the same)."""
        last_all = 0.0
        while not self._stop.wait(period_s):
            now = time.monotonic()
            repeat = now - last_all >= repeat_s
            if repeat:
                last_all = now
            try:
                for robot, boot, through, sweeps in self.fuser.ack_marks():
                    mark = (through, sweeps)
                    if not repeat and self._acked.get((robot, boot)) == mark:
                        continue
                    if self.roster is not None and not self.roster.admits(robot):
                        continue
                    self._acked[(robot, boot)] = mark
                    pub = self._ack_pubs.get(robot)
                    if pub is None:
                        pub = self._ack_pubs[robot] = self.session.declare_publisher(
                            keys.ack_key(self.settings.fleet, robot, self.region))
                    pub.put(encode(FusionAck(fleet=self.settings.fleet, robot_id=robot, boot_id=boot,
                                             time_ns=time.time_ns(), profiles_through=through,
                                             sweeps_through=sweeps)))
            except Exception as exc:  # a closing session
                log.debug("acknowledgements not published: %s", exc)

    def _resend_loop(self) -> None:
        """Ask robots again for the Profiles of finished sweeps that never arrived."""
        period = max(0.05, min(1.0, self.settings.resend_after_s / 2))
        while not self._stop.wait(period):
            for robot, boot, seqs in self.fuser.missing_profiles():
                if self.roster is None or self.roster.admits(robot):
                    for i in range(0, len(seqs), keys.MAX_SEQS):  # a robot answers at most MAX_SEQS at once
                        self.request_resend(robot, boot, seqs[i:i + keys.MAX_SEQS])

    def request_resend(self, robot: str, boot: int, seqs: list[int], timeout_s: float = 5.0) -> dict[str, Any] | None:
        """Ask ``robot`` (``cmd/resend``) to publish ``seqs`` of ``boot`` again; its reply, or None."""
        selector = f"{keys.cmd_key(self.settings.fleet, robot, 'resend')}?boot={boot};seqs={keys.format_seqs(seqs)}"
        if self.region is not None:  # the robot says which of them went only to other regions
            selector += f";region={self.region}"
        log.warning("robot %s boot %x: %d profiles missing (seqs %s): asking again",
                    robot, boot, len(seqs), keys.format_seqs(seqs))
        try:
            for reply in self.session.get(selector, timeout=timeout_s):
                if reply.ok is None:
                    log.warning("robot %s refused to resend: %s", robot,
                                reply.err.payload.to_bytes().decode(errors="replace"))
                    return None
                answer = dict(json.loads(reply.ok.payload.to_bytes()))
                if answer.get("missing"):
                    log.warning("robot %s no longer holds seqs %s", robot, answer["missing"])
                if self.region is not None and answer.get("elsewhere"):
                    away = keys.parse_seqs(str(answer["elsewhere"]))
                    self.fuser.skip_seqs(robot, boot, [s for s in away if s in set(seqs)])
                return answer
        except Exception as exc:  # a closing session, a malformed reply
            log.warning("resend request to %s failed: %s", robot, exc)
        return None

    def _explore(self) -> None:
        try:
            self.explorer.run(self._stop)
        except Exception:
            log.exception("exploration failed")
            self.explorer._set(state="failed")

    def _on_explore_query(self, query: Any) -> None:
        """``fusion/explore``: the explorer's report (:meth:`~triscan.fusion.explorer.Explorer.report`), JSON."""
        try:
            query.reply(self.key("explore"), json.dumps(self.explorer.report()).encode())
        except Exception as exc:  # a query that went away
            log.warning("explore query not answered: %s", exc)

    def _slots_loop(self, period_s: float = 1.0) -> None:
        """Keep the live robots' laser slots (:func:`~triscan.protocol.slots.assign_slots`) up to date."""
        from triscan.protocol.slots import assign_slots

        while not self._stop.wait(period_s):
            poses, ids = self.fuser.robot_poses()
            alive = set(self.robots_alive)
            here = {rid: (float(p[0]), float(p[1]), float(p[2])) for rid, p in zip(ids, poses, strict=True)
                    if rid in alive and (self.roster is None or self.roster.admits(rid))}
            for rid, slot in assign_slots(here, self.settings.laser_conflict_m).items():
                if self.slots_sent.get(rid) != slot and self.send_laser_slot(rid, *slot):
                    self.slots_sent[rid] = slot

    def send_laser_slot(self, robot: str, slot: int, slots: int, timeout_s: float = 5.0) -> bool:
        """Give ``robot`` its laser slot (``cmd/laser_slot``); True when it accepted."""
        selector = f"{keys.cmd_key(self.settings.fleet, robot, 'laser_slot')}?slot={slot};slots={slots}"
        try:
            for reply in self.session.get(selector, timeout=timeout_s):
                if reply.ok is None:
                    log.warning("robot %s refused laser slot %d of %d: %s", robot, slot, slots,
                                reply.err.payload.to_bytes().decode(errors="replace"))
                    return False
                log.info("robot %s: laser slot %d of %d", robot, slot, slots)
                return True
        except Exception as exc:  # a closing session, a robot gone
            log.warning("laser slot for %s not sent: %s", robot, exc)
        return False

    def _checkpoint_loop(self) -> None:
        assert self.state_dir is not None
        while not self._stop.wait(self.settings.checkpoint_period_s):
            try:
                self.engine.checkpoint(self.state_dir)
                if self.checkpoint_error is not None:
                    log.warning("checkpoints to %s work again", self.state_dir)
                self.checkpoint_error = None
            except OSError as exc:
                self.checkpoint_failures += 1
                first = self.checkpoint_error is None
                self.checkpoint_error = f"checkpoint to {self.state_dir} failed: {exc.strerror or exc}"
                if first:
                    log.error("%s (the map is kept in memory; it is exported on shutdown)", self.checkpoint_error)

    def _on_cloud_query(self, query: Any) -> None:
        try:
            query.reply(self.key("cloud"), cloud_ply_bytes(self.fuser))
        except Exception as exc:
            log.exception("cloud query failed")
            query.reply_err(str(exc))

    def _on_export_query(self, query: Any) -> None:
        """``fusion/export[?color_by=robot|obstacle]``: the export's files as one zip archive
        (:mod:`~triscan.fusion.bundle`); the caller writes them where it runs."""
        from triscan.fusion.bundle import pack

        try:
            params = {str(k): str(v) for k, v in dict(query.parameters).items()}
            if "out" in params:
                raise ValueError("out= is not accepted: the export returns its files, and triscan-fusion export "
                                 "writes them where it runs (--out)")
            viewers = {v for v in params.get("viewers", "").split(",") if v}
            if viewers - {"mcap", "rosbag"}:
                raise ValueError(f"viewers= takes mcap and/or rosbag, got {params['viewers']!r}")
            self.engine.wait_idle(10.0)
            self.engine.align_now()
            with tempfile.TemporaryDirectory(prefix="triscan-export-") as tmp:
                paths = dict(self.fuser.export(Path(tmp) / "files", params.get("color_by", "robot")))
                if viewers:
                    paths.update(self._viewer_files(Path(tmp), viewers))
                if self.site is not None and self.region is not None:  # what a site-wide export merges with
                    from triscan.fusion.gather import REGION_KIND, write_region_file

                    paths[REGION_KIND] = write_region_file(Path(tmp) / "files", self.site, self.region)
                data = pack(paths)
            query.reply(self.key("export"), data)  # its own key: a gathering query on export/** sees whose
        except Exception as exc:
            log.exception("export query failed")
            query.reply_err(str(exc))

    def _viewer_files(self, tmp: Path, viewers: set[str]) -> dict[str, Path]:
        """The map now as a one-summary run MCAP and/or rosbag2, as export files: kind ``mcap``,
        and ``rosbag/<name>`` for each file of the bag (the archive holds plain names only)."""
        from triscan.fusion.runexport import export_state

        mcap = tmp / "run.mcap" if "mcap" in viewers else None
        bag = tmp / "rosbag" if "rosbag" in viewers else None
        export_state(self.fuser, mcap=mcap, rosbag=bag, align=False)
        out: dict[str, Path] = {} if mcap is None else {"mcap": mcap}
        if bag is not None:
            for f in sorted(bag.iterdir()):
                flat = tmp / f"rosbag__{f.name}"
                f.rename(flat)
                out[f"{ROSBAG_KIND}{f.name}"] = flat
        return out

    def close(self) -> None:
        """Undeclare everything, apply what is queued, stop the engine, align if out of date, checkpoint."""
        self._stop.set()
        for entity in (*self._subs, self._alive_sub, *self._queryables, self._token):
            try:
                entity.undeclare()
            except Exception as exc:
                log.debug("undeclare: %s", exc)
        for t in self._threads:
            t.join(timeout=30)
        self.engine.wait_idle(30.0)
        self.engine.close()
        for entity in (self._obstacles_pub, self._status_pub, *self._ack_pubs.values()):
            try:
                entity.undeclare()
            except Exception as exc:
                log.debug("undeclare: %s", exc)
        if self.fuser.alignment_stale():  # the checkpoint and the shutdown export hold the final corrections
            self.fuser.realign()
        if self.state_dir is not None:
            try:
                self.engine.checkpoint(self.state_dir)
            except OSError as exc:  # a full or read-only disk: say so; the caller still exports
                self.checkpoint_failures += 1
                self.checkpoint_error = f"the final checkpoint to {self.state_dir} failed: {exc.strerror or exc}"
                log.error("%s (the write-ahead log keeps what came after the last one)", self.checkpoint_error)
        if self.engine.wal is not None:
            self.engine.wal.close()


WAL_DIR = "wal"


def recover(fuser: Fuser, state_dir: Path) -> int:
    """Replay ``state_dir``'s write-ahead log into ``fuser`` (restored from the checkpoint there, or
    fresh): what arrived after the last checkpoint. Returns the messages replayed."""
    from triscan.fusion.wal import read_segments, segment_numbers

    wal_dir = Path(state_dir) / WAL_DIR
    if not wal_dir.is_dir() or not segment_numbers(wal_dir):
        return 0
    before, dups = fuser.counters.profiles, fuser.counters.duplicates
    engine = FusionEngine(fuser, align_in_background=False)
    n = 0
    try:
        for key, payload in read_segments(wal_dir):
            engine.submit(key, payload)
            n += 1
        engine.wait_idle(600.0)
    finally:
        engine.close()
    # a log the last checkpoint already held (killed between writing the checkpoint and dropping the
    # log) replays as duplicates: no robot sent them twice, so they are not counted as duplicates
    held = fuser.counters.duplicates - dups
    fuser.counters.duplicates = dups
    if n:
        log.warning("recovered %d messages from the write-ahead log in %s (%d profiles new since the checkpoint, "
                    "%d already in it)", n, wal_dir, fuser.counters.profiles - before, held)
    return n


def export_key(fleet: str) -> str:
    """``triscan/<fleet>/fusion/export``: the export queryable (``[?color_by=robot|obstacle]``; it
    replies with the files as a zip archive, :mod:`~triscan.fusion.bundle`)."""
    return keys.fusion_key(fleet, "cloud").rsplit("/", 1)[0] + "/export"


def cloud_ply_bytes(fuser: Fuser) -> bytes:
    """The fused cloud as binary PLY bytes: x, y, z, colour, ``robot`` (the lowest robot index that
    saw the voxel) and ``count`` per voxel."""
    from triscan.fusion.export import write_ply

    c, n, robots = fuser.fused()
    with tempfile.TemporaryDirectory() as tmp:
        path = write_ply(Path(tmp) / "cloud.ply", c, None, robots.first(), fuser.robot_ids, extra={"count": n})
        return path.read_bytes()


# ----------------------------------------------------------------------------- CLI


def _common(p: argparse.ArgumentParser, zenoh_flags: bool = False) -> None:
    if not zenoh_flags:
        p.add_argument("--config", type=Path, metavar="fusion.toml", help="fusion settings ([fusion], [obstacles], "
                       "[crossing] tables)")
    p.add_argument("--fleet", default=None, help="fleet name (default: 'default')")
    p.add_argument("--voxel-mm", type=float, default=None, help="voxel edge in mm (default 5)")
    p.add_argument("--no-align", action="store_true", help="trust the robots' odometry (no per-robot correction)")
    add_log_level(p)


#: what ``triscan-fusion --help`` says of its subcommands
SUBCOMMANDS_HELP = """subcommands:
  serve    run the service (the default: triscan-fusion [serve] ...)
  export   ask the running service for its export, or export a checkpoint (--state)
  replay   fuse a recording made with --record

  triscan-fusion SUBCOMMAND --help  for each one's flags"""


def build_parser() -> argparse.ArgumentParser:
    from triscan.fusion.liveview import COLOR_BY, DEFAULT_VIEW_PORT
    from triscan.protocol.session import DEFAULT_ROUTER_ENDPOINT, add_zenoh_args

    p = argparse.ArgumentParser(
        prog="triscan-fusion", usage="triscan-fusion [serve|export|replay] [options]",
        description="The triscan fusion service: the fleet's Zenoh router, the fused map, obstacles and exports.")
    p.epilog = SUBCOMMANDS_HELP
    _common(p, zenoh_flags=True)
    p.add_argument("--state", type=Path, metavar="DIR", help="checkpoint the map here and restore it on restart")
    p.add_argument("--out", type=Path, metavar="DIR", help="export here on shutdown (default: DIR of --state)")
    p.add_argument("--record", type=Path, metavar="FILE.mcap", help="record the incoming stream (MCAP)")
    view = p.add_argument_group("live view (needs the 'view' extra: pip install 'triscan[view]')")
    view.add_argument("--view", type=int, nargs="?", const=DEFAULT_VIEW_PORT, default=None, metavar="PORT",
                      help=f"serve the live view in a browser at http://127.0.0.1:PORT (default {DEFAULT_VIEW_PORT}; "
                      "its data relay on PORT+1; 0: free ports)")
    view.add_argument("--view-bind", default="127.0.0.1", metavar="ADDR",
                      help="address the view listens on (default 127.0.0.1, this machine only); 0.0.0.0 serves the "
                      "LAN: the view is outside the fleet's access control, anyone who reaches it sees the map")
    view.add_argument("--view-relay-port", type=int, default=None, metavar="PORT",
                      help="port of the view's data relay (default: the page's port + 1)")
    view.add_argument("--view-color", choices=COLOR_BY, default="robot",
                      help="colour the view's points by robot (default) or by height above the floor")
    p.add_argument("--laser-slots", action="store_true", default=None,
                   help="give the live robots laser time slots so that neighbours never light at once "
                   "([fusion] laser_slots; docs/agent.md, \"Laser time slots\")")
    p.add_argument("--explore", action="store_true", default=None,
                   help="send the live robots to look where verdicts are undecided: a first sweep each, then rounds "
                   "of goto and sweep until every verdict is decided or the budget is spent ([fusion] explore; "
                   "docs/explore.md)")
    p.add_argument("--explore-rounds", type=int, default=None, metavar="N",
                   help="rounds of the exploration at most ([fusion] explore_rounds, default 30)")
    p.add_argument("--explore-budget-m", type=float, default=None, metavar="M",
                   help="distance the robots may drive in all ([fusion] explore_budget_m, default 20)")
    p.add_argument("--explore-speed-m-s", type=float, default=None, metavar="V",
                   help="driving speed asked of the robots ([fusion] explore_speed_m_s, default 0.02)")
    site = p.add_argument_group("several base stations (docs/sites.md)")
    site.add_argument("--site", type=Path, default=None, metavar="site.toml",
                      help="the site's regions (tiles or polygons in map, m), one service each: with --region")
    site.add_argument("--region", default=None, metavar="NAME",
                      help="the region of --site this service takes: only the Profiles near it reach it; mesh the "
                      "routers with --connect (default: the whole fleet, no site)")
    add_zenoh_args(p, default_mode="router", roles=("base",))
    for action in p._actions:
        if "--config" in action.option_strings:
            action.help = ("fusion settings (fusion.toml: [fusion], [obstacles], [crossing], [zenoh]) "
                           "or a Zenoh JSON5 file")
    p.set_defaults(listen_default=DEFAULT_ROUTER_ENDPOINT)
    return examples(p, "triscan-fusion serve --config fusion.toml --keys keys/base --state /var/lib/triscan/state",
                    "triscan-fusion --insecure --listen tcp/0.0.0.0:7447 --fleet lab --out map/",
                    "triscan-fusion --keys keys/base2 --site site.toml --region east --state /var/lib/triscan/state "
                    "--connect tls/192.168.1.10:7447")


def settings_from(args: argparse.Namespace) -> FusionSettings:
    path, tables = split_config(args)  # read once: [zenoh] is taken out, it names the session's file
    return FusionSettings.from_tables(
        path, tables, fleet=args.fleet, voxel_m=None if args.voxel_mm is None else args.voxel_mm * 1e-3,
        align=False if getattr(args, "no_align", False) else None,
        laser_slots=True if getattr(args, "laser_slots", None) else None,
        explore=True if getattr(args, "explore", None) else None,
        explore_rounds=getattr(args, "explore_rounds", None), explore_budget_m=getattr(args, "explore_budget_m", None),
        explore_speed_m_s=getattr(args, "explore_speed_m_s", None),
    )


def serve(argv: list[str]) -> int:
    """``triscan-fusion [serve]``: run the service until SIGINT/SIGTERM; 0 on a clean stop, 1 when the final
    checkpoint or the shutdown export failed (stderr says what, and where the files went instead), 2 on bad input."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.view is None and (args.view_bind != "127.0.0.1" or args.view_relay_port is not None
                              or args.view_color != "robot"):
        parser.error("--view-bind, --view-relay-port and --view-color need --view")
    if (args.site is None) != (args.region is None):
        parser.error("--site and --region go together: the site's file and this service's region in it")
    _logging(args)

    from triscan.protocol.pki import RosterWatch
    from triscan.protocol.session import INSECURE_WARNING, file_sets, init_zenoh_log, settings_from_args

    init_zenoh_log()
    state_lock = None
    try:
        zs = settings_from_args(args)  # the key folder, checked; --fleet from it
        settings = settings_from(args)
        site = None
        if args.site is not None:
            from triscan.protocol.site import load_site

            site = load_site(args.site)
            site.region(args.region)  # a name the file does not hold: exit 2 naming the ones it does
        roster = None
        if zs.identity is not None:
            roster = RosterWatch(zs.identity.roster_path)
            log.info("roster: %d robots, %d viewers, %d operators, %d base stations", len(roster.roster.robots),
                     len(roster.roster.viewers), len(roster.roster.operators), len(roster.roster.bases))
        else:
            print(f"triscan-fusion: {INSECURE_WARNING}", file=sys.stderr)
        if not zs.listen and not file_sets(zs.config_path, "listen/endpoints"):  # the file's endpoints win
            from dataclasses import replace

            zs = replace(zs, listen=(args.listen_default,))
        from triscan.fusion.statelock import StateLock, check_writable

        if args.state:
            state_lock = StateLock(args.state).acquire()  # released by the kernel however this process ends
            check_writable(args.state)
        if args.out:
            check_writable(args.out)
        if args.state and (args.state / "state.json").exists():
            fuser = Fuser.restore(args.state, settings)
        else:
            fuser = Fuser(settings)
        recorder = None
        if args.record:
            from triscan.fusion.recording import Recorder

            recorder = Recorder(args.record, overwrite=True, metadata={"fleet": settings.fleet})
    except (ValueError, TriscanError, OSError) as exc:
        print(f"triscan-fusion: {exc}", file=sys.stderr)
        if state_lock is not None:
            state_lock.release()
        return 2
    try:
        return _serve(args, zs, settings, fuser, recorder, roster, site)
    finally:
        if state_lock is not None:
            state_lock.release()


def _serve(args: argparse.Namespace, zs: Any, settings: FusionSettings, fuser: Fuser, recorder: Any,
           roster: Any, site: Any = None) -> int:
    import zenoh

    from triscan.protocol.session import open_session

    out = args.out or args.state
    view = None
    if args.view is not None:
        from triscan.fusion.liveview import LiveView, ViewError, ViewSettings

        try:
            view = LiveView(fuser, ViewSettings(port=args.view, relay_port=args.view_relay_port, bind=args.view_bind,
                                                color_by=args.view_color), application_id=f"triscan {settings.fleet}")
            view.start()
        except (ViewError, ValueError) as exc:
            print(f"triscan-fusion: {exc}", file=sys.stderr)
            if recorder is not None:
                recorder.close()
            return 2
        print(f"triscan-fusion: live view on {view.url} (data relay {view.relay_url})", flush=True)
    try:
        session = open_session(zs)
    except zenoh.ZError as exc:
        print(f"triscan-fusion: cannot open the Zenoh router on {', '.join(listen_endpoints(zs))}: {exc}",
              file=sys.stderr)
        if recorder is not None:
            recorder.close()
        if view is not None:
            view.close()
        return 2
    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        log.info("signal %d: shutting down", signum)
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        service = FusionService(fuser, session, settings, args.state, out, recorder, roster, view, site=site,
                                region=args.region)
        how = f"mTLS as {zs.identity.name}, access control for the roster" if zs.identity else "plain TCP, INSECURE"
        where = "" if site is None else f", region {args.region} of site {site.name}"
        print(f"triscan-fusion: listening on {', '.join(listen_endpoints(zs))} (fleet {settings.fleet}{where}; {how})",
              flush=True)
        try:
            while not stop.wait(0.2):
                pass
        finally:
            service.close()
    finally:
        if view is not None:
            view.close()
        session.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    failed = [service.checkpoint_error] if service.checkpoint_error else []
    if out:
        failed += shutdown_export(fuser, Path(out), args.state)
    for what in failed:
        print(f"triscan-fusion: {what}", file=sys.stderr, flush=True)
    return 1 if failed else 0


def listen_endpoints(zs: Any) -> tuple[str, ...]:
    """Where the router listens: the flags' endpoints, else its Zenoh config file's."""
    from triscan.protocol.session import configured_endpoints

    return configured_endpoints(zs, "listen")


def shutdown_export(fuser: Fuser, out: Path, fallback: Path | None) -> list[str]:
    """Export into ``out``, else into ``fallback`` (the state folder); returns what failed (empty: nothing).

    A full or read-only disk must not cost the map: the files go wherever they can, and the
    messages say where they could not.
    """
    if fuser.alignment_stale():
        fuser.realign()
    failed = []
    for target in dict.fromkeys(t for t in (out, fallback) if t is not None):  # each once, in order
        try:
            paths = fuser.export(target)
        except OSError as exc:
            failed.append(f"export to {target} failed: {exc.strerror or exc}")
            log.error("%s", failed[-1])
            continue
        print(f"triscan-fusion: exported {', '.join(str(p) for p in paths.values())}", flush=True)
        return failed
    failed.append("nothing was exported: the map is lost unless a checkpoint holds it")
    return failed


def export_cmd(argv: list[str]) -> int:
    """``triscan-fusion export --out DIR``: ask the running service for its export (over Zenoh) and
    write the files into DIR here, or, with ``--state DIR``, export a checkpoint without any service."""
    from triscan.protocol.session import add_zenoh_args, file_sets, open_session, settings_from_args

    p = argparse.ArgumentParser(
        prog="triscan-fusion export",
        description="Export fused.ply, obstacles.json, topview.png and the occupancy grid into DIR: from the "
                    "running service (its files, written here), or from a checkpoint with --state. --mcap and "
                    "--rosbag write the map for Foxglove and ROS 2: the running service's now, or a checkpoint's "
                    "(--state), as one summary; or the whole run of a recording (--recording).")
    _common(p, zenoh_flags=True)
    p.add_argument("--state", type=Path, default=None, metavar="DIR", help="export this checkpoint instead")
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="write the files here (required "
                   "unless --mcap or --rosbag is given)")
    p.add_argument("--color-by", choices=["robot", "obstacle"], default="robot")
    p.add_argument("--timeout-s", type=float, default=120.0, help="wait this long for the service (default 120 s)")
    p.add_argument("--recording", type=Path, default=None, metavar="FILE.mcap",
                   help="replay this recording (triscan-fusion --record) for --mcap/--rosbag (and --out)")
    p.add_argument("--mcap", type=Path, default=None, metavar="FILE",
                   help="write the run as MCAP: the triscan messages and Foxglove channels (docs/recordings.md)")
    p.add_argument("--rosbag", type=Path, default=None, metavar="DIR",
                   help="write the run as a ROS 2 bag (MCAP storage) into DIR, which must not exist")
    p.add_argument("--site", type=Path, default=None, metavar="site.toml",
                   help="wait for every region of this site to answer (without it: whichever regions a first answer "
                   "names); each region's files go to DIR/<region>/, the merged obstacles.json to DIR")
    add_zenoh_args(p, default_mode="client", roles=("base", "operator"))
    examples(p, "triscan-fusion export --out map/ --keys keys/operator --connect tls/192.168.1.10:7447",
             "triscan-fusion export --rosbag bag/ --mcap map.mcap --keys keys/operator --connect tls/192.168.1.10:7447",
             "triscan-fusion export --state /var/lib/triscan/state --out map/")
    args = p.parse_args(argv)
    _logging(args)
    if args.out is None and args.mcap is None and args.rosbag is None:
        p.error("expected --out DIR, --mcap FILE or --rosbag DIR")
    if args.recording is not None and args.state is not None:
        p.error("--recording and --state are two sources: give one")
    if args.recording is not None or (args.state is not None and (args.mcap or args.rosbag)):
        return _export_run_cmd(args)
    try:
        zs = None if args.state is not None else settings_from_args(args)  # a checkpoint needs no keys
        settings = settings_from(args)
        if zs is None:
            paths = {k: str(v) for k, v in Fuser.restore(args.state, settings).export(args.out, args.color_by).items()}
        else:
            if not zs.connect and not file_sets(zs.config_path, "connect/endpoints"):
                from dataclasses import replace

                zs = replace(zs, connect=("tcp/127.0.0.1:7447",))
            from triscan.fusion.bundle import unpack

            if args.rosbag is not None and args.rosbag.exists():
                raise FileExistsError(f"rosbag folder {args.rosbag} exists (a new bag only): remove it or choose "
                                      "another")
            viewers = ",".join(k for k, v in (("mcap", args.mcap), ("rosbag", args.rosbag)) if v is not None)
            params = f"color_by={args.color_by}" + (f";viewers={viewers}" if viewers else "")
            expect: tuple[str, ...] = ()
            if args.site is not None:
                from triscan.protocol.site import load_site

                expect = load_site(args.site).names
            from triscan.fusion.gather import gather_exports

            with open_session(zs) as session:  # one query every service of the fleet answers
                answers = gather_exports(session, settings.fleet, params, args.timeout_s, expect)
            if not answers:
                where = ", ".join(zs.connect) or "the --config file's endpoints"
                raise ValueError(f"no fusion service of fleet {settings.fleet!r} answered on {where} "
                                 f"within {args.timeout_s:g} s")
            if len(answers) == 1 and answers[0][0].endswith("/fusion/export"):  # the whole fleet's service
                with tempfile.TemporaryDirectory(prefix="triscan-export-") as tmp:
                    got = unpack(answers[0][1], Path(args.out) if args.out is not None else Path(tmp))
                    paths = place_viewer_files(got, args.mcap, args.rosbag)
                    if args.out is None:  # only the viewers' files were asked for
                        paths = {k: v for k, v in paths.items() if k in ("mcap", "rosbag")}
            else:
                paths = _site_export(answers, settings.fleet, args, expect)
    except (ValueError, TriscanError, OSError) as exc:
        print(f"triscan-fusion export: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # zenoh errors (no router) are not TriscanErrors
        print(f"triscan-fusion export: {exc}", file=sys.stderr)
        return 2
    for kind, path in paths.items():
        print(f"{kind}: {path}")
    return 0


def _site_export(answers: list[tuple[str, bytes]], fleet: str, args: argparse.Namespace,
                 expect: tuple[str, ...]) -> dict[str, str]:
    """Several services answered: each one's files into ``--out/<region>/``, the merged obstacles.json
    into ``--out`` (:mod:`~triscan.fusion.gather`); ValueError when a region of the site did not answer."""
    from triscan.fusion.bundle import unpack
    from triscan.fusion.gather import RegionPart, missing_regions, write_site_export

    if args.out is None or args.mcap is not None or args.rosbag is not None:
        raise ValueError("a site's export writes each region's files and the merged obstacles.json into --out DIR; "
                         "--mcap and --rosbag take one service's map (ask it with its own --connect)")
    parts = []
    for key, data in answers:
        if key.endswith("/fusion/export"):  # a service for the whole fleet beside regional ones: kept apart
            unpack(data, Path(args.out) / "fleet")
            log.warning("a service for the whole fleet answered beside the regions' (its acknowledgements cover "
                        "every region): its files are in %s, not merged", Path(args.out) / "fleet")
            continue
        region = keys.check_name(key.rsplit("/", 1)[-1], "region")
        parts.append(RegionPart.from_files(unpack(data, Path(args.out) / region)))
    missing = sorted(set(missing_regions(parts)) | (set(expect) - {p.name for p in parts}))
    if missing:
        raise ValueError(f"no answer from region(s) {', '.join(missing)} within {args.timeout_s:g} s (their "
                         f"services down, or their routers not meshed with this one); the others are in {args.out}")
    paths = {k: str(v) for k, v in write_site_export(parts, fleet, Path(args.out)).items()}
    for part in parts:
        paths.update({f"{part.name or 'fleet'}/{kind}": str(path) for kind, path in (part.files or {}).items()})
    return paths


#: kind prefix of a rosbag2's files in an export archive (``rosbag/metadata.yaml``, ...)
ROSBAG_KIND = "rosbag/"


def place_viewer_files(got: dict[str, Path], mcap: Path | None, rosbag: Path | None) -> dict[str, str]:
    """Move an export's viewer files where the user asked: the run MCAP to ``mcap``, the bag's files
    into the new folder ``rosbag``; kind → path of everything (the bag as one ``rosbag`` entry)."""
    import shutil

    out: dict[str, str] = {}
    bag_files = {k[len(ROSBAG_KIND):]: v for k, v in got.items() if k.startswith(ROSBAG_KIND)}
    for kind, path in got.items():
        if kind == "mcap" and mcap is not None:
            Path(mcap).parent.mkdir(parents=True, exist_ok=True)
            out[kind] = str(shutil.move(path, mcap))
        elif not kind.startswith(ROSBAG_KIND) and kind != "mcap":
            out[kind] = str(path)
    if rosbag is not None and bag_files:
        Path(rosbag).mkdir(parents=True)
        for name, path in bag_files.items():
            shutil.move(path, Path(rosbag) / name)
        out["rosbag"] = str(rosbag)
    return out


def _export_run_cmd(args: argparse.Namespace) -> int:
    """``export --recording FILE`` or ``export --state DIR --mcap/--rosbag``: the run for the viewers."""
    from triscan.fusion.runexport import export_run, export_state

    try:
        settings = settings_from(args)
        paths: dict[str, str] = {}
        if args.recording is not None:
            stats = export_run(args.recording, settings, mcap=args.mcap, rosbag=args.rosbag)
            if args.out is not None:
                fuser, engine, _ = replay(args.recording, settings)
                engine.close()
                paths.update({k: str(v) for k, v in fuser.export(args.out, args.color_by).items()})
        else:
            fuser = Fuser.restore(args.state, settings)
            stats = export_state(fuser, mcap=args.mcap, rosbag=args.rosbag)
            if args.out is not None:
                paths.update({k: str(v) for k, v in fuser.export(args.out, args.color_by).items()})
    except (ValueError, TriscanError, OSError) as exc:
        print(f"triscan-fusion export: {exc}", file=sys.stderr)
        return 2
    for kind in ("mcap", "rosbag"):
        if stats.get(kind):
            paths[kind] = stats[kind]
    for kind, path in paths.items():
        print(f"{kind}: {path}")
    print(f"{stats['messages']} messages, {stats['profiles']} profiles, {stats['summaries']} summaries"
          + (f", {stats['undecodable']} undecodable (kept in the MCAP only)" if stats["undecodable"] else ""))
    return 0


def replay(path: Path, settings: FusionSettings, *, strict: bool = False) -> tuple[Fuser, FusionEngine, int]:
    """Run a recording through a fresh Fuser, in order, then align; returns (fuser, engine, messages).

    The engine is left open (its counters are read afterwards); close it.
    """
    from triscan.fusion.recording import RecordingError, iter_recording

    fuser = Fuser(settings)
    engine = FusionEngine(fuser, align_in_background=False)
    n = 0
    try:
        for key, _t_ns, payload in iter_recording(path, strict=True):
            engine.submit(key, payload)
            n += 1
    except RecordingError as exc:
        if strict or n == 0:  # nothing to replay: not a recording, or damaged from its start
            engine.close()
            raise
        log.warning("%s; replaying the %d messages before the damage", exc, n)
    engine.wait_idle(600.0)
    engine.align_now()
    return fuser, engine, n


def replay_cmd(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="triscan-fusion replay", description="Fuse a recorded Profile stream.")
    _common(p)
    p.add_argument("file", type=Path, help="a recording made with triscan-fusion --record")
    p.add_argument("--out", type=Path, metavar="DIR", help="export the result here")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    examples(p, "triscan-fusion replay triscan-out/profiles.mcap --out replayed/")
    args = p.parse_args(argv)
    _logging(args)
    try:
        t0 = time.perf_counter()
        fuser, engine, n = replay(args.file, settings_from(args))
        obstacles = engine.update_summary()
        engine.close()
        rejected = engine.rejected()
        dt = time.perf_counter() - t0
        if args.out:
            fuser.export(args.out)
    except (ValueError, TriscanError, OSError) as exc:
        print(f"triscan-fusion replay: {exc}", file=sys.stderr)
        return 2
    summary = {"messages": n, "profiles": fuser.counters.profiles, "points": fuser.counters.points,
               "duplicates": fuser.counters.duplicates, "rejected": rejected,
               "obstacles": [o.to_json() for o in obstacles], "seconds": round(dt, 3)}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"replayed {n} messages ({summary['profiles']} profiles, {summary['points']} points) in {dt:.2f} s; "
              f"{len(obstacles)} obstacles")
        print(format_obstacles(obstacles))
    return 0


def format_obstacles(obstacles: Iterable[Obstacle | dict[str, Any]]) -> str:
    """The obstacle table people read: sizes marked ``>=``/``<=`` where they are bounds, the verdict."""
    rows = [o.to_json() if isinstance(o, Obstacle) else o for o in obstacles]
    head = f"{'id':>3} {'kind':<9} {'x_m':>7} {'y_m':>7} {'height_mm':>10} {'width_mm':>9} {'length_mm':>10} " \
           f"{'verdict':<10} {'robots':>6}  {'seen by':<12} rule"
    lines = [head, "-" * len(head)]
    for d in rows:
        dims = d.get("dimensions") or {}
        need = "-" if d["robots_needed"] is None else str(d["robots_needed"])
        if d.get("verdict") == "unknown" and d.get("robots_needed_min"):
            need = f">={d['robots_needed_min']}"
        cols = [_dimension_text(d, key, dims) for key in ("height_mm", "width_mm", "length_mm")]
        lines.append(f"{d['id']:>3} {d['kind']:<9} {d['x_m']:>7.3f} {d['y_m']:>7.3f} {cols[0]:>10} "
                     f"{cols[1]:>9} {cols[2]:>10} {d.get('verdict', '?'):<10} {need:>6}  "
                     f"{','.join(d['observed_by']):<12} {d['rule']}")
    return "\n".join(lines)


def _dimension_text(d: dict[str, Any], key: str, dims: dict[str, Any]) -> str:
    name = {"height_mm": "depth" if d["kind"] in ("hole", "trench") else "height", "width_mm": "width",
            "length_mm": "length"}[key]
    known = (dims.get(name) or {}).get("known", "measured")
    mark = {"min": ">=", "max": "<=", "unknown": "?"}.get(known, "")
    return f"{mark}{float(d[key]):.1f}"


def _logging(args: argparse.Namespace) -> None:
    configure_logging(args.log_level, "%(asctime)s fusion %(levelname)s %(name)s: %(message)s")


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``triscan-fusion``."""
    args = list(sys.argv[1:] if argv is None else argv)
    if args and args[0] == "export":
        return export_cmd(args[1:])
    if args and args[0] == "replay":
        return replay_cmd(args[1:])
    if args and args[0] == "serve":
        args = args[1:]
    try:
        return serve(args)
    except CheckpointError as exc:
        print(f"triscan-fusion: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
