"""The C reference firmware: its build (host and AVR, with the size report), its C unit tests,
and the golden and fuzzed frames that the C receiver and the Python codec must treat alike."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest
from firmware_build import FIRMWARE, make, needs_host_toolchain
from hypothesis import given, settings
from hypothesis import strategies as st
from system_tools import needs_program

from triscan.agent import mcu_protocol as mp
from triscan.tools.mcu_golden import golden_frames

GOLDEN = Path(__file__).parent / "data" / "mcu"
pytestmark = needs_host_toolchain

#: ATmega328P: 32 KiB flash less the 512-byte boot loader of an Uno/Nano, 2 KiB RAM
FLASH_BYTES = 32768 - 512
RAM_BYTES = 2048


@pytest.fixture(scope="module")
def build(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("fw")
    make(path, "host")
    return path


# ----------------------------------------------------------------------------- build


@needs_program("avr-gcc", "gcc-avr avr-libc")
def test_make_builds_both_images_and_reports_flash_and_ram(tmp_path: Path) -> None:
    done = make(tmp_path)  # `make -C firmware`: the host and the AVR build
    host, elf, hex_ = (tmp_path / "host" / "triscan-fw-host", tmp_path / "avr" / "triscan-fw.elf",
                       tmp_path / "avr" / "triscan-fw.hex")
    assert host.is_file() and elf.is_file() and hex_.is_file()
    assert elf.read_bytes()[:4] == b"\x7fELF"
    lines = hex_.read_text().splitlines()
    assert all(line.startswith(":") for line in lines) and lines[-1] == ":00000001FF"  # Intel HEX, closed
    report = (tmp_path / "avr" / "size.txt").read_text()
    assert report in done.stdout  # printed by the build too
    assert "atmega328p" in report
    flash = int(re.search(r"Program:\s+(\d+) bytes", report).group(1))  # type: ignore[union-attr]
    ram = int(re.search(r"Data:\s+(\d+) bytes", report).group(1))  # type: ignore[union-attr]
    assert 2000 < flash < FLASH_BYTES, report
    assert 300 < ram < RAM_BYTES - 512, report  # room left for the stack


@needs_program("avr-gcc", "gcc-avr avr-libc")
def test_the_uvc_variant_builds_without_vsync(tmp_path: Path) -> None:
    make(tmp_path, "avr", "AVR_DEFS=-DFW_NO_VSYNC")
    assert (tmp_path / "avr" / "triscan-fw.hex").is_file()


def test_the_c_unit_tests_pass(tmp_path: Path) -> None:
    done = make(tmp_path, "test", f"GOLDEN={GOLDEN}")
    assert re.search(r"golden frames: 18 files", done.stdout), done.stdout
    assert re.search(r"\d{3,} checks, 0 failures", done.stdout), done.stdout


def test_a_missing_golden_folder_fails_the_c_tests(tmp_path: Path) -> None:
    done = subprocess.run(["make", "-C", str(FIRMWARE), f"BUILD={tmp_path}", "test", f"GOLDEN={tmp_path}/none"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode != 0 and "cannot open" in done.stdout


# ----------------------------------------------------------------------------- golden frames


def test_the_golden_files_are_what_the_codec_writes() -> None:
    frames = golden_frames()
    assert sorted(p.stem for p in GOLDEN.glob("*.bin")) == sorted(frames)
    for name, wire in frames.items():
        assert (GOLDEN / f"{name}.bin").read_bytes() == wire, name


@pytest.mark.parametrize("name", sorted(golden_frames()))
def test_python_decodes_and_reencodes_each_golden_frame(name: str) -> None:
    wire = (GOLDEN / f"{name}.bin").read_bytes()
    (frame,) = mp.Packetizer().feed(wire)
    if frame.msg_type in mp.COMMAND_TYPES:
        assert mp.encode_command(mp.decode_command(frame), frame.seq) == wire
    elif frame.msg_type in (mp.MsgType.ACK, mp.MsgType.NACK, mp.MsgType.BOOT):
        reply = mp.decode_reply(frame)
        if isinstance(reply, mp.Ack):
            again = mp.encode_ack(reply.seq, reply.command_type, reply.body)
        elif isinstance(reply, mp.Nack):
            again = mp.encode_nack(reply.seq, reply.command_type, reply.code)
        else:
            again = mp.encode_boot(reply.firmware_version, reply.boot_id, reply.reason)
        assert again == wire
    else:
        assert mp.encode_frame(frame) == wire and len(frame.payload) == 255


def test_the_c_receiver_decodes_each_golden_frame_as_python_does(build: Path) -> None:
    for path in sorted(GOLDEN.glob("*.bin")):
        wire = path.read_bytes()
        assert c_decode(build, wire) == py_decode(wire), path.name


# ----------------------------------------------------------------------------- fuzzing


def c_decode(build: Path, data: bytes) -> tuple[list[tuple[int, int, bytes]], tuple[int, ...]]:
    """Frames (type, seq, payload) and counters of the C receiver over ``data``."""
    out = subprocess.run([str(build / "host" / "triscan-fw-decode")], input=data, capture_output=True,
                         timeout=30, check=True).stdout.decode()
    frames, stats = [], ()
    for line in out.splitlines():
        w = line.split()
        if w[0] == "frame":
            frames.append((int(w[1]), int(w[2]), bytes.fromhex(w[3]) if len(w) > 3 else b""))
        elif w[0] == "stats":
            stats = tuple(int(v) for v in w[1:])
    return frames, stats


def py_decode(data: bytes, *, bytewise: bool = True) -> tuple[list[tuple[int, int, bytes]], tuple[int, ...]]:
    """The same from the Python Packetizer (fed byte by byte, as a UART delivers them, or at once)."""
    p = mp.Packetizer()
    frames = []
    for chunk in ([data[i : i + 1] for i in range(len(data))] if bytewise else [data]):
        frames += [(f.msg_type, f.seq, f.payload) for f in p.feed(chunk)]
    s = p.stats
    return frames, (s.frames, s.garbage, s.truncated, s.crc_errors, s.length_errors, s.version_errors,
                    s.overflows, s.bytes_skipped)


_GOLDEN_WIRES = [p.read_bytes() for p in sorted(GOLDEN.glob("*.bin"))]


@st.composite
def mangled_streams(draw: st.DrawFn) -> bytes:
    """Golden frames, cut, bit-flipped, with bytes inserted or deleted, noise and overlong runs between."""
    parts = []
    for _ in range(draw(st.integers(1, 6))):
        kind = draw(st.sampled_from(["frame", "flip", "cut", "insert", "delete", "noise", "long", "raw"]))
        wire = bytearray(draw(st.sampled_from(_GOLDEN_WIRES)))
        if kind == "flip":
            i = draw(st.integers(0, len(wire) - 1))
            wire[i] ^= 1 << draw(st.integers(0, 7))
        elif kind == "cut":
            wire = wire[: draw(st.integers(1, len(wire) - 1))]
        elif kind == "insert":
            i = draw(st.integers(0, len(wire)))
            wire[i:i] = draw(st.binary(min_size=1, max_size=4))
        elif kind == "delete":
            i = draw(st.integers(1, len(wire) - 2))
            del wire[i]
        elif kind == "noise":
            wire = bytearray(draw(st.binary(max_size=40)))
        elif kind == "long":
            wire = bytearray(draw(st.binary(min_size=250, max_size=400)).replace(b"\x00", b"\x01"))
        elif kind == "raw":  # a frame of the right shape with a random header (versions, lengths)
            body = bytearray(draw(st.binary(min_size=8, max_size=270)))
            if draw(st.booleans()):
                body[-2:] = mp.crc16_ccitt_false(bytes(body[:-2])).to_bytes(2, "little")
            wire = bytearray(b"\x00" + mp.cobs_encode(bytes(body)) + b"\x00")
        parts.append(bytes(wire))
    return b"".join(parts)


@settings(max_examples=60, deadline=None)
@given(data=mangled_streams())
def test_fuzzed_streams_are_accepted_and_rejected_alike_in_c_and_python(build: Path, data: bytes) -> None:
    c_frames, c_stats = c_decode(build, data)
    py_frames, py_stats = py_decode(data)
    assert c_frames == py_frames
    assert c_stats == py_stats  # the same counters: garbage, truncated, CRC, length, version, overflows
    assert py_decode(data, bytewise=False)[0] == py_frames  # however the bytes arrive


@settings(max_examples=30, deadline=None)
@given(data=st.binary(max_size=600))
def test_random_bytes_are_rejected_alike(build: Path, data: bytes) -> None:
    assert c_decode(build, data) == py_decode(data)


def test_a_frame_claiming_more_than_255_payload_bytes_is_refused_by_both(build: Path) -> None:
    payload = bytes(range(1, 129)) + b"\x00" + bytes(range(1, 128))  # 256 bytes; the zero keeps COBS at +1 byte
    body = bytes([1, 0x7F, 1, 0, 0, 1]) + payload  # header: length 256
    raw = body + mp.crc16_ccitt_false(body).to_bytes(2, "little")
    wire = b"\x00" + mp.cobs_encode(raw) + b"\x00"
    assert len(wire) - 2 <= mp.MAX_ENCODED
    frames, stats = c_decode(build, wire)
    assert frames == [] and stats[4] == 1  # a length error in C ...
    assert py_decode(wire) == (frames, stats)  # ... and in Python, where it used to raise ValueError
    assert py_decode(wire, bytewise=False) == (frames, stats)


def test_bench_firmware_json_reports_the_figures(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    import json

    from triscan.tools.bench_firmware import main as bench

    assert bench(["--json", "--commands", "10", "--work-dir", str(tmp_path)]) == 0
    res = json.loads(capsys.readouterr().out)
    for side in ("python", "c_host"):
        assert res[side]["status_ms_p50"] > 0 and res[side]["commands_per_s"] > 0
    assert res["c_vs_python_status_p50"] > 0
    if "avr_flash_bytes" in res:  # with avr-gcc
        assert 2000 < res["avr_flash_bytes"] < FLASH_BYTES and 300 < res["avr_ram_bytes"] < RAM_BYTES
    else:
        assert res["avr"].startswith("not measured")
