"""The session recording: one MCAP file per session with every frame, event, prompt and answer.

A `Recorder` is a context manager (a file left without its summary is what `close()` prevents).
Times are integer nanoseconds on the server's reference clock: `log_time` = when the server
received the message, `publish_time` = the client's capture time mapped to the server clock.
Channel list, flushing and crash safety: docs/recording.md.

The caller's thread (the server's event loop) only appends records to the open chunk, a few
microseconds each. Chunks are compressed and written by a writer thread that serves every
recorder: zstd and file writes release the GIL, so the loop runs while a chunk is compressed.
The records are MCAP's (the `mcap` package's record types for everything but the per-message
ones, which are packed here in bulk: its `Writer` spends about 4 us of Python per message on the
loop).
"""

from __future__ import annotations

import json
import struct
import sys
import tempfile
import threading
import time
import zlib
from array import array
from collections import deque
from collections.abc import Iterable, Iterator
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.writer import MCAP0_MAGIC
from pydantic_core import to_json

from protocol.engine import EFFECT_ADAPTER, EVENT_ADAPTER
from protocol.messages import (
    STREAM_DATA,
    AnswerMsg,
    ClockReport,
    PromptMsg,
    RobotStatusMsg,
    StreamKind,
)
from storage import foxglove
from storage.errors import StorageError

PROFILE = "sean-together"
FORMAT_VERSION = "1"

# pydantic-core's Rust encoder: four times faster than json's on our frames, and it writes
# NaN/inf as null where json would write invalid JSON.
_DUMPS = to_json


def _schema_bytes(schema: dict) -> bytes:
    return json.dumps(schema, separators=(",", ":")).encode()


# Protocol channels: topic -> (schema name, JSON schema).
PROTOCOL_CHANNELS: dict[str, tuple[str, dict]] = {
    "/protocol/events": ("sean_together.EngineEvent", EVENT_ADAPTER.json_schema()),
    "/protocol/effects": ("sean_together.EngineEffect", EFFECT_ADAPTER.json_schema()),
    "/protocol/prompts": ("sean_together.Prompt", PromptMsg.model_json_schema()),
    "/protocol/answers": (
        "sean_together.Answer",
        {
            "type": "object",
            "properties": {
                **AnswerMsg.model_json_schema()["properties"],
                "tapped_at_server": {"type": "integer"},
                "received_at": {"type": "integer"},
                "role": {"type": "string"},
                "duplicate": {"type": "boolean"},
            },
        },
    ),
    # Every robot_status of the robot client (docs/robot.md), with the server's receive time.
    "/robot/status": (
        "sean_together.RobotStatus",
        {
            "type": "object",
            "properties": {
                **RobotStatusMsg.model_json_schema()["properties"],
                "received_at": {"type": "integer", "description": "server clock (ns)"},
            },
        },
    ),
    "/session/notes": (
        "sean_together.Note",
        {
            "type": "object",
            "properties": {"text": {"type": "string"}, "kind": {"type": "string"}},
        },
    ),
    # Foxglove's well-known schemas, derived from the channels above, for its 3D and Log panels.
    "/foxglove/tf": ("foxglove.FrameTransform", foxglove.FrameTransform.model_json_schema()),
    "/foxglove/pedestrians": ("foxglove.PosesInFrame", foxglove.PosesInFrame.model_json_schema()),
    "/foxglove/occupancy": ("foxglove.Grid", foxglove.Grid.model_json_schema()),
    "/foxglove/log": ("foxglove.Log", foxglove.Log.model_json_schema()),
}

CLOCK_SCHEMA = {
    "type": "object",
    "properties": {
        **ClockReport.model_json_schema()["properties"],
        "received_at": {"type": "integer", "description": "server clock (ns)"},
    },
}

# Which of our streams also go to a Foxglove channel, and as what.
_FOXGLOVE_CHILD = {StreamKind.ROBOT_POSE: "robot", StreamKind.PARTICIPANT_POSE: "participant"}
_FOXGLOVE_DERIVED = frozenset((*_FOXGLOVE_CHILD, StreamKind.PEDESTRIANS))  # copied, throttled
# Foxglove copies of pose streams are for looking at: at most 30 per second (capture time) is
# smooth to the eye and keeps the copies off the ingest budget. Our own channels keep every frame.
FOXGLOVE_PERIOD_NS = 33_000_000

# Chunks handed to the writer thread and not yet written, in bytes: past this the loop waits
# (a disk that cannot keep up slows ingest down rather than filling the memory).
MAX_PENDING_BYTES = 64 * 1024 * 1024

# The chunk indexes wait for the summary in an unnamed file next to the recording, written through
# a buffer of this size (a system call every few hundred chunks), not in memory: a chunk index is
# about 150 bytes, 4 chunks a second, 2 MB per session-hour (docs/recording.md).
CHUNK_INDEX_BUFFER = 64 * 1024
# The summary is written from that file in pieces of this size.
_SUMMARY_PIECE = 1024 * 1024

# A message record's opcode, length, channel id, sequence, log time and publish time (MCAP spec).
_MESSAGE = struct.Struct("<BQHIQQ")
_MESSAGE_FIXED = 22  # the record length without the data
# A chunk record up to its compressed records: opcode, length, start, end, uncompressed size,
# uncompressed CRC, compression ("zstd"), compressed size.
_CHUNK = struct.Struct("<BQQQQII4sQ")
_MESSAGE_INDEX = struct.Struct("<BQHI")
_DATA_END = struct.pack("<BQI", Opcode.DATA_END, 4, 0)
_LITTLE = sys.byteorder == "little"


def stream_topic(name: str) -> str:
    return f"/world/{name}"


class RecorderError(StorageError):
    """The recording could not be written (the writer thread's error is the cause)."""


class Recorder:
    """Writes one session's MCAP file. Use as a context manager, or call `close()`; what is
    written after `close()` is not part of the recording and is dropped."""

    def __init__(
        self,
        path: Path,
        *,
        metadata: dict[str, str],
        chunk_size: int = 256 * 1024,
        flush_interval_s: float = 0.25,
    ):
        """`flush_interval_s`: the longest a message waits in memory before `maybe_flush` hands
        it to the writer thread (real seconds); a crash (kill -9) loses at most about this much
        of what reached the server. `flush()` writes everything so far and waits for it."""
        self.path = Path(path)
        self._flush_interval = flush_interval_s
        self._chunk_size = chunk_size
        self._last_flush = time.monotonic()
        self._kinds: dict[str, StreamKind] = {}
        self._stream_channels: dict[str, int] = {}  # a stream's name -> its channel, per frame
        self._foxglove_last: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._closed = False
        self.messages = 0
        # Per chunk, the newest 4096: its oldest message's wait for disk, ns.
        self.flush_latencies: deque[int] = deque(maxlen=4096)
        self._new_chunk()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = _Writer(self.path, self.flush_latencies)
        self._writer.header(
            _record(Header(profile=PROFILE, library=f"sean-together/{FORMAT_VERSION}"))
        )
        self._writer.metadata(
            "session",
            _record(Metadata(name="session", metadata={k: str(v) for k, v in metadata.items()})),
        )
        for topic, (schema_name, schema) in PROTOCOL_CHANNELS.items():
            self._channels[topic] = self._channel(topic, schema_name, schema)

    # -- the open chunk (the caller's thread) ---------------------------------------------------

    def _new_chunk(self) -> None:
        self._parts: list[bytes] = []
        self._size = 0  # bytes of records in the open chunk
        self._index: dict[int, list[int]] = {}  # channel id -> [log_time, offset, ...]
        self._start = self._end = 0
        self._count = 0
        self._oldest: int | None = None  # monotonic ns of its first message

    def _add(
        self, channel_id: int, log_time: int, publish_time: int, sequence: int, data: bytes
    ) -> None:
        index = self._index.get(channel_id)
        if index is None:
            index = self._index[channel_id] = []
        index += (log_time, self._size)
        self._parts += (
            _MESSAGE.pack(
                Opcode.MESSAGE,
                _MESSAGE_FIXED + len(data),
                channel_id,
                sequence,
                log_time,
                publish_time,
            ),
            data,
        )
        self._size += _MESSAGE.size + len(data)
        if self._count:
            if log_time < self._start:
                self._start = log_time
            elif log_time > self._end:
                self._end = log_time
        else:
            self._start = self._end = log_time
            self._oldest = time.monotonic_ns()
        self._count += 1
        self.messages += 1
        if self._size > self._chunk_size:
            self._hand_off()

    def _hand_off(self, *, wake: bool = True) -> None:
        """The open chunk goes to the writer (and wakes its thread); a new one opens."""
        if self._count:
            self._writer.chunk(
                _ChunkJob(
                    self._parts, self._size, self._start, self._end, self._index, self._oldest
                ),
                wake=wake,
            )
            self._new_chunk()
        self._last_flush = time.monotonic()

    def _channel(self, topic: str, schema_name: str, schema: dict) -> int:
        schema_id = self._schemas.get(schema_name)
        if schema_id is None:
            schema_id = self._schemas[schema_name] = len(self._schemas) + 1
            self._definition(
                _record(
                    Schema(
                        id=schema_id,
                        name=schema_name,
                        encoding="jsonschema",
                        data=_schema_bytes(schema),
                    )
                ),
                schema=True,
            )
        channel_id = len(self._channels) + 1
        self._definition(
            _record(
                Channel(
                    id=channel_id,
                    topic=topic,
                    message_encoding="json",
                    schema_id=schema_id,
                    metadata={},
                )
            ),
            schema=False,
        )
        return channel_id

    def _definition(self, record: bytes, *, schema: bool) -> None:
        """A schema or channel: in the open chunk (so it precedes its messages in the file) and
        in the summary."""
        self._parts.append(record)
        self._size += len(record)
        self._writer.definition(record, schema=schema)

    # -- the interface ---------------------------------------------------------------------------

    def add_channel(self, topic: str, schema_name: str, schema: dict) -> None:
        """A JSON channel of the server's own (live prediction's /prediction/*)."""
        if topic not in self._channels:
            self._channels[topic] = self._channel(topic, schema_name, schema)

    @property
    def closed(self) -> bool:
        return self._closed

    def add_stream(self, name: str, kind: StreamKind) -> None:
        topic = stream_topic(name)
        self._kinds[name] = kind
        if topic not in self._channels:
            model = STREAM_DATA[kind]
            self._channels[topic] = self._channel(
                topic, f"sean_together.{model.__name__}", model.model_json_schema()
            )
        self._stream_channels[name] = self._channels[topic]

    def write_frame(
        self, name: str, *, seq: int, log_time: int, publish_time: int, data: dict[str, Any]
    ) -> bytes | None:
        """Record a frame; its message's JSON bytes (None once closed), for live prediction."""
        if self._closed:
            return None
        packed = _DUMPS(data)
        self._add(self._stream_channels[name], log_time, publish_time, seq, packed)
        kind = self._kinds[name]
        if kind in _FOXGLOVE_DERIVED:
            channels = self._channels
            last = self._foxglove_last.get(name, -FOXGLOVE_PERIOD_NS)
            if publish_time - last >= FOXGLOVE_PERIOD_NS:
                self._foxglove_last[name] = publish_time
                if kind is StreamKind.PEDESTRIANS:
                    topic = "/foxglove/pedestrians"
                    message = foxglove.poses_in_frame(data["agents"], publish_time)
                else:
                    topic = "/foxglove/tf"
                    message = foxglove.frame_transform(_FOXGLOVE_CHILD[kind], data, publish_time)
                self._add(channels[topic], log_time, publish_time, seq, _DUMPS(message))
        elif kind is StreamKind.OCCUPANCY:
            self._add(
                self._channels["/foxglove/occupancy"],
                log_time,
                publish_time,
                seq,
                _DUMPS(foxglove.grid(data, publish_time)),
            )
        return packed

    def write(
        self, topic: str, *, log_time: int, message: dict[str, Any], publish_time: int | None = None
    ) -> None:
        if self._closed:
            return
        self._add(
            self._channels[topic],
            log_time,
            log_time if publish_time is None else publish_time,
            0,
            _DUMPS(message),
        )

    def write_log(
        self, text: str, *, log_time: int, stamp: int | None = None, warning: bool = False
    ) -> None:
        """A line for Foxglove's Log panel (protocol events, prompts, answers, notes); `stamp`
        is when it happened if that differs from when it was logged (log_time)."""
        stamp = log_time if stamp is None else stamp
        self.write(
            "/foxglove/log",
            log_time=log_time,
            publish_time=stamp,
            message=foxglove.log(text, stamp, level=foxglove.WARNING if warning else foxglove.INFO),
        )

    def write_clock(self, client: str, *, log_time: int, message: dict[str, Any]) -> None:
        """Each clock estimate of a client, on /clock/<client>, so mapping can be redone offline."""
        topic = f"/clock/{client}"
        if self._closed:
            return
        if topic not in self._channels:
            self._channels[topic] = self._channel(
                topic, "sean_together.ClockEstimate", CLOCK_SCHEMA
            )
        self.write(topic, log_time=log_time, message={**message, "received_at": log_time})

    def maybe_flush(self) -> bool:
        """Hand the open chunk to the writer thread when its oldest message has waited
        `flush_interval_s`; does not wait for the write."""
        if self._count and time.monotonic() - self._last_flush >= self._flush_interval:
            self._hand_off()
            return True
        return False

    def flush_nowait(self) -> Future[None]:
        """Hand everything recorded so far to the writer thread; the future is done once it is
        in the file (or fails with a RecorderError). For an asyncio caller that wants to await
        the disk: `await asyncio.wrap_future(recorder.flush_nowait())`."""
        if self._closed:
            done: Future[None] = Future()
            done.set_result(None)
            return done
        self._hand_off()
        return self._writer.barrier()

    def flush(self) -> None:
        """Everything recorded so far is in the file when this returns. The caller writes what
        the thread has not yet taken itself: compressing the open chunk (at most
        `flush_interval_s` of frames when `maybe_flush` is called regularly) is typically well
        under a millisecond, less than waking the thread would cost on a busy machine."""
        if self._closed:
            return
        self._hand_off(wake=False)  # the thread would only race us for the file lock
        self._writer.drain()

    def close(self) -> None:
        """Writes the last chunk and the summary, and closes the file; waits for both."""
        if self._closed:
            return
        self._closed = True
        self._hand_off(wake=False)
        self._writer.finish()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _crc32(data: bytes, piece: int = 4096) -> int:
    """zlib's CRC-32 in pieces small enough that zlib keeps the GIL (it lets go above 5 KB):
    20-odd microseconds for a 64 KB chunk, cheaper on a busy loop than getting the GIL back."""
    crc, view = 0, memoryview(data)
    for at in range(0, len(view), piece):
        crc = zlib.crc32(view[at : at + piece], crc)
    return crc


def _record(record) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


class _ChunkJob:
    __slots__ = ("end", "index", "oldest", "parts", "size", "start")

    def __init__(
        self,
        parts: list[bytes],
        size: int,
        start: int,
        end: int,
        index: dict[int, list[int]],
        oldest: int | None,
    ):
        self.parts, self.size, self.start, self.end = parts, size, start, end
        self.index, self.oldest = index, oldest


class _WriterThread:
    """The one thread that writes for every recorder of the process, in the order each
    recorder's jobs were handed over. One thread, not one per session: the loop then shares the
    GIL with a single other thread, and each chunk costs it at most two hand-backs."""

    _shared: _WriterThread | None = None
    _create = threading.Lock()

    def __init__(self) -> None:
        self._ready: deque[_Writer] = deque()  # writers with jobs (perhaps already done)
        self._wake = threading.Event()
        self.thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self.thread.start()

    @classmethod
    def shared(cls) -> _WriterThread:
        with cls._create:
            if cls._shared is None or not cls._shared.thread.is_alive():
                cls._shared = cls()
            return cls._shared

    def notify(self, writer: _Writer) -> None:
        self._ready.append(writer)
        self._wake.set()

    def _run(self) -> None:
        while True:
            self._wake.wait()
            self._wake.clear()
            while self._ready:
                writer = self._ready.popleft()
                with writer.file_lock:
                    writer.work()


class _Writer:
    """One recording's file: the jobs handed over, written in order one at a time, and the
    summary at the end. The writer thread does them as they come; a caller that must wait for
    the disk anyway (`drain`) does what is left itself, which saves waiting for the OS to run
    the thread. Whoever writes holds `file_lock`, and jobs are only taken under it, so the
    order holds. The Python work per chunk is a few small packs; zstd and the write run
    without the GIL.

    The summary's chunk indexes, one per chunk, go to an unnamed temporary file in the
    recording's folder (gone with the process if it dies, on the same disk as the recording)
    and are copied into the summary at the end; the rest of the summary is a few records per
    channel. So a recording's memory does not grow with its length."""

    def __init__(self, path: Path, latencies: deque[int]):
        self._file = open(path, "wb", buffering=0)
        self._chunk_indexes = tempfile.TemporaryFile(
            dir=path.parent, prefix=f".{path.name}.", buffering=CHUNK_INDEX_BUFFER
        )
        self._latencies = latencies
        self._jobs: deque = deque()
        self._thread = _WriterThread.shared()
        self.file_lock = threading.Lock()
        self._pending = 0  # bytes of chunks handed over and not yet written
        self._room = threading.Condition()
        self._error: BaseException | None = None
        self._finished = False
        self._offset = 0
        self._compressor = zstandard.ZstdCompressor()
        # The summary, built up as the file is written.
        self._schemas: list[bytes] = []
        self._channels: list[bytes] = []
        self._metadata_indexes: list[bytes] = []
        self._stats = Statistics(
            attachment_count=0,
            channel_count=0,
            channel_message_counts={},
            chunk_count=0,
            message_count=0,
            message_end_time=0,
            message_start_time=0,
            metadata_count=0,
            schema_count=0,
        )
        self._put(("raw", MCAP0_MAGIC))

    # -- the caller's side -----------------------------------------------------------------------

    def _put(self, job, size: int = 0, *, wake: bool = True) -> None:
        if size:
            with self._room:
                while self._pending > MAX_PENDING_BYTES and self._thread.thread.is_alive():
                    self._room.wait(0.1)
                self._pending += size
        self._jobs.append(job)
        if wake:
            self._thread.notify(self)

    def header(self, record: bytes) -> None:
        self._put(("raw", record))

    def metadata(self, name: str, record: bytes) -> None:
        self._put(("metadata", name, record))

    def definition(self, record: bytes, *, schema: bool) -> None:
        (self._schemas if schema else self._channels).append(record)  # only read at finish

    def chunk(self, job: _ChunkJob, *, wake: bool = True) -> None:
        self._put(("chunk", job), job.size, wake=wake)

    def barrier(self) -> Future[None]:
        future: Future[None] = Future()
        self._put(("barrier", future))
        return future

    def drain(self) -> None:
        """Everything handed over is in the file when this returns (or RecorderError)."""
        with self.file_lock:
            self.work()
        self._raise()

    def finish(self) -> None:
        """The summary and the footer, and the file closed, when this returns."""
        self._put(("finish",), wake=False)
        self.drain()

    def _raise(self) -> None:
        if self._error is not None:
            error = RecorderError(f"writing {self._file.name} failed: {self._error!r}")
            error.__cause__ = self._error
            raise error

    # -- whoever holds the file lock -------------------------------------------------------------

    def work(self) -> None:
        """Every job handed over so far, then the file's buffer to the OS."""
        jobs, done = self._jobs, []
        while jobs:
            job = jobs.popleft()
            kind = job[0]
            if self._error is None and kind != "barrier":
                try:
                    getattr(self, f"_do_{kind}")(*job[1:])
                except BaseException as exc:  # noqa: BLE001 - raised to whoever waits next
                    self._error = exc
            if kind == "chunk":
                with self._room:
                    self._pending -= job[1].size
                    self._room.notify_all()
            elif kind == "barrier":
                done.append(job[1])
            elif kind == "finish":
                self._finished = True
        if not self._file.closed:
            try:
                if self._error is None:
                    self._file.flush()
                if self._finished:
                    self._file.close()
                    self._chunk_indexes.close()
            except OSError as exc:
                self._error = self._error or exc
        for future in done:
            if self._error is None:
                future.set_result(None)
            else:
                try:
                    self._raise()
                except RecorderError as error:
                    future.set_exception(error)

    def _write(self, *data: bytes) -> None:
        """One system call for all of `data` (the file is unbuffered): each call that releases
        the GIL is a wait to get it back while the loop is busy, so a chunk makes two (zstd and
        this), not one per record."""
        view = memoryview(b"".join(data) if len(data) > 1 else data[0])
        self._offset += len(view)
        while view:
            view = view[self._file.write(view) :]

    def _do_raw(self, data: bytes) -> None:
        self._write(data)

    def _do_metadata(self, name: str, record: bytes) -> None:
        self._metadata_indexes.append(
            _record(MetadataIndex(offset=self._offset, length=len(record), name=name))
        )
        self._stats.metadata_count += 1
        self._write(record)

    def _do_chunk(self, job: _ChunkJob) -> None:
        raw = b"".join(job.parts)
        crc = _crc32(raw)
        compressed = self._compressor.compress(raw)  # without the GIL
        start = self._offset
        chunk_length = _CHUNK.size + len(compressed)
        records = [
            _CHUNK.pack(
                Opcode.CHUNK,
                chunk_length - 9,
                job.start,
                job.end,
                len(raw),
                crc,
                4,
                b"zstd",
                len(compressed),
            ),
            compressed,
        ]
        index_offsets: dict[int, int] = {}
        offset = index_start = start + chunk_length
        counts = self._stats.channel_message_counts
        for channel_id, entries in job.index.items():
            packed = array("Q", entries)
            if not _LITTLE:
                packed.byteswap()
            index_offsets[channel_id] = offset
            records += (
                _MESSAGE_INDEX.pack(
                    Opcode.MESSAGE_INDEX, 6 + 8 * len(entries), channel_id, 8 * len(entries)
                ),
                packed.tobytes(),
            )
            offset += _MESSAGE_INDEX.size + 8 * len(entries)
            counts[channel_id] = counts.get(channel_id, 0) + len(entries) // 2
        self._write(*records)
        self._chunk_indexes.write(
            _record(
                ChunkIndex(
                    message_start_time=job.start,
                    message_end_time=job.end,
                    chunk_start_offset=start,
                    chunk_length=chunk_length,
                    message_index_offsets=index_offsets,
                    message_index_length=offset - index_start,
                    compression="zstd",
                    compressed_size=len(compressed),
                    uncompressed_size=len(raw),
                )
            )
        )
        stats = self._stats
        messages = sum(len(entries) for entries in job.index.values()) // 2
        stats.message_start_time = (
            job.start if not stats.message_count else min(stats.message_start_time, job.start)
        )
        stats.message_end_time = max(stats.message_end_time, job.end)
        stats.message_count += messages
        stats.chunk_count += 1
        if job.oldest is not None:  # in the file now: this is the real wait
            self._latencies.append(time.monotonic_ns() - job.oldest)

    def _do_finish(self) -> None:
        """Data end, then the summary (schemas, channels, statistics, chunk and metadata
        indexes), its offsets and the footer, as the `mcap` package's writer lays them out. The
        chunk indexes are copied from their file in pieces, so the summary of a long recording
        is never in memory whole."""
        self._write(_DATA_END)
        summary_start = self._offset
        stats = self._stats
        stats.schema_count, stats.channel_count = len(self._schemas), len(self._channels)
        # Every channel, those without messages too (0), in channel id order.
        counts = stats.channel_message_counts
        stats.channel_message_counts = {
            i: counts.get(i, 0) for i in range(1, len(self._channels) + 1)
        }
        spill = self._chunk_indexes
        spill_length = spill.tell()
        spill.flush()
        spill.seek(0)
        groups: list[tuple[int, int, Iterable[bytes]]] = [  # opcode, length, its bytes
            (Opcode.SCHEMA, *_whole(self._schemas)),
            (Opcode.CHANNEL, *_whole(self._channels)),
            (Opcode.STATISTICS, *_whole([_record(stats)])),
            (Opcode.CHUNK_INDEX, spill_length, _pieces(spill, spill_length)),
            (Opcode.METADATA_INDEX, *_whole(self._metadata_indexes)),
        ]
        offsets, crc = bytearray(), 0
        for opcode, length, pieces in groups:
            if not length:
                continue
            offsets += _record(
                SummaryOffset(
                    group_opcode=opcode,
                    group_start=self._offset,
                    group_length=length,
                )
            )
            for piece in pieces:
                crc = zlib.crc32(piece, crc)
                self._write(piece)
        summary_offset_start = self._offset
        footer_head = struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(offsets, crc))
        self._write(
            bytes(offsets),
            _record(
                Footer(
                    summary_start=summary_start,
                    summary_offset_start=summary_offset_start,
                    summary_crc=crc,
                )
            ),
            MCAP0_MAGIC,
        )


def _whole(records: list[bytes]) -> tuple[int, list[bytes]]:
    data = b"".join(records)
    return len(data), [data]


def _pieces(file, length: int) -> Iterator[bytes]:
    """`length` bytes of `file` from where it is, in pieces of at most `_SUMMARY_PIECE`."""
    while length:
        piece = file.read(min(length, _SUMMARY_PIECE))
        if not piece:
            raise RecorderError(f"the chunk index file ended {length} bytes early")
        length -= len(piece)
        yield piece
