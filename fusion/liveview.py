"""The live view: the fused map, the robots and the obstacles in a browser, served by the base station.

``triscan-fusion --view [PORT]`` serves the Rerun web viewer (shipped inside the ``rerun-sdk``
wheel: the page needs no internet) on ``http://127.0.0.1:PORT`` and a Rerun relay on ``PORT + 1``
that the page streams from. Every summary of the service (:class:`~triscan.fusion.service.FusionEngine`'s
summary loop) hands its obstacles to :meth:`LiveView.update`, which only stores them; the view's
own thread, at most every ``period_s``, takes the newest, with the robots' poses, and logs them,
and at most every ``cloud_period_s`` the fused map as the summary left it too
(:meth:`~triscan.fusion.fuser.Fuser.last_fused`: never merged again for the view). Frames that
arrive while it logs replace each other (only the newest is drawn); Profiles are never dropped
or delayed for the view.

What is logged (``map`` frame, REP 103: x forward, z up; metres):

- ``map/cloud/by_robot/<robot>`` (``color_by="robot"``, the default): the fused voxels, coloured
  by the first robot that saw each (:func:`~triscan.fusion.export.palette`, as in ``fused.ply``);
- ``map/cloud/by_height`` (``color_by="height"``): the voxels coloured by height above the floor
  (:func:`~triscan.fusion.export.colors_by_height`, blue low to red high);
- ``map/robots/<robot>``: the robot's pose (a transform) and, under it, ``base_link``: an arrow
  along its x axis labelled with its id;
- ``map/obstacles``: one box per obstacle, coloured by verdict and labelled
  ``#id kind height: verdict, robots needed`` (:func:`obstacle_label`).

The view binds 127.0.0.1 unless told otherwise: it is outside the fleet's access control
(anyone who reaches the port sees the map), so another address is logged as a WARNING.
"""

from __future__ import annotations

import ipaddress
import logging
import threading
import time
import urllib.parse
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from triscan.fusion.export import colors_by_height, palette
from triscan.fusion.floor import FloorPlane
from triscan.fusion.obstacles import obstacle_label
from triscan.protocol import Obstacle

log = logging.getLogger(__name__)

#: the web page's port by default; the relay is on the next one
DEFAULT_VIEW_PORT = 9090
#: what the view is coloured by first (both are logged; the other is one click away)
COLOR_BY = ("robot", "height")
#: box colours by verdict, RGB
VERDICT_RGB: dict[str, tuple[int, int, int]] = {
    "drive": (60, 180, 75),
    "climb": (230, 190, 20),
    "bridge": (245, 130, 48),
    "pass": (70, 150, 220),
    "impassable": (200, 30, 30),
    "unknown": (150, 150, 150),
}
EXTRA_HINT = "the live view needs the 'view' extra: pip install 'triscan[view]' (it brings rerun-sdk)"


class ViewError(RuntimeError):
    """The live view cannot start: its extra is not installed, or a port is taken (the message says which)."""


@dataclass(frozen=True)
class ViewSettings:
    """Where and how the live view is served.

    Attributes
    ----------
    port : int
        TCP port of the web page; 0 picks a free one.
    relay_port : int or None
        TCP port of the Rerun relay the page streams from; ``None``: ``port + 1`` (a free one when
        ``port`` is 0).
    bind : str
        Address both listen on; 127.0.0.1 (this machine only) by default.
    color_by : str
        ``"robot"`` or ``"height"``: how the points are coloured (one is sent: each costs the data
        of the whole cloud).
    period_s : float
        The view logs the poses and the obstacles at most this often, s.
    cloud_period_s : float
        ... and the fused cloud at most this often, s (it is most of the data).
    max_points : int
        At most this many voxels per frame (an even subsample of a larger map).
    memory_limit : str
        What the relay buffers for viewers that connect late (oldest dropped first), e.g. ``"512MiB"``.
    """

    port: int = DEFAULT_VIEW_PORT
    relay_port: int | None = None
    bind: str = "127.0.0.1"
    color_by: str = "robot"
    period_s: float = 0.5
    cloud_period_s: float = 2.0
    max_points: int = 300_000
    memory_limit: str = "512MiB"

    def __post_init__(self) -> None:
        for name in ("port", "relay_port"):
            value = getattr(self, name)
            if value is not None and not 0 <= value <= 65535:
                raise ValueError(f"view {name}: expected 0..65535, got {value}")
        if self.relay_port is None and self.port == 65535:
            raise ValueError("view port: 65535 leaves no port for the relay (PORT + 1); give relay_port")
        if self.color_by not in COLOR_BY:
            raise ValueError(f"view color_by: expected one of {COLOR_BY}, got {self.color_by!r}")
        for name in ("period_s", "cloud_period_s"):
            if not 0.0 < getattr(self, name) <= 60.0:
                raise ValueError(f"view {name}: expected 0 < {name} <= 60, got {getattr(self, name)}")
        if self.max_points < 1:
            raise ValueError(f"view max_points: expected >= 1, got {self.max_points}")
        try:
            ipaddress.ip_address(self.bind)
        except ValueError:
            raise ValueError(f"view bind: expected an IP address such as 127.0.0.1 or 0.0.0.0, got {self.bind!r}")\
                from None


def is_loopback(address: str) -> bool:
    """Whether ``address`` (an IP address) reaches this machine only."""
    return ipaddress.ip_address(address).is_loopback


def url_host(bind: str) -> str:
    """The host part of the URL that reaches a server bound to ``bind`` from this machine: 127.0.0.1
    for every address (0.0.0.0), ``[addr]`` for an IPv6 one."""
    if bind in ("0.0.0.0", "::"):
        return "127.0.0.1"
    return f"[{bind}]" if ipaddress.ip_address(bind).version == 6 else bind


def bind_warning(bind: str, port: int, relay_port: int) -> str | None:
    """What the service warns of when the view listens beyond this machine (None on a loopback address)."""
    if is_loopback(bind):
        return None
    return (f"the live view listens on {bind} (ports {port} and {relay_port}): anyone who can reach them sees the "
            "map; it is outside the fleet's access control")


def page_url(host: str, port: int, relay_port: int) -> str:
    """The URL that opens the view: the web viewer at ``host:port``, streaming from the relay at ``host:relay_port``."""
    relay = f"rerun+http://{host}:{relay_port}/relay"
    return f"http://{host}:{port}/?url={urllib.parse.quote(relay, safe='')}"


# ----------------------------------------------------------------------------- what is drawn (pure)


def floor_z(floor: FloorPlane | None, xy: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Height z (m) of the floor plane under points ``xy`` (N, 2) m; 0 without a floor. Shape (N,)."""
    p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if floor is None or abs(float(floor.normal[2])) < 1e-6:
        return np.zeros(len(p))
    n = floor.normal
    return -(p @ n[:2] + floor.offset_m) / float(n[2])


@dataclass(frozen=True)
class ObstacleBoxes:
    """Obstacles as oriented boxes in ``map``: centres (N, 3) m, half sizes (N, 3) m (x along the
    obstacle's ``heading_deg``, where its width is measured), yaw (N,) rad about z, RGB (N, 3)
    uint8 by verdict, and labels."""

    centers: npt.NDArray[np.float64]
    half_sizes: npt.NDArray[np.float64]
    yaw_rad: npt.NDArray[np.float64]
    colors: npt.NDArray[np.uint8]
    labels: list[str]


def obstacle_boxes(obstacles: Sequence[Obstacle], floor: FloorPlane | None) -> ObstacleBoxes:
    """The boxes that draw ``obstacles`` on the floor: above it for obstacles and steps, below for
    holes and trenches (their ``height_mm`` is a depth); at least 5 mm thick to stay visible."""
    n = len(obstacles)
    xy = np.array([(o.x_m, o.y_m) for o in obstacles], dtype=np.float64).reshape(n, 2)
    z0 = floor_z(floor, xy)
    h = np.array([max(abs(o.height_mm), 5.0) * 1e-3 for o in obstacles]).reshape(n)
    down = np.array([o.kind in ("hole", "trench") for o in obstacles], dtype=bool).reshape(n)
    centers = np.column_stack([xy, z0 + np.where(down, -h / 2, h / 2)])
    half = np.column_stack([[max(o.width_mm, 5.0) * 5e-4 for o in obstacles],
                            [max(o.length_mm, 5.0) * 5e-4 for o in obstacles], h / 2]).reshape(n, 3)
    yaw = np.radians([o.heading_deg for o in obstacles]).reshape(n)
    colors = np.array([VERDICT_RGB.get(o.verdict, VERDICT_RGB["unknown"]) for o in obstacles],
                      dtype=np.uint8).reshape(n, 3)
    return ObstacleBoxes(centers, half, yaw, colors, [obstacle_label(o) for o in obstacles])


def subsample(n: int, max_points: int) -> npt.NDArray[np.intp] | slice:
    """Indices of an even subsample of ``n`` points to at most ``max_points`` (all of them: a full slice)."""
    if n <= max_points:
        return slice(None)
    return np.linspace(0, n - 1, max_points).astype(np.intp)


def heights_above_floor(points: npt.NDArray[np.float64], floor: FloorPlane | None) -> npt.NDArray[np.float64]:
    """Height (m) of ``points`` (M, 3) above the floor plane (their z without one), shape (M,)."""
    return floor.height_m(points) if floor is not None and len(points) else points[:, 2].copy()


def height_colors(heights_m: npt.NDArray[np.float64]) -> npt.NDArray[np.uint8]:
    """RGB (M, 3) by height, blue low to red high over the 1st..99th percentile of ``heights_m`` (m)."""
    if not len(heights_m):
        return np.zeros((0, 3), np.uint8)
    lo, hi = np.percentile(heights_m, [1.0, 99.0])
    return colors_by_height(heights_m, float(lo), float(max(hi, lo + 1e-3)))


@dataclass
class Frame:
    """One picture of the map: what :meth:`LiveView.update` got and what the view thread adds."""

    obstacles: list[Obstacle]
    seq: int
    arrived: float


# ----------------------------------------------------------------------------- the view


class LiveView:
    """The Rerun relay, the web viewer and the thread that logs the map to them.

    Parameters
    ----------
    fuser : Fuser
        The map it shows (read only: the last merge, the poses, the floor).
    settings : ViewSettings
        Ports, address, colouring, rate.
    application_id : str
        The recording's name in the viewer.
    """

    def __init__(self, fuser: Any, settings: ViewSettings | None = None, application_id: str = "triscan") -> None:
        self.fuser = fuser
        self.settings = settings or ViewSettings()
        self.application_id = application_id
        self.url = ""
        self.relay_url = ""
        #: frames drawn, and frames replaced by a newer one before they were drawn
        self.frames_logged = 0
        self.frames_dropped = 0
        self.errors = 0
        #: time the view's thread spent drawing, s: wall clock and its own CPU (the Rerun SDK's threads apart)
        self.draw_seconds = 0.0
        self.draw_cpu_seconds = 0.0
        self._rec: Any = None
        self._rr: Any = None
        self._pending: Frame | None = None
        self._last: Frame | None = None  # the frame drawn last
        self._seq = 0
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = time.monotonic()
        self._robots_drawn: set[str] = set()
        self._cloud_sent: Any = None  # the merge last drawn (the fuser's own tuple: new after each merge)
        self._cloud_at = -float("inf")

    # -- start and stop

    def start(self) -> LiveView:
        """Serve the relay and the page and start the view thread; returns self.

        Raises
        ------
        ViewError
            Without the ``view`` extra (rerun-sdk), or when a port is taken.
        """
        try:
            import rerun as rr
            import rerun.blueprint as rrb
        except ImportError as exc:
            raise ViewError(f"{EXTRA_HINT} ({exc})") from None
        from triscan.protocol.session import free_tcp_port

        s = self.settings
        port = s.port or free_tcp_port(s.bind)
        relay_port = s.relay_port if s.relay_port else (port + 1 if s.port else free_tcp_port(s.bind))
        self._rr = rr
        rec = rr.RecordingStream(self.application_id, recording_id=uuid.uuid4())
        loopback = is_loopback(s.bind)
        try:
            # the page and the relay are on two ports: a page opened from another machine comes from
            # another origin, which the relay must allow (localhost is allowed by default)
            relay = rec.serve_relay(bind_ip=s.bind, grpc_port=relay_port, default_blueprint=self._blueprint(rrb),
                                    server_memory_limit=s.memory_limit,
                                    cors_allow_origin=None if loopback else [f"http://*:{port}"])
        except (RuntimeError, ValueError) as exc:
            raise ViewError(f"live view: cannot serve the relay on {s.bind}:{relay_port}: {exc}") from None
        try:
            rr.serve_web_viewer(bind_ip=s.bind, web_port=port, open_browser=False, connect_to=relay)
        except (RuntimeError, ValueError) as exc:
            rec.disconnect()
            raise ViewError(f"live view: cannot serve the page on {s.bind}:{port}: {exc}") from None
        host = url_host(s.bind)
        self.url = page_url(host, port, relay_port)
        self.relay_url = f"rerun+http://{host}:{relay_port}/relay"
        warning = bind_warning(s.bind, port, relay_port)
        if warning:
            log.warning("%s", warning)
        rec.log("map", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._rec = rec
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._loop, name="fusion-view", daemon=True)
        self._thread.start()
        log.info("live view: %s", self.url)
        return self

    def _blueprint(self, rrb: Any) -> Any:
        view = rrb.Spatial3DView(origin="/", name="triscan map")
        return rrb.Blueprint(view, rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                             rrb.TimePanel(state="collapsed", timeline="scan_time"))

    def close(self) -> None:
        """Stop the view thread and the relay (the page's server lives as long as the process)."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=30)
        if self._rec is not None:
            try:
                self._rec.flush(timeout_sec=5.0)
                self._rec.disconnect()
            except Exception as exc:  # a relay already gone
                log.debug("view: %s", exc)
            self._rec = None

    # -- frames

    def update(self, obstacles: Sequence[Obstacle]) -> None:
        """A new summary: draw it with the map as it is now (returns at once; a frame not yet drawn is replaced)."""
        with self._cond:
            self._seq += 1
            if self._pending is not None:
                self.frames_dropped += 1
            self._pending = Frame(list(obstacles), self._seq, time.monotonic())
            self._cond.notify()

    def _loop(self) -> None:
        last = 0.0
        while not self._stop.is_set():
            # at most one frame per period: wait out the period, then take the newest frame
            self._stop.wait(max(0.0, self.settings.period_s - (time.monotonic() - last)))
            with self._cond:
                # a new summary, or a cloud newer than the one drawn (the map settled meanwhile: no
                # summary will come to draw it)
                while self._pending is None and not self._stop.is_set() and not self._cloud_due():
                    self._cond.wait(min(1.0, self.settings.cloud_period_s))
                frame, self._pending = self._pending, None
                if frame is None and self._last is not None and not self._stop.is_set():
                    frame = Frame(self._last.obstacles, self._last.seq, time.monotonic())
                if frame is not None:
                    self._last = frame
            if frame is None:
                continue
            last = time.monotonic()
            try:
                t0, c0 = time.perf_counter(), time.thread_time()
                self._draw(frame)
                self.draw_seconds += time.perf_counter() - t0
                self.draw_cpu_seconds += time.thread_time() - c0
                self.frames_logged += 1
            except Exception:
                self.errors += 1
                if self.errors <= 10 or self.errors % 1000 == 0:
                    log.exception("live view: frame %d not drawn (%d so far)", frame.seq, self.errors)

    def _cloud_due(self) -> bool:
        """Whether a merge newer than the cloud drawn waits, and the cloud period is over."""
        merged = self.fuser.last_fused()
        return (merged is not None and merged is not self._cloud_sent
                and time.monotonic() - self._cloud_at >= self.settings.cloud_period_s)

    def _draw(self, frame: Frame) -> None:
        rr, rec, s = self._rr, self._rec, self.settings
        if rec is None:
            return
        rec.set_time("scan_time", duration=time.monotonic() - self._t0)
        rec.set_time("frame", sequence=self.frames_logged + 1)
        floor = self.fuser.floor()
        robot_ids = self.fuser.robot_ids
        merged = self.fuser.last_fused()
        now = time.monotonic()
        if merged is not None and merged is not self._cloud_sent and now - self._cloud_at >= s.cloud_period_s:
            self._cloud_sent, self._cloud_at = merged, now
            self._draw_cloud(merged, robot_ids, floor)
        poses, ids = self.fuser.robot_poses()  # cheap: one matrix product per robot
        z = floor_z(floor, poses[:, :2]) if len(poses) else np.zeros(0)
        colours = palette(len(robot_ids))
        for (x, y, yaw), zi, rid in zip(poses, z, ids, strict=True):
            index = robot_ids.index(rid) if rid in robot_ids else 0
            rec.log(f"map/robots/{rid}", rr.Transform3D(translation=(float(x), float(y), float(zi)),
                                                        rotation=rr.RotationAxisAngle(axis=(0, 0, 1),
                                                                                      radians=float(yaw))))
            if rid not in self._robots_drawn:  # fixed in the robot's frame: logged once
                rec.log(f"map/robots/{rid}/base_link",
                        rr.Arrows3D(vectors=[(0.08, 0.0, 0.0)], origins=[(0.0, 0.0, 0.01)], radii=0.006,
                                    colors=colours[index], labels=[rid], show_labels=True), static=True)
                self._robots_drawn.add(rid)
        boxes = obstacle_boxes(frame.obstacles, floor)
        rec.log("map/obstacles", rr.Boxes3D(
            centers=boxes.centers, half_sizes=boxes.half_sizes, labels=boxes.labels, radii=0.0015,
            colors=np.column_stack([boxes.colors, np.full(len(boxes.colors), 110, np.uint8)]),
            rotation_axis_angles=[rr.RotationAxisAngle(axis=(0, 0, 1), radians=float(a)) for a in boxes.yaw_rad],
            show_labels=True, fill_mode="Solid"))

    def _draw_cloud(self, merged: tuple[Any, Any, Any], robot_ids: list[str], floor: FloorPlane | None) -> None:
        """The fused voxels: per robot in its colour, or all by height (:attr:`ViewSettings.color_by`)."""
        rr, rec, s = self._rr, self._rec, self.settings
        centroids, _counts, robots = merged
        pick = subsample(len(centroids), s.max_points)
        pts = np.ascontiguousarray(centroids[pick], dtype=np.float32)
        radius = 0.6 * self.fuser.settings.voxel_m
        if s.color_by == "height":
            colours = height_colors(heights_above_floor(pts.astype(np.float64), floor))
            rec.log("map/cloud/by_height", rr.Points3D(pts, colors=colours, radii=radius, point_shading="flat"))
            return
        first = robots.first()[pick]
        order = np.argsort(first, kind="stable")  # one pass: each robot's points are a slice
        bounds = np.searchsorted(first[order], np.arange(len(robot_ids) + 1))
        palette_rgb = palette(len(robot_ids))
        for i, rid in enumerate(robot_ids):
            mine = pts[order[bounds[i]:bounds[i + 1]]]
            rec.log(f"map/cloud/by_robot/{rid}", rr.Points3D(mine, colors=palette_rgb[i], radii=radius,
                                                             point_shading="flat"))

