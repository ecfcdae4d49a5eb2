"""MCAP recording of the Profile stream: round trips, other readers, crashes, damage."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from triscan.fusion.recording import Recorder, RecordingError, iter_recording


def messages(n: int, robots: int = 3, seed: int = 0) -> list[tuple[str, int, bytes]]:
    rng = np.random.default_rng(seed)
    out = []
    t0 = 1_765_000_000_000_000_000
    for i in range(n):
        key = f"triscan/test/robot/r{i % robots}/profile"
        payload = rng.integers(0, 256, int(rng.integers(0, 3000)), dtype=np.uint8).tobytes()
        out.append((key, t0 + i * 1_000_000, payload))
    return out


def record(path: Path, msgs, **kwargs) -> None:
    with Recorder(path, **kwargs) as rec:
        for key, t, data in msgs:
            rec.append(key, data, t)


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_round_trip(tmp_path, compression):
    msgs = messages(500)
    path = tmp_path / "run.mcap"
    record(path, msgs, compression=compression, chunk_size=16 * 1024)
    assert list(iter_recording(path)) == msgs


def test_mcap_library_reads_our_files(tmp_path):
    """Users' tools: the mcap package's indexed reader sees the same topics, times and bytes."""
    from mcap.reader import make_reader

    msgs = messages(200)
    path = tmp_path / "run.mcap"
    record(path, msgs, metadata={"fleet": "test"})
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 200
        assert sorted(c.topic for c in summary.channels.values()) == sorted({k for k, _, _ in msgs})
        got = [(ch.topic, m.log_time, m.data) for _, ch, m in reader.iter_messages(log_time_order=False)]
        assert got == msgs
        assert [m.metadata for m in reader.iter_metadata()] == [{"wire_version": "4", "fleet": "test"}]
        assert reader.get_header().profile == "triscan"
    assert list(iter_recording(path)) == msgs  # and our own reader, metadata record and all


def test_empty_recording(tmp_path):
    path = tmp_path / "empty.mcap"
    Recorder(path).close()
    assert list(iter_recording(path)) == []


def test_existing_file_is_not_overwritten_unless_asked(tmp_path):
    path = tmp_path / "run.mcap"
    record(path, messages(3))
    with pytest.raises(FileExistsError):
        Recorder(path)
    record(path, messages(5, seed=1), overwrite=True)
    assert len(list(iter_recording(path))) == 5


def test_append_validation_and_closed(tmp_path):
    rec = Recorder(tmp_path / "r.mcap")
    with pytest.raises(ValueError, match="non-empty key"):
        rec.append("", b"x", 1)
    with pytest.raises(ValueError, match=r"time_ns >= 0, got -1"):
        rec.append("k", b"x", -1)
    rec.append("k", memoryview(b"abc"), 5)  # any bytes-like
    rec.close()
    rec.close()  # idempotent
    with pytest.raises(ValueError, match="is closed"):
        rec.append("k", b"x", 1)
    assert list(iter_recording(tmp_path / "r.mcap")) == [("k", 5, b"abc")]
    with pytest.raises(ValueError, match="compression"):
        Recorder(tmp_path / "x.mcap", compression="gzip")
    with pytest.raises(ValueError, match="chunk_size > 0"):
        Recorder(tmp_path / "y.mcap", chunk_size=0)


def test_threads_append_concurrently(tmp_path):
    path = tmp_path / "threads.mcap"
    per_thread = 300
    with Recorder(path, chunk_size=8 * 1024) as rec:
        def work(r: int) -> None:
            for i in range(per_thread):
                rec.append(f"triscan/t/robot/r{r}/profile", r.to_bytes(1, "little") * 50, i)

        threads = [threading.Thread(target=work, args=(r,)) for r in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    got = list(iter_recording(path))
    assert len(got) == 4 * per_thread
    for r in range(4):
        mine = [(t, d) for k, t, d in got if k == f"triscan/t/robot/r{r}/profile"]
        assert [t for t, _ in mine] == list(range(per_thread))  # per-key order kept
        assert all(d == bytes([r]) * 50 for _, d in mine)


CRASHER = """
import os, sys
from triscan.fusion.recording import Recorder
rec = Recorder(sys.argv[1], chunk_size=1 << 30, flush_interval_s=3600)
for i in range(100):
    rec.append("triscan/c/robot/r0/profile", i.to_bytes(4, "little") * 100, i)
rec.flush()
for i in range(100, 150):  # never flushed: lost with the open chunk
    rec.append("triscan/c/robot/r0/profile", i.to_bytes(4, "little") * 100, i)
print("ready", flush=True)
os.kill(os.getpid(), 9)
"""


def test_data_flushed_before_a_crash_survives(tmp_path):
    path = tmp_path / "crash.mcap"
    proc = subprocess.run([sys.executable, "-c", CRASHER, str(path)], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert proc.stdout.strip() == "ready"
    got = []
    with pytest.raises(RecordingError, match="without an MCAP footer") as info:
        for item in iter_recording(path):
            got.append(item)
    assert [t for _, t, _ in got] == list(range(100))
    assert info.value.messages_read == 100
    assert info.value.offset == path.stat().st_size
    assert str(path) in str(info.value)
    # lenient mode replays the same and stops quietly
    assert len(list(iter_recording(path, strict=False))) == 100


def test_flush_interval_writes_chunks_while_recording(tmp_path):
    path = tmp_path / "live.mcap"
    rec = Recorder(path, chunk_size=1 << 30, flush_interval_s=1e-9)
    for i in range(20):
        rec.append("k", b"x" * 10, i)
    # not closed, not flushed by hand: the interval wrote every message already
    got = list(iter_recording(path, strict=False))
    assert [t for _, t, _ in got] == list(range(20))
    rec.close()


def test_truncation_anywhere_yields_the_prefix_and_names_the_offset(tmp_path):
    msgs = messages(120, seed=2)
    path = tmp_path / "full.mcap"
    record(path, msgs, chunk_size=4 * 1024)
    data = path.read_bytes()
    rng = np.random.default_rng(3)
    cuts = sorted({0, 1, 7, 8, 20, len(data) - 1, len(data) - 9, *rng.integers(9, len(data), 40)})
    for cut in cuts:
        bad = tmp_path / "cut.mcap"
        bad.write_bytes(data[:cut])
        got = []
        with pytest.raises(RecordingError) as info:
            for item in iter_recording(bad):
                got.append(item)
        assert got == msgs[: len(got)]  # a prefix, in order, intact
        assert 0 <= info.value.offset <= cut
        assert info.value.messages_read == len(got)
        assert "cut.mcap" in str(info.value)


def test_corrupt_byte_is_caught_by_the_chunk_crc(tmp_path):
    msgs = messages(200, seed=4)
    path = tmp_path / "full.mcap"
    record(path, msgs, chunk_size=4 * 1024, compression="none")
    data = bytearray(path.read_bytes())
    # flip a byte inside a message payload in the middle of the data section
    _, _, payload = msgs[100]
    at = bytes(data).find(payload[:64]) if len(payload) >= 64 else -1
    assert at > 0
    data[at + 10] ^= 0xFF
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    got = []
    with pytest.raises(RecordingError, match=r"corrupt record \(CRCValidationError") as info:
        for item in iter_recording(bad):
            got.append(item)
    assert got == msgs[: len(got)] and len(got) <= 100  # nothing from the damaged chunk
    assert info.value.offset < at


def test_not_mcap_and_missing(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"PLY? no, just junk bytes here")
    with pytest.raises(RecordingError, match="not an MCAP file") as info:
        list(iter_recording(junk))
    assert info.value.offset == 0
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(RecordingError, match="empty file"):
        list(iter_recording(empty))
    with pytest.raises(FileNotFoundError):
        list(iter_recording(tmp_path / "missing.mcap"))


def test_fsync_option(tmp_path):
    path = tmp_path / "sync.mcap"
    with Recorder(path, fsync=True) as rec:
        rec.append("k", b"abc", 1)
        rec.flush()
        assert os.path.getsize(path) > 0
    assert list(iter_recording(path)) == [("k", 1, b"abc")]


@pytest.fixture(scope="module")
def small_recording(tmp_path_factory):
    msgs = messages(60, seed=5)
    path = tmp_path_factory.mktemp("rec") / "small.mcap"
    record(path, msgs, chunk_size=2 * 1024, metadata={"fleet": "test"})  # as the service records
    return msgs, path.read_bytes()


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_fuzzed_bytes_never_yield_wrong_messages(small_recording, tmp_path, data):
    """Any damaged byte: the reader yields a correct prefix and stops with RecordingError
    (or, where the byte is outside what messages depend on, yields everything)."""
    msgs, good = small_recording
    buf = bytearray(good)
    for _ in range(data.draw(st.integers(1, 3))):
        at = data.draw(st.integers(0, len(buf) - 1))
        buf[at] ^= data.draw(st.integers(1, 255))
    path = tmp_path / "fuzz.mcap"
    path.write_bytes(bytes(buf))
    got = _read_what_can_be_read(path)
    assert got == msgs[: len(got)]


def _read_what_can_be_read(path):
    """The messages a damaged recording yields before its RecordingError (which must agree)."""
    got = []
    try:
        for item in iter_recording(path):
            got.append(item)
    except RecordingError as exc:
        assert exc.messages_read == len(got)
        assert 0 <= exc.offset <= path.stat().st_size
    return got


def test_a_damaged_record_type_never_drops_or_invents_messages(small_recording, tmp_path):
    """Every top-level record's opcode flipped: an unknown type is not skipped in silence (what
    the chunk held would vanish) and no record turns into a message."""
    import struct

    msgs, good = small_recording
    heads, off = [], 8
    while off + 9 <= len(good) - 8:
        heads.append(off)
        off += 9 + struct.unpack_from("<Q", good, off + 1)[0]
    assert len(heads) > 20
    path = tmp_path / "op.mcap"
    for at in heads:
        for flip in (0x01, 0x02, 0x04, 0x0F, 0xF0, 0xFF):
            buf = bytearray(good)
            buf[at] ^= flip
            path.write_bytes(bytes(buf))
            got = _read_what_can_be_read(path)
            assert got == msgs[: len(got)], (at, flip)


def test_every_channel_declares_its_schema_and_decodes(tmp_path):
    """Each message type on its own key: encoding triscan/1, a schema per type whose text is the layout,
    and mcap's reader with triscan.protocol's decoder factory gives back the messages that went in."""
    from mcap.reader import make_reader

    from triscan.protocol import encode, keys
    from triscan.protocol.codec import VERSION
    from triscan.protocol.recordings import MESSAGE_ENCODING, decoder_factory
    from triscan.protocol.samples import example_messages

    sent = {type(m).__name__: m for m in example_messages(4).values()}
    on_key = {
        "Profile": keys.profile_key("lab", "r1"), "SweepDone": keys.sweep_key("lab", "r1"),
        "RobotStatus": keys.status_key("lab", "r1"), "ObstacleSummary": keys.fusion_key("lab", "obstacles"),
        "FusionStatus": keys.fusion_key("lab", "status"), "FusionAck": keys.ack_key("lab", "r1"),
    }
    path = tmp_path / "all.mcap"
    with Recorder(path) as rec:
        for i, (name, msg) in enumerate(sent.items()):
            rec.append(on_key[name], encode(msg), 1_000 + i)
            rec.append(on_key[name], encode(msg), 2_000 + i)  # a second message reuses channel and schema
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[decoder_factory()])
        summary = reader.get_summary()
        assert summary is not None
        assert len(summary.channels) == 6 and len(summary.schemas) == 6
        for ch in summary.channels.values():
            schema = summary.schemas[ch.schema_id]
            name = next(n for n, k in on_key.items() if k == ch.topic)
            assert ch.message_encoding == MESSAGE_ENCODING == "triscan/1"
            assert schema.name == f"triscan.{name}" and schema.encoding == "triscan/1"
            text = schema.data.decode()
            assert text.startswith(f"# triscan.{name}, wire version {VERSION}")
        profile_text = summary.schemas[next(c.schema_id for c in summary.channels.values()
                                            if c.topic == on_key["Profile"])].data.decode()
        assert "| 456 | f32[N][3] | points |" in profile_text and "capture_time_ns" in profile_text
        sweep_text = summary.schemas[next(c.schema_id for c in summary.channels.values()
                                          if c.topic == on_key["SweepDone"])].data.decode()
        assert "| last_seq | u64 |" in sweep_text and "| duration_s | f64 |" in sweep_text
        got = [(ch.topic, m.log_time, type(d).__name__, d) for _, ch, m, d in reader.iter_decoded_messages()]
    assert [(t, n) for t, _, n, _ in got] == [(on_key[n], n) for _ in range(2) for n in sent]  # log-time order
    for _, _, name, msg in got:
        assert encode(msg) == encode(sent[name])  # decoded to the same message, every field


def test_schema_text_follows_the_codec_and_the_docs():
    """The field tables come from the codec's own schemas; every field is in docs/protocol.md too."""
    from triscan.protocol.codec import _SCHEMAS, VERSION
    from triscan.protocol.messages import MESSAGE_TYPES
    from triscan.protocol.recordings import schema_name_for_key, schema_text

    docs = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    for cls in MESSAGE_TYPES.values():
        text = schema_text(cls.__name__)
        if cls.__name__ != "Profile":
            for name, kind in _SCHEMAS[VERSION][cls]:
                assert f"| {name} | {kind} |" in text
                assert f"| {name} | {kind}" in docs, (cls.__name__, name)
    assert schema_name_for_key("triscan/lab/robot/r1/profile") == "triscan.Profile"
    assert schema_name_for_key("triscan/lab/fusion/ack/r2") == "triscan.FusionAck"
    assert schema_name_for_key("k") == schema_name_for_key("triscan/lab/robot/r1/cmd/x") == "triscan.Message"
    with pytest.raises(ValueError, match="expected a triscan message type"):
        schema_text("Nope")


def test_a_bad_message_in_a_recording_is_named_by_the_decoder(tmp_path):
    """Damaged bytes on a triscan channel: the decoder raises DecodeError with the field, and
    another reader's channels are left to their own decoders."""
    from mcap.reader import make_reader

    from triscan.protocol import DecodeError, encode
    from triscan.protocol.recordings import decoder_factory
    from triscan.protocol.samples import example_messages

    good = encode(example_messages(4)["sweep_done"])
    path = tmp_path / "bad.mcap"
    with Recorder(path) as rec:
        rec.append("triscan/lab/robot/r1/sweep", good, 1)
        rec.append("triscan/lab/robot/r1/sweep", b"TSCN" + good[4:-1], 2)
        other = rec.add_channel("/other", "json", ("x", "jsonschema", b"{}"))
        rec.write(other, b"{}", 3)
    with open(path, "rb") as f:
        it = make_reader(f, decoder_factories=[decoder_factory()]).iter_decoded_messages(topics=[
            "triscan/lab/robot/r1/sweep"])
        assert type(next(it)[3]).__name__ == "SweepDone"
        with pytest.raises(DecodeError) as err:
            next(it)
    assert err.value.field == "length"
    # iter_recording (the replay) yields only the triscan channels
    assert [k for k, _, _ in iter_recording(path)] == ["triscan/lab/robot/r1/sweep"] * 2
    assert [k for k, _, _ in iter_recording(path, encodings=None)][-1] == "/other"
