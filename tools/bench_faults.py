"""``triscan-bench faults``: a user's bad day, run on the real processes, and what each fault cost.

Each row starts a fusion service (``triscan-fusion --state``) and two simulated agents
(``triscan-agent --sim arena --once``), all as their own OS processes over mutual TLS on
127.0.0.1 with a throw-away fleet CA, does one thing to them, and counts:

- ``sent``: Profiles the agents say they published (their ``sweep N: X/Y profiles`` log lines);
- ``accepted``: distinct Profiles the service holds at the end (its final checkpoint), after any
  restart; ``duplicates``: repeats it dropped; ``lost``: ``sent - accepted``;
- ``recover_s``: from the end of the fault (a restart, a SIGCONT) until the service held its final
  count; ``leaked``: processes of the row still alive 15 s after it ended (an orphaned alignment
  worker, a service that did not stop).

The baseline is the first row: the same run with no fault. Goal (issue 11): lost 0 and leaked 0
in every row (in the full-spool row only the oldest entries the agents dropped and counted are
missing), recovery within 15 s.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from triscan.protocol.cli import HelpFormatter, examples, plain

FLEET = "faults"
ROBOTS = ("r1", "r2")
SCENE = "arena"


@dataclass
class Row:
    """One fault's figures (the ``--json`` list's entries)."""

    fault: str
    sent: int = 0
    accepted: int = 0
    duplicates: int = 0
    lost: int = 0
    recover_s: float = 0.0
    leaked: int = 0
    note: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


class Run:
    """One row's processes: a service, agents, and a base-station client watching its status."""

    def __init__(self, root: Path, sweep: str) -> None:
        from triscan.protocol.session import free_tcp_port
        from triscan.tools.demo import make_demo_keys

        self.root = root
        self.sweep = sweep
        self.keys = make_demo_keys(root / "keys", FLEET, list(ROBOTS))
        self.endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
        self.state = root / "state"
        self.marker = f"TRISCAN_FAULT_ROW={os.getpid()}-{time.time_ns()}"
        self.procs: list[subprocess.Popen[bytes]] = []
        self.service: subprocess.Popen[bytes] | None = None
        self.agents: dict[str, subprocess.Popen[bytes]] = {}
        self._status: list[Any] = []
        self._client: Any = None
        self._sub: Any = None

    def _watch(self) -> None:
        """The base station's own client, watching the status (once a router is up; it reconnects)."""
        from triscan.protocol import decode, keys
        from triscan.protocol.pki import KeyFolder
        from triscan.protocol.session import client_config, open_session

        if self._client is None:
            self._client = open_session(client_config([self.endpoint], identity=KeyFolder.load(self.keys / "base")))
            self._sub = self._client.declare_subscriber(keys.fusion_key(FLEET, "status"),
                                                        lambda s: self._status.append(decode(s.payload.to_bytes())))

    def _spawn(self, argv: list[str], log: str) -> subprocess.Popen[bytes]:
        name, value = self.marker.split("=", 1)
        env = dict(os.environ, PYTHONUNBUFFERED="1", **{name: value})
        fh = (self.root / log).open("ab")
        proc = subprocess.Popen([sys.executable, "-m", *argv], stdout=fh, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True)
        self.procs.append(proc)
        return proc

    def start_service(self, *extra: str, wait: bool = True) -> subprocess.Popen[bytes]:
        self._status.clear()  # what counts from now on is what this service says
        self.service = self._spawn(["triscan.fusion.service", "--keys", str(self.keys / "base"), "--listen",
                                    self.endpoint, "--state", str(self.state), "--log-level", "WARNING", *extra],
                                   "fusion.log")
        if wait:
            self.wait_log("fusion.log", "listening on", 60)
            self._watch()
        return self.service

    def start_agents(self, *extra: str) -> None:
        for rid in ROBOTS:
            self.agents[rid] = self._spawn(
                ["triscan.agent.node", "--robot", rid, "--keys", str(self.keys / rid), "--connect", self.endpoint,
                 "--scene", SCENE, "--once", "--wait-subscriber-s", "30", f"--sweep={self.sweep}",
                 "--spool-dir", str(self.root / "spool"), "--log-level", "INFO", *extra], f"agent-{rid}.log")

    def spool_drops(self) -> int:
        """Spool entries the agents dropped (oldest first), as their logs count them."""
        import re

        total = 0
        for rid in ROBOTS:
            path = self.root / f"agent-{rid}.log"
            counts = [int(n) for n in re.findall(r"dropped the oldest entry \((\d+) dropped so far\)",
                                                 path.read_text(errors="replace"))] if path.exists() else []
            total += max(counts, default=0)
        return total

    def wait_agents(self, timeout_s: float = 180.0) -> None:
        deadline = time.monotonic() + timeout_s
        for a in self.agents.values():
            a.wait(max(1.0, deadline - time.monotonic()))

    def wait_sweeping(self, timeout_s: float = 60.0) -> None:
        """Until every agent is connected and sweeping."""
        for rid in ROBOTS:
            self.wait_log(f"agent-{rid}.log", "sweep 1 on", timeout_s)

    def wait_log(self, log: str, needle: str, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            path = self.root / log
            if path.exists() and needle in path.read_text(errors="replace"):
                return True
            time.sleep(0.05)
        return False

    def status(self) -> Any | None:
        return self._status[-1] if self._status else None

    def accepted_now(self) -> int:
        s = self.status()
        return int(s.profiles_accepted) if s is not None else 0

    def settle(self, timeout_s: float = 30.0, quiet_s: float = 2.0) -> float:
        """Wait until the accepted count stops changing for ``quiet_s``; returns when it last changed."""
        last, changed = -1, time.monotonic()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            n = self.accepted_now()
            if n != last:
                last, changed = n, time.monotonic()
            elif time.monotonic() - changed >= quiet_s:
                break
            time.sleep(0.1)
        return changed

    def sent(self) -> int:
        """Profiles published, from the agents' logs: per run of an agent (a restart appends to its
        log, with a new boot), per sweep, the last progress line's count."""
        import re

        total = 0
        for rid in ROBOTS:
            path = self.root / f"agent-{rid}.log"
            text = path.read_text(errors="replace") if path.exists() else ""
            for run in re.split(r"(?m)^.*\bup: scanners\b.*$", text)[1:]:
                done: dict[int, int] = {}  # sweep -> profiles published (the progress lines count up)
                for m in re.finditer(r"sweep (\d+): (\d+)/\d+ profiles", run):
                    done[int(m.group(1))] = max(done.get(int(m.group(1)), 0), int(m.group(2)))
                total += sum(done.values())
        return total

    def stop_service(self) -> int:
        assert self.service is not None
        if self.service.poll() is None:
            self.service.send_signal(signal.SIGTERM)
            try:
                self.service.wait(90)
            except subprocess.TimeoutExpired:
                self.service.kill()
                self.service.wait()
        return int(self.service.returncode)

    def final_counters(self) -> dict[str, int]:
        try:
            return dict(json.loads((self.state / "state.json").read_text())["counters"])
        except (OSError, ValueError, KeyError):
            return {}

    def close(self) -> int:
        """Stop everything; the processes of the row still alive 15 s later."""
        if self._client is not None:
            self._sub.undeclare()
            self._client.close()
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(60)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        return leaked(self.marker)


def leaked(marker: str, grace_s: float = 15.0) -> int:
    """Processes whose environment holds ``marker`` and that are still alive after ``grace_s``."""
    def alive() -> list[int]:
        out = []
        for d in os.listdir("/proc"):
            if not d.isdigit() or int(d) == os.getpid():
                continue
            try:
                env = Path(f"/proc/{d}/environ").read_bytes().split(b"\0")
                state = Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[0]
            except OSError:
                continue
            if marker.encode() in env and state != "Z":
                out.append(int(d))
        return out

    deadline = time.monotonic() + grace_s
    while alive() and time.monotonic() < deadline:
        time.sleep(0.2)
    gone = alive()
    for pid in gone:  # do not leave them to the next row
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
    return len(gone)


def _finish(run: Run, row: Row, fault_end: float | None) -> Row:
    changed = run.settle()
    if run.service is not None and run.service.poll() is None:
        rc = run.stop_service()
        row.extra["service_exit"] = rc
    c = run.final_counters()
    row.sent = run.sent()
    row.accepted, row.duplicates = int(c.get("profiles", 0)), int(c.get("duplicates", 0))
    row.lost = row.sent - row.accepted
    row.recover_s = round(max(0.0, changed - fault_end), 2) if fault_end is not None else 0.0
    return row


# ----------------------------------------------------------------------------- the faults


def no_fault(run: Run) -> Row:
    run.start_service()
    run.start_agents()
    run.wait_agents()
    return _finish(run, Row("none (baseline)"), None)


def service_kill9_after_agents(run: Run) -> Row:
    run.start_service()
    run.start_agents()
    run.wait_agents()
    run.settle(quiet_s=1.0)
    assert run.service is not None
    run.service.kill()  # before any periodic checkpoint (10 s): only the write-ahead log holds them
    run.service.wait()
    run.start_service()
    return _finish(run, Row("service kill -9 after the sweeps, restart"), time.monotonic())


def service_kill9_mid_sweep(run: Run) -> Row:
    run.start_service()
    run.start_agents()
    run.wait_sweeping()
    time.sleep(1.5)
    assert run.service is not None
    run.service.kill()
    run.service.wait()
    time.sleep(2.0)
    run.start_service()
    end = time.monotonic()
    run.wait_agents()
    return _finish(run, Row("service kill -9 mid-sweep, restart after 2 s"), end)


def agents_before_service(run: Run) -> Row:
    run.start_agents()
    time.sleep(3.0)  # they scan into their spools, waiting for a subscriber
    run.start_service()
    end = time.monotonic()
    run.wait_agents()
    return _finish(run, Row("agents started 3 s before the service"), end)


def full_spool_outage(run: Run) -> Row:
    """The service goes down as the agents start sweeping, with spools of 50 kB (about 8 Profiles): the
    oldest entries go, counted; the service comes back once the sweeps are done."""
    import re

    run.start_service()
    run.start_agents("--spool-max-mb", "0.05")
    run.wait_sweeping()
    assert run.service is not None
    run.service.kill()  # the outage: the agents sweep on into their spools
    run.service.wait()
    deadline = time.monotonic() + 120

    def swept(rid: str) -> bool:  # "sweep 1: 21/21 profiles": the whole sweep went into the spool
        path = run.root / f"agent-{rid}.log"
        return path.exists() and re.search(r"sweep 1: (\d+)/\1 profiles", path.read_text(errors="replace")) is not None

    while not all(swept(rid) for rid in ROBOTS) and time.monotonic() < deadline:
        time.sleep(0.2)
    run.start_service()
    end = time.monotonic()
    run.wait_agents()
    row = _finish(run, Row("agents' spools full (50 kB) during an outage of the service"), end)
    row.extra["spool_dropped"] = run.spool_drops()
    dropped = row.extra["spool_dropped"]
    row.note = (f"{dropped} dropped from the spools (counted); {dropped - row.lost} of them came back by resend "
                f"(the agents still held them in memory)" if row.lost <= dropped else
                f"{row.lost} lost but only {dropped} dropped and counted")
    return row


def service_frozen(run: Run, seconds: float = 10.0) -> Row:
    run.start_service()
    run.start_agents()
    run.wait_sweeping()
    time.sleep(0.5)
    assert run.service is not None
    run.service.send_signal(signal.SIGSTOP)
    time.sleep(seconds)
    run.service.send_signal(signal.SIGCONT)
    end = time.monotonic()
    run.wait_agents()
    row = _finish(run, Row(f"service frozen {seconds:g} s (SIGSTOP) mid-sweep"), end)
    if row.lost:
        row.note = ("lost although the agents keep what is unacknowledged: see their logs for "
                    "'not acknowledged within'")
    return row


def agent_kill9_mid_sweep(run: Run) -> Row:
    """An agent killed mid-sweep and started again: the Profiles it had sent come from its
    unacknowledged store (or were already held), and it sweeps anew under a new boot."""
    run.start_service()
    run.start_agents()
    run.wait_log("agent-r1.log", "sweep 1: 10/", 60)
    run.agents["r1"].kill()
    run.agents["r1"].wait()
    time.sleep(1.0)
    run.agents["r1"] = run._spawn(
        ["triscan.agent.node", "--robot", "r1", "--keys", str(run.keys / "r1"), "--connect", run.endpoint,
         "--scene", SCENE, "--once", "--wait-subscriber-s", "30", f"--sweep={run.sweep}",
         "--spool-dir", str(run.root / "spool"), "--log-level", "INFO"], "agent-r1.log")
    end = time.monotonic()
    run.wait_agents()
    return _finish(run, Row("agent kill -9 mid-sweep, started again"), end)


def oversized_messages(run: Run) -> Row:
    """Well-formed messages past the service's limits (protocol/limits.py), then the sweeps."""
    import dataclasses

    import numpy as np

    from triscan.protocol import SweepDone, encode, keys
    from triscan.protocol.pki import KeyFolder
    from triscan.protocol.samples import random_profile
    from triscan.protocol.session import client_config, open_session

    run.start_service()
    rng = np.random.default_rng(1)
    huge = random_profile(rng, 20_000, robot_id="r1", boot_id=99, seq=0)
    far = dataclasses.replace(random_profile(rng, 64, robot_id="r1", boot_id=99, seq=1),
                              points=np.full((64, 3), 5.0, dtype=np.float32))
    endless = SweepDone(robot_id="r1", boot_id=99, sweep_id=1, scanner="rear", first_seq=0, last_seq=20_000_000,
                        profiles=1, points=1, frames_dropped=0, start_time_ns=1, duration_s=1.0,
                        joint_start_rad=0.0, joint_end_rad=0.0)
    with open_session(client_config([run.endpoint], identity=KeyFolder.load(run.keys / "r1"))) as r1:
        for key, msg in ((keys.profile_key(FLEET, "r1"), huge), (keys.profile_key(FLEET, "r1"), far),
                         (keys.sweep_key(FLEET, "r1"), endless)):
            r1.put(key, encode(msg))
        time.sleep(1.0)
    run.start_agents()
    run.wait_agents()
    row = _finish(run, Row("oversized: 20,000 points, points 5 m away, a 2e7-seq SweepDone; then the sweeps"),
                  None)
    s = run.status()
    row.extra["rejected"] = int(s.profiles_rejected) if s is not None else -1
    return row


def _mount_small(path: Path, size: str, *options: str) -> str | None:
    """Mount a tmpfs of ``size`` on ``path``; None when done, else why it could not (not root)."""
    path.mkdir(parents=True, exist_ok=True)
    opts = ",".join((f"size={size}", *options))
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], capture_output=True, text=True)
    return None if proc.returncode == 0 else (proc.stderr.strip() or f"mount exited {proc.returncode}")


def _umount(path: Path) -> None:
    subprocess.run(["umount", "-l", str(path)], capture_output=True)


def state_read_only(run: Run) -> Row:
    """A read-only state folder: the service refuses it at start, naming it; started on a good one, it
    takes the sweeps."""
    why = _mount_small(run.state, "4m", "ro")
    if why:
        return Row("read-only --state", note=f"not run: a read-only filesystem needs mount ({why})")
    try:
        first = run.start_service(wait=False)
        rc = first.wait(60)
        refused = rc == 2 and str(run.state) in (run.root / "fusion.log").read_text(errors="replace")
    finally:
        _umount(run.state)
    run.start_service()
    run.start_agents()
    run.wait_agents()
    row = _finish(run, Row("read-only --state: refused at start, then a writable one"), None)
    row.extra["first_exit"] = rc
    row.note = "refused at start (exit 2), naming the folder" if refused else f"first service exit {rc}"
    return row


def state_fills_up(run: Run) -> Row:
    """The state disk fills in mid-sweep (a 1.2 MiB tmpfs: the 1 MiB start probe passes) and is
    grown again 5 s later: log writes fail meanwhile (counted in state_errors, nothing acknowledged),
    the agents keep and offer again, and everything arrives once there is room."""
    why = _mount_small(run.state, "1200k")
    if why:
        return Row("--state fills up", note=f"not run: a small filesystem needs mount ({why})")
    try:
        run.start_service()
        run.start_agents()
        run.wait_sweeping()
        filler = run.state / "filler"
        with filler.open("wb") as f:  # what else fills the disk
            try:
                while True:
                    f.write(b"\0" * 65536)
                    f.flush()
            except OSError:
                pass
        time.sleep(5.0)
        s = run.status()
        errors = int(s.state_errors) if s is not None else 0
        subprocess.run(["mount", "-o", "remount,size=64m", str(run.state)], capture_output=True)
        filler.unlink()
        end = time.monotonic()
        run.wait_agents()
        row = _finish(run, Row("--state fills up mid-sweep for 5 s, then room again"), end)
    finally:
        _umount(run.state)
    row.extra["state_errors_while_full"] = errors
    return row


def garbage_and_forgery(run: Run) -> Row:
    import numpy as np

    from triscan.protocol import encode, keys
    from triscan.protocol.pki import KeyFolder
    from triscan.protocol.samples import random_profile
    from triscan.protocol.session import client_config, open_session

    run.start_service()
    with open_session(client_config([run.endpoint], identity=KeyFolder.load(run.keys / "r1"))) as r1:
        rng = np.random.default_rng(0)
        for i in range(50):
            r1.put(keys.profile_key(FLEET, "r1"), bytes(rng.integers(0, 256, 200, dtype=np.uint8)))  # garbage
            r1.put(keys.profile_key(FLEET, "r2"), encode(random_profile(rng, 64, robot_id="r2", seq=i)))  # forged
            r1.put(f"triscan/{FLEET}/robot/**", b"wildcard")  # no key chunk may be a wildcard
        time.sleep(1.0)
    run.start_agents()
    run.wait_agents()
    row = _finish(run, Row("garbage, forgeries and wildcard keys from a robot, then the sweeps"), None)
    s = run.status()
    row.extra["rejected"] = int(s.profiles_rejected) if s is not None else -1
    return row


def second_service_same_state(run: Run) -> Row:
    run.start_service()
    second = run._spawn(["triscan.fusion.service", "--keys", str(run.keys / "base"), "--listen",
                         "tls/127.0.0.1:1", "--state", str(run.state), "--log-level", "WARNING"], "fusion-2.log")
    rc = second.wait(60)
    run.start_agents()
    run.wait_agents()
    row = _finish(run, Row("a second service on the same --state"), None)
    row.extra["second_exit"] = rc
    row.note = "refused (exit 2), naming the holder" if rc == 2 and \
        "is held by" in (run.root / "fusion-2.log").read_text() else f"second service exit {rc}"
    return row


FAULTS: dict[str, Callable[[Run], Row]] = {
    "none": no_fault,
    "kill9-after": service_kill9_after_agents,
    "kill9-mid": service_kill9_mid_sweep,
    "agents-first": agents_before_service,
    "frozen": service_frozen,
    "full-spool": full_spool_outage,
    "agent-kill9": agent_kill9_mid_sweep,
    "state-read-only": state_read_only,
    "state-full": state_fills_up,
    "garbage": garbage_and_forgery,
    "oversized": oversized_messages,
    "two-services": second_service_same_state,
}


def main(argv: list[str] | None = None) -> int:
    """Run the fault matrix; print a table (or a JSON list with ``--json``)."""
    p = argparse.ArgumentParser(prog="triscan-bench faults", description=plain(__doc__),
                                formatter_class=HelpFormatter)
    p.add_argument("--json", action="store_true", help="print a JSON list of rows")
    p.add_argument("--sweep", default="-10:10:1", help="each agent's sweep plan (default -10:10:1: 21 profiles)")
    p.add_argument("--only", action="append", choices=sorted(FAULTS), help="run these rows only (repeatable)")
    p.add_argument("--keep", type=Path, default=None, help="keep each row's folder (logs, state) under DIR")
    examples(p, "triscan-bench faults --only kill9-mid --json")
    args = p.parse_args(argv)
    rows: list[Row] = []
    names = args.only or list(FAULTS)
    for name in names:
        with tempfile.TemporaryDirectory(prefix=f"triscan-fault-{name}-") as tmp:
            root = (args.keep / name) if args.keep else Path(tmp)
            root.mkdir(parents=True, exist_ok=True)
            if not args.json:
                print(f"[{len(rows) + 1}/{len(names)}] {name} ...", file=sys.stderr, flush=True)
            run = Run(root, args.sweep)
            try:
                row = FAULTS[name](run)
            except Exception as exc:  # a row that could not run says so and the matrix goes on
                row = Row(name, note=f"could not run: {exc}")
            finally:
                row_leaked = run.close()
            row.leaked = row_leaked
            rows.append(row)
    if args.json:
        print(json.dumps([{k: v for k, v in asdict(r).items() if k in ("fault", "sent", "accepted", "duplicates",
                                                                        "lost", "recover_s", "leaked", "note",
                                                                        "extra")} for r in rows]))
        return 0
    print(f"{'fault':<66} {'sent':>5} {'accepted':>8} {'dup':>5} {'lost':>5} {'recover_s':>9} {'leaked':>6}  note")
    for r in rows:
        print(f"{r.fault:<66} {r.sent:>5} {r.accepted:>8} {r.duplicates:>5} {r.lost:>5} {r.recover_s:>9.1f} "
              f"{r.leaked:>6}  {r.note}{' ' + json.dumps(r.extra) if r.extra else ''}")
    base = rows[0] if rows and rows[0].fault.startswith("none") else None
    if base is not None:
        print(f"baseline (no fault): {base.sent} sent, {base.accepted} accepted")
    bad = [r.fault for r in rows if r.lost > r.extra.get("spool_dropped", 0) or r.leaked or r.recover_s > 15]
    print("goal lost 0, leaked 0, recovery <= 15 s: " + ("met in every row" if not bad else f"not met: {bad}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
