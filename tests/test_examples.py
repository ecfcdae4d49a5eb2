"""``examples/``: what a user copies onto a robot and a base station loads, so none can rot.

The settings files go through the programs' own readers (the agent's ``settings_from``, the fusion
service's), the Zenoh JSON5 files through zenoh's ``Config.from_file``, and each systemd unit's
``ExecStart`` command through the console script it names and that program's argument parser.
The fusion example also runs: ``triscan-fusion serve`` with it (its ``[zenoh]`` table pointing at a
loopback copy of the JSON5) comes up, which it did not while ``serve`` re-read the whole file.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import signal
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import zenoh

from triscan.protocol.session import free_tcp_port
from triscan.protocol.settings_file import split_config

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
UNITS = sorted((EXAMPLES / "systemd").glob("*.service"))


def _agent_args(*extra: str) -> argparse.Namespace:
    from triscan.agent.cli import build_parser

    return build_parser().parse_args(["--robot", "r1", "--config", str(EXAMPLES / "agent.toml"), "--insecure",
                                      *extra])


def test_the_example_agent_toml_loads_with_the_agents_reader() -> None:
    from triscan.agent.settings import settings_from
    from triscan.agent.spool import default_spool_dir

    s = settings_from(_agent_args(), ("rear",))
    assert s.fleet == "lab" and s.reoffer_s == 5.0 and s.ack_wait_s == 30.0 and s.exposure_control is False
    assert s.stripe.candidates == 3 and s.stripe.competing_px == 3.0
    assert s.spool_dir == default_spool_dir()  # the example leaves the spool to the state folder


def test_the_example_fusion_toml_loads_with_the_services_reader() -> None:
    from triscan.fusion.service import build_parser, settings_from

    args = build_parser().parse_args(["--config", str(EXAMPLES / "fusion.toml"), "--insecure"])
    s = settings_from(args)
    assert s.fleet == "lab" and s.checkpoint_period_s == 10.0 and s.voxel_m == 0.005
    assert args.config == EXAMPLES / "zenoh-fusion.json5"  # [zenoh] named the session's file


@pytest.mark.parametrize(("toml", "mode", "where"), [
    ("agent.toml", "client", "connect/endpoints"),
    ("fusion.toml", "router", "listen/endpoints"),
])
def test_each_side_names_a_zenoh_json5_that_zenoh_loads(toml: str, mode: str, where: str) -> None:
    args = argparse.Namespace(config=EXAMPLES / toml)
    split_config(args)
    assert args.config is not None and args.config.is_file(), f"{toml} names {args.config}"
    config = zenoh.Config.from_file(str(args.config))
    assert json.loads(config.get_json("mode")) == mode
    endpoints = json.loads(config.get_json(where))
    assert endpoints and all(e.startswith("tls/") for e in endpoints)  # keys are the default: links are TLS
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False


def _unit(path: Path) -> dict[str, list[str]]:
    """``Key=Value`` lines of a systemd unit, per ``Section.Key`` (repeatable keys keep every value)."""
    section, out = "", {}
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
            continue
        key, sep, value = line.partition("=")
        assert sep, f"{path.name}: not a Key=Value line: {raw!r}"
        out.setdefault(f"{section}.{key}", []).append(value)
    return out


def test_there_is_a_unit_for_the_agent_and_one_for_the_base_station() -> None:
    assert {p.name for p in UNITS} == {"triscan-agent@.service", "triscan-fusion.service"}


@pytest.mark.parametrize("unit", UNITS, ids=lambda p: p.name)
def test_each_units_commands_exist_and_their_flags_are_accepted(unit: Path) -> None:
    from triscan.agent.cli import build_parser as agent_parser
    from triscan.agent.cli import join_negative_values
    from triscan.fusion.service import build_parser as fusion_parser

    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    entries = _unit(unit)
    assert {"Unit.Description", "Service.ExecStart", "Install.WantedBy"} <= set(entries)
    commands = entries["Service.ExecStart"] + entries.get("Service.ExecStartPre", [])
    for command in commands:
        argv = shlex.split(command.lstrip("-").replace("%i", "r1"))
        program = Path(argv[0]).name
        assert program in scripts, f"{unit.name}: {program} is no triscan command ({sorted(scripts)})"
        args = argv[1:]
        if program == "triscan-agent":
            parsed = agent_parser().parse_args(join_negative_values(args))
            assert parsed.robot == "r1"
        elif program == "triscan-fusion":
            assert args[0] == "serve"
            parsed = fusion_parser().parse_args(args[1:])
        else:
            raise AssertionError(f"{unit.name}: unexpected {program}")
        config = Path(parsed.config)
        assert (EXAMPLES / config.name).is_file(), f"{unit.name} reads {config}: no such example to copy"
    state = entries.get("Service.StateDirectory", [])
    assert state == ["triscan"] and "XDG_STATE_HOME=/var/lib" in entries.get("Service.Environment", [])


def test_triscan_fusion_serves_with_the_example_fusion_toml(tmp_path: Path) -> None:
    """The docs' fusion.toml (with its [zenoh] table) starts the service (it exited 2 before)."""
    port = free_tcp_port()
    (tmp_path / "fusion.toml").write_text((EXAMPLES / "fusion.toml").read_text())
    json5 = (EXAMPLES / "zenoh-fusion.json5").read_text().replace("tls/192.168.1.10:7447", f"tcp/127.0.0.1:{port}")
    (tmp_path / "zenoh-fusion.json5").write_text(json5)
    proc = subprocess.Popen([sys.executable, "-m", "triscan.fusion.service", "serve", "--config",
                             str(tmp_path / "fusion.toml"), "--insecure", "--out", str(tmp_path / "out")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert f"listening on tcp/127.0.0.1:{port} (fleet lab" in line, (line, proc.stderr.read() if
                                                                         proc.poll() is not None else "")
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert (tmp_path / "out" / "fused.ply").exists()


def test_the_readme_and_docs_point_at_the_examples() -> None:
    text = (ROOT / "README.md").read_text() + (ROOT / "docs" / "fusion.md").read_text()
    for name in ("examples/agent.toml", "examples/fusion.toml", "examples/systemd"):
        assert name in text
    assert "docs/examples" not in text
