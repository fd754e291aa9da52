"""Reading MCAP files: the one reading layer of the export, the recovery and the doctor.

Two ways in, one file format:

* `McapFile(path)` for random access (the export): the chunks and channels from the summary's
  index, or, for a file without one (cut short by a crash), from one scan of what is there;
  `load(chunk)` decompresses one chunk and gives each channel's messages as arrays of offsets, so
  that their headers are read with numpy and only the payloads a caller wants are touched.
* `read_records(path)` for a linear read (recovery, doctor): every record in file order, up to
  the damage and past damaged chunks.

The `mcap` package reads the summary; everything else is parsed here, because decoding every
message into a Python object is what makes a library read slow (bench/export_speed.py measures
both). tests/test_mcapfile.py holds the two to the same answers, on whole and cut-short files.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from storage.errors import StorageError

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 1, 2, 3, 4, 5, 6
OP_MESSAGE_INDEX, OP_METADATA, OP_DATA_END = 7, 12, 15
_U64 = struct.Struct("<Q")
_U32 = struct.Struct("<I")
_U16 = struct.Struct("<H")
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
MESSAGE_HEADER_BYTES = 31  # opcode, record length and the message head above


class McapReadError(StorageError):
    """An MCAP file, or a part of one, cannot be read."""


@dataclass(frozen=True)
class Schema:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True)
class Channel:
    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]


@dataclass(frozen=True)
class Message:
    channel_id: int
    sequence: int
    log_time: int
    publish_time: int
    data: bytes


@dataclass(frozen=True)
class Metadata:
    name: str
    metadata: dict[str, str]


# ------------------------------------------------------------------------------- records


def _str(data, pos: int) -> tuple[str, int]:
    n = _U32.unpack_from(data, pos)[0]
    end = pos + 4 + n
    if end > len(data):
        raise McapReadError("a string runs past its record")
    return bytes(data[pos + 4 : end]).decode("utf-8"), end


def _map(data, pos: int) -> tuple[dict[str, str], int]:
    n = _U32.unpack_from(data, pos)[0]
    end, pos = pos + 4 + n, pos + 4
    out = {}
    while pos < end:
        key, pos = _str(data, pos)
        out[key], pos = _str(data, pos)
    if pos != end:
        raise McapReadError("a map runs past its length")
    return out, end


def _schema(body) -> Schema:
    sid = _U16.unpack_from(body, 0)[0]
    name, p = _str(body, 2)
    encoding, p = _str(body, p)
    n = _U32.unpack_from(body, p)[0]
    return Schema(sid, name, encoding, bytes(body[p + 4 : p + 4 + n]))


def _channel(body) -> Channel:
    cid, sid = struct.unpack_from("<HH", body, 0)
    topic, p = _str(body, 4)
    encoding, p = _str(body, p)
    metadata, _ = _map(body, p)
    return Channel(cid, sid, topic, encoding, metadata)


def _message(body) -> Message:
    cid, seq, log, pub = _MESSAGE_HEAD.unpack_from(body, 0)
    return Message(cid, seq, log, pub, bytes(body[22:]))


def _decompress(compression: str, data, size: int) -> bytes:
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    if compression == "":
        return bytes(data)
    raise McapReadError(f"unsupported chunk compression {compression!r}")


def parse_chunk(buf, pos: int = 0) -> tuple[bytes, int, int]:
    """(uncompressed records, message start time, end time) of the chunk record at buf[pos],
    its CRC checked."""
    if buf[pos] != OP_CHUNK:
        raise McapReadError("not a chunk record")
    p = pos + 9
    start, end, size = struct.unpack_from("<QQQ", buf, p)
    crc = _U32.unpack_from(buf, p + 24)[0]
    compression, p = _str(buf, p + 28)
    n = _U64.unpack_from(buf, p)[0]
    data = buf[p + 8 : p + 8 + n]
    if len(data) != n:
        raise McapReadError("chunk cut short")
    try:
        records = _decompress(compression, data, size)
    except McapReadError:
        raise
    except Exception as exc:  # the codec's own error: a damaged chunk
        raise McapReadError(f"chunk does not decompress ({exc})") from None
    if len(records) != size:
        raise McapReadError(f"chunk decompresses to {len(records)} bytes, not {size}")
    if crc and zlib.crc32(records) != crc:
        raise McapReadError("chunk CRC mismatch")
    return records, start, end


def _records(data) -> Iterator[tuple[int, int, int, int]]:
    """(opcode, offset of the record, start and end of its body) of each record in `data`;
    McapReadError if the last one runs past the end."""
    pos, n = 0, len(data)
    while pos < n:
        if pos + 9 > n:
            raise McapReadError(f"a record is cut short at byte {pos}")
        op, length = data[pos], _U64.unpack_from(data, pos + 1)[0]
        body, end = pos + 9, pos + 9 + length
        if end > n:
            raise McapReadError(f"a record is cut short at byte {pos}")
        yield op, pos, body, end
        pos = end


def chunk_contents(
    records: bytes,
) -> tuple[dict[int, Schema], dict[int, Channel], dict[int, tuple[np.ndarray, np.ndarray]]]:
    """Schemas, channels and a per-channel (log times, record offsets) index of a chunk's
    uncompressed records."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    found: dict[int, tuple[list, list]] = {}
    view = memoryview(records)
    for op, pos, body, end in _records(records):
        if op == OP_MESSAGE:
            if end - body < _MESSAGE_HEAD.size:
                raise McapReadError(f"a message record of {end - body} bytes")
            cid = _U16.unpack_from(records, body)[0]
            logs, offsets = found.setdefault(cid, ([], []))
            logs.append(_U64.unpack_from(records, body + 6)[0])
            offsets.append(pos)
        elif op == OP_CHANNEL:
            channel = _channel(view[body:end])
            channels[channel.id] = channel
        elif op == OP_SCHEMA:
            schema = _schema(view[body:end])
            schemas[schema.id] = schema
    index = {
        cid: (np.asarray(logs, dtype=np.uint64), np.asarray(offsets, dtype=np.int64))
        for cid, (logs, offsets) in found.items()
    }
    return schemas, channels, index


# ------------------------------------------------------------------------ a linear read


@dataclass
class Scan:
    """What a linear read of a file found; filled in as its iterator advances."""

    complete: bool = False  # the footer was reached
    damage: str | None = None  # the first problem, or why the read stopped early
    problems: list[str] = field(default_factory=list)  # every problem, in file order
    profile: str = ""
    library: str = ""
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: list[Metadata] = field(default_factory=list)
    messages: int = 0

    def problem(self, text: str) -> None:
        self.problems.append(text)
        if self.damage is None:
            self.damage = text


@dataclass
class ScannedChunk:
    offset: int  # file offset of the chunk record
    length: int  # bytes of the record, opcode and length included
    start: int  # message log time range
    end: int
    index: dict[int, tuple[np.ndarray, np.ndarray]]
    records: bytes | None  # the uncompressed records, when the caller asked to keep them


def _top_level(
    handle, scan: Scan, *, keep_records: bool
) -> Iterator[tuple[int, int, bytes | ScannedChunk]]:
    """(opcode, file offset, body or chunk) of each top-level record, reading on past a damaged
    chunk and stopping at the footer, at a record cut short, or at the end of the file."""
    size = os.fstat(handle.fileno()).st_size
    handle.seek(0)
    if handle.read(len(MAGIC)) != MAGIC:
        scan.problem("not an MCAP file (no magic bytes)")
        return
    pos = len(MAGIC)
    while True:
        if pos + 9 > size:
            if pos < size:
                scan.problem(
                    f"ends in the middle of a record at byte {pos} (cut short); its "
                    f"last {size - pos} bytes are ignored"
                )
            break
        handle.seek(pos)
        head = handle.read(9)
        op, length = head[0], _U64.unpack_from(head, 1)[0]
        if pos + 9 + length > size:
            scan.problem(
                f"ends in the middle of a record at byte {pos} (cut short); its last "
                f"{size - pos} bytes are ignored"
            )
            break
        if op == OP_CHUNK:
            handle.seek(pos)
            buf = handle.read(9 + length)
            try:
                records, start, end = parse_chunk(buf)
                schemas, channels, index = chunk_contents(records)
            except (McapReadError, struct.error, UnicodeDecodeError) as exc:
                scan.problem(f"chunk at byte {pos} unreadable ({exc}); its messages are missing")
            else:
                scan.schemas.update(schemas)
                scan.channels.update(channels)
                yield (
                    op,
                    pos,
                    ScannedChunk(
                        pos, 9 + length, start, end, index, records if keep_records else None
                    ),
                )
        elif op in (OP_HEADER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_METADATA, OP_FOOTER):
            body = handle.read(length)
            try:
                if op == OP_MESSAGE and len(body) < _MESSAGE_HEAD.size:
                    raise McapReadError(f"a message record of {len(body)} bytes")
                if op == OP_HEADER:
                    scan.profile, p = _str(body, 0)
                    scan.library, _ = _str(body, p)
                elif op == OP_SCHEMA:
                    schema = _schema(body)
                    scan.schemas[schema.id] = schema
                elif op == OP_CHANNEL:
                    channel = _channel(body)
                    scan.channels[channel.id] = channel
                elif op == OP_METADATA:
                    name, p = _str(body, 0)
                    scan.metadata.append(Metadata(name, _map(body, p)[0]))
            except (McapReadError, struct.error, UnicodeDecodeError) as exc:
                scan.problem(f"record at byte {pos} unreadable ({exc})")
            else:
                yield op, pos, body
            if op == OP_FOOTER:
                handle.seek(pos + 9 + length)
                if handle.read(len(MAGIC)) == MAGIC:
                    scan.complete = True
                else:
                    scan.problem("the closing magic bytes after the footer are missing")
                break
        pos += 9 + length
    if not scan.complete and scan.damage is None:
        scan.problem("the file ends without a footer")


def read_records(path: Path) -> tuple[Scan, Iterator[tuple[Channel, Message]]]:
    """Read a file record by record, whole or damaged. Returns the scan (filled in as the
    iterator advances) and an iterator over (channel, message) in file order."""
    scan = Scan()

    def messages() -> Iterator[tuple[Channel, Message]]:
        with open(path, "rb") as handle:
            for op, pos, item in _top_level(handle, scan, keep_records=True):
                if op == OP_MESSAGE and isinstance(item, bytes):
                    found = [_message(item)]
                elif isinstance(item, ScannedChunk) and item.records is not None:
                    view = memoryview(item.records)
                    found = [
                        _message(view[body:end])
                        for kind, _, body, end in _records(item.records)
                        if kind == OP_MESSAGE
                    ]
                else:
                    continue
                for message in found:
                    channel = scan.channels.get(message.channel_id)
                    if channel is None:
                        scan.problem(
                            f"a message at byte {pos} names channel "
                            f"{message.channel_id}, which is not defined before it"
                        )
                        continue
                    scan.messages += 1
                    yield channel, message

    return scan, messages()


# ---------------------------------------------------------------------- random access


@dataclass
class Chunk:
    """One chunk of a file: where it is, its log-time range, and where its messages are."""

    order: int  # position in its file
    offset: int  # file offset of the chunk record
    length: int  # bytes of the chunk record, opcode and length included
    index_length: int  # bytes of the message index records that follow it
    start: int
    end: int
    index_offsets: dict[int, int] | None  # channel id -> file offset of its message index
    scanned: dict[int, tuple[np.ndarray, np.ndarray]] | None = None  # without a summary

    def has(self, channel_id: int) -> bool:
        if self.index_offsets is not None:
            return channel_id in self.index_offsets
        return self.scanned is not None and channel_id in self.scanned


_HEADER = np.arange(MESSAGE_HEADER_BYTES)


@dataclass
class LoadedChunk:
    """A chunk's uncompressed records, and per channel the (log times, offsets) of its
    messages."""

    records: bytes
    index: dict[int, tuple[np.ndarray, np.ndarray]]

    def __post_init__(self):
        self.view = np.frombuffer(self.records, dtype=np.uint8)

    def headers(
        self, channel_id: int, log_lo: int | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """(record offsets, record lengths, sequences, publish times) of a channel's messages
        logged at or after `log_lo`, in one vectorised gather; None when there are none."""
        found = self.index.get(channel_id)
        if found is None or len(found[0]) == 0:
            return None
        logs, offsets = found
        if log_lo is not None:
            offsets = offsets[logs >= np.uint64(max(log_lo, 0))]
        if len(offsets) == 0:
            return None
        block = self.view[offsets[:, None] + _HEADER]
        length = np.ascontiguousarray(block[:, 1:9]).view("<u8")[:, 0].astype(np.int64)
        seq = np.ascontiguousarray(block[:, 11:15]).view("<u4")[:, 0].astype(np.int64)
        pub = np.ascontiguousarray(block[:, 23:31]).view("<u8")[:, 0].astype(np.int64)
        return offsets, length, seq, pub

    def message(self, offset: int) -> Message:
        length = _U64.unpack_from(self.records, offset + 1)[0]
        return _message(memoryview(self.records)[offset + 9 : offset + 9 + length])


class McapFile:
    """One MCAP file opened for random access: its channels and chunks, through the summary's
    index, or, for a file without a summary, by one scan of what is there (`indexed` False,
    `problems` saying what was lost)."""

    def __init__(self, path: Path, *, use_summary: bool = True):
        self.path = Path(path)
        self.indexed = False
        self.summary_error: str | None = None  # why the summary could not be used
        self.problems: list[str] = []
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.chunks: list[Chunk] = []
        self._handle = open(self.path, "rb")
        try:
            if self._handle.read(len(MAGIC)) != MAGIC:
                raise McapReadError("not an MCAP file")
            if use_summary:
                try:
                    self._read_summary()
                except Exception as exc:  # a cut-off or damaged end of file
                    self.chunks, self.channels, self.schemas = [], {}, {}
                    self.summary_error = str(exc) or type(exc).__name__
            if not self.indexed:
                self._scan()
        except BaseException:
            self._handle.close()
            raise

    def close(self) -> None:
        self._handle.close()

    def __enter__(self) -> McapFile:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def schema_name(self, channel_id: int) -> str:
        channel = self.channels.get(channel_id)
        schema = self.schemas.get(channel.schema_id) if channel else None
        return schema.name if schema else ""

    def _read_summary(self) -> None:
        from mcap.reader import SeekingReader

        self._handle.seek(0)
        summary = SeekingReader(self._handle, validate_crcs=False).get_summary()
        if summary is None or not summary.chunk_indexes:
            raise McapReadError("no summary section" if summary is None else "no chunk index")
        self.schemas = {
            sid: Schema(sid, s.name, s.encoding, bytes(s.data))
            for sid, s in summary.schemas.items()
        }
        self.channels = {
            cid: Channel(cid, c.schema_id, c.topic, c.message_encoding, dict(c.metadata))
            for cid, c in summary.channels.items()
        }
        ordered = sorted(summary.chunk_indexes, key=lambda ci: ci.chunk_start_offset)
        self.chunks = [
            Chunk(
                i,
                ci.chunk_start_offset,
                ci.chunk_length,
                ci.message_index_length,
                ci.message_start_time,
                ci.message_end_time,
                dict(ci.message_index_offsets),
            )
            for i, ci in enumerate(ordered)
        ]
        self.indexed = True

    def _scan(self) -> None:
        scan = Scan()
        for _, _, item in _top_level(self._handle, scan, keep_records=False):
            if isinstance(item, ScannedChunk):
                self.chunks.append(
                    Chunk(
                        len(self.chunks),
                        item.offset,
                        item.length,
                        0,
                        item.start,
                        item.end,
                        None,
                        item.index,
                    )
                )
        self.schemas, self.channels = scan.schemas, scan.channels
        self.problems = [p for p in scan.problems if p != "the file ends without a footer"]
        if not self.chunks:
            raise McapReadError("no readable chunk")

    def load(self, chunk: Chunk, channel_ids: set[int] | None = None) -> LoadedChunk:
        """Decompress one chunk; its message index for `channel_ids` (None: every channel)."""
        handle = self._handle
        handle.seek(chunk.offset)
        buf = handle.read(chunk.length + chunk.index_length)
        records, _, _ = parse_chunk(buf)
        if chunk.scanned is not None:
            return LoadedChunk(records, chunk.scanned)
        index = {}
        for cid, offset in (chunk.index_offsets or {}).items():
            if channel_ids is not None and cid not in channel_ids:
                continue
            p = offset - chunk.offset
            if p + 15 > len(buf) or buf[p] != OP_MESSAGE_INDEX:
                raise McapReadError("message index not where the chunk index says")
            n = _U32.unpack_from(buf, p + 11)[0]
            pairs = np.frombuffer(buf, dtype="<u8", count=n // 8, offset=p + 15).reshape(-1, 2)
            index[cid] = (pairs[:, 0], pairs[:, 1].astype(np.int64))
        return LoadedChunk(records, index)

    def messages(self) -> Iterator[Message]:
        """Every message of every chunk, chunk by chunk in file order, each chunk's in log-time
        order (as its message index lists them)."""
        for chunk in self.chunks:
            loaded = self.load(chunk)
            pieces = [(logs, offsets) for logs, offsets in loaded.index.values()]
            if not pieces:
                continue
            logs = np.concatenate([p[0] for p in pieces])
            offsets = np.concatenate([p[1] for p in pieces])
            for i in np.lexsort((offsets, logs)).tolist():
                yield loaded.message(int(offsets[i]))
