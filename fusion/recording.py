"""Recording of the incoming Profile stream to an MCAP file, and reading it back.

MCAP (https://mcap.dev) is the robotics log container: ``mcap`` CLI, Foxglove and the ``mcap``
Python readers open our files. Each Zenoh key expression is one MCAP channel (topic = the key);
each message is the encoded message exactly as received, ``log_time`` = the receive time in ns
since the Unix epoch. Every channel declares message encoding ``triscan/1`` and a schema per
message type (``triscan.Profile``, ``triscan.SweepDone``...; :mod:`triscan.protocol.recordings`)
whose data is the byte layout; the ``triscan`` metadata record names the wire version
(``wire_version``). :meth:`Recorder.add_channel` and :meth:`Recorder.write` add channels of other
encodings (the viewers' schemas of :mod:`triscan.fusion.runexport`).

Crash safety: messages go into chunks (zstd-compressed, CRC-checked) that are written out when
they reach ``chunk_size`` bytes, when ``flush_interval_s`` has passed since the last write, and
on :meth:`Recorder.flush`. Whatever was written survives the process dying; only the chunk being
filled is lost. A file that was not closed has no MCAP footer: :func:`iter_recording` still
yields every message before the end and then says where the file stops.

The recorder is thread-safe (one lock around each append), so Zenoh callbacks may call it.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Collection, Iterator, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

from triscan.protocol.codec import VERSION
from triscan.protocol.errors import TriscanError
from triscan.protocol.recordings import MESSAGE_ENCODING, TRISCAN_ENCODINGS, schema_for_key

log = logging.getLogger(__name__)

#: MCAP profile field of our files
MCAP_PROFILE = "triscan"
#: default channel message encoding: the triscan wire family (triscan.protocol.recordings)
DEFAULT_MESSAGE_ENCODING = MESSAGE_ENCODING
#: the largest single record the reader accepts before calling the file corrupt, bytes
MAX_RECORD_BYTES = 256 * 1024 * 1024


class RecordingError(TriscanError):
    """A recording is damaged or truncated.

    Attributes
    ----------
    path : pathlib.Path
        The file.
    offset : int
        Byte offset where the damage starts (the end of the last good record).
    messages_read : int
        Messages yielded before the damage.
    """

    def __init__(self, path: str | os.PathLike[str], offset: int, messages_read: int, reason: str):
        self.path = Path(path)
        self.offset = int(offset)
        self.messages_read = int(messages_read)
        super().__init__(
            f"recording {self.path}: {reason} at byte offset {self.offset} "
            f"(after {self.messages_read} good messages)"
        )


class Recorder:
    """Append received messages to an MCAP recording.

    Parameters
    ----------
    path : str or os.PathLike
        The ``.mcap`` file to create.
    overwrite : bool
        Replace an existing file; otherwise an existing file raises ``FileExistsError``.
    chunk_size : int
        Uncompressed chunk size that triggers a write, bytes.
    flush_interval_s : float
        Longest time a message waits in the open chunk before being written, s (checked on
        each append; call :meth:`flush` when the stream stops).
    compression : {"zstd", "lz4", "none"}
        Chunk compression.
    message_encoding : str
        MCAP message encoding of the channels :meth:`append` opens (``triscan/1``).
    metadata : mapping of str to str, optional
        Stored in the MCAP metadata record named ``triscan`` (e.g. fleet), with ``wire_version``
        (the wire version this package writes) added.
    fsync : bool
        Also ``fsync`` on every flush (survives a power cut, not only a process crash).

    Examples
    --------
    >>> with Recorder("run.mcap") as rec:          # doctest: +SKIP
    ...     rec.append("triscan/f/robot/r1/profile", payload, time.time_ns())
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        overwrite: bool = False,
        chunk_size: int = 256 * 1024,
        flush_interval_s: float = 1.0,
        compression: str = "zstd",
        message_encoding: str = DEFAULT_MESSAGE_ENCODING,
        metadata: Mapping[str, str] | None = None,
        fsync: bool = False,
    ) -> None:
        from mcap.writer import CompressionType, Writer

        kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                 "none": CompressionType.NONE}
        if compression not in kinds:
            raise ValueError(f"expected compression in {sorted(kinds)}, got {compression!r}")
        if chunk_size <= 0:
            raise ValueError(f"expected chunk_size > 0 (bytes), got {chunk_size}")
        if not flush_interval_s > 0:
            raise ValueError(f"expected flush_interval_s > 0 (s), got {flush_interval_s}")
        self.path = Path(path)
        self._file = open(self.path, "wb" if overwrite else "xb")  # closed by close()
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=kinds[compression])
        self._writer.start(profile=MCAP_PROFILE, library="triscan")
        self._writer.add_metadata("triscan", {"wire_version": str(VERSION),
                                              **{str(k): str(v) for k, v in (metadata or {}).items()}})
        self._encoding = message_encoding
        self._channels: dict[str, int] = {}
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._sequence: dict[int, int] = {}
        self._lock = threading.Lock()
        self._flush_interval_ns = int(flush_interval_s * 1e9)
        self._last_flush_ns = time.monotonic_ns()
        self._fsync = fsync
        self._closed = False
        self.messages = 0
        self.bytes_in = 0

    def append(self, key: str, data: bytes, time_ns: int | None = None) -> None:
        """Record one message.

        Parameters
        ----------
        key : str
            The Zenoh key expression it arrived on (the MCAP topic).
        data : bytes
            The encoded message, as received.
        time_ns : int, optional
            Receive time, ns since the Unix epoch (now when omitted).
        """
        if not key:
            raise ValueError("expected a non-empty key expression, got ''")
        stamp = time.time_ns() if time_ns is None else int(time_ns)
        if stamp < 0:
            raise ValueError(f"expected time_ns >= 0, got {stamp}")
        payload = bytes(data)
        with self._lock:
            if self._closed:
                raise ValueError(f"recording {self.path} is closed")
            channel = self._channels.get(key)
            if channel is None:
                channel = self._add_channel_locked(key, self._encoding, schema_for_key(key))
                self._channels[key] = channel
            self._write_locked(channel, payload, stamp, stamp)

    def add_channel(self, topic: str, message_encoding: str, schema: tuple[str, str, bytes] | None,
                    metadata: Mapping[str, str] | None = None) -> int:
        """Open a channel of any encoding; returns its id for :meth:`write`.

        Parameters
        ----------
        topic : str
            The MCAP topic.
        message_encoding : str
            E.g. ``protobuf``.
        schema : tuple of (str, str, bytes), optional
            ``(name, encoding, data)``; a schema already written is reused.
        metadata : mapping of str to str, optional
            The channel's metadata.
        """
        if not topic:
            raise ValueError("expected a non-empty topic, got ''")
        with self._lock:
            if self._closed:
                raise ValueError(f"recording {self.path} is closed")
            return self._add_channel_locked(topic, message_encoding, schema, metadata)

    def write(self, channel: int, data: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Write one message on a channel of :meth:`add_channel` (times in ns since the Unix epoch)."""
        if log_time_ns < 0:
            raise ValueError(f"expected log_time_ns >= 0, got {log_time_ns}")
        with self._lock:
            if self._closed:
                raise ValueError(f"recording {self.path} is closed")
            if channel not in self._sequence:
                raise ValueError(f"recording {self.path}: no channel {channel}")
            self._write_locked(channel, bytes(data), int(log_time_ns),
                               int(log_time_ns if publish_time_ns is None else publish_time_ns))

    def _add_channel_locked(self, topic: str, encoding: str, schema: tuple[str, str, bytes] | None,
                            metadata: Mapping[str, str] | None = None) -> int:
        schema_id = 0
        if schema is not None:
            schema_id = self._schemas.get(schema, 0)
            if not schema_id:
                name, schema_encoding, data = schema
                schema_id = self._schemas[schema] = self._writer.register_schema(name, schema_encoding, data)
        channel: int = self._writer.register_channel(topic, encoding, schema_id=schema_id,
                                                     metadata=dict(metadata or {}))
        self._sequence[channel] = 0
        return channel

    def _write_locked(self, channel: int, payload: bytes, log_ns: int, publish_ns: int) -> None:
        seq = self._sequence[channel]
        self._sequence[channel] = seq + 1
        self._writer.add_message(channel, log_time=log_ns, data=payload,
                                 publish_time=publish_ns, sequence=seq & 0xFFFFFFFF)
        self.messages += 1
        self.bytes_in += len(payload)
        now = time.monotonic_ns()
        if now - self._last_flush_ns >= self._flush_interval_ns:
            self._flush_locked(now)

    def _flush_locked(self, now_ns: int) -> None:
        self._writer.flush()
        if self._fsync:
            os.fsync(self._file.fileno())
        self._last_flush_ns = now_ns

    def flush(self) -> None:
        """Write the open chunk and everything buffered to the file."""
        with self._lock:
            if not self._closed:
                self._flush_locked(time.monotonic_ns())

    def close(self) -> None:
        """Write the MCAP summary and footer and close the file (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
                self._file.flush()
                if self._fsync:
                    os.fsync(self._file.fileno())
            finally:
                self._file.close()
        log.info("recording %s closed: %d messages, %d B of payload",
                 self.path, self.messages, self.bytes_in)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def iter_recording(
    path: str | os.PathLike[str], strict: bool = True,
    encodings: Collection[str] | None = TRISCAN_ENCODINGS,
) -> Iterator[tuple[str, int, bytes]]:
    """Yield the messages of a recording in file order.

    Parameters
    ----------
    path : str or os.PathLike
        An MCAP file (ours, or any MCAP file: channel topics are the keys).
    strict : bool
        On damage or truncation, raise :class:`RecordingError` after yielding every message
        before it (True), or log a warning and stop (False: replaying a crashed recording).
    encodings : collection of str, optional
        Yield only the messages of channels with these message encodings (default: the triscan
        wire messages, ``triscan/1`` and the older ``triscan.profile``, not the viewers' channels
        of a run recording); None: every message.

    Yields
    ------
    tuple of (str, int, bytes)
        ``(key, time_ns, data)``: the key expression, the receive time (ns since the Unix
        epoch) and the message bytes.

    Raises
    ------
    RecordingError
        (strict) If the file is not MCAP, is truncated (no footer: the recorder was not
        closed) or a record is corrupt (bad CRC, bad length), naming the file and the offset.
    FileNotFoundError
        If there is no such file.
    """
    from mcap.records import Channel, Chunk, DataEnd, Footer, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    path = Path(path)
    count = 0
    topics: dict[int, str] = {}
    skipped: set[int] = set()
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        # the stream reader skips records of unknown type, as MCAP allows; in our own files
        # there are none, so one is a damaged opcode, and what it held must not silently vanish
        unknown = _first_unknown_record(f, size)
        f.seek(0)
        good_end = 0
        reader = StreamReader(f, validate_crcs=True, emit_chunks=True,
                              record_size_limit=MAX_RECORD_BYTES)
        records = reader.records
        footer = False
        data_ended = False
        while True:
            try:
                record = next(records)
                inner = (breakup_chunk(record, validate_crc=True)
                         if isinstance(record, Chunk) else [record])
            except StopIteration:
                break
            except Exception as exc:  # any parse failure means the file is damaged here
                reason = _damage_reason(exc, f.fileno(), good_end, size)
                if strict:
                    raise RecordingError(path, good_end, count, reason) from exc
                log.warning("recording %s: %s at byte offset %d; replaying the %d messages before",
                            path, reason, good_end, count)
                return
            if unknown is not None and f.tell() > unknown[0]:
                reason = f"unknown record type {unknown[1]:#04x} (a damaged opcode?)"
                if strict:
                    raise RecordingError(path, unknown[0], count, reason)
                log.warning("recording %s: %s at byte offset %d; replaying the %d messages before",
                            path, reason, unknown[0], count)
                return
            for rec in inner:
                if isinstance(rec, Channel):
                    topics[rec.id] = rec.topic
                    if encodings is not None and rec.message_encoding not in encodings:
                        skipped.add(rec.id)
                elif isinstance(rec, DataEnd):
                    data_ended = True
                elif isinstance(rec, Message):
                    topic = topics.get(rec.channel_id)
                    if topic is None or data_ended:
                        # (the summary section holds no messages: one there is a damaged opcode)
                        reason = (f"message on unknown channel {rec.channel_id}" if topic is None
                                  else "a message after the data section (a damaged opcode?)")
                        if strict:
                            raise RecordingError(path, good_end, count, reason)
                        log.warning("recording %s: %s at byte offset %d", path, reason, good_end)
                        return
                    if rec.channel_id in skipped:
                        continue
                    count += 1
                    yield topic, int(rec.log_time), bytes(rec.data)
                elif isinstance(rec, Footer):
                    footer = True
            good_end = f.tell()
    if not footer:  # pragma: no cover - the stream reader raises before this
        raise RecordingError(path, good_end, count, "no footer")


def _first_unknown_record(f: Any, size: int) -> tuple[int, int] | None:
    """(offset, opcode) of the first record in the data section of a type :class:`Recorder` never
    writes there, in a file it wrote (its header names our profile); None otherwise.

    Walks the record headers only (opcode u8, length u64), from the magic to DATA_END.
    """
    import struct

    from mcap.opcode import Opcode

    # what our data section holds; anything else before DATA_END is a damaged opcode
    # (messages, channels and schemas only ever inside chunks, which carry a CRC; the metadata
    # the service records, e.g. its fleet, stands on its own)
    known = {int(op) for op in (Opcode.HEADER, Opcode.METADATA, Opcode.CHUNK, Opcode.MESSAGE_INDEX,
                                Opcode.DATA_END)}
    f.seek(8)
    head = f.read(9)
    if len(head) < 9 or head[0] != int(Opcode.HEADER):
        return None
    (length,) = struct.unpack_from("<Q", head, 1)
    body = f.read(min(length, 1 << 16))
    if MCAP_PROFILE.encode() not in body[:4 + len(MCAP_PROFILE)]:
        return None  # another writer's file: private record types are its right
    offset = 8 + 9 + length
    while offset + 9 <= size:
        f.seek(offset)
        head = f.read(9)
        if head[0] not in known:
            return offset, head[0]
        if head[0] == int(Opcode.DATA_END):
            return None
        (length,) = struct.unpack_from("<Q", head, 1)
        offset += 9 + length
    return None


def _damage_reason(exc: Exception, fd: int, offset: int, size: int) -> str:
    """Words for what went wrong at ``offset`` of a file of ``size`` bytes."""
    import struct

    from mcap.exceptions import InvalidMagic, RecordLengthLimitExceeded

    if size == 0:
        return "empty file"
    if isinstance(exc, InvalidMagic):
        if offset == 0:
            return "not an MCAP file (bad magic)"
        return "bad closing magic" if size - offset >= 8 else "truncated closing magic"
    if offset >= size:
        return "ends without an MCAP footer (the recorder was not closed: a crash?)"
    left = size - offset
    if offset == 0:
        return "truncated magic" if left < 8 else f"corrupt start ({type(exc).__name__}: {exc})"
    if left < 9:
        return f"truncated inside a record header ({left} B left)"
    (length,) = struct.unpack("<Q", os.pread(fd, 8, offset + 1))
    if isinstance(exc, RecordLengthLimitExceeded):
        return f"corrupt record length ({length} B)"
    if 9 + length > left:
        return f"truncated inside a record (it needs {9 + length} B, {left} B left)"
    return f"corrupt record ({type(exc).__name__}: {exc})"
