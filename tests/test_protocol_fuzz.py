"""Property tests of the decoder: random and mutated bytes give a message or a DecodeError.

The mutated messages are of both wire versions (the version-1 golden files, version-2 encodings);
valid messages of version 2 (Profiles with and without ray origins, obstacles with dimensions and
needs) survive their round trips through the wire and through ``obstacles.json``.
"""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path
from typing import Any

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from triscan.protocol import (
    MAGIC,
    VERDICTS,
    DecodeError,
    Dimension,
    Need,
    Obstacle,
    ObstacleSummary,
    Profile,
    decode,
    encode,
)
from triscan.protocol.messages import OBSTACLE_FIELDS
from triscan.protocol.samples import example_messages, random_profile

GOLDEN_V1 = Path(__file__).parent / "data" / "protocol"
VALID = (
    [p.read_bytes() for p in sorted(GOLDEN_V1.glob("*.bin"))]  # version 1
    + [p.read_bytes() for p in sorted((GOLDEN_V1 / "v2").glob("*.bin"))]  # version 2
    + [p.read_bytes() for p in sorted((GOLDEN_V1 / "v3").glob("*.bin"))]  # version 3
    + [encode(m) for m in example_messages(4).values()]
    + [encode(random_profile(np.random.default_rng(1), 40))]
    + [encode(random_profile(np.random.default_rng(2), 20, origins=False))]
)
assert {data[4] for data in VALID} == {1, 2, 3, 4}
FUZZ = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
#: for the obstacle strategies, slow to draw: fewer examples, several checks each
_SLOW_TO_DRAW = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _decode_or_reject(data: bytes) -> None:
    try:
        msg = decode(data)
    except DecodeError as exc:
        assert exc.field and exc.reason
        return
    # whatever decodes is a valid message that survives its own round trip (as version 4)
    assert decode(encode(msg)) == msg


@FUZZ
@given(st.binary(max_size=600))
def test_random_bytes(data: bytes) -> None:
    _decode_or_reject(data)


@FUZZ
@given(st.one_of(st.sampled_from([1, 2]), st.integers(0, 255)), st.integers(0, 7), st.binary(max_size=600))
def test_random_bodies_behind_a_valid_header(version: int, msg_type: int, body: bytes) -> None:
    header = MAGIC + struct.pack("<BBHI", version, msg_type, 0, len(body))
    _decode_or_reject(header + body)


@st.composite
def mutated(draw: st.DrawFn) -> bytes:
    data = bytearray(draw(st.sampled_from(VALID)))
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["set", "truncate", "insert", "delete", "word", "version"]))
        at = draw(st.integers(0, max(0, len(data) - 1)))
        if op == "set" and data:
            data[at] = draw(st.integers(0, 255))
        elif op == "truncate":
            del data[at:]
        elif op == "insert":
            data[at:at] = draw(st.binary(min_size=1, max_size=8))
        elif op == "delete":
            del data[at : at + draw(st.integers(1, 8))]
        elif op == "word" and len(data) >= at + 8:
            special = [0, 1, 0xFF, 0x7FF8000000000000, 0x7FF0000000000000, (1 << 64) - 1]
            data[at : at + 8] = struct.pack("<Q", draw(st.sampled_from(special)))
        elif op == "version" and len(data) > 4:  # a body read under the other version's layout
            data[4] = 3 - data[4] if data[4] in (1, 2) else 2
    if draw(st.booleans()) and len(data) >= 12:  # keep the header's length consistent
        struct.pack_into("<I", data, 8, len(data) - 12)
    return bytes(data)


@FUZZ
@given(mutated())
def test_mutated_valid_messages(data: bytes) -> None:
    _decode_or_reject(data)


@FUZZ
@given(st.sampled_from(VALID), st.integers(0, 440), st.integers(0, 255))
def test_every_byte_of_a_fixed_part_or_record_can_be_wrong(data: bytes, at: int, value: int) -> None:
    buf = bytearray(data)
    buf[at % len(buf)] = value
    _decode_or_reject(bytes(buf))


# ----------------------------------------------------------------------------- valid messages
_COORD = st.floats(-10.0, 10.0, allow_nan=False)
_ORIGIN = st.tuples(_COORD, _COORD, _COORD)


@settings(max_examples=100, deadline=None)
@given(
    st.integers(0, 300),
    st.integers(0, 2**64 - 1),
    st.floats(-1.5, 1.5),
    st.sampled_from(["front", "rear"]),
    st.text(alphabet="abcXYZ019_.-", min_size=1, max_size=64).filter(lambda s: s[0].isalnum()),
    st.integers(0, 2**32 - 1),
    st.one_of(st.none(), st.tuples(_ORIGIN, _ORIGIN)),
)
def test_any_valid_profile_round_trips(
    n: int, seq: int, joint: float, scanner: str, robot_id: str, seed: int,
    origins: tuple[tuple[float, float, float], tuple[float, float, float]] | None,
) -> None:  # fmt: skip
    base = random_profile(np.random.default_rng(seed), n)
    camera, laser = origins if origins is not None else (None, None)
    msg = Profile(
        robot_id=robot_id, boot_id=base.boot_id, seq=seq, sweep_id=seed,
        capture_time_ns=base.capture_time_ns, joint_rad=joint, scanner=scanner,
        points=base.points, intensity=base.intensity, quality=base.quality, pose=base.pose,
        pose_covariance=base.pose_covariance, calibration_id=base.calibration_id,
        camera_origin_m=camera, laser_origin_m=laser,
    )  # fmt: skip
    data = encode(msg)
    assert data[439] == (0 if origins is None else 1)
    out = decode(data)
    assert out == msg
    assert out.camera_origin_m == camera and out.laser_origin_m == laser


_FINITE = st.floats(allow_nan=False, allow_infinity=False)
_NONNEG = st.floats(0.0, 1e9, allow_nan=False)
_COUNT = st.integers(0, 2**31 - 1)
_IDENT = st.from_regex(r"[a-z][a-z0-9_]{0,31}", fullmatch=True)
_NAME = st.text(alphabet="abcXYZ019_.-", min_size=1, max_size=64).filter(lambda s: s[0].isalnum())
_PRINTABLE = st.characters(min_codepoint=32, max_codepoint=0x2FF, include_characters=" ",
                           exclude_categories=("Cc", "Cf", "Cs", "Co", "Cn", "Zl", "Zp", "Zs"))  # fmt: skip
_TEXT = st.text(_PRINTABLE, max_size=40)
_JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**63) | _FINITE | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner, max_size=3),
    max_leaves=6,
)

_DIMENSION = st.one_of(
    st.builds(Dimension, _IDENT, st.just("measured"), _FINITE, _NONNEG),
    st.builds(Dimension, _IDENT, st.sampled_from(["min", "max"]), _FINITE),
    st.builds(Dimension, _IDENT, st.just("unknown")),
)


@st.composite
def needs(draw: st.DrawFn) -> Need:
    lo, hi = sorted(draw(st.lists(st.floats(-90.0, 90.0), min_size=2, max_size=2)))
    what = draw(_TEXT.filter(bool))
    return Need(what, draw(_FINITE), draw(_FINITE), draw(st.floats(-math.pi, math.pi)), lo, hi)


@st.composite
def obstacles(draw: st.DrawFn) -> Obstacle:
    verdict = draw(st.sampled_from(VERDICTS))
    if verdict == "unknown":
        feasible, needed = None, None
    elif verdict == "impassable":
        feasible, needed = False, None
    else:
        feasible, needed = draw(st.booleans()), draw(st.none() | _COUNT)
    low = draw(st.none() | st.integers(0, needed if needed is not None else 2**31 - 1))
    extra = draw(st.dictionaries(st.text(max_size=10).filter(lambda k: k not in OBSTACLE_FIELDS), _JSON, max_size=3))
    return Obstacle(
        id=draw(st.integers(0, 2**32 - 1)), kind=draw(_IDENT), x_m=draw(_FINITE), y_m=draw(_FINITE),
        height_mm=draw(_FINITE), width_mm=draw(_NONNEG), length_mm=draw(_NONNEG), robots_needed=needed,
        feasible=feasible, rule=draw(_TEXT), bridge_robots=draw(st.none() | _COUNT),
        top_depth_known=draw(st.none() | st.booleans()), observed_by=tuple(draw(st.lists(_NAME, max_size=3))),
        points=draw(st.integers(0, 2**32 - 1)), confidence=draw(st.floats(0.0, 1.0)), verdict=verdict,
        robots_needed_min=low, heading_deg=draw(_FINITE), voxels=draw(st.integers(0, 2**32 - 1)),
        top_depth_mm=draw(st.none() | _NONNEG), organism_width=draw(st.none() | _COUNT),
        open_confirmed=draw(st.none() | st.booleans()),
        dimensions=tuple(draw(st.lists(_DIMENSION, max_size=4, unique_by=lambda d: d.name))),
        needs=tuple(draw(st.lists(needs(), max_size=3))), extra=extra,
    )  # fmt: skip


@_SLOW_TO_DRAW
@given(st.lists(obstacles(), max_size=4), st.integers(0, 2**64 - 1), _NAME)
def test_any_valid_obstacle_summary_round_trips_on_the_wire_and_in_json(
    obs: list[Obstacle], seq: int, frame: str
) -> None:
    summary = ObstacleSummary(fleet="lab", seq=seq, time_ns=seq // 3, obstacles=tuple(obs), frame_id=frame)
    data = encode(summary)
    assert decode(data) == summary
    doc: dict[str, Any] = json.loads(json.dumps(summary.to_json(), allow_nan=False))
    assert ObstacleSummary.from_json(doc) == summary
    for o, entry in zip(obs, doc["obstacles"], strict=True):
        assert Obstacle.from_json(entry) == o


@_SLOW_TO_DRAW
@given(st.lists(obstacles(), min_size=1, max_size=2),
       st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)), min_size=8, max_size=8))
def test_mutated_obstacle_records(obs: list[Obstacle], changes: list[tuple[int, int]]) -> None:
    valid = encode(ObstacleSummary(fleet="lab", seq=1, time_ns=2, obstacles=tuple(obs)))
    for at, value in changes:  # several single-byte changes of each drawn record (drawing is the slow part)
        data = bytearray(valid)
        data[12 + at % (len(data) - 12)] = value
        _decode_or_reject(bytes(data))
