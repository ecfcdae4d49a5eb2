"""What a robot installs: ``pip install "triscan[agent]"`` brings no Open3D, trimesh, matplotlib or
MCAP, so the agent's modules must never import them (nor the fusion or simulator packages, which
need them), and ``triscan-agent`` must run without them.

The check runs in a fresh interpreter whose import system refuses those packages (a meta path
finder that raises), so a module that pulls one in, directly or through another, fails here even
though this machine has them all. The packaging itself (the extras' dependency lists, the package
data, the licence) is checked on the wheel metadata setuptools writes for this checkout.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: what only the base station or the simulator needs (pyproject.toml [fusion] and [sim])
NOT_ON_A_ROBOT = ("open3d", "trimesh", "matplotlib", "mcap", "triscan.fusion", "triscan.sim_scenes")

_CHECK = textwrap.dedent('''
    import importlib, importlib.abc, pkgutil, sys

    BLOCKED = {blocked!r}

    class Refuse(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if any(name == b or name.startswith(b + ".") for b in BLOCKED):
                raise ImportError(f"{{name}} is not installed with triscan[agent] (imported by the agent)")
            return None

    sys.meta_path.insert(0, Refuse())
    import triscan.agent
    names = sorted(m.name for m in pkgutil.iter_modules(triscan.agent.__path__, "triscan.agent."))
    for name in names:
        importlib.import_module(name)
    print("imported", len(names), "agent modules")
    from triscan.agent.cli import main
    sys.argv = ["triscan-agent", "--help"]
    try:
        main(["--help"])
    except SystemExit as exc:
        print("--help exit", exc.code)
''')


def _run_check(blocked: tuple[str, ...]) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", _CHECK.format(blocked=blocked)], capture_output=True, text=True,
                          timeout=120)


def test_the_agent_imports_nothing_a_robot_does_not_install() -> None:
    proc = _run_check(NOT_ON_A_ROBOT)
    assert proc.returncode == 0, proc.stderr
    n = int(proc.stdout.split("imported ", 1)[1].split()[0])
    assert n >= 15, proc.stdout  # every module of agent/, not an empty package
    assert "--help exit 0" in proc.stdout and "usage: triscan-agent" in proc.stdout


def test_the_import_check_would_catch_an_agent_that_pulls_in_a_blocked_package() -> None:
    """The same check with numpy refused must fail, naming it: the finder does refuse."""
    proc = _run_check(("numpy",))
    assert proc.returncode != 0 and "numpy is not installed with triscan[agent]" in proc.stderr


def test_the_extras_split_what_each_part_needs() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]

    def names(reqs: list[str]) -> set[str]:
        return {r.split(";")[0].split("[")[0].split(">")[0].split("=")[0].split("<")[0].strip().lower()
                for r in reqs}

    base = names(project["dependencies"])
    assert base == {"numpy", "eclipse-zenoh", "cryptography"}  # what triscan.protocol imports
    agent = names(extras["agent"]) | base
    assert not agent & {"open3d", "trimesh", "matplotlib", "mcap"}
    assert {"opencv-python-headless", "pyserial", "numba"} <= agent  # numba: the tracked band (agent/stripe_band.py)
    assert {"open3d", "matplotlib", "mcap", "numba"} <= names(extras["fusion"])  # numba: the carving's kernels
    assert {"open3d", "trimesh"} <= names(extras["sim"]) and "triscan[agent]" in extras["sim"]
    assert {"dev", "agent", "fusion", "sim", "all"} <= set(extras)
    # every part's extra (a new one too, e.g. a viewer's) is in `all`; dev stays apart
    in_all = {x for r in extras["all"] if r.startswith("triscan[") for x in r[len("triscan["):-1].split(",")}
    assert in_all == set(extras) - {"all", "dev"}, in_all
    assert '".[all,dev]"' in (ROOT / "run").read_text()  # ./run setup installs everything


@pytest.mark.parametrize("package", ["agent", "fusion", "protocol", "sim_scenes", "tools"])
def test_every_package_says_it_is_typed(package: str) -> None:
    assert (ROOT / package / "py.typed").is_file()


def test_the_licence_file_is_the_declared_one() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["license"] == "Apache-2.0" and project["license-files"] == ["LICENSE"]
    text = (ROOT / "LICENSE").read_text()
    assert "Apache License" in text and "Version 2.0, January 2004" in text
    assert "END OF TERMS AND CONDITIONS" in text and len(text) > 10_000  # the full text, not a pointer


def test_the_shipped_scenes_are_package_data() -> None:
    """sim_scenes/scenes is declared, so setuptools installs it without its 'would be ignored' warning."""
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert "triscan.sim_scenes.scenes" in cfg["packages"]
    assert cfg["package-data"]["triscan.sim_scenes.scenes"] == ["*.toml"]
    assert list((ROOT / "sim_scenes" / "scenes").glob("*.toml"))
