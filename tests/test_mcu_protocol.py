"""The MCU wire protocol without a port: CRC, COBS, frames, the packetizer and the message codec."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from triscan.agent import mcu_protocol as mp

payloads = st.binary(max_size=mp.MAX_PAYLOAD)
frames = st.builds(
    mp.Frame,
    msg_type=st.integers(0, 255),
    seq=st.integers(0, mp.SEQ_MODULO - 1),
    payload=payloads,
)
f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)


def feed_all(chunks: list[bytes]) -> tuple[list[mp.Frame], mp.PacketizerStats]:
    packetizer = mp.Packetizer()
    out: list[mp.Frame] = []
    for chunk in chunks:
        out += packetizer.feed(chunk)
    return out, packetizer.stats


# --------------------------------------------------------------------------- CRC and COBS


def test_crc16_ccitt_false_check_value() -> None:
    assert mp.crc16_ccitt_false(b"123456789") == 0x29B1
    assert mp.crc16_ccitt_false(b"") == 0xFFFF
    # running CRC over chunks equals the CRC of the whole
    assert mp.crc16_ccitt_false(b"6789", mp.crc16_ccitt_false(b"12345")) == 0x29B1


@pytest.mark.parametrize(
    ("raw", "encoded"),
    [  # the examples of Cheshire & Baker / Wikipedia
        (b"\x00", b"\x01\x01"),
        (b"\x00\x00", b"\x01\x01\x01"),
        (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
        (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
        (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
        (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255)) + b"\x01"),
        (bytes(range(0, 255)), b"\x01\xff" + bytes(range(1, 255)) + b"\x01"),
    ],
)
def test_cobs_known_vectors(raw: bytes, encoded: bytes) -> None:
    assert mp.cobs_encode(raw) == encoded
    assert mp.cobs_decode(encoded) == raw


@given(st.binary(max_size=2000))
def test_cobs_round_trip_has_no_zero_and_bounded_overhead(data: bytes) -> None:
    encoded = mp.cobs_encode(data)
    assert 0 not in encoded
    assert len(encoded) <= len(data) + 1 + len(data) // 254
    assert mp.cobs_decode(encoded) == data


@pytest.mark.parametrize("bad", [b"", b"\x05\x11\x22", b"\x03\x11\x00"])
def test_cobs_decode_rejects_malformed(bad: bytes) -> None:
    with pytest.raises(mp.FrameError) as info:
        mp.cobs_decode(bad)
    assert info.value.kind == "cobs"


# --------------------------------------------------------------------------- frames


@given(frames)
def test_frame_round_trip(frame: mp.Frame) -> None:
    wire = mp.encode_frame(frame)
    assert wire[0] == 0 and wire[-1] == 0 and 0 not in wire[1:-1]
    assert mp.unpack_frame(mp.pack_frame(frame)) == frame
    out, stats = feed_all([wire])
    assert out == [frame]
    assert stats.resyncs == 0 and stats.frames == 1


@given(st.lists(frames, min_size=1, max_size=6), st.data())
def test_packetizer_any_chunking(items: list[mp.Frame], data: st.DataObject) -> None:
    stream = b"".join(mp.encode_frame(f) for f in items)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=10)))
    chunks = [stream[a:b] for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True)]
    out, stats = feed_all(chunks)
    assert out == items
    assert stats.resyncs == 0


@given(st.lists(st.tuples(frames, st.binary(max_size=40)), min_size=1, max_size=6))
def test_noise_between_frames_never_costs_a_frame(items: list[tuple[mp.Frame, bytes]]) -> None:
    """Every frame starts with a delimiter, so noise that came before it is closed off as garbage."""
    stream = b"".join(noise + mp.encode_frame(frame) for frame, noise in items)
    out, stats = feed_all([stream])
    assert out == [frame for frame, _ in items]
    assert stats.resyncs <= sum(len([p for p in noise.split(b"\x00") if p]) for _, noise in items)


@settings(max_examples=200)
@given(frames, st.data())
def test_any_single_bit_error_is_detected_and_the_next_frame_survives(frame: mp.Frame, data: st.DataObject) -> None:
    raw = bytearray(mp.pack_frame(frame))
    bit = data.draw(st.integers(0, len(raw) * 8 - 1))
    raw[bit // 8] ^= 1 << (bit % 8)
    corrupted = b"\x00" + mp.cobs_encode(bytes(raw)) + b"\x00"
    good = mp.Frame(mp.MsgType.ACK, 1, b"\x21")
    out, stats = feed_all([corrupted + mp.encode_frame(good)])
    assert out == [good]
    assert stats.resyncs == 1
    assert stats.crc_errors + stats.truncated + stats.length_errors == 1


@given(frames, st.data())
def test_truncated_frame_is_counted_and_skipped(frame: mp.Frame, data: st.DataObject) -> None:
    wire = mp.encode_frame(frame)
    cut = data.draw(st.integers(2, len(wire) - 2))  # keep the leading delimiter, lose the end
    good = mp.Frame(mp.MsgType.BOOT, 0, bytes(7))
    out, stats = feed_all([wire[:cut], mp.encode_frame(good)])
    assert out == [good]
    assert stats.truncated + stats.garbage == 1


def test_version_mismatch_is_counted() -> None:
    wire = mp.encode_frame(mp.Frame(mp.MsgType.STOP, 3, b"", version=2))
    out, stats = feed_all([wire])
    assert out == [] and stats.version_errors == 1


def test_overlong_run_without_delimiter_is_dropped_then_resyncs() -> None:
    good = mp.Frame(mp.MsgType.READ_STATUS, 9)
    packetizer = mp.Packetizer()
    for _ in range(10):
        assert packetizer.feed(b"\x55" * 100) == []
    assert packetizer.pending <= mp.MAX_ENCODED
    assert packetizer.feed(b"\x55" * 10 + mp.encode_frame(good)) == [good]
    assert packetizer.stats.overflows == 1
    assert packetizer.stats.bytes_skipped >= 1010


@given(st.binary(max_size=600))
def test_packetizer_never_raises_on_noise(noise: bytes) -> None:
    packetizer = mp.Packetizer()
    packetizer.feed(noise)
    good = mp.Frame(mp.MsgType.ACK, 2, b"\x31")
    assert packetizer.feed(mp.encode_frame(good)) == [good]


def test_frame_validation() -> None:
    with pytest.raises(ValueError, match=r"expected seq 0\.\.65535, got 70000"):
        mp.Frame(mp.MsgType.STOP, 70000)
    with pytest.raises(ValueError, match="at most 255 bytes, got 256"):
        mp.Frame(mp.MsgType.STOP, 1, bytes(256))


# --------------------------------------------------------------------------- message codec

commands = st.one_of(
    st.builds(
        mp.SetLaser,
        scanner=st.sampled_from(mp.Scanner),
        on=st.booleans(),
        power_mw=st.none() | st.integers(0, 65534).map(lambda uw: uw / 1000.0),
    ),
    st.builds(mp.SetJoint, angle_rad=f32),
    st.builds(mp.Drive, v_m_s=f32, omega_rad_s=f32),
    st.sampled_from([mp.ReadJoint(), mp.Stop(), mp.ReadOdometry(), mp.ReadStatus(), mp.Reset()]),
)


@given(commands, st.integers(0, mp.SEQ_MODULO - 1))
@example(mp.Drive(3.4000001549684603e38, 3.4028234663852886e38), 0)  # float32 values at the top of the range
def test_command_round_trip(command: mp.Command, seq: int) -> None:
    (frame,) = feed_all([mp.encode_command(command, seq)])[0]
    assert frame.seq == seq and frame.msg_type == command.msg_type
    assert mp.decode_command(frame) == command


bodies = st.one_of(
    st.tuples(
        st.just(mp.MsgType.SET_LASER),
        st.builds(mp.LaserState, st.sampled_from(mp.Scanner), st.booleans(),
                  st.integers(0, 65535).map(lambda uw: uw / 1000.0)),
    ),
    st.tuples(st.sampled_from([mp.MsgType.SET_JOINT, mp.MsgType.READ_JOINT]),
              st.builds(mp.JointState, f32, f32, st.booleans())),
    st.tuples(
        st.just(mp.MsgType.READ_ODOMETRY),
        st.builds(
            mp.OdometryPose,
            st.integers(0, 2**32 - 1).map(lambda ms: ms / 1000.0),
            f32, f32, f32,
            st.lists(f32, min_size=6, max_size=6).map(
                lambda u: (u[0], u[1], u[2], u[1], u[3], u[4], u[2], u[4], u[5])
            ),
        ),
    ),
    st.tuples(
        st.just(mp.MsgType.READ_STATUS),
        st.builds(mp.McuStatus, f32, f32, st.integers(0, 63).map(mp.Fault),
                  st.integers(0, 2**32 - 1).map(lambda ms: ms / 1000.0)),
    ),
    st.tuples(st.sampled_from([mp.MsgType.DRIVE, mp.MsgType.STOP, mp.MsgType.RESET]), st.none()),
)  # fmt: skip


@given(bodies, st.integers(0, mp.SEQ_MODULO - 1))
def test_ack_round_trip(item: tuple[mp.MsgType, mp.ReplyBody | None], seq: int) -> None:
    command_type, body = item
    (frame,) = feed_all([mp.encode_ack(seq, command_type, body)])[0]
    assert mp.decode_reply(frame) == mp.Ack(seq, command_type, body)


@given(st.integers(0, mp.SEQ_MODULO - 1), st.sampled_from(sorted(mp.COMMAND_TYPES)), st.integers(0, 255))
def test_nack_round_trip(seq: int, command_type: int, code: int) -> None:
    (frame,) = feed_all([mp.encode_nack(seq, command_type, code)])[0]
    reply = mp.decode_reply(frame)
    assert isinstance(reply, mp.Nack)
    assert (reply.seq, reply.command_type, int(reply.code)) == (seq, command_type, code)


def test_boot_round_trip() -> None:
    (frame,) = feed_all([mp.encode_boot(7, 0xDEADBEEF, mp.BootReason.WATCHDOG)])[0]
    assert mp.decode_reply(frame) == mp.Boot(0, 7, 0xDEADBEEF, mp.BootReason.WATCHDOG)


def test_decoders_reject_wrong_payloads() -> None:
    with pytest.raises(mp.FrameError, match="expected a 4-byte SET_JOINT payload, got 3 bytes"):
        mp.decode_command(mp.Frame(mp.MsgType.SET_JOINT, 1, b"abc"))
    with pytest.raises(mp.FrameError, match="expected a command type, got 0x7F"):
        mp.decode_command(mp.Frame(0x7F, 1))
    with pytest.raises(mp.FrameError, match="expected a finite angle_rad"):
        mp.decode_command(mp.Frame(mp.MsgType.SET_JOINT, 1, struct.pack("<f", math.nan)))
    with pytest.raises(mp.FrameError, match="expected a 16-byte ACK body for 0x40, got 3 bytes"):
        mp.decode_reply(mp.Frame(mp.MsgType.ACK, 1, b"\x40" + bytes(3)))
    with pytest.raises(mp.FrameError, match="expected a reply type"):
        mp.decode_reply(mp.Frame(mp.MsgType.STOP, 1))


def test_command_validation() -> None:
    with pytest.raises(ValueError, match="expected scanner 'front' or 'rear', got 'side'"):
        mp.SetLaser("side", True)
    with pytest.raises(ValueError, match=r"expected power_mw in 0..65.534 mW, got 70.0"):
        mp.SetLaser(mp.Scanner.REAR, True, 70.0)
    with pytest.raises(ValueError, match="expected a finite angle_rad, got nan"):
        mp.SetJoint(math.nan)
    assert mp.SetLaser("front", True).scanner is mp.Scanner.FRONT


def test_worked_example_of_the_docs() -> None:
    """The example frames in docs/mcu-protocol.md, byte for byte."""
    joint = mp.encode_command(mp.SetJoint(math.radians(10.0)), seq=0x0102)
    assert joint.hex(" ") == "00 06 01 20 02 01 04 07 c2 b8 32 3e 1e a5 00"
    ten_deg = math.radians(10.0)
    ack = mp.encode_ack(0x0102, mp.MsgType.SET_JOINT, mp.JointState(ten_deg, ten_deg, False))
    assert ack.hex(" ") == "00 06 01 80 02 01 0a 0a 20 c2 b8 32 3e c2 b8 32 3e 03 6e 9a 00"
    laser = mp.encode_command(mp.SetLaser(mp.Scanner.REAR, True, 1.0), seq=5)
    assert laser.hex(" ") == "00 04 01 10 05 02 04 07 01 01 e8 03 61 7b 00"
    nack = mp.encode_nack(0x0103, mp.MsgType.SET_JOINT, mp.NackCode.BAD_VALUE)
    assert nack.hex(" ") == "00 06 01 81 03 01 02 05 20 03 29 da 00"


def _crc_table() -> list[int]:
    """The lookup table the protocol module used before it called binascii.crc_hqx."""
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return table


_OLD_TABLE = _crc_table()


def crc_by_table(data: bytes, crc: int = 0xFFFF) -> int:
    """The former table-driven CRC-16/CCITT-FALSE, kept here as the reference."""
    for byte in data:
        crc = ((crc << 8) & 0xFFFF) ^ _OLD_TABLE[((crc >> 8) ^ byte) & 0xFF]
    return crc


def crc_by_bits(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE one bit at a time, straight from its definition (poly 0x1021)."""
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


@given(st.binary(max_size=300), st.integers(0, 0xFFFF))
@example(b"123456789", 0xFFFF)
def test_crc_matches_the_former_table_and_the_bitwise_definition(data: bytes, start: int) -> None:
    """binascii.crc_hqx is the same polynomial, unreflected; started at 0xFFFF it is CCITT-FALSE."""
    assert mp.crc16_ccitt_false(data, start) == crc_by_table(data, start) == crc_by_bits(data, start)
    assert mp.crc16_ccitt_false(data) == crc_by_table(data)
    assert crc_by_bits(b"123456789") == 0x29B1  # the reference itself meets the standard check value


@given(st.binary(max_size=64))
def test_crc_takes_every_bytes_like(data: bytes) -> None:
    expected = crc_by_table(data)
    assert mp.crc16_ccitt_false(bytearray(data)) == expected
    assert mp.crc16_ccitt_false(memoryview(b"xx" + data)[2:]) == expected
