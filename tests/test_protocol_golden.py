"""Golden files: one encoded message of each type per wire version.

``tests/data/protocol/*.bin`` are version 1, ``tests/data/protocol/v2/*.bin`` version 2 and
``tests/data/protocol/v3/*.bin`` version 3: frozen (``encode`` writes none of them any more), they
must decode to ``example_messages(1)``, ``(2)`` and ``(3)`` forever. ``tests/data/protocol/v4/*.bin``
are version 4: ``encode(example_messages(4)[stem])`` must give them byte for byte, and they decode
back.

Write the files of a new version (only with a wire-format version bump, under a new directory):
``.venv/bin/python -m triscan.protocol.samples tests/data/protocol/v5``
"""

from __future__ import annotations

import struct
from pathlib import Path

import pytest

from triscan.protocol import MESSAGE_TYPES, ObstacleSummary, Profile, decode, encode
from triscan.protocol.samples import example_messages

GOLDEN_V1 = Path(__file__).parent / "data" / "protocol"
GOLDEN_V2 = GOLDEN_V1 / "v2"
GOLDEN_V3 = GOLDEN_V1 / "v3"
GOLDEN_V4 = GOLDEN_V1 / "v4"
EXPECTED_V1 = example_messages(1)
EXPECTED_V2 = example_messages(2)
EXPECTED_V3 = example_messages(3)
EXPECTED_V4 = example_messages(4)


@pytest.mark.parametrize(("directory", "expected"),
                         [(GOLDEN_V1, EXPECTED_V1), (GOLDEN_V2, EXPECTED_V2), (GOLDEN_V3, EXPECTED_V3),
                          (GOLDEN_V4, EXPECTED_V4)])
def test_one_golden_file_per_message_type(directory: Path, expected: dict[str, object]) -> None:
    assert sorted(p.stem for p in directory.glob("*.bin")) == sorted(expected)
    types = set(MESSAGE_TYPES) if directory in (GOLDEN_V3, GOLDEN_V4) else set(MESSAGE_TYPES) - {6}  # FusionAck: v3
    assert {m.TYPE for m in expected.values()} == types  # type: ignore[attr-defined]


@pytest.mark.parametrize("stem", sorted(EXPECTED_V1))
def test_golden_v1_still_decodes_to_the_expected_message(stem: str) -> None:
    data = (GOLDEN_V1 / f"{stem}.bin").read_bytes()
    assert data[4] == 1
    msg = decode(data)
    assert msg == EXPECTED_V1[stem]
    assert decode(encode(msg)) == msg  # and re-encodes as version 4 without loss
    assert encode(msg)[4] == 4


@pytest.mark.parametrize("stem", sorted(EXPECTED_V2))
def test_golden_v2_still_decodes_and_differs_from_v3_only_in_the_version_byte(stem: str) -> None:
    data = (GOLDEN_V2 / f"{stem}.bin").read_bytes()
    assert data[4] == 2
    assert decode(data) == EXPECTED_V2[stem]
    v3 = (GOLDEN_V3 / f"{stem}.bin").read_bytes()
    if stem == "fusion_status":  # version 3 appends state_errors (u32)
        assert v3[12:-4] == data[12:] and struct.unpack_from("<I", v3, len(v3) - 4)[0] == 2
    else:
        assert v3[:4] + v3[5:] == data[:4] + data[5:] and v3[4] == 3


@pytest.mark.parametrize("stem", sorted(EXPECTED_V3))
def test_golden_v3_still_decodes_and_differs_from_v4_only_in_the_version_byte(stem: str) -> None:
    data = (GOLDEN_V3 / f"{stem}.bin").read_bytes()
    assert data[4] == 3
    msg = decode(data)
    assert msg == EXPECTED_V3[stem]
    v4 = (GOLDEN_V4 / f"{stem}.bin").read_bytes()
    if stem == "profile":  # version 4 inserts exposure_us, gain (2 f64) at 440 and sets flags bit 1
        assert isinstance(msg, Profile) and msg.exposure_us is None and msg.gain is None
        assert v4[12:439] == data[12:439] and v4[439] == data[439] | 0x02 and v4[456:] == data[440:]
        assert struct.unpack_from("<2d", v4, 440) == (8333.25, 1.5)
    else:
        assert v4[:4] + v4[5:] == data[:4] + data[5:] and v4[4] == 4
    assert decode(encode(msg)) == msg and encode(msg)[4] == 4  # re-encodes as version 4 without loss


@pytest.mark.parametrize("stem", sorted(EXPECTED_V4))
def test_golden_v4_encodes_byte_for_byte_and_decodes(stem: str) -> None:
    data = (GOLDEN_V4 / f"{stem}.bin").read_bytes()
    assert data[4] == 4
    assert encode(EXPECTED_V4[stem]) == data
    assert decode(data) == EXPECTED_V4[stem]


def test_golden_v4_profile_layout_by_offset() -> None:
    """The version-4 fixed part: version 2's up to the flags at 439, the exposure at 440, points at 456."""
    data = (GOLDEN_V4 / "profile.bin").read_bytes()
    msg = EXPECTED_V4["profile"]
    assert isinstance(msg, Profile) and msg.exposure_us == 8333.25 and msg.gain == 1.5
    n, scanner, rid_len, cid_len, flags = struct.unpack_from("<IBBBB", data, 432)
    assert (n, scanner, rid_len, cid_len, flags) == (8, 1, 2, len("cal-r1-2026-12-01"), 0x03)
    assert struct.unpack_from("<2d", data, 440) == (8333.25, 1.5)
    assert struct.unpack_from("<3f", data, 456) == pytest.approx((0.10, -0.02, 0.0))
    assert data[456 + 14 * n :] == b"r1cal-r1-2026-12-01"


def test_a_v3_profile_with_the_exposure_flag_is_refused() -> None:
    from triscan.protocol import DecodeError

    data = bytearray((GOLDEN_V3 / "profile.bin").read_bytes())
    data[439] |= 0x02
    with pytest.raises(DecodeError, match="bit 0 only") as info:
        decode(bytes(data))
    assert info.value.field == "flags"


def test_a_fusion_ack_is_refused_in_an_older_version() -> None:
    from triscan.protocol import DecodeError

    data = bytearray((GOLDEN_V3 / "fusion_ack.bin").read_bytes())
    data[4] = 2
    with pytest.raises(DecodeError, match="type"):
        decode(bytes(data))


@pytest.mark.parametrize("stem", ["sweep_done", "robot_status", "fusion_status"])
def test_unchanged_bodies_differ_only_in_the_version_byte(stem: str) -> None:
    v1 = (GOLDEN_V1 / f"{stem}.bin").read_bytes()
    v2 = (GOLDEN_V2 / f"{stem}.bin").read_bytes()
    assert v1[:4] + v1[5:] == v2[:4] + v2[5:]


def test_golden_v1_profile_layout_by_offset() -> None:
    """A few fields read at the documented version-1 offsets, as a C decoder would."""
    data = (GOLDEN_V1 / "profile.bin").read_bytes()
    assert data[:4] == b"TSCN" and data[4] == 1 and data[5] == 1
    (sweep_id, boot_id, seq, t_ns, joint) = struct.unpack_from("<IQQQd", data, 12)
    assert (sweep_id, boot_id, seq, t_ns, joint) == (
        3, 0x0123_4567_89AB_CDEF, 42, 1_797_163_200_000_000_000, -0.5
    )  # fmt: skip
    n, scanner, rid_len, cid_len, _ = struct.unpack_from("<IBBBB", data, 384)
    assert (n, scanner, rid_len, cid_len) == (8, 1, 2, len("cal-r1-2026-12-01"))
    assert struct.unpack_from("<3f", data, 392) == pytest.approx((0.10, -0.02, 0.0))
    end = 392 + 14 * n
    assert data[end : end + 2] == b"r1"
    assert len(data) == end + rid_len + cid_len


def test_golden_v2_profile_layout_by_offset() -> None:
    """The version-2 fixed part: origins at 384, the tail at 432, flags at 439, points at 440."""
    data = (GOLDEN_V2 / "profile.bin").read_bytes()
    msg = EXPECTED_V2["profile"]
    assert isinstance(msg, Profile)
    assert data[:4] == b"TSCN" and data[4] == 2 and data[5] == 1
    assert struct.unpack_from("<I", data, 8)[0] == len(data) - 12
    (sweep_id, boot_id, seq, t_ns, joint) = struct.unpack_from("<IQQQd", data, 12)
    assert (sweep_id, boot_id, seq, t_ns, joint) == (3, 0x0123_4567_89AB_CDEF, 42, 1_797_163_200_000_000_000, -0.5)
    assert struct.unpack_from("<6d", data, 48) == msg.pose.as_tuple()
    assert struct.unpack_from("<36d", data, 96) == tuple(msg.pose_covariance.ravel())
    origins = struct.unpack_from("<6d", data, 384)
    assert origins == (*msg.camera_origin_m, *msg.laser_origin_m)  # type: ignore[misc]
    n, scanner, rid_len, cid_len, flags = struct.unpack_from("<IBBBB", data, 432)
    assert (n, scanner, rid_len, cid_len, flags) == (8, 1, 2, len("cal-r1-2026-12-01"), 0x01)
    assert struct.unpack_from("<3f", data, 440) == pytest.approx((0.10, -0.02, 0.0))
    end = 440 + 14 * n
    assert data[440 + 12 * n : end] == bytes(msg.intensity) + bytes(msg.quality)
    assert data[end : end + 2] == b"r1"
    assert data[end + 2 :] == b"cal-r1-2026-12-01"


def test_golden_v2_summary_uses_every_new_obstacle_field() -> None:
    summary = EXPECTED_V2["obstacle_summary"]
    assert isinstance(summary, ObstacleSummary)
    obs = summary.obstacles
    assert {o.verdict for o in obs} >= {"pass", "bridge", "unknown", "impassable"}
    assert any(o.open_confirmed for o in obs) and any(o.needs for o in obs)
    assert any(o.robots_needed_min is not None and o.verdict == "unknown" for o in obs)
    assert {d.known for o in obs for d in o.dimensions} == {"measured", "min", "max", "unknown"}
    assert any(o.top_depth_mm is not None for o in obs) and any(o.organism_width for o in obs)
    assert any(o.feasible is None for o in obs) and any(o.extra for o in obs)
