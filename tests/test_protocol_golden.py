"""Golden files: one encoded message of each type, decoded and re-encoded byte for byte.

Regenerate (only with a wire-format version bump):
``.venv/bin/python -c "from pathlib import Path; from triscan.protocol.samples import
write_golden; write_golden(Path('tests/data/protocol'))"``
"""

from __future__ import annotations

import struct
from pathlib import Path

import pytest

from triscan.protocol import MESSAGE_TYPES, decode, encode
from triscan.protocol.samples import example_messages

GOLDEN = Path(__file__).parent / "data" / "protocol"
EXPECTED = example_messages()


def test_one_golden_file_per_message_type() -> None:
    assert sorted(p.stem for p in GOLDEN.glob("*.bin")) == sorted(EXPECTED)
    assert {m.TYPE for m in EXPECTED.values()} == set(MESSAGE_TYPES)


@pytest.mark.parametrize("stem", sorted(EXPECTED))
def test_golden_decodes_to_the_expected_message(stem: str) -> None:
    data = (GOLDEN / f"{stem}.bin").read_bytes()
    msg = decode(data)
    assert msg == EXPECTED[stem]
    assert encode(EXPECTED[stem]) == data


def test_golden_profile_layout_by_offset() -> None:
    """A few fields read at the documented offsets, as a C decoder would."""
    data = (GOLDEN / "profile.bin").read_bytes()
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
