"""``triscan-agent`` as a program: exit codes, messages, signals, agent.toml.

The hardware path (``--serial PORT --camera DEV``) runs against a simulated firmware on a real
pty owned by the test (so the test can look at the joint and the lasers afterwards) and a real
video file read by OpenCV; ``--sim`` runs the plugged-in simulator. Zenoh: a real router on
127.0.0.1, multicast off.
"""

from __future__ import annotations

import math
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import zenoh
from waiting import wait_until

from triscan.agent.cli import build_parser, main
from triscan.agent.settings import AgentSettings, settings_from
from triscan.protocol import Profile, SweepDone, decode, keys
from triscan.protocol.pki import FleetCA, KeyFolder
from triscan.protocol.session import client_config, first_reply, free_tcp_port, open_session, secure_router_config
from triscan.sim_scenes.mcu_sim import FaultSettings, FirmwareSettings, PtyFirmware, SimFirmware

FLEET = "cli"



@pytest.fixture(scope="module")
def keys_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The module's fleet: a base station on 127.0.0.1 and the robots the tests run."""
    ca = FleetCA.init(tmp_path_factory.mktemp("keys") / "ca", FLEET)
    ca.issue("base", "base", ("127.0.0.1",))
    for rid in ("r1", "r2", "r3", "r4", "r9"):
        ca.issue(rid)
    return ca.dir


@pytest.fixture(scope="module")
def endpoint(keys_dir: Path) -> Iterator[str]:
    """This module's agents run secured: the router is the base station's (mTLS, access control)."""
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    with open_session(secure_router_config(KeyFolder.load(keys_dir / "base"), [ep])):
        yield ep


@pytest.fixture
def client(endpoint: str, keys_dir: Path) -> Iterator[zenoh.Session]:
    """The base station's own client: reads the robots, commands them."""
    with open_session(client_config([endpoint], identity=KeyFolder.load(keys_dir / "base"))) as session:
        yield session


@pytest.fixture(scope="module")
def video(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 640 x 480 MJPG clip of 400 frames: a smooth background, a bright line on odd frames."""
    path = tmp_path_factory.mktemp("video") / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 30, (640, 480))
    background = np.broadcast_to(np.linspace(20, 60, 640, dtype=np.uint8), (480, 640))
    for i in range(400):
        frame = np.array(background)
        if i % 2:
            frame[300:303, :] = 240
        writer.write(cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR))
    writer.release()
    return path


@pytest.fixture
def firmware() -> Iterator[PtyFirmware]:
    with PtyFirmware(SimFirmware()) as pty:
        yield pty


@pytest.fixture
def keep_signals() -> Iterator[None]:
    """main() installs SIGINT/SIGTERM handlers; put pytest's back afterwards."""
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for s, handler in saved.items():
        signal.signal(s, handler)


def agent_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "triscan.agent.node", *args]


def zenoh_flags(endpoint: str, keys_dir: Path, robot: str = "r1") -> list[str]:
    return ["--connect", endpoint, "--keys", str(keys_dir / robot)]


# ----------------------------------------------------------------------------- --once


def test_once_with_the_simulator_publishes_one_sweep_and_exits_0(
    endpoint: str, client: zenoh.Session, tmp_path: Path, keys_dir: Path
) -> None:
    got: list[object] = []
    subs = [client.declare_subscriber(key, lambda s: got.append(decode(s.payload.to_bytes())))
            for key in (keys.profile_key(FLEET, "r1"), keys.sweep_key(FLEET, "r1"))]
    alive: list[zenoh.SampleKind] = []
    client.liveliness().declare_subscriber(keys.alive_key(FLEET, "r1"), lambda s: alive.append(s.kind))
    proc = subprocess.run(
        agent_cmd("--robot", "r1", "--sim", "paper_table1", "--sweep", "0:5:5", "--once", "--wait-subscriber-s", "10",
                  "--spool-dir", str(tmp_path / "spool"), *zenoh_flags(endpoint, keys_dir, "r1")),
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert wait_until(lambda: len(got) == 3, 5)
    profiles = [m for m in got if isinstance(m, Profile)]
    done = [m for m in got if isinstance(m, SweepDone)]
    assert [p.seq for p in profiles] == [0, 1] and len(done) == 1 and done[0].profiles == 2
    assert all(p.n_points > 100 for p in profiles)
    assert wait_until(lambda: alive == [zenoh.SampleKind.PUT, zenoh.SampleKind.DELETE], 5)  # token gone at exit
    assert not list((tmp_path / "spool").rglob("*.msg"))  # all delivered
    for s in subs:
        s.undeclare()


# ----------------------------------------------------------------------------- signals


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_parks_the_joint_switches_the_laser_off_keeps_the_spool_and_exits_0(
    signum: int, endpoint: str, client: zenoh.Session, firmware: PtyFirmware, video: Path, tmp_path: Path,
    keys_dir: Path,
) -> None:
    spool = tmp_path / "spool" / "r2"
    proc = subprocess.Popen(
        agent_cmd("--robot", "r2", "--serial", firmware.port, "--camera", str(video),
                  "--spool-dir", str(tmp_path / "spool"), *zenoh_flags(endpoint, keys_dir, "r2")),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert wait_until(lambda: bool(list(client.liveliness().get(keys.alive_key(FLEET, "r2"), timeout=1.0))), 20)
        reply = first_reply(client, keys.cmd_key(FLEET, "r2", "sweep", "start") + "?sweep=-20:20:1", 5.0)
        assert reply is not None and reply.ok is not None
        fw = firmware.firmware
        assert wait_until(lambda: len(list(spool.glob("*.msg"))) >= 3, 20)  # nobody subscribes: it spools
        assert abs(fw.joint_rad(fw.now_ns())) > math.radians(1)  # mid-sweep
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    now = fw.now_ns()
    assert not fw.laser_on("rear", now)
    assert fw.joint_rad(now) == pytest.approx(0.0, abs=math.radians(0.1))  # parked
    kept = sorted(spool.glob("*.msg"))
    assert len(kept) >= 3 and not list(spool.glob("*.tmp"))
    assert "kept in the spool" in err and f"signal {int(signum)}" in err
    assert not list(client.liveliness().get(keys.alive_key(FLEET, "r2"), timeout=1.0))  # session closed
    # what was kept is whole: the sweep's profiles in order, then its SweepDone
    from triscan.agent.outbox import unpack_entry

    msgs = [decode(unpack_entry(p.read_bytes())[1]) for p in kept]
    assert [m.seq for m in msgs if isinstance(m, Profile)] == list(range(len(msgs) - 1))
    assert isinstance(msgs[-1], SweepDone) and msgs[-1].profiles == len(msgs) - 1 < 41


# ----------------------------------------------------------------------------- errors


def test_an_unknown_flag_exits_2() -> None:
    proc = subprocess.run(agent_cmd("--robot", "r1", "--frobnicate"), capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2 and "unrecognized arguments: --frobnicate" in proc.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--robot", "r1", "--sim", "no_such_scene"], "no_such_scene"),
        (["--robot", "r9", "--sim", "paper_table1"], "no robot 'r9'"),
        (["--robot", "r1", "--sim", "paper_table1", "--sweep", "a:b:c"], "FROM:TO:STEP"),
        (["--robot", "r1", "--sim", "paper_table1", "--sweep", "-45:0:5"], "joint angle"),
        (["--robot", "r/1", "--sim", "paper_table1"], "robot id"),
        (["--robot", "r1"], "give --sim SCENE, or --serial PORT and --camera DEV"),
        (["--robot", "r1", "--serial", "/dev/null", "--camera", "0", "--scanner", "front"], "--camera-front"),
    ],
)
def test_bad_settings_say_what_is_wrong_and_exit_2(
    args: list[str], message: str, keep_signals: None, capsys: pytest.CaptureFixture[str], endpoint: str,
    keys_dir: Path,
) -> None:
    robot = args[1] if args[1] in ("r1", "r9") else "r1"
    assert main([*args, *zenoh_flags(endpoint, keys_dir, robot), "--once"]) == 2
    assert message in capsys.readouterr().err


def test_serial_faults_beyond_retries_name_the_port_and_command_and_exit_1(
    keep_signals: None, capsys: pytest.CaptureFixture[str], endpoint: str, video: Path, tmp_path: Path,
    keys_dir: Path,
) -> None:
    dead = SimFirmware(FirmwareSettings(faults=FaultSettings(drop_rate=1.0)))  # executes, never answers
    with PtyFirmware(dead) as pty:
        rc = main(["--robot", "r3", "--serial", pty.port, "--camera", str(video), "--once",
                   "--spool-dir", str(tmp_path), *zenoh_flags(endpoint, keys_dir, "r3")])
    err = capsys.readouterr().err
    assert rc == 1
    assert f"triscan-agent: {pty.port}: SET_JOINT: no valid reply after 4 attempts" in err


def test_a_missing_camera_exits_1(keep_signals: None, capsys: pytest.CaptureFixture[str], firmware: PtyFirmware,
                                  tmp_path: Path, endpoint: str, keys_dir: Path) -> None:
    rc = main(["--robot", "r4", "--serial", firmware.port, "--camera", str(tmp_path / "none.avi"), "--once",
               *zenoh_flags(endpoint, keys_dir, "r4")])
    assert rc == 1 and "none.avi" in capsys.readouterr().err


# ----------------------------------------------------------------------------- agent.toml


def test_agent_toml_sets_the_agent_and_flags_win(tmp_path: Path) -> None:
    toml = tmp_path / "agent.toml"
    toml.write_text('[agent]\nfleet = "lab"\nsweep = "-20:20:2"\nsettle_ms = 80\nspool_dir = "/tmp/sp"\n'
                    'spool_max_mb = 2\nflush_frames = 2\nlaser_power_mw = 1.5\ncamera_exposure = 120\n'
                    '[stripe]\nsmooth_sigma_px = 2.0\n')
    s = settings_from(build_parser().parse_args(["--robot", "r1", "--config", str(toml)]), ("rear",))
    assert (s.fleet, s.spool_dir, s.spool_max_bytes, s.flush_frames, s.laser_power_mw) == (
        "lab", Path("/tmp/sp"), 2 * 1024 * 1024, 2, 1.5)
    assert str(s.sweep) == "-20:20:2 deg, 80 ms settling" and s.stripe.smooth_sigma_px == 2.0
    assert (s.camera_exposure, s.camera_gain) == (120, None)
    s = settings_from(build_parser().parse_args(["--robot", "r1", "--config", str(toml), "--sweep", "0:4:2",
                                                 "--fleet", "f2", "--settle-ms", "10"]), ("rear",))
    assert (str(s.sweep), s.fleet) == ("0:4:2 deg, 10 ms settling", "f2")
    toml.write_text("[agent]\nsweeps = 3\n")
    with pytest.raises(ValueError, match=r"unknown key\(s\) in \[agent\]: \['sweeps'\]"):
        settings_from(build_parser().parse_args(["--robot", "r1", "--config", str(toml)]), ("rear",))


def test_the_spool_defaults_to_the_users_state_folder_never_the_current_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    parse = build_parser().parse_args
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    assert settings_from(parse(["--robot", "r1"]), ("rear",)).spool_dir == tmp_path / "state" / "triscan" / "spool"
    assert AgentSettings(robot_id="r1").spool_dir == tmp_path / "state" / "triscan" / "spool"
    monkeypatch.setenv("XDG_STATE_HOME", "relative/ignored")  # the XDG specification ignores relative paths
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert settings_from(parse(["--robot", "r1"]), ("rear",)).spool_dir == (
        tmp_path / "home" / ".local" / "state" / "triscan" / "spool")
    monkeypatch.delenv("XDG_STATE_HOME")
    assert AgentSettings(robot_id="r1").spool_dir == tmp_path / "home" / ".local" / "state" / "triscan" / "spool"
    # a relative spool_dir in agent.toml is relative to the file, not to wherever the agent starts
    (tmp_path / "etc").mkdir()
    toml = tmp_path / "etc" / "agent.toml"
    toml.write_text('[agent]\nspool_dir = "spool"\n')
    assert settings_from(parse(["--robot", "r1", "--config", str(toml)]), ("rear",)).spool_dir == (
        tmp_path / "etc" / "spool")
    assert settings_from(parse(["--robot", "r1", "--config", str(toml), "--spool-dir", "x"]),
                         ("rear",)).spool_dir == Path("x")
    toml.write_text("[agent]\nspool_dir = 3\n")
    with pytest.raises(ValueError, match=r"agent.toml: \[agent\] spool_dir: expected a folder path, got 3"):
        settings_from(parse(["--robot", "r1", "--config", str(toml)]), ("rear",))


def test_help_names_units() -> None:
    text = build_parser().format_help()
    for needle in ("FROM:TO:STEP", "degrees", "ms", "MB", "--once", "--sim SCENE", "--serial PORT"):
        assert needle in text



@pytest.mark.parametrize(("line", "needle"), [
    ("settle_ms = -5", "[agent] settle_ms: expected a number in [0, 5000], got -5"),
    ("laser_power_mw = 9", "[agent] laser_power_mw: expected a number in [0, 5], got 9"),
    ("spool_max_mb = 0", "[agent] spool_max_mb"),
    ('scanners = ["top"]', "[agent] scanners"),
    ('status_period_s = "fast"', "[agent] status_period_s"),
])
def test_every_agent_setting_has_a_checked_range(tmp_path: Path, line: str, needle: str) -> None:
    from triscan.agent.settings import load_agent_config

    cfg = tmp_path / "agent.toml"
    with pytest.raises(ValueError) as err:
        load_agent_config(cfg, _toml(f"[agent]\n{line}\n"))
    assert str(err.value).startswith(str(cfg)) and needle in str(err.value)


def _toml(text: str) -> dict:
    import tomllib

    return tomllib.loads(text)


def test_the_agent_process_runs_opencv_on_one_thread() -> None:
    # its OpenCV calls are small (a frame, a band of rows): a second thread costs more CPU
    # than it saves (docs/stripe.md); the entry point sets it, the library leaves it alone
    code = ("import cv2; cv2.setNumThreads(2); import triscan.agent.stripe; assert cv2.getNumThreads() == 2; "
            "from triscan.agent.cli import configure_process; configure_process(); print(cv2.getNumThreads())")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert proc.stdout.strip() == "1"
