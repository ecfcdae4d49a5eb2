"""Messages and codec: round trips, validation at construction, DecodeError naming the field."""

from __future__ import annotations

import dataclasses
import json
import math
import struct

import numpy as np
import pytest

from triscan.protocol import (
    MAGIC,
    DecodeError,
    FieldError,
    Obstacle,
    ObstacleSummary,
    Pose,
    Profile,
    SweepDone,
    decode,
    encode,
    profile_size,
)
from triscan.protocol.codec import PROFILE_FIXED_SIZE
from triscan.protocol.messages import OBSTACLE_JSON_KEYS
from triscan.protocol.samples import example_messages, random_profile

EXAMPLES = example_messages()


@pytest.fixture
def profile() -> Profile:
    return random_profile(np.random.default_rng(7), 640, robot_id="robot1", seq=11)


@pytest.mark.parametrize("stem", sorted(EXAMPLES))
def test_every_type_round_trips(stem: str) -> None:
    msg = EXAMPLES[stem]
    data = encode(msg)
    assert data[:4] == MAGIC
    assert data[5] == msg.TYPE
    assert struct.unpack_from("<I", data, 8)[0] == len(data) - 12
    out = decode(data)
    assert type(out) is type(msg)
    assert out == msg
    assert encode(out) == data


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("n", [0, 1, 640, 3000])
def test_random_profiles_round_trip(seed: int, n: int) -> None:
    msg = random_profile(np.random.default_rng(seed), n, seq=seed)
    data = encode(msg)
    assert len(data) == profile_size(n, msg.robot_id, msg.calibration_id)
    out = decode(data)
    assert out == msg
    assert out.points.dtype == np.float32 and out.points.shape == (n, 3)
    np.testing.assert_array_equal(out.points, msg.points)
    np.testing.assert_array_equal(out.intensity, msg.intensity)
    np.testing.assert_array_equal(out.quality, msg.quality)
    assert out.pose == msg.pose


def test_640_point_profile_fits_10_kb(profile: Profile) -> None:
    assert len(encode(profile)) <= 10_000


def test_decoded_arrays_are_zero_copy_and_read_only(profile: Profile) -> None:
    data = encode(profile)
    out = decode(data)
    assert isinstance(out, Profile)
    raw = np.frombuffer(data, np.uint8)
    for arr in (out.points, out.intensity, out.quality, out.pose_covariance):
        assert np.shares_memory(arr, raw)
        assert not arr.flags.writeable
    assert out.points.ctypes.data % 4 == raw.ctypes.data % 4  # points start 8-aligned in the msg
    assert PROFILE_FIXED_SIZE % 8 == 0


def test_mutable_buffers_are_copied_once(profile: Profile) -> None:
    buf = bytearray(encode(profile))
    out = decode(buf)
    assert isinstance(out, Profile)
    buf[PROFILE_FIXED_SIZE : PROFILE_FIXED_SIZE + 4] = struct.pack("<f", 99.0)
    assert out.points[0, 0] == profile.points[0, 0]
    assert decode(memoryview(bytes(buf))).points[0, 0] == 99.0


def test_inequality_is_seen() -> None:
    p = EXAMPLES["profile"]
    assert isinstance(p, Profile)
    pts = p.points.copy()
    pts[3, 2] += 1e-3
    assert dataclasses.replace(p, points=pts) != p
    assert dataclasses.replace(p, seq=43) != p
    assert p != EXAMPLES["sweep_done"]


# ----------------------------------------------------------------------------- construction
def test_construction_normalises_dtypes(profile: Profile) -> None:
    p = dataclasses.replace(
        profile,
        points=profile.points.astype(np.float64),
        intensity=profile.intensity.astype(np.int64),
        pose_covariance=np.eye(6, dtype=np.float32),
    )
    assert p.points.dtype == np.float32
    assert p.intensity.dtype == np.uint8
    assert p.pose_covariance.dtype == np.float64
    assert decode(encode(p)) == p


@pytest.mark.parametrize(
    ("change", "field", "match"),
    [
        ({"points": np.zeros(4, np.float32)}, "points", r"expected shape \(N, 3\), got \(4,\)"),
        ({"points": np.full((640, 3), np.nan, np.float32)}, "points", "finite"),
        ({"intensity": np.zeros(3, np.uint8)}, "intensity", r"expected shape \(640,\)"),
        ({"quality": np.full(640, 300)}, "quality", "uint8"),
        ({"joint_rad": 2.0}, "joint_rad", "expected a value in"),
        ({"joint_rad": math.nan}, "joint_rad", "finite"),
        ({"robot_id": "r*"}, "robot_id", "no wildcard"),
        ({"robot_id": "a/b"}, "robot_id", "separator"),
        ({"robot_id": ""}, "robot_id", "1-64"),
        ({"scanner": "left"}, "scanner", "front"),
        ({"seq": -1}, "seq", r"\[0, "),
        ({"sweep_id": 1 << 32}, "sweep_id", "integer in"),
        ({"boot_id": 1.5}, "boot_id", "integer"),
        ({"calibration_id": "a\nb"}, "calibration_id", "printable"),
        ({"pose_covariance": -np.eye(6)}, "pose_covariance", "non-negative diagonal"),
        ({"pose_covariance": np.eye(3)}, "pose_covariance", r"\(6, 6\)"),
    ],
)
def test_profile_construction_rejects(profile: Profile, change: dict[str, object], field: str, match: str) -> None:
    with pytest.raises(FieldError, match=match) as info:
        dataclasses.replace(profile, **change)
    assert info.value.field == field
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [({"yaw_rad": 3.2}, "pose.yaw_rad"), ({"pitch_rad": -1.6}, "pose.pitch_rad"),
     ({"roll_rad": math.inf}, "pose.roll_rad"), ({"x_m": math.nan}, "pose.x_m")],
)  # fmt: skip
def test_pose_rejects_out_of_range(kwargs: dict[str, float], field: str) -> None:
    with pytest.raises(FieldError) as info:
        Pose(**kwargs)
    assert info.value.field == field


def test_small_messages_reject_bad_fields() -> None:
    sweep = EXAMPLES["sweep_done"]
    with pytest.raises(FieldError, match="last_seq"):
        dataclasses.replace(sweep, last_seq=0, first_seq=5)
    with pytest.raises(FieldError, match="duration_s"):
        dataclasses.replace(sweep, duration_s=-1.0)
    status = EXAMPLES["robot_status"]
    with pytest.raises(FieldError, match="battery_fraction"):
        dataclasses.replace(status, battery_fraction=1.5)
    with pytest.raises(FieldError, match=r"last_errors\[0\]"):
        dataclasses.replace(status, last_errors=("bad\x00",))
    with pytest.raises(FieldError, match="laser_on"):
        dataclasses.replace(status, laser_on=1)
    fusion = EXAMPLES["fusion_status"]
    with pytest.raises(FieldError, match=r"robots_alive\[1\]"):
        dataclasses.replace(fusion, robots_alive=("r1", "r#"))


# ----------------------------------------------------------------------------- obstacles
def test_obstacle_json_has_the_fusion_keys_and_round_trips() -> None:
    summary = EXAMPLES["obstacle_summary"]
    assert isinstance(summary, ObstacleSummary)
    doc = json.loads(json.dumps(summary.to_json()))
    assert list(doc) == ["format", "fleet", "frame_id", "stamp_ns", "seq", "obstacles"]
    for entry, obstacle in zip(doc["obstacles"], summary.obstacles, strict=True):
        assert list(entry)[: len(OBSTACLE_JSON_KEYS)] == list(OBSTACLE_JSON_KEYS)
        assert Obstacle.from_json(entry) == obstacle
    assert doc["obstacles"][1]["floor_seen"] is True  # extra keys survive
    assert doc["obstacles"][2]["robots_needed"] is None
    assert ObstacleSummary.from_json(doc) == summary


def _gate() -> Obstacle:
    summary = EXAMPLES["obstacle_summary"]
    assert isinstance(summary, ObstacleSummary)
    return summary.obstacles[0]


def test_obstacle_rejects() -> None:
    gate = _gate()
    changes: list[tuple[dict[str, object], str]] = [
        ({"kind": "Big Wall"}, "kind"),
        ({"width_mm": -1.0}, "width_mm"),
        ({"confidence": 1.5}, "confidence"),
        ({"robots_needed": -2}, "robots_needed"),
        ({"extra": {"id": 3}}, "extra"),
        ({"extra": {"x": math.nan}}, "extra"),
        ({"extra": {"x": object()}}, "extra"),
        ({"observed_by": ("r 1",)}, "observed_by[0]"),
    ]
    for change, field in changes:
        with pytest.raises(FieldError) as info:
            dataclasses.replace(gate, **change)
        assert info.value.field == field, change
    with pytest.raises(FieldError, match="x_m"):
        Obstacle.from_json({"id": 1, "kind": "wall"})


def test_new_obstacle_kinds_and_keys_decode() -> None:
    gate = _gate()
    newer = dataclasses.replace(gate, kind="ramp", extra={"slope_deg": 12.5, "tags": ["a"]})
    summary = ObstacleSummary(fleet="lab", seq=1, time_ns=0, obstacles=(newer,))
    assert decode(encode(summary)) == summary


# ----------------------------------------------------------------------------- decode errors
def _patch(data: bytes, offset: int, fmt: str, value: object) -> bytes:
    buf = bytearray(data)
    struct.pack_into(fmt, buf, offset, value)
    return bytes(buf)


def _decode_error(data: bytes) -> DecodeError:
    with pytest.raises(DecodeError) as info:
        decode(data)
    return info.value


def test_envelope_errors_name_the_part(profile: Profile) -> None:
    data = encode(profile)
    assert _decode_error(b"XXXX" + data[4:]).field == "magic"
    err = _decode_error(_patch(data, 4, "<B", 5))
    assert (err.field, err.reason) == ("version", "expected one of (1, 2, 3, 4), got 5")
    assert _decode_error(_patch(data, 4, "<B", 0)).field == "version"
    assert _decode_error(_patch(data, 5, "<B", 99)).field == "type"
    assert _decode_error(_patch(data, 6, "<H", 1)).field == "flags"
    assert "truncated" in _decode_error(data[:-1]).reason
    assert _decode_error(data[:7]).field == "length"
    assert _decode_error(b"").field == "length"
    assert "disagree" in _decode_error(data + b"\0").reason
    assert _decode_error("not bytes").field == "data"  # type: ignore[arg-type]


def test_profile_sizes_that_disagree(profile: Profile) -> None:
    data = encode(profile)
    err = _decode_error(_patch(data, 432, "<I", 641))
    assert err.field == "n_points" and "disagree" in err.reason
    assert _decode_error(_patch(data, 432, "<I", 1 << 30)).field == "n_points"
    assert _decode_error(_patch(data, 437, "<B", 200)).field == "n_points"  # robot_id length
    # a consistent header around a short body: truncated Profile
    short = _patch(data[:100], 8, "<I", 88)
    assert _decode_error(short).field == "length"


@pytest.mark.parametrize(
    ("offset", "fmt", "value", "field"),
    [
        (PROFILE_FIXED_SIZE + 4, "<f", math.nan, "points"),
        (PROFILE_FIXED_SIZE + 12 * 639 + 8, "<f", -math.inf, "points"),
        (40, "<d", math.nan, "joint_rad"),
        (40, "<d", 1.7, "joint_rad"),
        (48, "<d", math.inf, "pose.x_m"),
        (72, "<d", -3.5, "pose.yaw_rad"),
        (80, "<d", 1.6, "pose.pitch_rad"),
        (88, "<d", 4.0, "pose.roll_rad"),
        (96 + 8 * 14, "<d", math.nan, "pose_covariance"),
        (96 + 8 * 7, "<d", -1.0, "pose_covariance"),
        (384, "<d", math.nan, "camera_origin_m[0]"),
        (424, "<d", 10.5, "laser_origin_m[2]"),
        (436, "<B", 2, "scanner"),
        (439, "<B", 7, "flags"),
        (439, "<B", 0x80, "flags"),
    ],
)
def test_profile_field_errors(profile: Profile, offset: int, fmt: str, value: float, field: str) -> None:
    assert _decode_error(_patch(encode(profile), offset, fmt, value)).field == field


def test_large_finite_points_still_decode(profile: Profile) -> None:
    big = np.full((640, 3), 3e38, np.float32)  # a float32 sum would overflow; values are finite
    p = dataclasses.replace(profile, points=big)
    assert decode(encode(p)) == p


@pytest.mark.parametrize("bad", ["*", "$", "/", "?", "#", " ", "@", "\x00", "é"])
def test_robot_ids_with_wildcards_or_separators_are_rejected(profile: Profile, bad: str) -> None:
    data = encode(profile)
    start = data.rindex(b"robot1")
    raw = bad.encode("utf-8")
    forged = data[: start + 2] + raw + data[start + 3 :]
    forged = _patch(forged, 437, "<B", 6 - 1 + len(raw))
    forged = _patch(forged, 8, "<I", len(forged) - 12)
    assert _decode_error(forged).field == "robot_id"
    sweep = encode(dataclasses.replace(EXAMPLES["sweep_done"], robot_id="robot1"))
    start = sweep.index(b"robot1")
    forged = sweep[: start + 2] + raw + sweep[start + 3 :]
    forged = _patch(forged, start - 1, "<B", 5 + len(raw))
    forged = _patch(forged, 8, "<I", len(forged) - 12)
    assert _decode_error(forged).field == "robot_id"


def test_nested_field_names() -> None:
    data = encode(EXAMPLES["obstacle_summary"])
    at = data.index(b"r2", data.index(b"trench"))
    err = _decode_error(data[:at] + b"r?" + data[at + 2 :])
    assert err.field == "obstacles[1].observed_by[0]"
    at = data.index(b"gateway")
    assert _decode_error(data[:at] + b"GATEWAY" + data[at + 7 :]).field == "obstacles[0].kind"
    at = data.index(b'{"floor_seen":true}')
    bad_json = data[:at] + b'{"floor_seen":NaN}' + b" " + data[at + 19 :]
    assert _decode_error(bad_json).field == "obstacles[1].extra"


def test_invalid_utf8_is_named(profile: Profile) -> None:
    data = encode(profile)
    at = data.rindex(b"cal-")
    assert _decode_error(data[:at] + b"\xff" + data[at + 1 :]).field == "calibration_id"


def test_sweep_done_non_finite_duration() -> None:
    msg = EXAMPLES["sweep_done"]
    assert isinstance(msg, SweepDone)
    data = encode(msg)
    at = data.index(struct.pack("<d", msg.duration_s))
    err = _decode_error(_patch(data, at, "<d", math.nan))
    assert err.field == "duration_s" and "finite" in err.reason
    assert _decode_error(data[:-3] + b"\0\0\0\0")
    assert _decode_error(_patch(data, 8, "<I", len(data) - 13)[:-1]).field == "joint_end_rad"


def test_pose_matrix_is_yaw_then_pitch_then_roll() -> None:
    # the one implementation both sides use: z-y'-x'' against the elementary rotations
    def rot(axis: int, a: float) -> np.ndarray:
        c, s = math.cos(a), math.sin(a)
        i, j = [k for k in range(3) if k != axis]
        r = np.eye(3)
        r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
        return r if axis != 1 else r.T  # about y the signs of sin swap

    rng = np.random.default_rng(4)
    for _ in range(20):
        x, y, z = rng.uniform(-5, 5, 3)
        yaw, pitch, roll = rng.uniform(-math.pi, math.pi), rng.uniform(-1.5, 1.5), rng.uniform(-math.pi, math.pi)
        T = Pose(x, y, z, yaw, pitch, roll).to_matrix()
        np.testing.assert_allclose(T[:3, :3], rot(2, yaw) @ rot(1, pitch) @ rot(0, roll), atol=1e-12)
        np.testing.assert_allclose(T[:3, 3], [x, y, z])
        np.testing.assert_allclose(T[3], [0, 0, 0, 1])
