"""``triscan-demo``: a simulated fleet scans a scene, the fusion service merges it, PLY out.

It starts ``triscan-fusion`` (its own Zenoh router on a free 127.0.0.1 port), then every robot
of the scene as its own OS process (``triscan-agent --sim SCENE --once``, each with its
simulated MCU on a pseudo-terminal), all talking only over Zenoh with multicast scouting off,
secured: it makes a throw-away fleet CA and certificates in ``--out``/``keys`` (mutual TLS,
access control per robot; ``--insecure`` runs plain TCP instead); it shows the sweeps'
progress, lets the fusion service export ``fused.ply``,
``obstacles.json`` and ``topview.png`` into ``--out``, prints the obstacle table and the error
against the scene's truth, and shuts everything down cleanly. The run itself is left as
``run.mcap`` (the triscan messages with their schemas and the Foxglove channels: points, poses,
obstacles, the fused cloud) and ``rosbag/`` (a ROS 2 bag), both from the service's recording
(``logs/fusion.mcap``) by :func:`triscan.fusion.runexport.export_run`.

``--view [PORT]`` (the ``view`` extra) has the fusion service serve the live view
(:mod:`triscan.fusion.liveview`) on ``http://127.0.0.1:PORT``: the demo prints its URL before
the robots start, and after the export keeps it serving until Ctrl-C or ``--view-seconds``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from triscan.protocol.cli import add_log_level, examples

log = logging.getLogger("triscan.demo")


class Monitor:
    """Counts the profiles and sweeps each robot publishes (a Zenoh client of the demo's router)."""

    def __init__(self, endpoint: str, fleet: str, identity: Any | None = None) -> None:
        from triscan.protocol import decode, keys
        from triscan.protocol.session import client_config, open_session

        self._decode = decode
        self.profiles: dict[str, int] = {}
        self.sweeps: dict[str, int] = {}
        self.obstacles: list[Any] = []
        self._lock = threading.Lock()
        self.session = open_session(client_config([endpoint], multicast=False, identity=identity))
        self._subs = [
            self.session.declare_subscriber(keys.all_robots_key(fleet, "profile"), self._count("profiles")),
            self.session.declare_subscriber(keys.all_robots_key(fleet, "sweep"), self._count("sweeps")),
        ]

    def _count(self, what: str) -> Any:
        def cb(sample: Any) -> None:
            parts = str(sample.key_expr).split("/")
            robot = parts[3] if len(parts) > 3 else "?"
            with self._lock:
                d = getattr(self, what)
                d[robot] = d.get(robot, 0) + 1
        return cb

    def export(self, fleet: str, out: Path, timeout_s: float = 120.0) -> dict[str, str]:
        """Ask the fusion service to export into ``out``; returns the files it wrote."""
        from triscan.fusion.bundle import unpack
        from triscan.fusion.service import export_key
        from triscan.protocol.session import first_reply

        reply = first_reply(self.session, export_key(fleet), timeout_s)
        if reply is None:
            raise RuntimeError("export: the fusion service did not answer")
        if reply.ok is None:
            raise RuntimeError(f"export failed: {reply.err.payload.to_bytes().decode(errors='replace')}")
        return {k: str(v) for k, v in unpack(reply.ok.payload.to_bytes(), out).items()}

    def explore_report(self, fleet: str, timeout_s: float = 10.0) -> dict[str, Any] | None:
        """The fusion service's explorer report (``fusion/explore``), or None when it did not answer."""
        from triscan.protocol import keys
        from triscan.protocol.session import first_reply

        reply = first_reply(self.session, keys.regional_fusion_key(fleet, "explore", None), timeout_s)
        if reply is None or reply.ok is None:
            return None
        return dict(json.loads(reply.ok.payload.to_bytes()))

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


def _spawn(argv: list[str], log_path: Path) -> subprocess.Popen[bytes]:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    fh = log_path.open("wb")
    return subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, env=env, start_new_session=True)


def _wait_for_line(path: Path, needle: str, proc: subprocess.Popen[bytes], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and needle in path.read_text(errors="replace"):
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.1)
    return False


def _stop(proc: subprocess.Popen[bytes], timeout_s: float = 20.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return int(proc.returncode)


def make_demo_keys(directory: Path, fleet: str, robots: list[str]) -> Path:
    """A throw-away fleet CA in ``directory`` (replacing an older one): a base station ``base`` on
    127.0.0.1 and every robot; returns the CA folder."""
    import shutil

    from triscan.protocol.pki import FleetCA

    shutil.rmtree(directory, ignore_errors=True)
    ca = FleetCA.init(directory, fleet, days=90)  # remade at every run; past the 30-day expiry warning
    ca.issue("base", "base", ("127.0.0.1",), days=90)
    for rid in robots:
        ca.issue(rid, "robot", days=90)
    return directory


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``triscan-demo``."""
    from triscan.fusion.liveview import DEFAULT_VIEW_PORT
    from triscan.protocol.session import free_tcp_port
    from triscan.sim_scenes.scene import SceneError, load_scene

    p = argparse.ArgumentParser(prog="triscan-demo", description=__doc__.split("\n\n")[0].replace("``", ""))
    p.add_argument("--scene", default="arena", help="a scene path or a shipped scene name (default arena)")
    p.add_argument("--robots", type=int, default=None, help="how many of the scene's robots take part (default all)")
    p.add_argument("--out", type=Path, default=Path("triscan-out"), help="output directory (default ./triscan-out)")
    p.add_argument("--sweep", default=None, help="sweep plan FROM:TO:STEP in degrees (default the agents' -30:30:1)")
    p.add_argument("--fleet", default="demo", help="fleet name (default demo)")
    p.add_argument("--agent-config", type=Path, default=None, metavar="AGENT.TOML",
                   help="settings every agent reads (examples/agent.toml), e.g. exposure_control = true")
    p.add_argument("--timeout-s", type=float, default=600.0, help="give up after this long (default 600 s)")
    p.add_argument("--insecure", action="store_true", help="plain TCP without keys (default: mutual TLS with a "
                   "throw-away CA in OUT/keys)")
    p.add_argument("--view", type=int, nargs="?", const=DEFAULT_VIEW_PORT, default=None, metavar="PORT",
                   help=f"watch the scan in a browser: the live view on http://127.0.0.1:PORT (default "
                   f"{DEFAULT_VIEW_PORT}; 0: a free port; needs the 'view' extra)")
    p.add_argument("--view-seconds", type=float, default=None, metavar="S",
                   help="with --view: keep the view serving this long after the export (default: until Ctrl-C)")
    p.add_argument("--explore", action="store_true",
                   help="the robots go and look: the fusion service (--explore) has each sweep, then sends them where "
                   "verdicts are undecided (goto, sweep) until they are decided or the rounds run out")
    p.add_argument("--explore-rounds", type=int, default=6, metavar="N",
                   help="with --explore: rounds of the exploration at most (default 6)")
    p.add_argument("--explore-speed-m-s", type=float, default=0.05, metavar="V",
                   help="with --explore: the robots' driving speed (default 0.05 m/s)")
    add_log_level(p)
    examples(p, "triscan-demo --scene arena --out triscan-out", "triscan-demo --scene corridor --robots 2 --insecure",
             "triscan-demo --scene steps --explore")
    args = p.parse_args(argv)
    if args.view_seconds is not None and args.view is None:
        p.error("--view-seconds needs --view")
    logging.basicConfig(level=getattr(logging, args.log_level), format="%(asctime)s demo: %(message)s",
                        datefmt="%H:%M:%S")
    try:
        scene = load_scene(args.scene)
    except SceneError as exc:
        print(f"triscan-demo: {exc}", file=sys.stderr)
        return 2
    robots = [r.id for r in scene.robots][: args.robots] if args.robots else [r.id for r in scene.robots]
    if not robots:
        print(f"triscan-demo: scene {scene.name} has no robots", file=sys.stderr)
        return 2
    out = args.out.resolve()
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    for stale in ("fused.ply", "obstacles.json", "topview.png", "run.mcap", "profiles.mcap"):
        (out / stale).unlink(missing_ok=True)
    import shutil

    shutil.rmtree(out / "rosbag", ignore_errors=True)  # a bag is written new, never over an old one
    t0 = time.monotonic()
    port = free_tcp_port()
    if args.insecure:
        endpoint, keydir = f"tcp/127.0.0.1:{port}", None
        security = ["--insecure"]
    else:
        from triscan.protocol.errors import TriscanError

        endpoint = f"tls/127.0.0.1:{port}"
        try:
            keydir = make_demo_keys(out / "keys", args.fleet, robots)
        except (TriscanError, ValueError, OSError) as exc:
            print(f"triscan-demo: cannot make the demo's keys: {exc}", file=sys.stderr)
            return 2
        security = ["--keys", str(keydir / "base")]
    py = sys.executable
    log.info("scene %s: %d robots (%s); fusion on %s (%s); output in %s", scene.name, len(robots), ", ".join(robots),
             endpoint, "plain TCP, insecure" if keydir is None else f"mutual TLS, keys in {keydir}", out)
    view = [] if args.view is None else ["--view", str(args.view)]
    explore = [] if not args.explore else ["--explore", "--explore-rounds", str(args.explore_rounds),
                                           "--explore-speed-m-s", f"{args.explore_speed_m_s:g}"]
    fusion = _spawn([py, "-m", "triscan.fusion.service", "--listen", endpoint, "--no-multicast", *security,
                     "--fleet", args.fleet, "--record", str(logs / "fusion.mcap"), "--log-level", "INFO", *view,
                     *explore], logs / "fusion.log")
    agents: dict[str, subprocess.Popen[bytes]] = {}
    monitor: Monitor | None = None
    reported = False
    try:
        if not _wait_for_line(logs / "fusion.log", "listening on", fusion, 60):
            said = [ln for ln in (logs / "fusion.log").read_text(errors="replace").splitlines()
                    if ln.startswith("triscan-fusion:") and "INSECURE" not in ln]
            print(f"triscan-demo: the fusion service did not start{': ' + said[-1] if said else ''}; "
                  f"see {logs / 'fusion.log'}", file=sys.stderr)
            return 1
        view_url = _view_url(logs / "fusion.log") if args.view is not None else None
        if view_url:
            print(f"live view: {view_url}", flush=True)
        if keydir is None:
            monitor = Monitor(endpoint, args.fleet)
        else:
            from triscan.protocol.pki import KeyFolder

            monitor = Monitor(endpoint, args.fleet, KeyFolder.load(keydir / "base"))  # the base station's own tool
        for rid in robots:
            own = ["--insecure"] if keydir is None else ["--keys", str(keydir / rid)]
            cmd = [py, "-m", "triscan.agent.node", "--robot", rid, "--scene", args.scene, "--connect", endpoint,
                   "--no-multicast", *own, "--fleet", args.fleet, "--wait-subscriber-s", "20",
                   "--spool-dir", str(out / "spool")]
            if not args.explore:  # one sweep and exit; exploring, the agent serves the explorer's commands
                cmd.append("--once")
            if args.sweep:
                cmd.append(f"--sweep={args.sweep}")
            if args.agent_config is not None:
                cmd += ["--config", str(args.agent_config.resolve())]
            agents[rid] = _spawn(cmd, logs / f"agent-{rid}.log")
        if args.explore:
            if not _explore(monitor, args.fleet, agents, logs, t0, args.timeout_s):
                return 1
        steps = _expected_steps(args.sweep)
        last = 0.0
        while not args.explore and any(a.poll() is None for a in agents.values()):
            if time.monotonic() - t0 > args.timeout_s:
                print("triscan-demo: timed out", file=sys.stderr)
                return 1
            if time.monotonic() - last > 2.0:
                last = time.monotonic()
                parts = [f"{rid} {monitor.profiles.get(rid, 0):3d}/{steps}" for rid in robots]
                log.info("sweeping: %s", "  ".join(parts))
            time.sleep(0.1)
        failed = {rid: a.returncode for rid, a in agents.items() if a.poll() is not None and a.returncode != 0}
        if failed:
            for rid, rc in failed.items():
                print(f"triscan-demo: agent {rid} exited {rc}; see {logs / f'agent-{rid}.log'}", file=sys.stderr)
            return 1
        total = sum(monitor.profiles.values())
        log.info("all sweeps done: %d profiles from %d robots in %.0f s", total, len(robots), time.monotonic() - t0)
        time.sleep(0.5)
        files = monitor.export(args.fleet, out)
        log.info("exported: %s", ", ".join(Path(f).name for f in files.values()))
        if view_url:  # the table while the view serves; the replay of the recording once it is closed
            report(scene, out, odometry=False)
            reported = True
            _keep_serving(view_url, args.view_seconds)
    finally:
        if monitor is not None:
            monitor.close()
        for a in agents.values():
            _stop(a)
        rc = _stop(fusion, 60)
        if rc not in (0, -signal.SIGTERM):
            log.warning("fusion service exited %d; see %s", rc, logs / "fusion.log")
    from triscan.protocol.errors import TriscanError

    try:
        write_run(logs / "fusion.mcap", out, args.fleet)
    except (OSError, ValueError, TriscanError) as exc:  # a damaged recording, a full disk
        print(f"triscan-demo: the run's recording could not be written: {exc}", file=sys.stderr)
        return 1
    report(scene, out, table=not reported)
    log.info("done in %.0f s: open %s in any point-cloud viewer, %s in Foxglove, %s with ROS 2",
             time.monotonic() - t0, out / "fused.ply", out / "run.mcap", out / "rosbag")
    return 0


def _explore(monitor: Monitor, fleet: str, agents: dict[str, subprocess.Popen[bytes]], logs: Path, t0: float,
             timeout_s: float) -> bool:
    """Follow the fusion service's explorer until it is done; says each leg as it ends. False on a
    timeout, an agent that exited, or an explorer that failed (stderr says which)."""
    from triscan.fusion.explorer import decided_text

    said = told = 0
    last = 0.0
    while True:
        if time.monotonic() - t0 > timeout_s:
            print("triscan-demo: timed out exploring", file=sys.stderr)
            return False
        gone = {rid: a.returncode for rid, a in agents.items() if a.poll() is not None}
        if gone:
            for rid, rc in gone.items():
                print(f"triscan-demo: agent {rid} exited {rc}; see {logs / f'agent-{rid}.log'}", file=sys.stderr)
            return False
        rep = monitor.explore_report(fleet)
        if rep is not None:
            for leg in rep["legs"][said:]:
                log.info("round %d: %s drove %.2f m to see obstacle %d's %s: %s (at %.3f, %.3f m), then swept %s deg",
                         leg["round"], leg["robot_id"], leg["length_m"], leg["obstacle_id"], leg["what"],
                         leg["result"], *leg["end_m"], ":".join(f"{a:g}" for a in leg["sweep_deg"]))
            said = len(rep["legs"])
            for row in rep.get("decided", [])[told:]:
                log.info("%s", decided_text(row))
            told = len(rep.get("decided", []))
            if rep["state"] in ("done", "stopped", "failed"):
                if rep["state"] == "failed":
                    print(f"triscan-demo: the exploration failed; see {logs / 'fusion.log'}", file=sys.stderr)
                    return False
                log.info("exploration %s after %d rounds in %.0f s: %.2f m driven, undecided %s -> %s%s", rep["state"],
                         rep["round"], time.monotonic() - t0, rep["driven_m"], rep["unknown_before"],
                         rep["unknown_after"], f"; stuck: {', '.join(rep['stuck'])}" if rep["stuck"] else "")
                return True
            if time.monotonic() - last > 5.0:
                last = time.monotonic()
                log.info("exploring: %s, round %d, profiles %s", rep["state"], rep["round"],
                         " ".join(f"{rid} {n}" for rid, n in sorted(monitor.profiles.items())))
        time.sleep(1.0)


def write_run(recording: Path, out: Path, fleet: str) -> None:
    """``out/run.mcap`` and ``out/rosbag/`` from the service's recording (the fusion replayed)."""
    from triscan.fusion.runexport import export_run
    from triscan.fusion.settings import FusionSettings

    quiet = logging.getLogger("triscan.fusion")
    level = quiet.level
    quiet.setLevel(logging.WARNING)  # the replay's own progress is not the demo's
    try:
        stats = export_run(recording, FusionSettings(fleet=fleet), mcap=out / "run.mcap", rosbag=out / "rosbag")
    finally:
        quiet.setLevel(level)
    log.info("run: %s (%d messages, %d profiles, %d summaries) and %s", out / "run.mcap", stats["messages"],
             stats["profiles"], stats["summaries"], out / "rosbag")


def _view_url(fusion_log: Path) -> str | None:
    """The live view's URL as the fusion service printed it (None: it printed none)."""
    for line in fusion_log.read_text(errors="replace").splitlines():
        if line.startswith("triscan-fusion: live view on "):
            return line.split("live view on ", 1)[1].split(" ", 1)[0]
    return None


def _keep_serving(url: str, seconds: float | None) -> None:
    """Wait while the live view serves: ``seconds`` (None: until Ctrl-C)."""
    how = "Ctrl-C stops it" if seconds is None else f"for {seconds:g} s (Ctrl-C stops it sooner)"
    log.info("the live view keeps serving on %s, %s", url, how)
    deadline = None if seconds is None else time.monotonic() + seconds
    try:
        while deadline is None or time.monotonic() < deadline:
            time.sleep(0.2 if deadline is None else max(0.0, min(0.2, deadline - time.monotonic())))
    except KeyboardInterrupt:
        log.info("stopping")


def _expected_steps(sweep: str | None) -> int:
    from triscan.agent.sweep import SweepPlan

    return len(SweepPlan.parse(sweep).angles_rad()) if sweep else len(SweepPlan().angles_rad())


def report(scene: Any, out: Path, table: bool = True, odometry: bool = True) -> None:
    """Print the obstacle table and the errors against the scene's truth (``table``), and the error of
    the same recording fused on odometry alone (``odometry``: once the service closed the recording)."""
    from triscan.fusion.service import format_obstacles
    from triscan.tools.truth import compare_to_truth, format_comparison

    if table:
        obstacles = json.loads((out / "obstacles.json").read_text())["obstacles"]
        print()
        print(format_obstacles(obstacles))
        print()
        print(format_comparison(compare_to_truth(scene, out / "fused.ply", obstacles)))
    recording = out / "run.mcap"
    if odometry and recording.exists():
        print(f"without the per-robot correction (odometry only): {odometry_only_rms_mm(scene, recording):.2f} mm RMS")


def odometry_only_rms_mm(scene: Any, recording: Path) -> float:
    """RMS distance (mm) to the true surfaces of the same recording fused on odometry alone."""
    import numpy as np

    from triscan.fusion.service import replay
    from triscan.fusion.settings import FusionSettings
    from triscan.tools.truth import cloud_distance_m

    quiet = logging.getLogger("triscan.fusion")
    level = quiet.level
    quiet.setLevel(logging.WARNING)  # the replay's own progress is not the demo's
    try:
        fuser, engine, _ = replay(recording, FusionSettings(align=False))
        engine.close()
    finally:
        quiet.setLevel(level)
    centroids = fuser.fused()[0]
    d = cloud_distance_m(scene, centroids)
    return float(np.sqrt(np.mean(d**2)) * 1e3) if len(d) else float("nan")


if __name__ == "__main__":
    sys.exit(main())
