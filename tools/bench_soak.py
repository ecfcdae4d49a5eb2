"""``triscan-bench soak``: the running fusion service under a fleet's load for minutes, through the agents' own path.

``triscan-bench soak --robots 32 --minutes 10 [--json]`` starts ``triscan-fusion`` as its own OS
process (with ``--state``, so every acknowledgement waits for the write-ahead log, as in the field)
on 127.0.0.1, secured by a throw-away fleet CA (mutual TLS and access control, multicast scouting
off; ``--insecure``: plain TCP), and load generators as OS processes of ``--robots-per-process``
robots each (:mod:`triscan.tools.soak_load`: 2 cores cannot run 32 renderers, so each robot replays
one pre-computed synthetic sweep, re-stamped per Profile). Every robot has its own Zenoh session
and certificate and publishes through the agent's own :class:`~triscan.agent.link.RobotLink`:
data publishers RELIABLE with congestion control BLOCK, the outbox with its spool and
unacknowledged store, offers again of what stays unacknowledged, the ``resend`` command, a
SweepDone at the end of every sweep. Each sends ``--rate-hz`` Profiles/s (default 30) on a fixed
schedule for the run's length, then waits for the service to acknowledge everything.

Reported at the end:

- ``sent``: distinct Profiles the robots handed to their links; ``received``: distinct Profiles
  the service accepted (its FusionStatus ``profiles_accepted``); ``lost`` = ``sent - received``
  (goal 0); ``duplicates``: repeats the service dropped (FusionStatus ``profiles_duplicate``:
  Profiles and SweepDones offered again or resent) and ``puts``: every put the links made, so that
  ``puts - sent - sweeps - duplicates`` (``puts_unaccounted``) counts puts that never arrived
  (goal 0);
- the service's RSS (``VmRSS`` of ``/proc/PID/status``) every ``--rss-every-s`` (default 5 s):
  ``rss_mb_first`` (the first reading under load), ``rss_mb_last`` (the last under load),
  ``rss_mb_by_minute`` (the last reading of each minute of the load), ``rss_mb_idle`` (before the
  load), ``rss_mb_after_wait`` (when the robots stopped waiting for acknowledgements); goal flat;
- **latency**, ms: from a Profile's hand-over to its robot's link (the agent's
  ``publish_profile``) until the arrival, back at that robot, of the service's FusionAck that
  covers it — the service acknowledges a Profile once it is in the map and written to its
  write-ahead log (it acknowledges at most every 0.2 s, so that is in the figure). This is the
  delivery latency the agents themselves see; it is not the latency to an obstacle summary
  (``triscan-bench fusion`` measures that in process). ``latency_p99_ms`` over the whole run,
  ``latency_p50_ms``, and ``latency_p99_ms_by_minute`` by the minute of the hand-over.

The baseline in the same run is the first minute: ``rss_ratio_last_vs_first_minute`` (the last
minute's RSS over the first's) and ``latency_p99_ratio_last_vs_first_minute`` (the same for p99;
both 1.0 in a run of one minute or less). The load ends at the run's length: a robot held back by
the service's back-pressure (congestion control BLOCK) hands over fewer, and ``rate_hz_reached``
says how many per second; ``service_rate_hz`` is what the service took in per robot and second
while the load ran (``intake_share_during_load`` of the schedule).
A progress line goes to stderr every ``--progress-s``; if the service exits, the soak stops
everything and fails naming its exit code and its log's last lines. No process outlives it:
children are stopped on every exit path (and get SIGKILL from the kernel if this process dies).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from triscan.protocol.cli import HelpFormatter, examples, plain

FLEET = "soak"


class SoakError(RuntimeError):
    """The soak could not run to its end (the service or a generator exited, a timeout)."""


@dataclass(frozen=True)
class SoakSettings:
    """What a soak runs: ``robots`` robots at ``rate_hz`` Profiles/s for ``seconds`` s,
    ``robots_per_process`` per load generator; RSS read every ``rss_every_s`` s."""

    robots: int = 32
    seconds: float = 600.0
    rate_hz: float = 30.0
    robots_per_process: int = 8
    rss_every_s: float = 5.0
    progress_s: float = 10.0
    secure: bool = True
    seed: int = 1
    profiles: int = 60
    points: int = 640
    reoffer_s: float = 5.0
    ack_wait_s: float = 120.0


def read_rss_mb(pid: int) -> float:
    """``VmRSS`` of process ``pid``, MB; NaN when it is gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError):
        pass
    return math.nan


def children_of(pid: int) -> list[int]:
    """The direct children of ``pid`` (``/proc/PID/task/*/children``)."""
    out: list[int] = []
    try:
        for task in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{task}/children") as f:
                out.extend(int(c) for c in f.read().split())
    except OSError:
        pass
    return out


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of ``pid`` so far, s (``/proc/PID/stat``); NaN when it is gone."""
    try:
        fields_ = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields_[11]) + int(fields_[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return math.nan


def _die_with_parent() -> None:
    """In a child before exec: SIGKILL when the soak's process dies (Linux ``PR_SET_PDEATHSIG``)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _wait_ready(gen: subprocess.Popen[bytes], ready: threading.Event) -> None:
    """Set ``ready`` when the generator's first line on stdout is ``ready``."""
    assert gen.stdout is not None
    if gen.stdout.readline().strip() == b"ready":
        ready.set()


def percentile(values: list[float], q: float) -> float:
    """The ``q``-th percentile of ``values`` (NaN when empty)."""
    return float(np.percentile(values, q)) if values else math.nan


@dataclass
class Soak:
    """One soak's processes and readings, in ``root`` (logs, keys, state, spools, results)."""

    root: Path
    settings: SoakSettings
    procs: list[subprocess.Popen[bytes]] = field(default_factory=list)
    service: subprocess.Popen[bytes] | None = None
    generators: list[subprocess.Popen[bytes]] = field(default_factory=list)
    rss: list[tuple[float, float]] = field(default_factory=list)  # (s since the load started, MB)
    rss_children: list[tuple[float, float]] = field(default_factory=list)
    statuses: list[Any] = field(default_factory=list)
    status_times: list[float] = field(default_factory=list)  # s since the load started (-1: before)
    endpoint: str = ""
    keys_dir: Path | None = None
    t0: float = 0.0
    service_cpu_s: float = math.nan
    monitor_s: float = math.nan
    received_at_load_end: int = -1
    _client: Any = None
    _sub: Any = None

    @property
    def robot_ids(self) -> list[str]:
        return [f"r{i + 1}" for i in range(self.settings.robots)]

    def _spawn(self, argv: list[str], log_name: str, **kw: Any) -> subprocess.Popen[bytes]:
        fh = (self.root / log_name).open("ab")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        stdout: Any = kw.pop("stdout", fh)
        proc: subprocess.Popen[bytes] = subprocess.Popen(
            [sys.executable, "-m", *argv], stdout=stdout, stderr=fh, env=env, preexec_fn=_die_with_parent, **kw)
        fh.close()
        self.procs.append(proc)
        return proc

    def log_tail(self, log_name: str, lines: int = 15) -> str:
        path = self.root / log_name
        text = path.read_text(errors="replace") if path.exists() else ""
        return "\n".join(text.splitlines()[-lines:])

    def start_service(self, timeout_s: float = 120.0) -> None:
        from triscan.protocol.session import free_tcp_port

        s = self.settings
        port = free_tcp_port()
        argv = ["triscan.fusion.service", "--state", str(self.root / "state"), "--out", str(self.root / "out"),
                "--log-level", "WARNING"]
        if s.secure:
            from triscan.tools.demo import make_demo_keys

            self.keys_dir = make_demo_keys(self.root / "keys", FLEET, self.robot_ids)
            self.endpoint = f"tls/127.0.0.1:{port}"
            argv += ["--keys", str(self.keys_dir / "base"), "--listen", self.endpoint]
        else:
            self.endpoint = f"tcp/127.0.0.1:{port}"
            argv += ["--insecure", "--no-multicast", "--fleet", FLEET, "--listen", self.endpoint]
        self.service = self._spawn(argv, "fusion.log")
        deadline = time.monotonic() + timeout_s
        while "listening on" not in self.log_tail("fusion.log", 200):
            self.check_service()
            if time.monotonic() > deadline:
                raise SoakError(f"the fusion service did not start listening within {timeout_s:.0f} s:\n"
                                f"{self.log_tail('fusion.log')}")
            time.sleep(0.1)
        self._watch()

    def _watch(self) -> None:
        """The base station's own client, keeping every FusionStatus."""
        from triscan.protocol import decode, keys
        from triscan.protocol.session import client_config, open_session

        identity = None
        if self.keys_dir is not None:
            from triscan.protocol.pki import KeyFolder

            identity = KeyFolder.load(self.keys_dir / "base")
        self._client = open_session(client_config([self.endpoint], identity=identity))
        def on_status(sample: Any) -> None:
            self.status_times.append(time.monotonic() - self.t0 if self.t0 else -1.0)
            self.statuses.append(decode(sample.payload.to_bytes()))

        self._sub = self._client.declare_subscriber(keys.fusion_key(FLEET, "status"), on_status)

    def check_service(self) -> None:
        """Raise :class:`SoakError` naming the exit code and the log's end if the service exited."""
        if self.service is not None and self.service.poll() is not None:
            at = f" after {time.monotonic() - self.t0:.0f} s of load" if self.t0 else ""
            raise SoakError(f"the fusion service exited with code {self.service.returncode}{at}; the end of its "
                            f"log ({self.root / 'fusion.log'}):\n{self.log_tail('fusion.log')}")

    def start_generators(self, timeout_s: float = 180.0) -> None:
        """The load generators, each until it says ``ready`` (its robots see the service)."""
        s = self.settings
        ids = self.robot_ids
        groups = [ids[i:i + s.robots_per_process] for i in range(0, len(ids), s.robots_per_process)]
        for k, group in enumerate(groups):
            argv = ["triscan.tools.soak_load", "--connect", self.endpoint, "--robots", ",".join(group),
                    "--fleet-size", str(s.robots), "--fleet", FLEET, "--rate-hz", f"{s.rate_hz:g}",
                    "--seconds", f"{s.seconds:g}", "--profiles", str(s.profiles), "--points", str(s.points),
                    "--seed", str(s.seed), "--spool-dir", str(self.root / "spool"), "--reoffer-s", f"{s.reoffer_s:g}",
                    "--ack-wait-s", f"{s.ack_wait_s:g}", "--result", str(self.root / f"load-{k}.json"),
                    "--ready-timeout-s", f"{timeout_s:g}"]
            if self.keys_dir is not None:
                argv += ["--keys-dir", str(self.keys_dir)]
            self.generators.append(self._spawn(argv, f"load-{k}.log", stdin=subprocess.PIPE, stdout=subprocess.PIPE))
        deadline = time.monotonic() + timeout_s
        for k, gen in enumerate(self.generators):
            ready = threading.Event()
            threading.Thread(target=_wait_ready, args=(gen, ready), name=f"ready-{k}", daemon=True).start()
            while not ready.wait(0.2):
                self.check_service()
                if gen.poll() is not None or time.monotonic() > deadline:
                    raise SoakError(f"load generator {k} did not get ready (exit {gen.poll()}); the end of its log:\n"
                                    f"{self.log_tail(f'load-{k}.log')}")

    def go(self) -> None:
        self.rss.append((-1.0, read_rss_mb(self.service.pid)))  # type: ignore[union-attr]  # idle
        self.t0 = time.monotonic() + 0.5
        for gen in self.generators:
            assert gen.stdin is not None
            gen.stdin.write(f"go {self.t0!r}\n".encode())
            gen.stdin.flush()

    def monitor(self, say: Any) -> None:
        """Until every generator exited: RSS readings, progress lines, the service's health."""
        s = self.settings
        assert self.service is not None
        next_rss, next_say = self.t0 + s.rss_every_s, self.t0 + s.progress_s
        last_n, last_t = 0, self.t0
        cpu0 = cpu_seconds(self.service.pid)
        last_cpu = cpu0
        while any(g.poll() is None for g in self.generators):
            self.check_service()
            for k, g in enumerate(self.generators):
                if g.poll() not in (None, 0):
                    raise SoakError(f"load generator {k} exited with code {g.returncode}; the end of its log:\n"
                                    f"{self.log_tail(f'load-{k}.log')}")
            now = time.monotonic()
            if self.received_at_load_end < 0 and now >= self.t0 + s.seconds:
                self.received_at_load_end = int(self.statuses[-1].profiles_accepted) if self.statuses else 0
            if now >= next_rss:
                next_rss += s.rss_every_s
                self.rss.append((now - self.t0, read_rss_mb(self.service.pid)))
                kids = children_of(self.service.pid)
                self.rss_children.append((now - self.t0, sum(read_rss_mb(c) for c in kids)))
            if now >= next_say:
                next_say += s.progress_s
                st = self.statuses[-1] if self.statuses else None
                n = int(st.profiles_accepted) if st is not None else 0
                rate = (n - last_n) / max(1e-9, now - last_t)
                cpu = cpu_seconds(self.service.pid)
                cores = (cpu - last_cpu) / max(1e-9, now - last_t)
                last_n, last_t, last_cpu = n, now, cpu
                say(f"soak {now - self.t0:4.0f}/{s.seconds:g} s: the service holds {n:,} Profiles "
                    f"(+{rate:,.0f}/s of {s.robots * s.rate_hz:,.0f}/s sent), "
                    f"{int(st.profiles_duplicate) if st is not None else 0} duplicates, "
                    f"RSS {self.rss[-1][1]:.0f} MB, service CPU {cores:.2f} cores")
            time.sleep(0.2)
        for k, g in enumerate(self.generators):
            if g.returncode != 0:
                raise SoakError(f"load generator {k} exited with code {g.returncode}; the end of its log:\n"
                                f"{self.log_tail(f'load-{k}.log')}")
        self.service_cpu_s = cpu_seconds(self.service.pid) - cpu0
        self.monitor_s = time.monotonic() - self.t0
        self.check_service()

    def final_status(self, timeout_s: float = 10.0) -> Any:
        """A FusionStatus published after every generator ended."""
        since = time.time_ns()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.check_service()
            if self.statuses and self.statuses[-1].time_ns > since:
                return self.statuses[-1]
            time.sleep(0.1)
        raise SoakError(f"no FusionStatus from the service within {timeout_s:.0f} s after the load")

    def stop_service(self, timeout_s: float = 300.0) -> dict[str, int]:
        """SIGTERM the service (it applies what it still has queued, checkpoints and exports); its final
        counters (``state.json``)."""
        assert self.service is not None
        if self.service.poll() is None:
            self.service.send_signal(signal.SIGTERM)
            try:
                self.service.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.service.kill()
                self.service.wait()
        try:
            return dict(json.loads((self.root / "state" / "state.json").read_text())["counters"])
        except (OSError, ValueError, KeyError):
            return {}

    def close(self) -> None:
        """Stop every process still running (SIGTERM, then SIGKILL after 30 s), close the client."""
        if self._client is not None:
            try:
                self._sub.undeclare()
                self._client.close()
            except Exception:
                pass
            self._client = None
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 30.0
        for p in self.procs:
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            for pipe in (p.stdin, p.stdout):
                if pipe is not None:
                    pipe.close()


def _by_minute(samples: list[tuple[float, float]]) -> list[float]:
    """The last reading of each minute of load time (readings before the load left out)."""
    out: dict[int, float] = {}
    for t, v in samples:
        if t >= 0:
            out[int(t // 60)] = v
    return [out[m] for m in sorted(out)]


def run_soak(settings: SoakSettings, root: Path, say: Any = lambda _text: None) -> dict[str, Any]:
    """Run one soak in ``root``; the figures (see the module docstring). Raises :class:`SoakError`."""
    soak = Soak(root, settings)
    try:
        soak.start_service()
        say(f"fusion service up on {soak.endpoint} ({'mutual TLS' if settings.secure else 'plain TCP'}); "
            f"starting {math.ceil(settings.robots / settings.robots_per_process)} load generators")
        soak.start_generators()
        say(f"{settings.robots} robots ready: {settings.rate_hz:g} Profiles/s each for {settings.seconds:g} s")
        load_before = os.getloadavg()
        soak.go()
        soak.monitor(say)
        load_after = os.getloadavg()
        status = soak.final_status()
        rss_service_end = read_rss_mb(soak.service.pid)  # type: ignore[union-attr]
        counters = soak.stop_service()
        service_exit = soak.service.returncode  # type: ignore[union-attr]
    finally:
        soak.close()
    loads = [json.loads((root / f"load-{k}.json").read_text()) for k in range(len(soak.generators))]
    sent = sum(x["sent_profiles"] for x in loads)
    sweeps = sum(x["sent_sweeps"] for x in loads)
    puts = sum(x["puts_profile"] + x["puts_sweep"] for x in loads)
    minutes = max(len(x["latency_ms_by_minute"]) for x in loads)
    lat_by_min = [[v for x in loads if m < len(x["latency_ms_by_minute"]) for v in x["latency_ms_by_minute"][m]]
                  for m in range(minutes)]
    lat_all = [v for m in lat_by_min for v in m]
    p99_by_min = [percentile(m, 99) for m in lat_by_min]
    # the readings while the load ran (the rest: while the robots waited for their acknowledgements)
    under_load = [(t, v) for t, v in soak.rss if 0 <= t <= settings.seconds + settings.rss_every_s / 2]
    rss_by_min = _by_minute(under_load)
    send_s = max(x["send_s"] for x in loads)
    received_live = int(status.profiles_accepted)
    # what reached the service at all: on SIGTERM it applies its queue before the final checkpoint
    received = int(counters.get("profiles", received_live))
    duplicates = int(counters.get("duplicates", status.profiles_duplicate))
    return {
        "robots": settings.robots, "seconds": settings.seconds, "rate_hz": settings.rate_hz,
        "generators": len(loads), "robots_per_process": settings.robots_per_process,
        "secure": settings.secure,
        "sent": sent, "received": received, "duplicates": duplicates, "lost": sent - received,
        "received_live": received_live, "duplicates_live": int(status.profiles_duplicate),
        "sent_by_robot": [n for x in loads for n in x["sent_by_robot"]],
        "sweeps": sweeps, "puts": puts, "puts_unaccounted": puts - received - sweeps - duplicates,
        "resent": sum(x["resent"] for x in loads), "reoffered": sum(x["reoffered"] for x in loads),
        "spooled": sum(x["spooled"] for x in loads), "spool_dropped": sum(x["spool_dropped"] for x in loads),
        "unacked_left": sum(x["unacked_left"] for x in loads),
        "not_acked_profiles": sum(x["not_acked_profiles"] for x in loads),
        "rejected": int(status.profiles_rejected), "state_errors": int(status.state_errors),
        "rate_hz_reached": sent / settings.robots / send_s if send_s > 0 else math.nan,
        "send_s": send_s, "late_max_s": max(x["late_max_s"] for x in loads),
        "late_p99_s": max(x["late_p99_s"] for x in loads),
        "latency_samples": len(lat_all),
        "latency_p50_ms": percentile(lat_all, 50), "latency_p99_ms": percentile(lat_all, 99),
        "latency_max_ms": max(lat_all, default=math.nan),
        "latency_p99_ms_by_minute": p99_by_min,
        "latency_p50_ms_by_minute": [percentile(m, 50) for m in lat_by_min],
        "latency_p99_ratio_last_vs_first_minute": p99_by_min[-1] / p99_by_min[0] if p99_by_min else math.nan,
        "rss_mb_idle": soak.rss[0][1] if soak.rss else math.nan,
        "rss_mb_first": under_load[0][1] if under_load else math.nan,
        "rss_mb_last": under_load[-1][1] if under_load else math.nan,
        "rss_mb_max": max((v for _t, v in under_load), default=math.nan),
        "rss_mb_end": rss_service_end,
        "rss_mb_by_minute": rss_by_min,
        "rss_ratio_last_vs_first_minute": rss_by_min[-1] / rss_by_min[0] if rss_by_min else math.nan,
        "rss_readings": [[round(t, 1), round(v, 1)] for t, v in soak.rss if t >= 0],
        "rss_mb_after_wait": soak.rss[-1][1] if soak.rss else math.nan,
        "rss_mb_children_last": soak.rss_children[-1][1] if soak.rss_children else math.nan,
        "service_cpu_cores": soak.service_cpu_s / soak.monitor_s,
        "generators_cpu_cores": sum(x["cpu_s"] for x in loads) / soak.monitor_s,
        "service_rate_hz": max(0, soak.received_at_load_end) / settings.robots / settings.seconds,
        "intake_share_during_load": max(0, soak.received_at_load_end) / (settings.robots * settings.rate_hz
                                                                         * settings.seconds),
        "delivered": all(x["delivered"] for x in loads),
        "loadavg_before": list(load_before), "loadavg_after": list(load_after),
        "voxels_by_minute": _by_minute([(t, float(st.voxels)) for t, st in
                                        zip(soak.status_times, soak.statuses, strict=False) if t <= settings.seconds]),
        "voxels": int(status.voxels), "points_received": int(status.points_received),
        "service_counters": counters, "service_exit": service_exit,
    }


def report(r: dict[str, Any]) -> str:
    """The figures as text, with units and the same-run baseline ratios."""
    lines = [
        f"soak: {r['robots']} robots x {r['rate_hz']:g} Profiles/s for {r['seconds']:g} s through the running service "
        f"({'mutual TLS' if r['secure'] else 'plain TCP'}, {r['generators']} load processes)",
        f"  Profiles sent {r['sent']:,}, received by the service {r['received']:,}, lost {r['lost']:,} (goal 0); "
        f"duplicates dropped {r['duplicates']:,} ({r['reoffered']:,} offered again, {r['resent']:,} resent on "
        f"request); puts {r['puts']:,}, unaccounted {r['puts_unaccounted']:,} (goal 0)",
        *([] if r["delivered"] else [
            f"  NOT all acknowledged within the wait after the load: {r['not_acked_profiles']:,} Profiles "
            f"unacknowledged when the robots gave up; the service held {r['received_live']:,} then, "
            f"{r['received']:,} once it had applied its queue at its stop (latency figures: acknowledged only)"]),
        f"  the service took in {r['service_rate_hz']:.1f} Profiles/s per robot while the load ran "
        f"({100 * r['intake_share_during_load']:.0f} % of the schedule's); "
        f"load average before/after {r['loadavg_before'][0]:.1f}/{r['loadavg_after'][0]:.1f} (a shared machine)",
        f"  rate reached {r['rate_hz_reached']:.1f} Profiles/s per robot (schedule {r['rate_hz']:g}; at worst "
        f"{r['late_max_s']:.2f} s behind it, p99 {r['late_p99_s']:.3f} s); service CPU {r['service_cpu_cores']:.2f} "
        f"cores, load generators {r['generators_cpu_cores']:.2f}",
        f"  latency hand-over -> FusionAck: p50 {r['latency_p50_ms']:.0f} ms, p99 {r['latency_p99_ms']:.0f} ms, max "
        f"{r['latency_max_ms']:.0f} ms ({r['latency_samples']:,} Profiles)",
        "  p99 by minute: " + ", ".join(f"{v:.0f}" for v in r["latency_p99_ms_by_minute"]) + " ms; last vs first "
        f"minute x{r['latency_p99_ratio_last_vs_first_minute']:.2f}",
        f"  service RSS: idle {r['rss_mb_idle']:.0f} MB, first under load {r['rss_mb_first']:.0f} MB, last "
        f"{r['rss_mb_last']:.0f} MB, max {r['rss_mb_max']:.0f} MB (+ its alignment worker "
        f"{r['rss_mb_children_last']:.0f} MB); after the robots' wait {r['rss_mb_after_wait']:.0f} MB",
        "  RSS by minute: " + ", ".join(f"{v:.0f}" for v in r["rss_mb_by_minute"]) + " MB; last vs first minute "
        f"x{r['rss_ratio_last_vs_first_minute']:.3f} (goal flat)",
        f"  map: {r['voxels']:,} voxels from {r['points_received']:,} points; service exit {r['service_exit']}",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``triscan-bench soak``."""
    p = argparse.ArgumentParser(prog="triscan-bench soak", description=plain(__doc__.split("\n\n")[0]),
                                formatter_class=HelpFormatter)
    p.add_argument("--robots", type=int, default=32, help="robots replayed (default 32)")
    length = p.add_mutually_exclusive_group()
    length.add_argument("--minutes", type=float, default=None, help="length of the load, minutes (default 10)")
    length.add_argument("--seconds", type=float, default=None, help="length of the load, s")
    p.add_argument("--rate-hz", type=float, default=30.0, help="Profiles per second per robot (default 30)")
    p.add_argument("--robots-per-process", type=int, default=8, help="robots per load generator process (default 8)")
    p.add_argument("--rss-every-s", type=float, default=5.0, help="read the service's RSS this often, s (default 5)")
    p.add_argument("--progress-s", type=float, default=10.0, help="a progress line this often, s (default 10)")
    p.add_argument("--ack-wait-s", type=float, default=120.0, help="after the load, how long the robots wait for "
                   "the service's acknowledgements, s (default 120)")
    p.add_argument("--insecure", action="store_true", help="plain TCP (default: mutual TLS with throw-away keys)")
    p.add_argument("--keep", type=Path, default=None, help="keep the soak's folder (logs, state, results) in DIR")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    examples(p, "triscan-bench soak --robots 32 --minutes 10", "triscan-bench soak --robots 8 --seconds 30 --json")
    args = p.parse_args(argv)
    seconds = args.seconds if args.seconds is not None else 60.0 * (args.minutes if args.minutes is not None else 10)
    for name, value in (("--robots", args.robots), ("--robots-per-process", args.robots_per_process)):
        if value < 1:
            p.error(f"{name}: expected >= 1, got {value}")
    for name, value in (("length", seconds), ("--rate-hz", args.rate_hz), ("--rss-every-s", args.rss_every_s),
                        ("--progress-s", args.progress_s)):
        if not (math.isfinite(value) and value > 0):
            p.error(f"{name}: expected > 0, got {value}")
    settings = SoakSettings(robots=args.robots, seconds=seconds, rate_hz=args.rate_hz,
                            robots_per_process=args.robots_per_process, rss_every_s=args.rss_every_s,
                            progress_s=args.progress_s, secure=not args.insecure, seed=args.seed,
                            ack_wait_s=args.ack_wait_s)

    def on_term(_signum: int, _frame: Any) -> None:
        raise KeyboardInterrupt  # the finally blocks stop the children

    signal.signal(signal.SIGTERM, on_term)

    def say(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    try:
        with tempfile.TemporaryDirectory(prefix="triscan-soak-") as tmp:
            root = args.keep if args.keep is not None else Path(tmp)
            root.mkdir(parents=True, exist_ok=True)
            result = run_soak(settings, root, say)
    except SoakError as exc:
        print(f"triscan-bench soak: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("triscan-bench soak: interrupted; every process it started is stopped", file=sys.stderr)
        return 130
    if args.json:
        print(json.dumps(result))
    else:
        print(report(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
