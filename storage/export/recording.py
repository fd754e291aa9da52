"""Reading a session's recording: every part's channels and chunks, and the messages of a
stream within a time range, through the MCAP index (or one scan of a file cut short)."""

from __future__ import annotations

import os
import struct
import zlib
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from storage.export.options import NS, Warn

# Stream kinds, by the schema name the recorder gives each /world/<name> channel.
KINDS = ("robot_pose", "participant_pose", "pedestrians", "gaze", "face", "occupancy", "goal")
_SCHEMA_KIND = {
    "sean_together.RobotPoseData": "robot_pose",
    "sean_together.ParticipantPoseData": "participant_pose",
    "sean_together.PedestriansData": "pedestrians",
    "sean_together.GazeData": "gaze",
    "sean_together.FaceData": "face",
    "sean_together.OccupancyData": "occupancy",
    "sean_together.GoalData": "goal",
}
WINDOW_KINDS = ("robot_pose", "participant_pose", "pedestrians", "gaze", "face")
STATE_KINDS = ("occupancy", "goal")  # sent once per task or on change: the latest one holds
EFFECTS_TOPIC = "/protocol/effects"

_MAGIC = b"\x89MCAP0\r\n"
_OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 2, 3, 4, 5, 6
_OP_MESSAGE_INDEX, _OP_DATA_END = 7, 15
_U64 = struct.Struct("<Q")
_U32 = struct.Struct("<I")
_U16 = struct.Struct("<H")
# Beyond a window, how far (log time) to look for late frames of a stream before giving up:
# frames reach the server some time after capture, more so on a sped-up clock.
_LAG_CAP_S = 2.0
# Frames captured inside a window may be logged slightly before it (clock mapping error).
_EARLY_S = 0.5
_CACHE_BYTES = 32 * 2**20  # decompressed chunks kept for the next window


class RecordingError(Exception):
    """A recording part cannot be read at all."""


_HEADER = np.arange(31)  # a message record's opcode, length, channel, sequence and two times


def _message_headers(buf: np.ndarray, offsets: np.ndarray):
    """(record length, sequence, publish time) of the message records at `offsets`, in one
    vectorised gather instead of a Python loop over the records."""
    block = buf[offsets[:, None] + _HEADER]
    length = np.ascontiguousarray(block[:, 1:9]).view("<u8")[:, 0].astype(np.int64)
    seq = np.ascontiguousarray(block[:, 11:15]).view("<u4")[:, 0].astype(np.int64)
    pub = np.ascontiguousarray(block[:, 23:31]).view("<u8")[:, 0].astype(np.int64)
    return length, seq, pub


def _read_str(data, pos: int) -> tuple[str, int]:
    n = _U32.unpack_from(data, pos)[0]
    return bytes(data[pos + 4:pos + 4 + n]).decode("utf-8", "replace"), pos + 4 + n


@dataclass
class _Chunk:
    part: int
    order: int  # position in its file
    offset: int  # file offset of the chunk record
    length: int  # bytes of the chunk record, opcode and length included
    index_length: int  # bytes of the message index records that follow it
    start: int  # message log time range
    end: int
    index_offsets: dict[int, int] | None  # channel id -> file offset of its message index
    scanned: dict[int, tuple[np.ndarray, np.ndarray]] | None = None  # (log times, offsets)

    def has(self, channel_id: int) -> bool:
        source = self.index_offsets if self.index_offsets is not None else self.scanned
        return channel_id in source


@dataclass
class _Loaded:
    records: bytes
    view: np.ndarray  # the same bytes as uint8, for vectorised header reads
    index: dict[int, tuple[np.ndarray, np.ndarray]]


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    if compression == "":
        return bytes(data)
    raise RecordingError(f"unsupported chunk compression {compression!r}")


def _parse_chunk(buf, pos: int = 0) -> tuple[bytes, int, int]:
    """(uncompressed records, start, end) of the chunk record at buf[pos]."""
    if buf[pos] != _OP_CHUNK:
        raise RecordingError("not a chunk record")
    p = pos + 9
    start, end, size = struct.unpack_from("<QQQ", buf, p)
    crc = _U32.unpack_from(buf, p + 24)[0]
    compression, p = _read_str(buf, p + 28)
    n = _U64.unpack_from(buf, p)[0]
    data = buf[p + 8:p + 8 + n]
    if len(data) != n:
        raise RecordingError("chunk cut short")
    records = _decompress(compression, data, size)
    if len(records) != size:
        raise RecordingError(f"chunk decompresses to {len(records)} bytes, not {size}")
    if crc and zlib.crc32(records) != crc:
        raise RecordingError("chunk CRC mismatch")
    return records, start, end


def _walk_records(records: bytes) -> tuple[dict, dict, dict[int, tuple[np.ndarray, np.ndarray]]]:
    """Schemas, channels and a per-channel (log times, offsets) index of uncompressed records."""
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, int]] = {}
    found: dict[int, tuple[list, list]] = {}
    pos, n = 0, len(records)
    while pos + 9 <= n:
        op = records[pos]
        length = _U64.unpack_from(records, pos + 1)[0]
        body = pos + 9
        if body + length > n:
            break
        if op == _OP_MESSAGE and length >= 22:
            cid = _U16.unpack_from(records, body)[0]
            log = _U64.unpack_from(records, body + 6)[0]
            logs, offsets = found.setdefault(cid, ([], []))
            logs.append(log)
            offsets.append(pos)
        elif op == _OP_CHANNEL:
            cid, sid = struct.unpack_from("<HH", records, body)
            topic, _ = _read_str(records, body + 4)
            channels[cid] = (topic, sid)
        elif op == _OP_SCHEMA:
            sid = _U16.unpack_from(records, body)[0]
            name, _ = _read_str(records, body + 2)
            schemas[sid] = name
        pos = body + length
    index = {cid: (np.asarray(logs, dtype=np.uint64), np.asarray(offsets, dtype=np.int64))
             for cid, (logs, offsets) in found.items()}
    return schemas, channels, index


class _Part:
    """One MCAP file of a session: its channels and chunks, read through the summary's index, or,
    for a file without a summary (cut short by a crash), by one scan of what is there."""

    def __init__(self, path: Path, number: int, warn: Warn, label: str):
        self.path = path
        self.number = number
        self.indexed = False
        self.channels: dict[int, tuple[str, str]] = {}  # id -> (topic, schema name)
        self.chunks: list[_Chunk] = []
        self._handle = open(path, "rb")
        try:
            magic = self._handle.read(8)
            if magic != _MAGIC:
                raise RecordingError("not an MCAP file")
            try:
                self._read_summary()
            except Exception as exc:  # a cut-off or damaged end of file: no usable summary
                self.chunks, self.channels = [], {}
                reason = str(exc) or type(exc).__name__
                warn(f"{label}: {path.name} has no readable summary ({reason}); reading what is "
                     f"there without the index")
                self._scan(warn, label)
        except BaseException:
            self._handle.close()
            raise

    def close(self) -> None:
        self._handle.close()

    def _read_summary(self) -> None:
        from mcap.reader import SeekingReader

        self._handle.seek(0)
        summary = SeekingReader(self._handle, validate_crcs=False).get_summary()
        if summary is None or not summary.chunk_indexes:
            raise RecordingError("no summary section" if summary is None else "no chunk index")
        schemas = {sid: s.name for sid, s in summary.schemas.items()}
        self.channels = {cid: (c.topic, schemas.get(c.schema_id, ""))
                         for cid, c in summary.channels.items()}
        ordered = sorted(summary.chunk_indexes, key=lambda ci: ci.chunk_start_offset)
        self.chunks = [
            _Chunk(self.number, i, ci.chunk_start_offset, ci.chunk_length, ci.message_index_length,
                   ci.message_start_time, ci.message_end_time, dict(ci.message_index_offsets))
            for i, ci in enumerate(ordered)]
        self.indexed = True

    def _scan(self, warn: Warn, label: str) -> None:
        handle = self._handle
        size = os.fstat(handle.fileno()).st_size
        pos, order = 8, 0
        schemas: dict[int, str] = {}
        raw_channels: dict[int, tuple[str, int]] = {}
        while pos + 9 <= size:
            handle.seek(pos)
            head = handle.read(9)
            op, length = head[0], _U64.unpack_from(head, 1)[0]
            if pos + 9 + length > size:
                warn(f"{label}: {self.path.name} ends in the middle of a record at byte {pos} "
                     f"(cut short); its last {size - pos} bytes are ignored")
                break
            if op in (_OP_FOOTER, _OP_DATA_END):
                break
            if op == _OP_CHUNK:
                handle.seek(pos)
                buf = handle.read(9 + length)
                try:
                    records, start, end = _parse_chunk(buf)
                    s, c, index = _walk_records(records)
                    schemas.update(s)
                    raw_channels.update(c)
                    self.chunks.append(_Chunk(self.number, order, pos, 9 + length, 0, start, end,
                                              None, index))
                    order += 1
                except Exception as exc:  # one bad chunk: the others are still worth reading
                    warn(f"{label}: {self.path.name}: chunk at byte {pos} unreadable ({exc}); "
                         f"its messages are missing")
            elif op in (_OP_SCHEMA, _OP_CHANNEL):
                handle.seek(pos)
                s, c, _ = _walk_records(handle.read(9 + length))
                schemas.update(s)
                raw_channels.update(c)
            pos += 9 + length
        self.channels = {cid: (topic, schemas.get(sid, "")) for cid, (topic, sid) in
                         raw_channels.items()}
        if not self.chunks:
            raise RecordingError("no readable chunk")

    def load(self, chunk: _Chunk, channel_ids: set[int]) -> _Loaded:
        handle = self._handle
        handle.seek(chunk.offset)
        buf = handle.read(chunk.length + chunk.index_length)
        records, _, _ = _parse_chunk(buf)
        if chunk.scanned is not None:
            index = chunk.scanned
        else:
            index = {}
            for cid, offset in chunk.index_offsets.items():
                if cid not in channel_ids:
                    continue
                p = offset - chunk.offset
                if buf[p] != _OP_MESSAGE_INDEX:
                    raise RecordingError("message index not where the chunk index says")
                n = _U32.unpack_from(buf, p + 11)[0]
                pairs = np.frombuffer(buf, dtype="<u8", count=n // 8, offset=p + 15).reshape(-1, 2)
                index[cid] = (pairs[:, 0], pairs[:, 1].astype(np.int64))
        return _Loaded(records, np.frombuffer(records, dtype=np.uint8), index)


class Messages:
    """Messages of one stream sorted by publish time: times, and where each undecoded JSON
    payload lies (which chunk's records, at which offset)."""

    def __init__(self, pub, seq, src, offset, length, buffers):
        self.pub, self.seq = pub, seq
        self._src, self._offset, self._length = src, offset, length
        self._buffers = buffers

    def __len__(self) -> int:
        return len(self.pub)

    def payload(self, i: int) -> bytes:
        o = int(self._offset[i])
        return self._buffers[int(self._src[i])][o + 31:o + 9 + int(self._length[i])].decode()

    def take(self, keep: np.ndarray) -> "Messages":
        return Messages(self.pub[keep], self.seq[keep], self._src[keep], self._offset[keep],
                         self._length[keep], self._buffers)

    @classmethod
    def collect(cls, parts: list[tuple]) -> "Messages":
        """From per-chunk pieces (sort key of the chunk, records, offsets, lengths, seq, pub)."""
        if not parts:
            z = np.zeros(0, np.int64)
            return cls(z, z, z, z, z, [])
        buffers = [p[1] for p in parts]
        src = np.concatenate([np.full(len(p[2]), i, np.int64) for i, p in enumerate(parts)])
        rank = np.concatenate([np.full(len(p[2]), p[0], np.int64) for p in parts])
        offset = np.concatenate([p[2] for p in parts])
        length = np.concatenate([p[3] for p in parts])
        seq = np.concatenate([p[4] for p in parts])
        pub = np.concatenate([p[5] for p in parts])
        # Publish time, then the file order: deterministic whatever order the chunks came in.
        order = np.lexsort((offset, rank, pub))
        return cls(pub[order], seq[order], src[order], offset[order], length[order], buffers)


class Recording:
    """All parts of one session's recording, queried by stream and wall-time range."""

    def __init__(self, paths: list[Path], warn: Warn, label: str):
        self.label = label
        self.warn = warn
        self.parts: list[_Part] = []
        self.part_status: dict[Path, str] = {}
        for number, path in enumerate(paths):
            try:
                part = _Part(path, number, warn, label)
            except (OSError, RecordingError) as exc:
                warn(f"{label}: recording {path.name} cannot be read ({exc}); skipped")
                self.part_status[path] = f"unreadable: {exc}"
                continue
            self.parts.append(part)
            self.part_status[path] = "read" if part.indexed else "read without index (no summary)"
        self.chunks = sorted((c for p in self.parts for c in p.chunks),
                             key=lambda c: (c.start, c.part, c.order))
        # Chunks sorted by start; their ends are only nearly sorted (the recovery pause is logged
        # back in time), so search the running maximum of the ends.
        ends = np.array([c.end for c in self.chunks], dtype=np.uint64)
        self._ends_max = np.maximum.accumulate(ends) if len(ends) else ends
        self._cache: OrderedDict[tuple[int, int], _Loaded | None] = OrderedDict()
        self._cached_bytes = 0
        self.streams: dict[str, dict[int, int]] = {}  # kind -> {part number: channel id}
        self.effects_channel: dict[int, int] = {}
        for part in self.parts:
            for cid, (topic, schema) in sorted(part.channels.items()):
                if topic == EFFECTS_TOPIC:
                    self.effects_channel[part.number] = cid
                    continue
                if not topic.startswith("/world/"):
                    continue
                kind = _SCHEMA_KIND.get(schema) or topic.removeprefix("/world/")
                if kind not in KINDS:
                    continue
                # Two streams of one kind: the one named after the kind wins (the usual names).
                current = self.streams.setdefault(kind, {})
                if part.number not in current or topic == f"/world/{kind}":
                    current[part.number] = cid
        self._bad_chunks: set[tuple[int, int]] = set()
        self._by_number = {p.number: p for p in self.parts}
        self._wanted = set(self.effects_channel.values()) | {
            cid for streams in self.streams.values() for cid in streams.values()}

    def close(self) -> None:
        for part in self.parts:
            part.close()

    def _load(self, chunk: _Chunk) -> _Loaded | None:
        key = (chunk.part, chunk.order)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        part = self._by_number[chunk.part]
        try:
            loaded = part.load(chunk, self._wanted)
        except Exception as exc:  # a damaged chunk costs its messages, not the export
            if key not in self._bad_chunks:
                self._bad_chunks.add(key)
                self.warn(f"{self.label}: {part.path.name}: chunk at byte {chunk.offset} "
                          f"unreadable ({exc}); its messages are missing")
            loaded = None
        self._cache[key] = loaded
        self._cached_bytes += len(loaded.records) if loaded else 0
        # Bounded memory: enough for a window and its neighbours, whatever the chunk size.
        while self._cached_bytes > _CACHE_BYTES and len(self._cache) > 1:
            _, old = self._cache.popitem(last=False)
            self._cached_bytes -= len(old.records) if old else 0
        return loaded

    def _channel_of(self, kind_or_topic: str) -> dict[int, int]:
        if kind_or_topic == EFFECTS_TOPIC:
            return self.effects_channel
        return self.streams.get(kind_or_topic, {})

    def _select(self, loaded: _Loaded, cid: int, log_lo: int | None):
        logs, offsets = loaded.index.get(cid, (None, None))
        if logs is None or len(logs) == 0:
            return None
        if log_lo is not None:
            keep = logs >= np.uint64(max(log_lo, 0))
            offsets = offsets[keep]
        if len(offsets) == 0:
            return None
        length, seq, pub = _message_headers(loaded.view, offsets)
        return offsets, length, seq, pub

    def all_messages(self, kind_or_topic: str) -> Messages:
        """Every message of a (sparse) stream or topic, in every part."""
        channels = self._channel_of(kind_or_topic)
        pieces = []
        for rank, chunk in enumerate(self.chunks):
            cid = channels.get(chunk.part)
            if cid is None or not chunk.has(cid):
                continue
            loaded = self._load(chunk)
            if loaded is None:
                continue
            got = self._select(loaded, cid, None)
            if got is not None:
                offsets, length, seq, pub = got
                # Copy out just these records: a whole chunk per message would add up over a
                # session (bounded memory).
                parts = [loaded.records[o:o + 9 + n] for o, n in zip(offsets.tolist(),
                                                                      length.tolist())]
                compact = np.cumsum([0] + [len(b) for b in parts[:-1]]).astype(np.int64)
                pieces.append((rank, b"".join(parts), compact, length, seq, pub))
        return Messages.collect(pieces)

    def window(self, kinds: tuple[str, ...], wall_lo: int, wall_hi: int,
               time_scale: float) -> dict[str, Messages]:
        """Messages of each stream captured (publish time) within [wall_lo, wall_hi].

        Chunks are visited in log-time order from just before wall_lo; a stream is done once one
        of its frames was captured after wall_hi (frames of a stream arrive in order), or when the
        log time is past wall_hi by more than any plausible delivery lag."""
        early = int(_EARLY_S * NS)
        cap = int(_LAG_CAP_S * max(1.0, time_scale) * NS)
        pending = {k for k in kinds if self._channel_of(k)}
        found: dict[str, list] = {k: [] for k in kinds}
        # Every chunk before `first` ends before the window.
        first = int(np.searchsorted(self._ends_max, np.uint64(max(wall_lo - early, 0)),
                                    side="left"))
        for rank in range(first, len(self.chunks)):
            if not pending:
                break
            chunk = self.chunks[rank]
            if chunk.start > wall_hi + cap:
                break
            if chunk.end < wall_lo - early:
                continue
            todo = [(k, self._channel_of(k).get(chunk.part)) for k in sorted(pending)]
            todo = [(k, cid) for k, cid in todo if cid is not None and chunk.has(cid)]
            if not todo:
                continue
            loaded = self._load(chunk)
            if loaded is None:
                continue
            for kind, cid in todo:
                got = self._select(loaded, cid, wall_lo - early)
                if got is None:
                    continue
                offsets, length, seq, pub = got
                if (pub > wall_hi).any():
                    pending.discard(kind)
                keep = (pub >= wall_lo) & (pub <= wall_hi)
                if keep.any():
                    found[kind].append((rank, loaded.records, offsets[keep], length[keep],
                                        seq[keep], pub[keep]))
        return {k: Messages.collect(found[k]) for k in kinds}
