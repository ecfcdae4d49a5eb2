"""The command lines agree: every command's ``--help`` is plain text ending with an example, one
way to set verbosity (``--log-level``, unknown levels rejected), one way to name a scene
(``--scene``; the old ``--sim`` and positional spellings still work), and the shared Zenoh flags on
every command that talks Zenoh. Each command runs through its real ``main``."""

from __future__ import annotations

import importlib
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS: dict[str, str] = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]

#: every command and subcommand a user types, as argv after the program name
COMMANDS: list[tuple[str, list[str]]] = [(name, []) for name in SCRIPTS] + [
    ("triscan-fusion", ["serve"]), ("triscan-fusion", ["export"]), ("triscan-fusion", ["replay"]),
    ("triscan-sim", ["render"]), ("triscan-sim", ["scan"]), ("triscan-sim", ["mcu"]), ("triscan-sim", ["generate"]),
    ("triscan-calibrate", ["intrinsics"]), ("triscan-calibrate", ["laser"]), ("triscan-calibrate", ["joint"]),
    ("triscan-keys", ["init"]), ("triscan-keys", ["issue"]), ("triscan-keys", ["list"]),
    *(("triscan-bench", [name]) for name in ("stripe", "render", "accuracy", "protocol", "agent", "fusion", "align",
                                              "calibration", "obstacles", "faults")),
]
ZENOH_FLAGS = ("--connect", "--listen", "--mode", "--config", "--keys", "--insecure", "--multicast",
               "--shared-memory")


def run(capsys: pytest.CaptureFixture[str], program: str, argv: list[str]) -> tuple[int, str, str]:
    module, func = SCRIPTS[program].split(":")
    main = getattr(importlib.import_module(module), func)
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    out, err = capsys.readouterr()
    return int(rc or 0), out, err


@pytest.mark.parametrize(("program", "sub"), COMMANDS, ids=lambda x: " ".join(x) if isinstance(x, list) else x)
def test_help_is_plain_text_with_an_example(capsys: pytest.CaptureFixture[str], program: str, sub: list[str]) -> None:
    rc, out, _ = run(capsys, program, [*sub, "--help"])
    assert rc == 0
    assert out.startswith("usage: "), out[:200]
    examples = [line.strip() for line in out.splitlines() if line.strip().startswith(program)]
    assert examples, f"{program} {' '.join(sub)} --help has no example line:\n{out}"
    if sub and program != "triscan-fusion":  # a subcommand's example runs that subcommand
        assert any(x.startswith(f"{program} {sub[0]}") for x in examples), out
    for markup in ("``", ":func:", ":class:", ":mod:", "\x1b["):
        assert markup not in out, f"{program} {' '.join(sub)} --help shows {markup!r}"
    # the CA's and calibration's subcommands take it; triscan-bench takes it for every benchmark
    if (program, sub) not in (("triscan-keys", []), ("triscan-calibrate", [])) and not (
            program == "triscan-bench" and sub):
        assert "--log-level" in out


def test_fusion_help_lists_its_subcommands(capsys: pytest.CaptureFixture[str]) -> None:
    _, out, _ = run(capsys, "triscan-fusion", ["--help"])
    for line in ("serve ", "export ", "replay "):
        assert any(row.strip().startswith(line) for row in out.splitlines()), out


@pytest.mark.parametrize(("program", "argv"), [
    ("triscan-agent", ["--robot", "r1"]), ("triscan-fusion", []), ("triscan-fusion", ["export", "--out", "x"]),
    ("triscan-fusion", ["replay", "x.mcap"]), ("triscan-design", []), ("triscan-stripe", ["on.png"]),
    ("triscan-demo", []), ("triscan-sim", ["render", "--scene", "paper_table1"]), ("triscan-sim", ["generate"]),
    ("triscan-sim", ["mcu"]), ("triscan-bench", ["stripe"]), ("triscan-calibrate", ["joint"]),
    ("triscan-keys", ["list"]),
])
def test_an_invalid_log_level_is_rejected(capsys: pytest.CaptureFixture[str], program: str, argv: list[str]) -> None:
    rc, _, err = run(capsys, program, [*argv, "--log-level", "LOUD"])
    assert rc == 2
    assert "expected one of DEBUG, INFO, WARNING, ERROR, CRITICAL" in err and "'LOUD'" in err


def test_a_log_level_is_taken_in_any_case() -> None:
    from triscan.agent.cli import build_parser

    assert build_parser().parse_args(["--robot", "r1", "--log-level", "debug"]).log_level == "DEBUG"


@pytest.mark.parametrize(("program", "sub"), [("triscan-agent", []), ("triscan-fusion", []),
                                              ("triscan-fusion", ["export"])])
def test_every_command_that_talks_zenoh_has_the_shared_flags(
    capsys: pytest.CaptureFixture[str], program: str, sub: list[str]
) -> None:
    _, out, _ = run(capsys, program, [*sub, "--help"])
    for flag in ZENOH_FLAGS:
        assert flag in out, f"{program} {' '.join(sub)} lacks {flag}"


def test_one_way_to_name_a_scene_and_the_old_spellings_still_work() -> None:
    from triscan.agent.cli import build_parser as agent
    from triscan.tools.calibrate import build_parser as calibrate
    from triscan.tools.sim_render import build_parser as render
    from triscan.tools.sim_render import scene_of

    for argv in (["--robot", "r1", "--scene", "arena"], ["--robot", "r1", "--sim", "arena"]):
        assert agent().parse_args(argv).sim == "arena"
    for argv in (["laser", "--scene", "arena"], ["laser", "--sim", "arena"]):
        assert calibrate().parse_args(argv).sim == "arena"
    assert scene_of(render().parse_args(["--scene", "arena"])) == "arena"
    assert scene_of(render().parse_args(["arena"])) == "arena"  # the positional, as scripts have it
    with pytest.raises(ValueError, match="two scenes named"):
        scene_of(render().parse_args(["arena", "--scene", "corridor"]))
    with pytest.raises(ValueError, match="no scene: give --scene"):
        scene_of(render().parse_args([]))
