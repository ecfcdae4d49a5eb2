"""``triscan-agent``: the command line of the robot node (:mod:`triscan.agent.node`).

Builds the parser, checks a robot's set-up (``--check``: MCU, camera, Zenoh), opens the
hardware (or the simulator's, ``--scene``) and the Zenoh session, and runs the :class:`~triscan.agent.node.Agent`
until SIGINT/SIGTERM or, with ``--once``, one sweep of every scanner.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

from triscan.agent.camera import CameraError, CameraSource, OpenCvCamera
from triscan.agent.hardware import PluginError, SimulatedRobot, load_sim_factory
from triscan.agent.heads import make_heads
from triscan.agent.mcu import LinkError, SerialMcuLink
from triscan.agent.node import Agent
from triscan.agent.optics import ScannerGeometry
from triscan.agent.settings import AgentSettings, settings_from
from triscan.protocol import keys
from triscan.protocol.errors import TriscanError

log = logging.getLogger("triscan.agent.node")

#: OpenCV worker threads of the agent's process: its calls work on one frame or a band of
#: rows at a time, where a second thread costs more CPU than it saves (the tracker's sweep:
#: 98 us of CPU and of wall time per pair on one thread, 160 us of CPU and 105 us of wall on
#: two; docs/stripe.md). A robot's cores are the camera's, Zenoh's and the MCU link's too.
OPENCV_THREADS = 1


def configure_process() -> None:
    """What the agent sets for its whole process (as logging, only entry points call it)."""
    import cv2

    cv2.setNumThreads(OPENCV_THREADS)


# ----------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    from triscan.protocol.cli import add_log_level, examples
    from triscan.protocol.session import add_zenoh_args

    p = argparse.ArgumentParser(prog="triscan-agent", description="The triscan robot node: captures laser "
                                "profiles, publishes them on Zenoh, answers commands.")
    p.add_argument("--robot", required=True, help="robot id (a key chunk: letters, digits, - and _)")
    p.add_argument("--fleet", default=None, help="fleet name (default: 'default')")
    p.add_argument("--scene", "--sim", dest="sim", metavar="SCENE",
                   help="simulated hardware: a scene path or a shipped scene name (--sim: the same)")
    p.add_argument("--seed", type=int, default=None, help="simulator seed (default: from the robot id)")
    p.add_argument("--serial", metavar="PORT", help="the MCU's serial port (device, pty path or pyserial URL)")
    p.add_argument("--camera", metavar="DEV", help="rear camera: device index, path, video file or GStreamer pipeline")
    p.add_argument("--camera-front", metavar="DEV", help="front camera, if the robot runs the front scanner")
    p.add_argument("--scanner", choices=["rear", "front", "both"], default=None,
                   help="which scanners to run (default: what the robot carries, else rear)")
    p.add_argument("--calibration", type=Path, metavar="FILE", help="calibration TOML from triscan-calibrate")
    p.add_argument("--sweep", metavar="FROM:TO:STEP", help="sweep plan in degrees (default -30:30:1)")
    p.add_argument("--settle-ms", type=float, default=None, help="joint settling per step in ms (default 50)")
    p.add_argument("--spool-dir", type=Path, default=None,
                   help="where unsent profiles wait (default $XDG_STATE_HOME/triscan/spool, "
                   "else ~/.local/state/triscan/spool)")
    p.add_argument("--spool-max-mb", type=float, default=None, help="spool bound in MB (default 64)")
    p.add_argument("--site", type=Path, default=None, metavar="site.toml",
                   help="the site's regions (one fusion service each, docs/sites.md): each Profile goes to the "
                   "services whose region it falls in (default: one service for the fleet)")
    p.add_argument("--once", action="store_true", help="run one sweep with the plan in force, then exit 0")
    p.add_argument("--wait-subscriber-s", type=float, default=0.0,
                   help="with --once: wait up to this long for a subscriber before scanning into the spool")
    p.add_argument("--connect-timeout-s", type=float, default=None,
                   help="keep trying to reach the router this long at start (default 60 s; with --check 5 s)")
    p.add_argument("--check", action="store_true",
                   help="check the camera(s), the MCU, Zenoh and the fusion service, print each result and exit "
                   "(0: all passed, 1: one failed); nothing moves, no laser goes on")
    add_log_level(p)
    add_zenoh_args(p, default_mode="client", roles=("robot",))
    for action in p._actions:
        if "--config" in action.option_strings:
            action.help = "agent settings (agent.toml: [agent], [stripe], [zenoh] tables) or a Zenoh JSON5 file"
    return examples(
        p,
        "triscan-agent --robot r1 --config agent.toml --keys keys/r1 --serial /dev/ttyACM0 --camera /dev/video0",
        "triscan-agent --robot r1 --config agent.toml --keys keys/r1 --serial /dev/ttyACM0 --camera /dev/video0 "
        "--check",
        "triscan-agent --robot r1 --scene paper_table1 --insecure --connect tcp/127.0.0.1:7447 --once",
    )


def _open_with_retry(open_session: Any, args: Any, timeout_s: float, stop: threading.Event) -> Any:
    """Open the Zenoh session, retrying while the router is not up yet (a client needs one)."""
    import zenoh

    deadline = time.monotonic() + timeout_s
    delay = 0.2
    while True:
        try:
            return open_session(args)
        except zenoh.ZError as exc:
            if time.monotonic() + delay > deadline or stop.is_set():
                raise LinkError(f"no Zenoh router reachable for {timeout_s:.0f} s ({exc})",
                                port=",".join(args.connect) or "zenoh", command="open session") from None
            log.warning("zenoh router not reachable yet (%s); retrying in %.1f s", exc, delay)
            time.sleep(delay)
            delay = min(2.0, delay * 2)


@dataclass(frozen=True)
class CheckResult:
    """One line of ``triscan-agent --check``: what was checked, whether it passed, what was seen."""

    name: str
    ok: bool
    detail: str

    def line(self) -> str:
        return f"{'ok  ' if self.ok else 'FAIL'} {self.name}: {self.detail}"


def run_check(args: argparse.Namespace) -> int:
    """``triscan-agent --check``: the camera(s), the MCU, Zenoh and the fusion service, each reported.

    Every check runs (one failing does not hide the others; what needs a failed one says so), each
    prints one line as it finishes, and the exit status is 0 only when all passed, else 1. It takes
    the flags the agent runs with, so the same command line with ``--check`` tests a set-up.
    """
    results: list[CheckResult] = []

    def report(name: str, ok: bool, detail: str) -> None:
        results.append(CheckResult(name, ok, detail))
        print(results[-1].line(), flush=True)

    timeout_s = 5.0 if args.connect_timeout_s is None else float(args.connect_timeout_s)
    sim: SimulatedRobot | None = None
    settings: AgentSettings | None = None
    zenoh_settings: Any = None
    port: str | None = None
    cameras: dict[str, CameraSource] = {}
    try:
        from triscan.protocol.session import settings_from_args

        try:
            keys.check_name(args.robot, "robot id")
            zenoh_settings = settings_from_args(args)
            if args.sim:
                seed = args.seed if args.seed is not None else sum(args.robot.encode()) * 7919
                sim = load_sim_factory()(args.sim, args.robot, seed=seed)
                port, carried = sim.serial_port, sim.scanners
            else:
                port, carried = args.serial, ("rear",)
            settings = settings_from(args, carried)
            report("settings", True, f"robot {settings.robot_id}, fleet {settings.fleet!r}, scanners "
                   f"{', '.join(settings.scanners)}, spool {settings.spool_dir}")
        except (ValueError, TriscanError, OSError, KeyError) as exc:
            report("settings", False, str(exc.args[0]) if isinstance(exc, KeyError) and exc.args else str(exc))
            report("camera", False, "not tried: the settings failed (which scanners run)")
        for scanner in settings.scanners if settings is not None else ():
            assert settings is not None
            dev = {"rear": args.camera, "front": args.camera_front}[scanner]
            name = f"camera {scanner}"
            try:
                if sim is not None:
                    cameras[scanner] = sim.camera(scanner)
                elif not dev:
                    raise CameraError("-", f"no device: give --camera{'-front' if scanner == 'front' else ''}")
                else:
                    cameras[scanner] = OpenCvCamera(str(dev), settings.camera_width_px, settings.camera_height_px,
                                                    settings.camera_exposure, settings.camera_gain)
                frame = cameras[scanner].grab()
                h, w = frame.image.shape[:2]
                report(name, True, f"{dev or 'simulated'}: a {w}x{h} frame")
            except (TriscanError, OSError, ValueError) as exc:
                report(name, False, str(exc))
        _check_mcu(port, report)
        _check_zenoh(zenoh_settings, settings, timeout_s, report)
    finally:
        for cam in cameras.values():
            cam.close()
        if sim is not None:
            sim.close()
    failed = [r.name for r in results if not r.ok]
    print(f"{len(results) - len(failed)} of {len(results)} checks passed" + (f"; failed: {', '.join(failed)}"
                                                                             if failed else ""), flush=True)
    return 1 if failed else 0


def _check_mcu(port: str | None, report: Any) -> None:
    if not port:
        report("MCU", False, "no serial port: give --serial PORT (or --scene SCENE)")
        return
    try:
        with SerialMcuLink(port) as link:
            status = link.read_status()
        report("MCU", True, f"{port}: answers (battery {status.battery_v:.2f} V, up {status.uptime_s:.0f} s, "
               f"faults {status.faults!r})")
    except (TriscanError, OSError, ValueError) as exc:
        report("MCU", False, f"{port}: {exc}")


def _check_zenoh(zs: Any, settings: AgentSettings | None, timeout_s: float, report: Any) -> None:
    if zs is None:
        report("zenoh", False, "not tried: the Zenoh settings failed")
        report("fusion service", False, "not tried: the Zenoh settings failed")
        return
    import zenoh

    from triscan.protocol.session import open_session

    where = describe_endpoints(zs)
    try:
        session = _open_with_retry(open_session, zs, timeout_s, threading.Event())
    except (LinkError, zenoh.ZError) as exc:
        report("zenoh", False, f"no router reachable via {where} within {timeout_s:g} s ({exc})")
        report("fusion service", False, "not tried: no Zenoh session")
        return
    with session:
        info = session.info
        routers, peers = list(info.routers_zid()), list(info.peers_zid())
        if routers or peers:
            report("zenoh", True, f"via {where}: {len(routers)} router(s), {len(peers)} peer(s)")
        else:
            report("zenoh", False, f"a session opened but found no router or peer via {where}")
        if settings is None:
            report("fusion service", False, "not tried: the settings failed (which fleet)")
            return
        key = keys.fusion_key(settings.fleet, "alive")
        alive = [r for r in session.liveliness().get(key, timeout=timeout_s) if r.ok is not None]
        if alive:
            report("fusion service", True, f"fleet {settings.fleet!r} alive ({key})")
        else:
            report("fusion service", False, f"no fusion service of fleet {settings.fleet!r} alive via {where} "
                   f"within {timeout_s:g} s (not started, another fleet name, or its router unreachable)")


def describe_endpoints(zs: Any) -> str:
    """Where the agent's session reaches the fleet, for messages: its connect endpoints, or scouting."""
    from triscan.protocol.session import configured_endpoints

    found = configured_endpoints(zs, "connect")
    return ", ".join(found) if found else "multicast scouting (no --connect endpoint)"


def join_negative_values(argv: list[str], options: tuple[str, ...] = ("--sweep",)) -> list[str]:
    """``["--sweep", "-30:30:1"]`` → ``["--sweep=-30:30:1"]``: argparse takes a value that starts
    with ``-`` and is no plain number for an option, so ``--sweep -30:30:1`` would fail."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        nxt = argv[i + 1] if i + 1 < len(argv) else ""
        if argv[i] in options and nxt[:1] == "-" and nxt[1:2] in set("0123456789."):
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
            continue
        out.append(argv[i])
        i += 1
    return out


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``triscan-agent``."""
    args = build_parser().parse_args(join_negative_values(sys.argv[1:] if argv is None else list(argv)))
    from triscan.protocol.cli import configure_logging

    configure_logging(args.log_level, f"%(asctime)s {args.robot} %(levelname)s %(name)s: %(message)s")
    from triscan.protocol.session import INSECURE_WARNING, init_zenoh_log, open_session, settings_from_args

    init_zenoh_log()
    configure_process()
    sim: SimulatedRobot | None = None
    mcu: SerialMcuLink | None = None
    cameras: dict[str, CameraSource] = {}
    agent: Agent | None = None
    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()
        if agent is not None:
            agent.stop()

    if args.check:
        return run_check(args)
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        keys.check_name(args.robot, "robot id")  # before anything starts
        zenoh_settings = settings_from_args(args)  # the key folder, checked; --fleet from it
        if zenoh_settings.identity is None and args.insecure:
            print(f"triscan-agent: {INSECURE_WARNING}", file=sys.stderr)
        elif zenoh_settings.identity is not None and zenoh_settings.identity.name != args.robot:
            raise ValueError(f"--robot {args.robot} but {zenoh_settings.identity.dir} holds the certificate of "
                             f"{zenoh_settings.identity.name}: a robot speaks only as itself")
        if args.sim:
            seed = args.seed if args.seed is not None else sum(args.robot.encode()) * 7919
            try:
                sim = load_sim_factory()(args.sim, args.robot, seed=seed)
            except KeyError as exc:  # no such robot in the scene
                raise ValueError(str(exc).strip("\"'")) from None
            port, carried = sim.serial_port, sim.scanners
            settings = settings_from(args, carried)
            cameras = {s: sim.camera(s) for s in settings.scanners}
            geometries = {s: sim.geometry(s) for s in settings.scanners}
        else:
            if not args.serial or not args.camera:
                print("triscan-agent: give --sim SCENE, or --serial PORT and --camera DEV", file=sys.stderr)
                return 2
            port = args.serial
            settings = settings_from(args, ("rear",))
            devs = {"rear": args.camera, "front": args.camera_front}
            for s in settings.scanners:
                if not devs[s]:
                    print(f"triscan-agent: the {s} scanner needs --camera{'-front' if s == 'front' else ''}",
                          file=sys.stderr)
                    return 2
                cameras[s] = OpenCvCamera(str(devs[s]), settings.camera_width_px, settings.camera_height_px,
                                          settings.camera_exposure, settings.camera_gain)
            geometries = {s: ScannerGeometry.default(s) for s in settings.scanners}
        heads = make_heads(settings.scanners, cameras, geometries, args.calibration)
        mcu = SerialMcuLink(port)
        connect_timeout_s = 60.0 if args.connect_timeout_s is None else args.connect_timeout_s
        with _open_with_retry(open_session, zenoh_settings, connect_timeout_s, stop) as session:
            agent = Agent(settings, session, mcu, heads, endpoint=describe_endpoints(zenoh_settings))
            try:
                if stop.is_set():
                    agent.stop()
                deadline = time.monotonic() + args.wait_subscriber_s
                while args.once and not agent._listening() and time.monotonic() < deadline and not stop.is_set():
                    time.sleep(0.05)
                rc = agent.run(args.once)
            finally:
                agent.close()
        return rc
    except (ValueError, TriscanError, OSError) as exc:
        if stop.is_set() and isinstance(exc, LinkError) and agent is None:
            log.info("stopped before the router was reached")
            return 0
        log.error("%s", exc)
        print(f"triscan-agent: {exc}", file=sys.stderr)
        return 1 if isinstance(exc, (LinkError, CameraError, PluginError)) else 2
    finally:
        if mcu is not None:
            mcu.close()
        for cam in cameras.values():
            cam.close()
        if sim is not None:
            sim.close()


if __name__ == "__main__":
    sys.exit(main())
