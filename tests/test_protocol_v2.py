"""Wire version 2: Profile ray origins, the obstacle record (verdict, dimensions, needs), reading version 1."""

from __future__ import annotations

import dataclasses
import json
import math
import struct
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from triscan.protocol import (
    DIMENSION_KNOWN,
    OBSTACLES_FORMAT,
    VERDICTS,
    VERSION,
    DecodeError,
    Dimension,
    FieldError,
    Need,
    Obstacle,
    ObstacleSummary,
    Profile,
    decode,
    encode,
    profile_size,
)
from triscan.protocol.codec import (
    _KINDS,
    _SCHEMAS_V1,
    HEADER,
    MAGIC,
    PROFILE_FIXED_SIZE,
    PROFILE_FIXED_SIZE_V1,
    PROFILE_FIXED_SIZE_V2,
)
from triscan.protocol.messages import OBSTACLE_FIELDS, OBSTACLE_JSON_KEYS, OBSTACLE_JSON_KEYS_V2, v1_verdict
from triscan.protocol.samples import NOMINAL_ORIGINS_M, example_messages, random_profile

GOLDEN_V1 = Path(__file__).parent / "data" / "protocol"
EXAMPLES = example_messages(2)
SUMMARY = EXAMPLES["obstacle_summary"]
assert isinstance(SUMMARY, ObstacleSummary)
GATE, TRENCH, STEP, WALL = SUMMARY.obstacles


def _decode_error(data: bytes) -> DecodeError:
    with pytest.raises(DecodeError) as info:
        decode(data)
    return info.value


def _patch(data: bytes, offset: int, fmt: str, *values: object) -> bytes:
    buf = bytearray(data)
    struct.pack_into(fmt, buf, offset, *values)
    return bytes(buf)


def as_v1_profile(data: bytes) -> bytes:
    """A version-2..4 Profile's bytes as version 1 wrote them: no origins (and no version-4
    exposure), ``reserved`` for flags."""
    tail = data[432:440] + data[456:] if data[4] >= 4 else data[432:]
    buf = bytearray(data[:384] + tail)
    buf[4] = 1
    buf[391] = 0
    struct.pack_into("<I", buf, 8, len(buf) - 12)
    return bytes(buf)


def encode_v1(msg: Any) -> bytes:
    """The version-1 field writer (gone from the codec, which writes version 2 only).

    ``msg`` is anything with the attributes of the version-1 schema (a SimpleNamespace for an
    obstacle, whose ``extra`` carries what version 1 had no field for).
    """

    def write(out: bytearray, obj: Any, cls: type) -> None:
        for name, kind in _SCHEMAS_V1[cls]:
            value = getattr(obj, name)
            if kind == "obstacle_list":
                out.extend(struct.pack("<H", len(value)))
                for ob in value:
                    write(out, ob, Obstacle)
            else:
                _KINDS[kind][0](out, value)

    out = bytearray(HEADER.pack(MAGIC, 1, ObstacleSummary.TYPE, 0, 0))
    write(out, msg, ObstacleSummary)
    struct.pack_into("<I", out, 8, len(out) - 12)
    return bytes(out)


def v1_obstacle(**change: Any) -> SimpleNamespace:
    """A version-1 obstacle record as today's fusion service sends it (heading etc. in extra)."""
    fields: dict[str, Any] = dict(
        id=5, kind="step", x_m=0.5, y_m=0.2, height_mm=62.0, width_mm=300.0, length_mm=150.0,
        robots_needed=2, feasible=True, rule="step 62 mm: N = 2", bridge_robots=None,
        top_depth_known=True, observed_by=("r1",), points=90, confidence=0.5,
        extra={"heading_deg": 12.5, "voxels": 40, "top_depth_mm": 150.0, "organism_width": None},
    )  # fmt: skip
    fields.update(change)
    return SimpleNamespace(**fields)


def v1_summary(*obstacles: SimpleNamespace) -> bytes:
    return encode_v1(SimpleNamespace(fleet="lab", seq=3, time_ns=10, obstacles=obstacles))


# ============================================================================= Profile
@pytest.fixture
def profile() -> Profile:
    return random_profile(np.random.default_rng(7), 640, robot_id="robot1", seq=11)


def test_random_profile_has_the_nominal_origins_by_default() -> None:
    rear = random_profile(np.random.default_rng(0), 10)
    assert (rear.camera_origin_m, rear.laser_origin_m) == ((-0.05, 0.0, 0.03), (-0.05, 0.0, 0.07))
    front = random_profile(np.random.default_rng(0), 10, scanner="front")
    assert (front.camera_origin_m, front.laser_origin_m) == NOMINAL_ORIGINS_M["front"]
    bare = random_profile(np.random.default_rng(0), 10, origins=False)
    assert bare.camera_origin_m is None and bare.laser_origin_m is None and not bare.has_origins
    assert dataclasses.replace(bare, camera_origin_m=rear.camera_origin_m, laser_origin_m=rear.laser_origin_m) == rear


def test_origins_are_normalised_to_tuples_of_floats(profile: Profile) -> None:
    p = dataclasses.replace(profile, camera_origin_m=np.array([0.1, 0.0, 0.02]), laser_origin_m=[1, 2, np.float32(3)])
    assert p.camera_origin_m == (0.1, 0.0, 0.02) and p.laser_origin_m == (1.0, 2.0, 3.0)
    assert all(type(v) is float for v in (*p.camera_origin_m, *p.laser_origin_m))
    assert decode(encode(p)) == p


@pytest.mark.parametrize(
    ("change", "field", "match"),
    [
        ({"laser_origin_m": None}, "laser_origin_m", "both ray origins or neither"),
        ({"camera_origin_m": None}, "camera_origin_m", "both ray origins or neither"),
        ({"camera_origin_m": (0.0, math.nan, 0.0)}, "camera_origin_m[1]", "finite"),
        ({"laser_origin_m": (0.0, 0.0, math.inf)}, "laser_origin_m[2]", "finite"),
        ({"laser_origin_m": (10.5, 0.0, 0.0)}, "laser_origin_m[0]", r"\[-10, 10\]"),
        ({"camera_origin_m": (0.0, -11.0, 0.0)}, "camera_origin_m[1]", r"\[-10, 10\]"),
        ({"camera_origin_m": (0.0, 0.0)}, "camera_origin_m", "3 coordinates"),
        ({"camera_origin_m": np.zeros((1, 3))}, "camera_origin_m", r"shape \(1, 3\)"),
        ({"camera_origin_m": "abc"}, "camera_origin_m", "3 coordinates"),
        ({"laser_origin_m": (0.0, True, 0.0)}, "laser_origin_m[1]", "finite number, got bool"),
    ],
)
def test_origin_construction_rejects(profile: Profile, change: dict[str, object], field: str, match: str) -> None:
    with pytest.raises(FieldError, match=match) as info:
        dataclasses.replace(profile, **change)
    assert info.value.field == field


def test_origins_at_the_limit_are_accepted(profile: Profile) -> None:
    p = dataclasses.replace(profile, camera_origin_m=(10.0, -10.0, 0.0), laser_origin_m=(-10.0, 10.0, 10.0))
    assert decode(encode(p)) == p


def test_v2_profile_bytes_with_and_without_origins(profile: Profile) -> None:
    data = encode(profile)
    assert data[4] == 4 and PROFILE_FIXED_SIZE == 456 and PROFILE_FIXED_SIZE % 8 == 0  # version 4: v2's + exposure
    assert PROFILE_FIXED_SIZE_V2 == 440
    assert struct.unpack_from("<6d", data, 384) == (*profile.camera_origin_m, *profile.laser_origin_m)  # type: ignore[misc]
    assert data[439] == 0x01
    bare = dataclasses.replace(profile, camera_origin_m=None, laser_origin_m=None)
    raw = encode(bare)
    assert raw[384:432] == bytes(48) and raw[439] == 0
    assert len(raw) == len(data) == profile_size(640, "robot1", profile.calibration_id)
    out = decode(raw)
    assert out == bare and out.camera_origin_m is None and out.laser_origin_m is None


def test_profile_sizes_per_version() -> None:
    assert profile_size(640, "r1", "cal-r1-2026-12-01") == 9_435  # a 640-point Profile, version 4
    assert profile_size(640, "r1", "cal-r1-2026-12-01", version=3) == 9_419
    assert profile_size(640, "r1", "cal-r1-2026-12-01", version=2) == 9_419
    assert profile_size(640, "r1", "cal-r1-2026-12-01", version=1) == 9_371
    assert PROFILE_FIXED_SIZE - PROFILE_FIXED_SIZE_V1 == 64


@pytest.mark.parametrize(("flags", "field"), [(0x04, "flags"), (0x05, "flags"), (0x81, "flags"), (0xFF, "flags")])
def test_unknown_profile_flag_bits_are_rejected(profile: Profile, flags: int, field: str) -> None:
    err = _decode_error(_patch(encode(profile), 439, "<B", flags))
    assert err.field == field and "bits 0 (origins) and 1 (exposure)" in err.reason and "439" in err.reason


@pytest.mark.parametrize(
    ("offset", "field"), [(384, "camera_origin_m"), (400, "camera_origin_m"), (408, "laser_origin_m"),
                          (431, "laser_origin_m")],
)  # fmt: skip
def test_origin_bytes_must_be_zero_when_the_flag_is_clear(profile: Profile, offset: int, field: str) -> None:
    bare = encode(dataclasses.replace(profile, camera_origin_m=None, laser_origin_m=None))
    err = _decode_error(_patch(bare, offset, "<B", 0x80))  # the sign bit of -0.0 is enough
    assert err.field == field and "zero bytes" in err.reason and "flags bit 0" in err.reason
    # the same origins with the flag set decode, and the flag cleared under present origins does not
    assert decode(_patch(encode(profile), 439, "<B", 1)) == profile
    assert _decode_error(_patch(encode(profile), 439, "<B", 0)).field == "camera_origin_m"


@pytest.mark.parametrize(
    ("offset", "value", "field"),
    [(384, math.nan, "camera_origin_m[0]"), (400, -math.inf, "camera_origin_m[2]"), (408, 12.0, "laser_origin_m[0]"),
     (424, -10.000001, "laser_origin_m[2]")],
)  # fmt: skip
def test_present_origins_are_checked(profile: Profile, offset: int, value: float, field: str) -> None:
    assert _decode_error(_patch(encode(profile), offset, "<d", value)).field == field


def test_v1_profiles_still_decode_without_origins(profile: Profile) -> None:
    v1 = as_v1_profile(encode(profile))
    assert len(v1) == profile_size(640, "robot1", profile.calibration_id, version=1)
    out = decode(v1)
    assert out == dataclasses.replace(profile, camera_origin_m=None, laser_origin_m=None)
    raw = np.frombuffer(v1, np.uint8)
    assert np.shares_memory(out.points, raw) and not out.points.flags.writeable  # zero-copy in v1 too
    assert encode(out)[4] == 4


@pytest.mark.parametrize(
    ("offset", "fmt", "value", "field"),
    [(391, "<B", 1, "reserved"), (388, "<B", 2, "scanner"), (384, "<I", 9, "n_points"),
     (392, "<f", math.nan, "points")],
)  # fmt: skip
def test_v1_profile_errors_at_the_v1_offsets(offset: int, fmt: str, value: object, field: str) -> None:
    data = (GOLDEN_V1 / "profile.bin").read_bytes()
    assert _decode_error(_patch(data, offset, fmt, value)).field == field


def test_truncated_profiles_per_version(profile: Profile) -> None:
    for data, size in ((encode(profile), 456), (as_v1_profile(encode(profile)), 392)):
        short = _patch(data[: size - 1], 8, "<I", size - 13)
        err = _decode_error(short)
        assert err.field == "length" and f">= {size} bytes" in err.reason


def test_encode_writes_version_4_for_every_type() -> None:
    assert VERSION == 4
    for msg in EXAMPLES.values():
        assert encode(msg)[4] == 4


# ============================================================================= Dimension and Need
@pytest.mark.parametrize(
    ("kwargs", "field", "match"),
    [
        ({"known": "guessed"}, "known", "expected one of"),
        ({"known": None}, "known", "expected one of"),
        ({"name": "Height"}, "name", "lowercase identifier"),
        ({"name": "top depth"}, "name", "lowercase identifier"),
        ({"name": ""}, "name", "lowercase identifier"),
        ({"value_mm": None}, "value_mm", "expected a value when known is 'measured'"),
        ({"value_mm": math.nan}, "value_mm", "finite"),
        ({"uncertainty_mm": -0.1}, "uncertainty_mm", r"\[0, inf\]"),
        ({"uncertainty_mm": math.inf}, "uncertainty_mm", "finite"),
        ({"known": "min", "uncertainty_mm": 1.0}, "uncertainty_mm", "expected 0 when known is 'min'"),
        ({"known": "max", "uncertainty_mm": 1.0}, "uncertainty_mm", "expected 0 when known is 'max'"),
        ({"known": "unknown"}, "value_mm", "expected None when known is 'unknown'"),
    ],
)
def test_dimension_rejects(kwargs: dict[str, Any], field: str, match: str) -> None:
    base: dict[str, Any] = {"name": "height", "known": "measured", "value_mm": 79.2, "uncertainty_mm": 3.5}
    with pytest.raises(FieldError, match=match) as info:
        Dimension(**{**base, **kwargs})
    assert info.value.field == field


def test_dimensions_of_each_kind() -> None:
    assert DIMENSION_KNOWN == ("measured", "min", "max", "unknown")
    assert Dimension("top_depth", "unknown") == Dimension("top_depth", "unknown", None, 0.0)
    assert Dimension("depth", "min", 35).value_mm == 35.0
    assert Dimension("height", "measured", 79.2, 3.5).to_json() == {
        "known": "measured", "value_mm": 79.2, "uncertainty_mm": 3.5}  # fmt: skip


@pytest.mark.parametrize(
    ("kwargs", "field", "match"),
    [
        ({"joint_lo_deg": 10.0, "joint_hi_deg": 5.0}, "joint_hi_deg", "expected >= joint_lo_deg 10"),
        ({"joint_lo_deg": -91.0}, "joint_lo_deg", r"\[-90, 90\]"),
        ({"joint_hi_deg": 90.5}, "joint_hi_deg", r"\[-90, 90\]"),
        ({"joint_lo_deg": math.nan}, "joint_lo_deg", "finite"),
        ({"yaw_rad": 3.2}, "yaw_rad", r"\[-3.14159, 3.14159\]"),
        ({"x_m": math.inf}, "x_m", "finite"),
        ({"y_m": "1"}, "y_m", "finite number"),
        ({"what": ""}, "what", "1-255 bytes"),
        ({"what": "top\ndepth"}, "what", "printable"),
        ({"what": "x" * 256}, "what", "at most 255"),
        ({"what": 3}, "what", "expected str"),
    ],
)
def test_need_rejects(kwargs: dict[str, Any], field: str, match: str) -> None:
    base: dict[str, Any] = {"what": "top depth", "x_m": 0.0, "y_m": -1.2, "yaw_rad": -1.5,
                            "joint_lo_deg": 0.0, "joint_hi_deg": 30.0}  # fmt: skip
    with pytest.raises(FieldError, match=match) as info:
        Need(**{**base, **kwargs})
    assert info.value.field == field


def test_need_json_form() -> None:
    need = Need("top depth", 0.0, -1.2, -1.5, 0.0, 30.0)
    assert need.to_json() == {"what": "top depth",
                              "view": {"x_m": 0.0, "y_m": -1.2, "yaw_rad": -1.5, "joint_deg": [0.0, 30.0]}}  # fmt: skip
    assert Need.from_json(need.to_json()) == need
    assert Need("a", 0, 0, 0, 10, 10).joint_lo_deg == 10.0  # lo == hi: one angle


# ============================================================================= Obstacle
def test_verdicts_and_obstacle_fields_in_order() -> None:
    assert VERDICTS == ("drive", "climb", "bridge", "pass", "impassable", "unknown")
    names = [f.name for f in dataclasses.fields(Obstacle)]
    assert names == [*OBSTACLE_JSON_KEYS, "verdict", "robots_needed_min", "heading_deg", "voxels", "top_depth_mm",
                     "organism_width", "open_confirmed", "dimensions", "needs", "extra"]  # fmt: skip
    assert set(OBSTACLE_FIELDS) == set(names) - {"extra"}


def test_obstacle_defaults_leave_an_undecided_obstacle() -> None:
    o = Obstacle(id=1, kind="obstacle", x_m=0.0, y_m=0.0, height_mm=10.0, width_mm=5.0, length_mm=5.0,
                 robots_needed=None, feasible=None, rule="not decided yet")  # fmt: skip
    assert (o.verdict, o.robots_needed_min, o.heading_deg, o.voxels, o.top_depth_mm, o.organism_width,
            o.open_confirmed, o.dimensions, o.needs, o.extra) == ("unknown", None, 0.0, 0, None, None, None, (), (), {})


@pytest.mark.parametrize(
    ("obstacle", "change", "field", "match"),
    [
        (GATE, {"verdict": "fly"}, "verdict", "expected one of"),
        (GATE, {"verdict": None}, "verdict", "expected one of"),
        (GATE, {"verdict": "unknown"}, "robots_needed", "expected None while verdict is 'unknown'"),
        (STEP, {"feasible": True}, "feasible", "expected None while verdict is 'unknown'"),
        (STEP, {"robots_needed": 3}, "robots_needed", "expected None while verdict is 'unknown'"),
        (WALL, {"robots_needed": 4}, "robots_needed", "expected None when verdict is 'impassable'"),
        (WALL, {"feasible": True}, "feasible", "expected False when verdict is 'impassable'"),
        (WALL, {"feasible": None}, "feasible", "expected False when verdict is 'impassable'"),
        (TRENCH, {"feasible": None}, "feasible", "expected True or False with verdict 'bridge'"),
        (TRENCH, {"robots_needed_min": 4}, "robots_needed_min", "expected <= robots_needed 3"),
        (TRENCH, {"robots_needed_min": -1}, "robots_needed_min", "integer in"),
        (GATE, {"feasible": 1}, "feasible", "expected a bool"),
        (GATE, {"heading_deg": math.nan}, "heading_deg", "finite"),
        (GATE, {"voxels": -1}, "voxels", "integer in"),
        (GATE, {"voxels": 1 << 32}, "voxels", "integer in"),
        (STEP, {"top_depth_mm": -1.0}, "top_depth_mm", r"\[0, inf\]"),
        (GATE, {"organism_width": -1}, "organism_width", "integer in"),
        (GATE, {"open_confirmed": "yes"}, "open_confirmed", "expected a bool"),
        (GATE, {"dimensions": ({"name": "width"},)}, "dimensions[0]", "expected Dimension"),
        (GATE, {"dimensions": Dimension("width", "unknown")}, "dimensions", "expected a sequence"),
        (STEP, {"dimensions": (*STEP.dimensions, Dimension("height", "min", 70.0))}, "dimensions[4].name",
         "unique names, got 'height' again"),
        (STEP, {"needs": ("top depth",)}, "needs[0]", "expected Need"),
        (GATE, {"extra": {"verdict": "pass"}}, "extra", "named fields"),
        (GATE, {"extra": {"heading_deg": 1.0}}, "extra", "named fields"),
        (GATE, {"extra": {"dimensions": {}}}, "extra", "named fields"),
    ],
)  # fmt: skip
def test_obstacle_rejects(obstacle: Obstacle, change: dict[str, Any], field: str, match: str) -> None:
    with pytest.raises(FieldError, match=match) as info:
        dataclasses.replace(obstacle, **change)
    assert info.value.field == field


def test_decided_verdicts_take_feasible_true_or_false() -> None:
    for verdict in ("drive", "climb", "bridge", "pass"):
        for feasible in (True, False):
            o = dataclasses.replace(TRENCH, verdict=verdict, feasible=feasible)
            assert decode(encode(dataclasses.replace(SUMMARY, obstacles=(o,)))) == dataclasses.replace(
                SUMMARY, obstacles=(o,))  # fmt: skip
    assert dataclasses.replace(WALL, verdict="climb").robots_needed is None  # infeasible climb: no count


def test_obstacle_json_order_and_forms() -> None:
    entry = STEP.to_json()
    assert list(entry) == [*OBSTACLE_JSON_KEYS, *OBSTACLE_JSON_KEYS_V2]
    assert entry["dimensions"] == {
        "height": {"known": "measured", "value_mm": 79.2, "uncertainty_mm": 3.5},
        "width": {"known": "min", "value_mm": 600.0, "uncertainty_mm": 0.0},
        "length": {"known": "max", "value_mm": 300.0, "uncertainty_mm": 0.0},
        "top_depth": {"known": "unknown", "value_mm": None, "uncertainty_mm": 0.0},
    }
    view = {"x_m": 0.0, "y_m": -1.2, "yaw_rad": -1.5, "joint_deg": [0.0, 30.0]}
    assert entry["needs"][0] == {"what": "top depth", "view": view}
    assert (entry["verdict"], entry["robots_needed_min"], entry["feasible"]) == ("unknown", 3, None)
    trench = TRENCH.to_json()
    assert list(trench)[-1] == "floor_seen"  # extra last
    unrounded = dataclasses.replace(GATE, x_m=1.23456789012345).to_json()
    assert unrounded["x_m"] == 1.23456789012345
    for o in SUMMARY.obstacles:
        assert Obstacle.from_json(json.loads(json.dumps(o.to_json()))) == o


def test_unknown_keys_go_to_extra() -> None:
    entry = {**GATE.to_json(), "slope_deg": 12.5, "tags": ["a"]}
    assert Obstacle.from_json(entry).extra == {"slope_deg": 12.5, "tags": ["a"]}


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"needs": [{"what": "far edge", "view": {"x_m": 0, "y_m": 0, "yaw_rad": 0, "joint_deg": [5, -5]}}]},
         "needs[0].joint_hi_deg"),
        ({"needs": [{"what": "far edge", "view": {"x_m": 0, "y_m": 0, "yaw_rad": 0, "joint_deg": 5}}]},
         "needs[0].view.joint_deg"),
        ({"needs": [{"what": "far edge", "view": {"x_m": 0, "y_m": 0, "yaw_rad": 0}}]}, "needs[0].view.joint_deg"),
        ({"needs": [{"what": "far edge", "view": {"x_m": 0, "y_m": 0, "yaw_rad": 0, "joint_deg": [0, 1], "z": 1}}]},
         "needs[0].view.z"),
        ({"needs": [{"view": {}}]}, "needs[0].what"),
        ({"needs": {"what": "x"}}, "needs"),
        ({"dimensions": {"height": {"known": "roughly", "value_mm": 1.0}}}, "dimensions.height.known"),
        ({"dimensions": {"height": {"value_mm": 1.0}}}, "dimensions.height.known"),
        ({"dimensions": {"height": {"known": "min", "value_mm": 1.0, "sigma": 2}}}, "dimensions.height.sigma"),
        ({"dimensions": {"Height": {"known": "unknown"}}}, "dimensions.Height.name"),
        ({"dimensions": [{"known": "unknown"}]}, "dimensions"),
        ({"verdict": "maybe"}, "verdict"),
        ({"observed_by": "r1"}, "observed_by"),
    ],
)  # fmt: skip
def test_from_json_names_the_bad_key(change: dict[str, Any], field: str) -> None:
    with pytest.raises(FieldError) as info:
        Obstacle.from_json({**GATE.to_json(), **change})
    assert info.value.field == field


# ----------------------------------------------------------------------------- format 1 entries
def _v1_entry(**change: Any) -> dict[str, Any]:
    """An obstacles.json entry of format 1, as today's fusion service writes it."""
    entry: dict[str, Any] = {
        "id": 4, "kind": "step", "x_m": 0.5, "y_m": 0.2, "height_mm": 62.0, "width_mm": 300.0,
        "length_mm": 150.0, "robots_needed": 2, "feasible": True, "rule": "step 62 mm: N = 2",
        "bridge_robots": None, "top_depth_known": True, "observed_by": ["r1", "r2"], "points": 120,
        "confidence": 0.8, "heading_deg": 12.5, "voxels": 40, "top_depth_mm": 150.0, "organism_width": None,
    }  # fmt: skip
    entry.update(change)
    return entry


def test_a_format_1_entry_maps_its_extra_keys_onto_the_fields() -> None:
    o = Obstacle.from_json(_v1_entry(floor_seen=False))
    assert (o.heading_deg, o.voxels, o.top_depth_mm, o.organism_width) == (12.5, 40, 150.0, None)
    assert o.verdict == "climb" and o.extra == {"floor_seen": False}
    assert o.dimensions == () and o.needs == () and o.robots_needed_min is None
    assert Obstacle.from_json(o.to_json()) == o  # and it is written back as format 2


@pytest.mark.parametrize(
    ("kind", "robots_needed", "feasible", "verdict"),
    [
        ("gateway", 1, True, "pass"), ("gateway", 3, True, "pass"), ("gateway", None, False, "impassable"),
        ("hole", 1, True, "drive"), ("trench", 1, True, "drive"), ("trench", 4, True, "bridge"),
        ("hole", 2, False, "bridge"), ("trench", None, False, "impassable"),
        ("step", 1, True, "drive"), ("step", 5, True, "climb"), ("wall", 3, False, "climb"),
        ("obstacle", 0, True, "drive"), ("ramp", 2, True, "climb"), ("step", None, False, "impassable"),
        ("step", None, None, "unknown"),
    ],
)  # fmt: skip
def test_format_1_verdicts(kind: str, robots_needed: int | None, feasible: bool | None, verdict: str) -> None:
    assert v1_verdict(kind, robots_needed, feasible) == verdict
    entry = _v1_entry(kind=kind, robots_needed=robots_needed, feasible=feasible)
    o = Obstacle.from_json(entry)
    assert (o.verdict, o.robots_needed, o.feasible) == (verdict, robots_needed, feasible)


def test_a_format_1_entry_without_a_verdict_to_map_to_is_refused() -> None:
    with pytest.raises(FieldError, match="version 1 has no verdict") as info:
        Obstacle.from_json(_v1_entry(robots_needed=None, feasible=True))
    assert info.value.field == "feasible"


# ----------------------------------------------------------------------------- ObstacleSummary JSON
def test_summary_json_format_2() -> None:
    doc = SUMMARY.to_json()
    assert OBSTACLES_FORMAT == 2
    assert list(doc) == ["format", "fleet", "frame_id", "stamp_ns", "seq", "obstacles"]
    assert (doc["format"], doc["fleet"], doc["frame_id"], doc["stamp_ns"], doc["seq"]) == (
        2, "lab", "map", SUMMARY.time_ns, 7)  # fmt: skip
    assert ObstacleSummary.from_json(json.loads(json.dumps(doc))) == SUMMARY
    odom = dataclasses.replace(SUMMARY, frame_id="odom")
    assert ObstacleSummary.from_json(odom.to_json()).frame_id == "odom"


def test_summary_json_format_1_gets_defaults() -> None:
    doc = {"obstacles": [_v1_entry(id=1), _v1_entry(id=2, kind="trench", robots_needed=3)]}
    s = ObstacleSummary.from_json(doc)
    assert (s.fleet, s.seq, s.time_ns, s.frame_id) == ("default", 0, 0, "map")
    assert [o.verdict for o in s.obstacles] == ["climb", "bridge"]
    assert ObstacleSummary.from_json({"format": 1, "obstacles": []}).obstacles == ()


@pytest.mark.parametrize(
    ("doc", "field"),
    [
        ({"format": 3, "obstacles": []}, "format"),
        ({"format": "2", "obstacles": []}, "format"),
        ({"format": True, "obstacles": []}, "format"),
        ({"format": 2, "fleet": "lab", "frame_id": "map", "seq": 1, "obstacles": []}, "stamp_ns"),
        ({"format": 2, "fleet": "lab", "stamp_ns": 0, "seq": 1, "obstacles": []}, "frame_id"),
        ({"format": 2, "fleet": "lab", "frame_id": "map", "stamp_ns": 0, "seq": -1, "obstacles": []}, "seq"),
        ({"format": 2, "fleet": "lab", "frame_id": "a/b", "stamp_ns": 0, "seq": 1, "obstacles": []}, "frame_id"),
        ({"obstacles": {}}, "obstacles"),
        ({}, "obstacles"),
        ({"obstacles": [{"id": 1}]}, "obstacles[0].kind"),
        ({"obstacles": [_v1_entry(), _v1_entry(verdict="unknown")]}, "obstacles[1].robots_needed"),
    ],
)  # fmt: skip
def test_summary_from_json_rejects(doc: dict[str, Any], field: str) -> None:
    with pytest.raises(FieldError) as info:
        ObstacleSummary.from_json(doc)
    assert info.value.field == field


@pytest.mark.parametrize(
    ("frame", "ok"), [("map", True), ("odom", True), ("robot1.odom", True), ("a" * 255, True), ("a" * 256, False),
                      ("", False), ("a/b", False), ("_map", False), ("m p", False), ("map*", False)],
)  # fmt: skip
def test_frame_id(frame: str, ok: bool) -> None:
    if ok:
        s = dataclasses.replace(SUMMARY, frame_id=frame)
        assert decode(encode(s)).frame_id == frame  # type: ignore[union-attr]
    else:
        with pytest.raises(FieldError) as info:
            dataclasses.replace(SUMMARY, frame_id=frame)
        assert info.value.field == "frame_id"


# ============================================================================= Obstacle on the wire
def _at(data: bytes, needle: bytes, start: int = 0) -> int:
    at = data.index(needle, start)
    assert data.count(needle) >= 1
    return at


def _swap(data: bytes, old: bytes, new: bytes, start: int = 0) -> bytes:
    """Replace one string field's bytes (same length) found after ``start``."""
    assert len(old) == len(new)
    at = _at(data, old, start)
    return data[:at] + new + data[at + len(old) :]


def test_v2_summary_layout_starts_with_frame_id() -> None:
    data = encode(SUMMARY)
    pos = 12
    assert data[pos] == 3 and data[pos + 1 : pos + 4] == b"lab"
    pos += 4 + 8 + 8
    assert data[pos] == 3 and data[pos + 1 : pos + 4] == b"map"
    assert struct.unpack_from("<H", data, pos + 4)[0] == 4


def test_wire_errors_name_the_nested_field() -> None:
    data = encode(SUMMARY)
    step_at = _at(data, b"step 79 mm")
    assert _decode_error(_swap(data, b"unknown", b"UNKNOWN", step_at)).field == "obstacles[2].verdict"
    assert _decode_error(_swap(data, b"measured", b"measureX", step_at)).field == "obstacles[2].dimensions[0].known"
    assert _decode_error(_swap(data, b"length", b"Length", step_at)).field == "obstacles[2].dimensions[2].name"
    dup = _swap(data, b"length", b"height", step_at)
    err = _decode_error(dup)
    assert err.field == "obstacles[2].dimensions[2].name" and "again" in err.reason
    wall_at = _at(data, b"wall 400")
    verdict = b"\x0aimpassable"  # the str8, not the rule's words
    assert _decode_error(_swap(data, verdict, b"\x0aimpossible", wall_at)).field == "obstacles[3].verdict"


def test_wire_need_with_lo_above_hi() -> None:
    data = encode(SUMMARY)
    at = _at(data, b"\x09top depth") + 10 + 3 * 8  # what, x, y, yaw, then lo and hi
    assert struct.unpack_from("<2d", data, at) == (0.0, 30.0)
    err = _decode_error(_patch(data, at, "<d", 45.0))
    assert err.field == "obstacles[2].needs[0].joint_hi_deg"


def _verdict_field_end(data: bytes, verdict: bytes, start: int) -> int:
    """Offset just after the str8 verdict of the obstacle whose rule is at ``start``."""
    at = data.index(bytes([len(verdict)]) + verdict, start)
    return at + 1 + len(verdict)


def test_wire_optional_fields_are_checked() -> None:
    data = encode(SUMMARY)
    # the wall: verdict, robots_needed_min opt_u32, heading f64, voxels u32, top_depth_mm opt_f64
    at = _verdict_field_end(data, b"impassable", _at(data, b"wall 400")) + 5 + 8 + 4
    assert struct.unpack_from("<Bd", data, at) == (1, 20.0)
    assert _decode_error(_patch(data, at, "<B", 2)).field == "obstacles[3].top_depth_mm"
    assert decode(_patch(data, at, "<Bd", 0, 0.0)).obstacles[3].top_depth_mm is None  # type: ignore[union-attr]
    err = _decode_error(_patch(data, at, "<Bd", 0, 20.0))
    assert err.field == "obstacles[3].top_depth_mm" and "zero bytes" in err.reason
    assert _decode_error(_patch(data, at, "<Bd", 1, -1.0)).field == "obstacles[3].top_depth_mm"
    assert _decode_error(_patch(data, at, "<Bd", 1, math.nan)).field == "obstacles[3].top_depth_mm"
    # the gateway: open_confirmed opt_bool after organism_width
    at = _verdict_field_end(data, b"pass", _at(data, b"gateway 85")) + 5 + 8 + 4 + 9 + 5
    assert data[at] == 1
    assert _decode_error(_patch(data, at, "<B", 7)).field == "obstacles[0].open_confirmed"


def test_wire_feasible_is_opt_bool_and_checked_against_the_verdict() -> None:
    data = encode(SUMMARY)
    rule = b"step 79 mm"
    at = data.index(rule) - 2 - 1  # str16 length before the rule, and feasible before that
    assert data[at] == 255  # null
    err = _decode_error(_patch(data, at, "<B", 1))
    assert err.field == "obstacles[2].feasible" and "unknown" in err.reason
    assert _decode_error(_patch(data, at, "<B", 3)).field == "obstacles[2].feasible"


def test_v2_obstacle_with_nothing_optional_round_trips() -> None:
    o = Obstacle(id=9, kind="hole", x_m=0.0, y_m=0.0, height_mm=0.0, width_mm=0.0, length_mm=0.0,
                 robots_needed=None, feasible=None, rule="")  # fmt: skip
    s = ObstacleSummary(fleet="f", seq=0, time_ns=0, obstacles=(o,))
    assert decode(encode(s)) == s


# ----------------------------------------------------------------------------- version 1 summaries
def test_v1_summary_records_are_mapped_like_format_1_entries() -> None:
    gate = v1_obstacle(id=1, kind="gateway", robots_needed=1, top_depth_known=None,
                       extra={"heading_deg": 90.0, "voxels": 7, "top_depth_mm": None, "organism_width": 2,
                              "floor_seen": True})  # fmt: skip
    wall = v1_obstacle(id=2, kind="wall", robots_needed=None, feasible=False, extra={})
    msg = decode(v1_summary(gate, wall, v1_obstacle(id=3)))
    assert isinstance(msg, ObstacleSummary) and msg.frame_id == "map" and (msg.fleet, msg.seq) == ("lab", 3)
    g, w, s = msg.obstacles
    assert (g.verdict, g.heading_deg, g.voxels, g.organism_width, g.extra) == ("pass", 90.0, 7, 2, {"floor_seen": True})
    assert (w.verdict, w.heading_deg, w.voxels) == ("impassable", 0.0, 0)
    assert (s.verdict, s.top_depth_mm, s.robots_needed) == ("climb", 150.0, 2)
    assert decode(encode(msg)) == msg


def test_v1_summary_errors() -> None:
    err = _decode_error(v1_summary(v1_obstacle(), v1_obstacle(robots_needed=None, feasible=True)))
    assert err.field == "obstacles[1].feasible" and "version 1 has no verdict" in err.reason
    assert _decode_error(v1_summary(v1_obstacle(extra={"id": 3}))).field == "obstacles[0].extra"
    assert _decode_error(v1_summary(v1_obstacle(extra={"voxels": -4}))).field == "obstacles[0].voxels"
    assert _decode_error(v1_summary(v1_obstacle(extra={"verdict": "fly"}))).field == "obstacles[0].verdict"
    data = v1_summary(v1_obstacle())
    at = data.index(b"step 62") - 3
    assert data[at] == 1  # version 1's feasible is a bool: 255 (null) is not
    assert _decode_error(_patch(data, at, "<B", 255)).field == "obstacles[0].feasible"


def test_v1_golden_summary_is_mapped() -> None:
    msg = decode((GOLDEN_V1 / "obstacle_summary.bin").read_bytes())
    assert isinstance(msg, ObstacleSummary) and msg.frame_id == "map"
    assert [o.verdict for o in msg.obstacles] == ["pass", "bridge", "impassable"]
    assert msg.obstacles[1].extra == {"floor_seen": True}
