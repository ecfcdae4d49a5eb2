"""Property tests of the decoder: random and mutated bytes give a message or a DecodeError."""

from __future__ import annotations

import struct

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from triscan.protocol import MAGIC, DecodeError, Profile, decode, encode
from triscan.protocol.samples import example_messages, random_profile

VALID = [encode(m) for m in example_messages().values()] + [encode(random_profile(np.random.default_rng(1), 40))]
FUZZ = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _decode_or_reject(data: bytes) -> None:
    try:
        msg = decode(data)
    except DecodeError as exc:
        assert exc.field and exc.reason
        return
    # whatever decodes is a valid message that survives its own round trip
    assert decode(encode(msg)) == msg


@FUZZ
@given(st.binary(max_size=600))
def test_random_bytes(data: bytes) -> None:
    _decode_or_reject(data)


@FUZZ
@given(st.integers(0, 255), st.integers(0, 7), st.binary(max_size=600))
def test_random_bodies_behind_a_valid_header(version: int, msg_type: int, body: bytes) -> None:
    header = MAGIC + struct.pack("<BBHI", 1 if version < 200 else version, msg_type, 0, len(body))
    _decode_or_reject(header + body)


@st.composite
def mutated(draw: st.DrawFn) -> bytes:
    data = bytearray(draw(st.sampled_from(VALID)))
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["set", "truncate", "insert", "delete", "word"]))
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
    if draw(st.booleans()) and len(data) >= 12:  # keep the header's length consistent
        struct.pack_into("<I", data, 8, len(data) - 12)
    return bytes(data)


@FUZZ
@given(mutated())
def test_mutated_valid_messages(data: bytes) -> None:
    _decode_or_reject(data)


@settings(max_examples=100, deadline=None)
@given(
    st.integers(0, 300),
    st.integers(0, 2**64 - 1),
    st.floats(-1.5, 1.5),
    st.sampled_from(["front", "rear"]),
    st.text(alphabet="abcXYZ019_.-", min_size=1, max_size=64).filter(lambda s: s[0].isalnum()),
    st.integers(0, 2**32 - 1),
)
def test_any_valid_profile_round_trips(n: int, seq: int, joint: float, scanner: str, robot_id: str, seed: int) -> None:
    base = random_profile(np.random.default_rng(seed), n)
    msg = Profile(
        robot_id=robot_id, boot_id=base.boot_id, seq=seq, sweep_id=seed,
        capture_time_ns=base.capture_time_ns, joint_rad=joint, scanner=scanner,
        points=base.points, intensity=base.intensity, quality=base.quality, pose=base.pose,
        pose_covariance=base.pose_covariance, calibration_id=base.calibration_id,
    )  # fmt: skip
    assert decode(encode(msg)) == msg
