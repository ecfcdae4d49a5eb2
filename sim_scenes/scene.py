"""Scene files: the TOML format of the simulated world, its loader and its dataclasses.

A scene is a public format (``docs/sim.md``)::

    [scene]
    name = "example"
    ambient = "office"            # "dark" | "office" | "sunlight", or a grey level on a white surface
    floor_reflectivity = 0.5
    floor_size_m = [1.5, 1.5]     # optional, x and y extent of the floor, centred on floor_center_m
    floor_center_m = [0.0, 0.0]   # optional

    [sensor]                      # optional, see triscan.sim_scenes.sensor.SensorConfig
    exposure = 1.0

    [laser]                       # optional, see triscan.sim_scenes.render.LaserConfig
    power_mw = 1.0

    [[robots]]
    id = "r1"
    x_m = 0.0
    y_m = 0.0
    yaw_deg = 0.0
    scanner = "rear"              # the scanner a bare ``--robot r1`` renders
    scanners = ["rear", "front"]  # optional, the scanners the robot carries
    # optional overrides: baseline_mm, tilt_deg, laser_height_mm, laser_power_mw

    [[objects]]
    kind = "box"                  # "box" | "cylinder" | "hole" | "ramp" | "wall"
    name = "A"                    # optional label (ground truth names it)
    x_m = -0.17
    y_m = 0.0
    z_m = 0.0                     # optional, base height (to stand on a platform)
    yaw_deg = 0.0
    size_m = [0.03, 0.05, 0.08]
    reflectivity = 0.6

    [truth]                       # free-form: the scene's true dimensions, for benchmarks and readers

Every problem is a :class:`SceneError` naming the file, the key (or line) and what is wrong.
All values are SI; angles in degrees only where the key says ``_deg``.
"""

from __future__ import annotations

import logging
import math
import re
import tomllib
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

from triscan.agent.optics import ScannerGeometry
from triscan.protocol.errors import TriscanError

log = logging.getLogger(__name__)

AMBIENT_LEVELS: dict[str, float] = {"dark": 2.0, "office": 60.0, "sunlight": 170.0}
"""Named ambient light: grey level (DN at exposure 1) of a white (reflectivity 1) surface facing the camera."""

OBJECT_KINDS = ("box", "cylinder", "hole", "ramp", "wall")
SCANNERS = ("front", "rear")


class SceneError(TriscanError):
    """A scene file that cannot be used.

    Parameters
    ----------
    source : str
        The file (or scene name) that was read.
    where : str
        The key (``robots[1].yaw_deg``) or line (``line 7``) that is wrong.
    reason : str
        What was expected and what came.
    """

    def __init__(self, source: str, where: str, reason: str) -> None:
        super().__init__(f"{source}: {where}: {reason}")
        self.source = source
        self.where = where
        self.reason = reason


@dataclass(frozen=True)
class RobotSpec:
    """A robot of the scene: its pose in ``map`` and its scanner overrides.

    Attributes
    ----------
    id : str
    x_m, y_m : float
        base_link in the map frame, metres.
    yaw_deg : float
        Heading, degrees (+ counter-clockwise seen from above).
    scanner : str
        The default scanner, ``"front"`` or ``"rear"``.
    scanners : tuple of str
        The scanners the robot carries (contains ``scanner``).
    baseline_mm, tilt_deg, laser_height_mm : float or None
        Overrides of :meth:`ScannerGeometry.default` for the default scanner.
    laser_power_mw : float or None
        Laser power override, mW.
    """

    id: str
    x_m: float
    y_m: float
    yaw_deg: float = 0.0
    scanner: str = "rear"
    scanners: tuple[str, ...] = ()
    baseline_mm: float | None = None
    tilt_deg: float | None = None
    laser_height_mm: float | None = None
    laser_power_mw: float | None = None

    @property
    def yaw_rad(self) -> float:
        return math.radians(self.yaw_deg)

    def geometry(self, scanner: str | None = None) -> ScannerGeometry:
        """The scanner geometry: the default mounting with this robot's overrides applied.

        The overrides apply to the robot's default ``scanner``; another scanner gets its default.
        """
        mount = self.scanner if scanner is None else scanner
        if mount not in SCANNERS:
            raise ValueError(f"scanner: expected 'front' or 'rear', got {mount!r}")
        base = ScannerGeometry.default(mount)
        if mount != self.scanner:
            return base
        overrides: dict[str, Any] = {}
        if self.baseline_mm is not None:
            overrides["baseline_m"] = self.baseline_mm / 1000.0
        if self.tilt_deg is not None:
            overrides["tilt_rad"] = math.radians(self.tilt_deg)
        if self.laser_height_mm is not None:
            overrides["laser_height_m"] = self.laser_height_mm / 1000.0
        return replace(base, **overrides) if overrides else base


@dataclass(frozen=True)
class ObjectSpec:
    """An object of the scene (its size and position are the ground truth).

    Attributes
    ----------
    kind : str
        ``box``, ``cylinder`` (size x = y = diameter), ``hole`` (a pit: x, y, depth),
        ``ramp`` (rising along its local +x from 0 to size z) or ``wall`` (a box).
    x_m, y_m : float
        Centre of the footprint on the floor, map frame, metres.
    yaw_deg : float
    size_m : tuple of float
        x, y, z extents, metres.
    reflectivity : float
        Lambertian albedo 0 (black) .. 1 (white).
    name : str
        Label (defaults to ``kind`` and index).
    z_m : float
        Height of the object's base above the floor, metres.
    """

    kind: str
    x_m: float
    y_m: float
    yaw_deg: float
    size_m: tuple[float, float, float]
    reflectivity: float = 0.5
    name: str = ""
    z_m: float = 0.0

    @property
    def yaw_rad(self) -> float:
        return math.radians(self.yaw_deg)


@dataclass(frozen=True)
class Scene:
    """A loaded scene.

    Attributes
    ----------
    name : str
    ambient : float
        Ambient grey level on a white surface facing the camera (names resolved), DN.
    floor_reflectivity : float
    robots, objects : tuple
    source : str
        The file it came from.
    floor_size_m, floor_center_m : tuple of float
        Extent and centre of the floor rectangle, metres.
    sensor, laser : dict
        Overrides of the sensor and laser settings (validated by their dataclasses).
    truth : dict
        The ``[truth]`` table as written.
    """

    name: str
    ambient: float
    floor_reflectivity: float
    robots: tuple[RobotSpec, ...]
    objects: tuple[ObjectSpec, ...]
    source: str = ""
    floor_size_m: tuple[float, float] = (3.0, 3.0)
    floor_center_m: tuple[float, float] = (0.0, 0.0)
    sensor: dict[str, Any] = field(default_factory=dict)
    laser: dict[str, Any] = field(default_factory=dict)
    truth: dict[str, Any] = field(default_factory=dict)

    def robot(self, robot_id: str) -> RobotSpec:
        """The robot named ``robot_id``; ``KeyError`` listing the scene's robots if none."""
        for r in self.robots:
            if r.id == robot_id:
                return r
        raise KeyError(f"scene {self.name!r}: no robot {robot_id!r} (has {[r.id for r in self.robots]})")


# --- loading ---------------------------------------------------------------------------------


def _scenes_dir() -> Any:
    return resources.files("triscan.sim_scenes") / "scenes"


def list_scenes() -> list[str]:
    """Names of the scenes shipped with the package, sorted."""
    return sorted(p.name[:-5] for p in _scenes_dir().iterdir() if p.name.endswith(".toml"))


def load_scene(name_or_path: str | Path) -> Scene:
    """Load a shipped scene by name, or a scene file by path.

    Raises
    ------
    SceneError
        If the file is missing, is not valid TOML, or has a wrong key, type or value.
    """
    text, source = _read(name_or_path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        text_msg = str(exc)
        found = re.search(r"\(at line (\d+), column (\d+)\)", text_msg)
        lineno = getattr(exc, "lineno", None) or (int(found.group(1)) if found else None)
        where = f"line {lineno}" if lineno else "syntax"
        reason = re.sub(r"\s*\(at line \d+, column \d+\)", "", getattr(exc, "msg", text_msg))
        if found:
            reason += f" (column {found.group(2)})"
        raise SceneError(source, where, f"invalid TOML: {reason}") from None
    return _parse(data, source)


def _read(name_or_path: str | Path) -> tuple[str, str]:
    s = str(name_or_path)
    path = Path(s)
    if path.suffix == ".toml" or path.is_file() or "/" in s or "\\" in s:
        try:
            return path.read_text(encoding="utf-8"), str(path)
        except OSError as exc:
            raise SceneError(str(path), "file", f"cannot be read: {exc.strerror or exc}") from None
        except UnicodeDecodeError as exc:
            raise SceneError(str(path), "file", f"expected UTF-8 text, got {exc.reason}") from None
    res = _scenes_dir() / f"{s}.toml"
    if not res.is_file():
        raise SceneError(s, "name", f"expected a scene file path or a shipped scene {list_scenes()}, got {s!r}")
    return res.read_text(encoding="utf-8"), f"{s} ({res})"


class _Table:
    """Reads the keys of one TOML table, checking types and ranges, and reports leftovers."""

    def __init__(self, source: str, where: str, data: object) -> None:
        if not isinstance(data, dict):
            raise SceneError(source, where, f"expected a table, got {type(data).__name__}")
        self.source, self.where, self.data = source, where, dict(data)
        self.used: set[str] = set()

    def _err(self, key: str, reason: str) -> SceneError:
        return SceneError(self.source, f"{self.where}.{key}" if self.where else key, reason)

    def _get(self, key: str, required: bool) -> Any:
        self.used.add(key)
        if key not in self.data:
            if required:
                raise self._err(key, "missing (required)")
            return None
        return self.data[key]

    def number(
        self, key: str, default: float | None = None, *, required: bool = False,
        lo: float = -math.inf, hi: float = math.inf, lo_open: bool = False,
    ) -> float | None:
        v = self._get(key, required)
        if v is None:
            return default
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self._err(key, f"expected a number, got {type(v).__name__} {v!r}")
        x = float(v)
        if not math.isfinite(x) or x < lo or x > hi or (lo_open and x == lo):
            lo_s = f"{'>' if lo_open else '>='} {lo:g}" if lo > -math.inf else ""
            hi_s = f"<= {hi:g}" if hi < math.inf else ""
            rng = " and ".join(s for s in (lo_s, hi_s) if s) or "finite"
            raise self._err(key, f"expected a number {rng}, got {v!r}")
        return x

    def string(self, key: str, default: str | None = None, *, required: bool = False,
               choices: tuple[str, ...] | None = None) -> str | None:
        v = self._get(key, required)
        if v is None:
            return default
        if not isinstance(v, str):
            raise self._err(key, f"expected a string, got {type(v).__name__} {v!r}")
        if choices is not None and v not in choices:
            raise self._err(key, f"expected one of {list(choices)}, got {v!r}")
        return v

    def vector(self, key: str, n: int, *, required: bool = False, positive: bool = False) -> tuple[float, ...] | None:
        v = self._get(key, required)
        if v is None:
            return None
        if (not isinstance(v, list) or len(v) != n
                or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)):
            raise self._err(key, f"expected a list of {n} numbers, got {v!r}")
        out = tuple(float(x) for x in v)
        if not all(math.isfinite(x) for x in out) or (positive and not all(x > 0 for x in out)):
            raise self._err(key, f"expected {n} finite numbers{' > 0' if positive else ''}, got {v!r}")
        return out

    def raw(self, key: str) -> Any:
        return self._get(key, False)

    def finish(self) -> None:
        extra = sorted(set(self.data) - self.used)
        if extra:
            raise self._err(extra[0], f"unknown key (expected one of {sorted(self.used)})")


_ROBOT_KEYS = ("baseline_mm", "tilt_deg", "laser_height_mm", "laser_power_mw")


def _parse(data: dict[str, Any], source: str) -> Scene:
    top = _Table(source, "", data)
    for key in ("scene", "robots", "objects", "sensor", "laser", "truth"):
        top.raw(key)
    top.finish()
    if "scene" not in data:
        raise SceneError(source, "scene", "missing (required table [scene])")
    sc = _Table(source, "scene", data["scene"])
    name = sc.string("name", required=True)
    amb_raw = sc.raw("ambient")
    if amb_raw is None:
        ambient = AMBIENT_LEVELS["office"]
    elif isinstance(amb_raw, str):
        if amb_raw not in AMBIENT_LEVELS:
            raise sc._err("ambient", f"expected one of {list(AMBIENT_LEVELS)} or a grey level 0..255, got {amb_raw!r}")
        ambient = AMBIENT_LEVELS[amb_raw]
    else:
        ambient = sc.number("ambient", lo=0.0, hi=255.0)  # type: ignore[assignment]
    floor_refl = sc.number("floor_reflectivity", 0.5, lo=0.0, hi=1.0)
    floor_size = sc.vector("floor_size_m", 2, positive=True) or (3.0, 3.0)
    floor_center = sc.vector("floor_center_m", 2) or (0.0, 0.0)
    sc.finish()

    robots = tuple(_parse_robot(source, i, r) for i, r in enumerate(_array(source, "robots", data)))
    seen: set[str] = set()
    for i, r in enumerate(robots):
        if r.id in seen:
            raise SceneError(source, f"robots[{i}].id", f"duplicate robot id {r.id!r}")
        seen.add(r.id)
    objects = tuple(_parse_object(source, i, o) for i, o in enumerate(_array(source, "objects", data)))

    sensor = _settings(source, "sensor", data.get("sensor", {}), "triscan.sim_scenes.sensor", "SensorConfig")
    laser = _settings(source, "laser", data.get("laser", {}), "triscan.sim_scenes.render", "LaserConfig")
    truth = data.get("truth", {})
    if not isinstance(truth, dict):
        raise SceneError(source, "truth", f"expected a table, got {type(truth).__name__}")
    scene = Scene(
        name=str(name), ambient=float(ambient), floor_reflectivity=float(floor_refl or 0.0),
        robots=robots, objects=objects, source=source,
        floor_size_m=(floor_size[0], floor_size[1]), floor_center_m=(floor_center[0], floor_center[1]),
        sensor=sensor, laser=laser, truth=truth,
    )
    log.debug("scene %s: %d robots, %d objects from %s", scene.name, len(robots), len(objects), source)
    return scene


def _array(source: str, key: str, data: dict[str, Any]) -> list[Any]:
    v = data.get(key, [])
    if not isinstance(v, list):
        raise SceneError(source, key, f"expected an array of tables [[{key}]], got {type(v).__name__}")
    return v


def _parse_robot(source: str, i: int, raw: object) -> RobotSpec:
    t = _Table(source, f"robots[{i}]", raw)
    rid = t.string("id", required=True)
    if not rid or not all(c.isalnum() or c in "_-" for c in str(rid)):
        raise t._err("id", f"expected a non-empty name of letters, digits, '_' or '-', got {rid!r}")
    scanner = t.string("scanner", "rear", choices=SCANNERS)
    scanners_raw = t.raw("scanners")
    if scanners_raw is None:
        scanners: tuple[str, ...] = (str(scanner),)
    else:
        if not isinstance(scanners_raw, list) or not scanners_raw or any(s not in SCANNERS for s in scanners_raw):
            raise t._err("scanners", f"expected a non-empty list of 'front' / 'rear', got {scanners_raw!r}")
        scanners = tuple(dict.fromkeys(str(s) for s in scanners_raw))
        if scanner not in scanners:
            raise t._err("scanner", f"expected one of the robot's scanners {list(scanners)}, got {scanner!r}")
    spec = RobotSpec(
        id=str(rid),
        x_m=float(t.number("x_m", required=True)),  # type: ignore[arg-type]
        y_m=float(t.number("y_m", required=True)),  # type: ignore[arg-type]
        yaw_deg=float(t.number("yaw_deg", 0.0, lo=-360.0, hi=360.0)),  # type: ignore[arg-type]
        scanner=str(scanner), scanners=scanners,
        baseline_mm=t.number("baseline_mm", lo=0.0, hi=90.0, lo_open=True),
        tilt_deg=t.number("tilt_deg", lo=-60.0, hi=60.0),
        laser_height_mm=t.number("laser_height_mm", lo=0.0, hi=100.0),
        laser_power_mw=t.number("laser_power_mw", lo=0.0, hi=5.0),
    )
    t.finish()
    try:
        spec.geometry()
    except ValueError as exc:
        raise SceneError(source, f"robots[{i}]", f"impossible scanner geometry: {exc}") from None
    return spec


def _parse_object(source: str, i: int, raw: object) -> ObjectSpec:
    t = _Table(source, f"objects[{i}]", raw)
    kind = str(t.string("kind", required=True, choices=OBJECT_KINDS))
    size = t.vector("size_m", 3, required=True, positive=True)
    assert size is not None
    if kind == "cylinder" and abs(size[0] - size[1]) > 1e-9:
        raise t._err("size_m", f"cylinder: expected x = y = diameter, got {list(size)}")
    refl_default = 0.0 if kind == "hole" else 0.5
    refl = t.number("reflectivity", refl_default, lo=0.0, hi=1.0)
    spec = ObjectSpec(
        kind=kind,
        x_m=float(t.number("x_m", required=True)),  # type: ignore[arg-type]
        y_m=float(t.number("y_m", required=True)),  # type: ignore[arg-type]
        yaw_deg=float(t.number("yaw_deg", 0.0, lo=-360.0, hi=360.0)),  # type: ignore[arg-type]
        size_m=(size[0], size[1], size[2]),
        reflectivity=float(refl),  # type: ignore[arg-type]
        name=str(t.string("name", f"{kind}{i}")),
        z_m=float(t.number("z_m", 0.0, lo=0.0, hi=10.0)),  # type: ignore[arg-type]
    )
    if kind == "hole" and spec.z_m != 0.0:
        raise t._err("z_m", f"hole: a pit is cut into the floor, expected z_m = 0, got {spec.z_m}")
    t.finish()
    return spec


def _settings(source: str, key: str, raw: object, module: str, cls_name: str) -> dict[str, Any]:
    """Validate a ``[sensor]`` / ``[laser]`` table against its settings dataclass."""
    import dataclasses
    import importlib

    t = _Table(source, key, raw)
    cls = getattr(importlib.import_module(module), cls_name)
    names = {f.name: f for f in dataclasses.fields(cls)}
    out: dict[str, Any] = {}
    for name in list(t.data):
        if name in names:
            out[name] = t.number(name)
    t.used.update(names)
    t.finish()
    try:
        cls(**out)
    except (TypeError, ValueError) as exc:
        raise SceneError(source, key, str(exc)) from None
    return out
