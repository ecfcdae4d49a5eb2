"""The live view in a browser, as a person opens it (issue 17).

``triscan-fusion --view`` runs as its own process on 127.0.0.1; two robots publish their sweeps of
boxes on a floor over real Zenoh; headless Chromium (Debian's ``chromium``) loads the page the
service prints, with the internet unreachable, and its screenshot must show each robot's points
in that robot's colour. The labels are read back through the viewer's own data path: the Rerun
CLI streams from the same relay the page streams from into an ``.rrd`` file, read with
``rerun.chunk``; the obstacle labels there must be the verdicts and robots needed of the summary
the service published on Zenoh, and the robots' labels and poses those of the two robots.
Without the ``view`` extra, ``--view`` is a clear error and the service without it never imports it.
"""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from system_tools import REQUIRED, needs_program
from waiting import wait_until

from triscan.fusion.floor import FloorPlane
from triscan.fusion.liveview import (
    EXTRA_HINT,
    VERDICT_RGB,
    ViewSettings,
    bind_warning,
    floor_z,
    is_loopback,
    obstacle_boxes,
    page_url,
    subsample,
    url_host,
)
from triscan.fusion.obstacles import obstacle_label
from triscan.protocol import FusionStatus, Obstacle, ObstacleSummary, decode, encode, keys
from triscan.protocol.session import (
    client_config,
    data_publisher,
    local_endpoint,
    open_session,
    wait_for_subscribers,
)
from triscan.tools.bench_fusion import Box, ScanSettings, SyntheticRobot, SyntheticScene, sweep

FLEET = "lv"
SCENE = SyntheticScene((Box(0.35, 0.05, 0.08, 0.12, 0.08, 0.3), Box(0.45, -0.15, 0.10, 0.06, 0.12, -0.5)))
ROBOTS = (SyntheticRobot("r1", 0.0, 0.0, 0.0, boot_id=1), SyntheticRobot("r2", 0.03, 0.10, -0.2, boot_id=2))


def _have_rerun() -> bool:
    try:
        import rerun  # noqa: F401
    except ImportError:
        return False
    return True


HAVE_RERUN = _have_rerun()
needs_view_extra = (pytest.mark.missing_system_program("rerun-sdk (the 'view' extra) is not installed")
                    if REQUIRED and not HAVE_RERUN else
                    pytest.mark.skipif(not HAVE_RERUN, reason="the 'view' extra is not installed: "
                                       "pip install 'triscan[view]'"))


# ----------------------------------------------------------------------------- what is drawn


def _obstacle(**kw: Any) -> Obstacle:
    base: dict[str, Any] = dict(id=3, kind="obstacle", x_m=0.5, y_m=-0.2, height_mm=60.0, width_mm=80.0,
                                length_mm=120.0, robots_needed=2, feasible=True, rule="r", verdict="climb")
    return Obstacle(**{**base, **kw})


def test_labels_say_verdict_and_robots_needed() -> None:
    assert obstacle_label(_obstacle()) == "#3 obstacle 60 mm: climb, 2 robots"
    assert obstacle_label(_obstacle(robots_needed=1, kind="gateway", verdict="pass")) == \
        "#3 gateway 60 mm: pass, 1 robot"
    unknown = _obstacle(robots_needed=None, feasible=None, verdict="unknown", robots_needed_min=3)
    assert obstacle_label(unknown) == "#3 obstacle 60 mm: unknown, >=3 robots"
    assert obstacle_label(_obstacle(robots_needed=None, feasible=False, verdict="impassable")).endswith(
        "impassable, -")


def test_boxes_stand_on_the_floor_and_trenches_go_below_it() -> None:
    tilted = FloorPlane(np.array([0.0, 0.0, 1.0]), -0.01, np.zeros(0, bool), 0.0)  # the floor at z = 0.01 m
    obs = [_obstacle(), _obstacle(id=4, kind="trench", height_mm=30.0, heading_deg=90.0, verdict="bridge",
                                  robots_needed=4, bridge_robots=4)]
    b = obstacle_boxes(obs, tilted)
    assert b.centers[0] == pytest.approx([0.5, -0.2, 0.01 + 0.03])
    assert b.half_sizes[0] == pytest.approx([0.04, 0.06, 0.03])
    assert b.centers[1][2] == pytest.approx(0.01 - 0.015)
    assert b.yaw_rad[1] == pytest.approx(math.pi / 2)
    assert [tuple(c) for c in b.colors] == [VERDICT_RGB["climb"], VERDICT_RGB["bridge"]]
    assert obstacle_boxes([], None).centers.shape == (0, 3)
    sloped = FloorPlane(np.array([0.0, 0.6, 0.8]), 0.0, np.zeros(0, bool), 0.0)
    assert floor_z(sloped, [[0.0, 1.0]]) == pytest.approx([-0.75])


def test_settings_are_checked_and_the_url_names_the_relay() -> None:
    for bad, where in ((dict(port=70000), "port"), (dict(bind="localhost:1"), "bind"),
                       (dict(color_by="speed"), "color_by"), (dict(period_s=0), "period_s"),
                       (dict(port=65535), "relay")):
        with pytest.raises(ValueError, match=where):
            ViewSettings(**bad)
    assert is_loopback("127.0.0.1") and is_loopback("::1") and not is_loopback("0.0.0.0")
    assert bind_warning("127.0.0.1", 9090, 9091) is None
    assert [url_host(a) for a in ("127.0.0.1", "0.0.0.0", "::", "::1", "192.168.1.5")] == \
        ["127.0.0.1", "127.0.0.1", "127.0.0.1", "[::1]", "192.168.1.5"]
    said = bind_warning("0.0.0.0", 9090, 9091)
    assert said is not None and "0.0.0.0" in said and "9091" in said and "access control" in said
    assert page_url("127.0.0.1", 9090, 9091) == "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9091%2Frelay"
    assert subsample(10, 20) == slice(None)
    idx = subsample(1000, 10)
    assert isinstance(idx, np.ndarray) and len(idx) == 10 and idx[0] == 0 and idx[-1] == 999


# ----------------------------------------------------------------------------- without the extra


def _run_service(code: str, args: list[str], tmp_path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=120,
                          cwd=tmp_path)


def test_view_without_the_extra_is_a_clear_error(tmp_path: Path) -> None:
    # rerun made unimportable, as on a base station installed without triscan[view]
    code = ("import sys; sys.modules['rerun'] = None\n"
            "from triscan.fusion.service import main\nsys.exit(main(sys.argv[1:]))")
    proc = _run_service(code, ["--listen", local_endpoint(), "--no-multicast", "--insecure", "--view", "0"], tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert EXTRA_HINT in proc.stderr


def test_view_flags_without_view_are_refused(capsys: pytest.CaptureFixture[str]) -> None:
    from triscan.fusion.service import main

    with pytest.raises(SystemExit) as exc:
        main(["--listen", local_endpoint(), "--no-multicast", "--insecure", "--view-bind", "0.0.0.0"])
    assert exc.value.code == 2 and "need --view" in capsys.readouterr().err


def test_the_service_without_view_does_not_import_the_viewer(tmp_path: Path) -> None:
    code = ("import sys\nfrom triscan.fusion.service import build_parser, FusionService\n"
            "from triscan.fusion.liveview import LiveView\nbuild_parser().parse_args(['--view'])\n"
            "assert 'rerun' not in sys.modules, 'rerun imported'\nprint('ok')")
    proc = _run_service(code, [], tmp_path)
    assert proc.returncode == 0 and "ok" in proc.stdout, proc.stderr


@needs_view_extra
def test_a_taken_port_is_a_clear_error(tmp_path: Path) -> None:
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = _run_service("import sys\nfrom triscan.fusion.service import main\nsys.exit(main(sys.argv[1:]))",
                            ["--listen", local_endpoint(), "--no-multicast", "--insecure", "--view", "0",
                             "--view-relay-port", str(port)], tmp_path)
    assert proc.returncode == 2
    assert f"cannot serve the relay on 127.0.0.1:{port}" in proc.stderr


# ----------------------------------------------------------------------------- in a browser


class Service:
    """``python -m triscan.fusion.service --view 0`` and what it prints."""

    def __init__(self, tmp: Path, endpoint: str) -> None:
        self.log = tmp / "fusion.log"
        self._fh = self.log.open("wb")
        self.proc = subprocess.Popen([sys.executable, "-m", "triscan.fusion.service", "--listen", endpoint,
                                      "--no-multicast", "--insecure", "--fleet", FLEET, "--view", "0"],
                                     stdout=self._fh, stderr=subprocess.STDOUT, env=dict(os.environ,
                                                                                         PYTHONUNBUFFERED="1"))

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def urls(self) -> tuple[str, str]:
        assert wait_until(lambda: "listening on" in self.text() or self.proc.poll() is not None, 60), self.text()
        m = re.search(r"live view on (\S+) \(data relay (\S+)\)", self.text())
        assert m, self.text()
        return m.group(1), m.group(2)

    def stop(self) -> int:
        self.proc.send_signal(signal.SIGTERM)
        rc = self.proc.wait(60)
        self._fh.close()
        return rc


def _publish(session: Any, summaries: list[ObstacleSummary], statuses: list[FusionStatus]) -> int:
    """Both robots' sweeps over Zenoh from ``session``; returns the Profiles sent. Collects the
    service's summaries and status."""
    rng = np.random.default_rng(17)
    sweeps = [sweep(SCENE, r, rng, ScanSettings(profiles=30, points=400)) for r in ROBOTS]
    lock = threading.Lock()

    def into(box: list[Any]) -> Any:
        def cb(sample: Any) -> None:
            with lock:
                box.append(decode(sample.payload.to_bytes()))
        return cb

    session.declare_subscriber(keys.fusion_key(FLEET, "obstacles"), into(summaries))
    session.declare_subscriber(keys.fusion_key(FLEET, "status"), into(statuses))
    for sw in sweeps:
        rid = sw.robot.robot_id
        pub = data_publisher(session, keys.profile_key(FLEET, rid))
        assert wait_for_subscribers(pub, 20.0)
        for p in sw.profiles:
            pub.put(encode(p))
        done = data_publisher(session, keys.sweep_key(FLEET, rid))
        assert wait_for_subscribers(done, 20.0)
        assert sw.done is not None
        done.put(encode(sw.done))
    return sum(len(sw.profiles) for sw in sweeps)


def _rerun_cli() -> Path:
    import rerun_cli

    return Path(rerun_cli.__file__).parent / "rerun"


def _download(relay_url: str, out_dir: Path, seconds: float) -> Path:
    """What the relay streams to a viewer, for ``seconds``, saved by the Rerun CLI as an .rrd file."""
    out_dir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, XDG_CONFIG_HOME=str(out_dir / "config"), XDG_DATA_HOME=str(out_dir / "data"),
               XDG_CACHE_HOME=str(out_dir / "cache"), HOME=str(out_dir), RERUN_ANALYTICS="false")
    with (out_dir / "rerun.log").open("wb") as fh:
        proc = subprocess.Popen([str(_rerun_cli()), "download", relay_url, "-o", str(out_dir)], stdout=fh,
                                stderr=subprocess.STDOUT, env=env, cwd=out_dir)
        try:
            proc.wait(seconds)  # the stream has no end: it runs until stopped
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    files = sorted(out_dir.glob("*.rrd"))
    assert files, (out_dir / "rerun.log").read_text(errors="replace")
    return files[0]


def _latest_rows(rrd: Path) -> dict[str, dict[str, Any]]:
    """The newest row of every entity in ``rrd`` (by the view's ``frame`` sequence), as {column: value}."""
    import warnings

    import pyarrow as pa
    from rerun.chunk import RrdReader

    latest: dict[str, tuple[int, dict[str, Any]]] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a stream cut off by the stop has no footer: read it whole
        reader = RrdReader(rrd)
        for chunk in reader.stream():
            batch = chunk.to_record_batch()
            table = {f.name: batch.column(i).to_pylist() for i, f in enumerate(batch.schema)
                     if not pa.types.is_temporal(f.type) and f.name != "rerun.controls.RowId"}
            n = chunk.num_rows
            for i in range(n):
                seq = table["frame"][i] if "frame" in table else -1
                seq = -1 if seq is None else int(seq)
                prev = latest.get(chunk.entity_path)
                if prev is None or seq >= prev[0]:
                    merged = dict(prev[1]) if prev is not None else {}
                    merged.update({k: v[i] for k, v in table.items() if v[i] is not None})
                    latest[chunk.entity_path] = (seq, merged)
    return {k: v[1] for k, v in latest.items()}


def _colour_pixels(png: bytes, rgb: tuple[int, int, int], tol: int = 10) -> int:
    """Pixels of ``png`` within ``tol`` of ``rgb`` in every channel, below the viewer's top bar."""
    import cv2

    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1].astype(np.int16)
    body = img[40:]  # the top bar's own colours (the software-rasteriser warning) are not the map's
    return int((np.abs(body - np.array(rgb, np.int16)).max(axis=2) <= tol).sum())


#: what the viewer's page fetches from the internet when it can (its welcome page's examples, a
#: web font); the test blocks both and the view works without them
OPTIONAL_REMOTE = ("https://app.rerun.io/", "https://fonts.googleapis.com/")


@pytest.mark.slow
@needs_view_extra
@needs_program("chromium", "chromium")
def test_chromium_shows_each_robots_points_and_the_viewer_holds_the_labels(tmp_path: Path) -> None:
    from browser import Chromium

    endpoint = local_endpoint()
    service = Service(tmp_path, endpoint)
    summaries: list[ObstacleSummary] = []
    statuses: list[FusionStatus] = []
    session = None
    try:
        url, relay = service.urls()
        assert url.startswith("http://127.0.0.1:") and relay.startswith("rerun+http://127.0.0.1:")
        session = open_session(client_config([endpoint], multicast=False))
        n = _publish(session, summaries, statuses)
        assert wait_until(lambda: statuses and statuses[-1].profiles_accepted == n, 60), service.text()
        assert wait_until(lambda: summaries and summaries[-1].obstacles, 60), service.text()

        # what the viewer's data path holds: the relay's stream, as the page gets it
        def settled() -> tuple[dict[str, dict[str, Any]], tuple[Obstacle, ...]] | None:
            last = summaries[-1].obstacles  # the summary to find, taken before the viewer's data
            rows = _latest_rows(_download(relay, tmp_path / f"rrd-{time.monotonic_ns()}", 8.0))
            want = [obstacle_label(o) for o in last]
            return (rows, last) if rows.get("/map/obstacles", {}).get("Boxes3D:labels") == want else None

        found = None
        deadline = time.monotonic() + 90
        while found is None and time.monotonic() < deadline:
            found = settled()
        assert found is not None, "the view never drew the service's last summary"
        rows, last = found
        labels = rows["/map/obstacles"]["Boxes3D:labels"]
        assert len(labels) == len(last) >= 2
        for o, label in zip(last, labels, strict=True):
            assert o.verdict in label and label.endswith(obstacle_label(o).split(": ", 1)[1])
        for r in ROBOTS:
            assert rows[f"/map/robots/{r.robot_id}/base_link"]["Arrows3D:labels"] == [r.robot_id]
            (t,) = rows[f"/map/robots/{r.robot_id}"]["Transform3D:translation"]
            assert math.hypot(t[0] - r.x_m, t[1] - r.y_m) < 0.02, (r, t)
        colours = {r.robot_id: rows[f"/map/cloud/by_robot/{r.robot_id}"]["Points3D:colors"][0] for r in ROBOTS}
        rgb = {rid: ((c >> 24) & 255, (c >> 16) & 255, (c >> 8) & 255) for rid, c in colours.items()}
        assert len(set(rgb.values())) == 2
        points = {rid: len(rows[f"/map/cloud/by_robot/{rid}"]["Points3D:positions"]) for rid in rgb}
        assert all(v > 500 for v in points.values()), points

        # as a person sees it: the page, drawn by a real browser with no internet
        with Chromium(tmp_path / "chromium-profile") as browser:
            page = browser.open(url, block=tuple(u + "*" for u in OPTIONAL_REMOTE))
            counts: dict[str, int] = {}

            def drawn() -> bool:
                try:
                    png = page.screenshot()
                except RuntimeError:  # not drawn yet: the page is still loading
                    return False
                (tmp_path / "view.png").write_bytes(png)
                counts.update({rid: _colour_pixels(png, c) for rid, c in rgb.items()})
                return all(v >= 300 for v in counts.values())

            assert wait_until(drawn, 90, period_s=2.0), f"robot colours on the page: {counts}; see {tmp_path}/view.png"
            time.sleep(5.0)  # the page has streamed the rest: the picture a person looks at, and the check again
            assert drawn(), counts
            # a colour that is no robot's (the next palette entry) is not on the page
            from triscan.fusion.export import palette

            assert _colour_pixels(page.screenshot(), tuple(int(v) for v in palette(3)[2])) < 50
            remote = [u for u in page.requests() if not u.startswith(("http://127.0.0.1:", "data:", "blob:"))]
            assert all(u.startswith(OPTIONAL_REMOTE) for u in remote), remote
    finally:
        if session is not None:
            session.close()
        rc = service.stop()
    assert rc == 0, service.text()
    assert "live view: frame" not in service.text()  # no frame failed to draw


@pytest.mark.slow
@needs_view_extra
def test_demo_view_prints_the_url_serves_the_page_and_stops_after_its_seconds(tmp_path: Path) -> None:
    """``triscan-demo --view``: the URL before the robots start, the page and the robots in its data
    while it serves, then a clean exit once ``--view-seconds`` are over."""
    import urllib.parse
    import urllib.request

    out = tmp_path / "demo"
    log = tmp_path / "demo.log"
    with log.open("wb") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "triscan.tools.demo", "--out", str(out), "--robots", "2",
                                 "--sweep=-10:10:5", "--insecure", "--view", "0", "--view-seconds", "25"],
                                stdout=fh, stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1"))
        try:
            def text() -> str:
                return log.read_text(errors="replace")

            assert wait_until(lambda: "live view: http" in text() or proc.poll() is not None, 120), text()
            url = re.search(r"live view: (\S+)", text())
            assert url, text()
            page = urllib.request.urlopen(url.group(1), timeout=30).read().decode(errors="replace")
            assert "re_viewer" in page  # the viewer's own page, from this machine
            relay = urllib.parse.parse_qs(urllib.parse.urlparse(url.group(1)).query)["url"][0]
            assert wait_until(lambda: "keeps serving" in text() or proc.poll() is not None, 300), text()
            rows = _latest_rows(_download(relay, tmp_path / "rrd", 8.0))
            robots = {k.split("/")[3] for k in rows if k.startswith("/map/robots/") and k.endswith("/base_link")}
            assert robots == {"r1", "r2"}, sorted(rows)
            assert any(k.startswith("/map/cloud/by_robot/") and len(v.get("Points3D:positions", [])) > 10
                       for k, v in rows.items())
            rc = proc.wait(120)  # --view-seconds bounds it
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                proc.wait(60)
    assert rc == 0, text()
    assert (out / "fused.ply").exists() and "done in" in text()
    assert "without the per-robot correction" in text()  # the replay waited for the closed recording


@needs_view_extra
def test_the_latency_benchmark_runs_with_the_view() -> None:
    """``triscan-bench fusion --view``'s runs: with the view, every Profile's latency is counted, the
    view drew frames and a viewer received them (the figures themselves are the benchmark's)."""
    from triscan.tools.bench_fusion import latency_run

    rng = np.random.default_rng(3)
    sweeps = [sweep(SCENE, r, rng, ScanSettings(profiles=20, points=300)) for r in ROBOTS]
    run = latency_run(sweeps, 20.0, 4.0, view=True)
    assert run["samples"] == run["profiles"] == 160
    assert run["view_frames"] > 0 and run["view_errors"] == 0  # type: ignore[operator]
    assert run["viewer_received_mb"] > 0  # type: ignore[operator]
    assert math.isfinite(float(run["p99_ms"]))  # type: ignore[arg-type]
    assert "view_frames" not in latency_run(sweeps, 20.0, 1.0)  # without: no view


@needs_view_extra
def test_color_by_height_sends_one_cloud_blue_low_red_high(tmp_path: Path) -> None:
    """An in-process view coloured by height: one cloud entity, no per-robot ones, its colours
    ordered by height above the floor; the last merge is drawn once the map settles, without a
    new summary."""
    from triscan.fusion.fuser import Fuser
    from triscan.fusion.liveview import LiveView
    from triscan.fusion.settings import FusionSettings

    rng = np.random.default_rng(5)
    fuser = Fuser(FusionSettings(fleet=FLEET, align=False))
    for r in ROBOTS:
        for p in sweep(SCENE, r, rng, ScanSettings(profiles=20, points=300)).profiles:
            fuser.ingest(p)
    view = LiveView(fuser, ViewSettings(port=0, color_by="height", cloud_period_s=0.5)).start()
    try:
        view.update([])  # a summary before the merge: obstacles and poses only
        assert wait_until(lambda: view.frames_logged >= 1, 30)
        obstacles = fuser.obstacles()  # the merge and the summary, as the service's summary thread makes them
        assert wait_until(lambda: view.frames_logged >= 2, 30)  # the new merge drawn, no update() needed
        rows = _latest_rows(_download(view.relay_url, tmp_path / "rrd", 6.0))
    finally:
        view.close()
    assert not any(k.startswith("/map/cloud/by_robot") for k in rows)
    cloud = rows["/map/cloud/by_height"]
    pts = np.array(cloud["Points3D:positions"])
    rgba = np.array(cloud["Points3D:colors"], dtype=np.uint64)
    red, blue = (rgba >> 24) & 255, (rgba >> 8) & 255
    assert len(pts) == len(fuser.fused()[0]) and len(rgba) == len(pts)
    z = pts[:, 2]
    low, top = z < np.percentile(z, 20), z > np.percentile(z, 99.5)
    assert blue[low].mean() > 200 > 50 > red[low].mean() and red[top].mean() > 200 > 50 > blue[top].mean()
    assert np.corrcoef(z, red.astype(float))[0, 1] > 0.9 and np.corrcoef(z, blue.astype(float))[0, 1] < -0.9
    assert "/map/obstacles" in rows and obstacles is not None
