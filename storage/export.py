"""Export recorded sessions to the SEAN TOGETHER dataset: one sample per answered prompt.

Rows first: `Exporter.samples()` yields one `Sample` per prompt (the 8 s of unpaused time before
it, resampled to 5 Hz, plus labels and metadata); `DatasetWriter` puts them on disk as .npy files
with a manifest. The layout and every rule are in docs/dataset.md.

Reading: the database says which prompts were answered and how; the recordings give the features.
Windows are found through the MCAP index (chunk indexes and per-channel message indexes), so only
the chunks that overlap a window are read and decompressed, and only the messages a resampled step
needs are JSON-decoded.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import struct
import sys
import time
import zlib
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocol.features import EYE_FEATURES, FACIAL_FEATURES
from storage import occupancy as occ

FORMAT_VERSION = "1"
NS = 1_000_000_000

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

N_EYE = len(EYE_FEATURES)
N_FACE = len(FACIAL_FEATURES)

Warn = Callable[[str], None]


class ExportError(Exception):
    """The export as a whole cannot go on (no database, an unknown session, an existing output)."""


@dataclass(frozen=True)
class ExportOptions:
    window_s: float = 8.0
    rate_hz: float = 5.0
    tolerance_s: float = 0.2  # a step needs a sample this close, else it is masked
    radius_m: float = 7.2  # other pedestrians this close to the robot (Hall's public space)
    max_people: int = 10
    fov_deg: float | None = None  # forward field of view (whole angle); None: all around
    rear_fov_deg: float | None = None  # backward field of view; None: as fov_deg
    occupancy_size_m: float = 7.2
    occupancy_px: int = 72  # 0.1 m per pixel, the resolution of the paper's lab map
    all_prompts: bool = False  # also prompts that were skipped, timed out or missed (no labels)
    resnet_weights: Path | None = None

    def __post_init__(self):
        if self.window_s <= 0 or self.rate_hz <= 0:
            raise ExportError("window and rate must be positive")
        if abs(self.window_s * self.rate_hz - round(self.window_s * self.rate_hz)) > 1e-9:
            raise ExportError(f"window_s x rate_hz must be a whole number of steps, got "
                              f"{self.window_s * self.rate_hz:g}")
        if self.tolerance_s < 0 or self.radius_m <= 0 or self.max_people < 0:
            raise ExportError("tolerance, radius and max people must not be negative")
        for name in ("fov_deg", "rear_fov_deg"):
            value = getattr(self, name)
            if value is not None and not 0 <= value <= 360:
                raise ExportError(f"{name} must be within 0-360 degrees")
        if self.occupancy_px <= 0 or self.occupancy_size_m <= 0:
            raise ExportError("the occupancy crop needs a positive size")

    @property
    def steps(self) -> int:
        return round(self.window_s * self.rate_hz)

    @property
    def step_ns(self) -> int:
        return round(NS / self.rate_hz)

    @property
    def tolerance_ns(self) -> int:
        return round(self.tolerance_s * NS)

    def as_dict(self) -> dict:
        rear = self.rear_fov_deg if self.rear_fov_deg is not None else self.fov_deg
        weights = None if self.resnet_weights is None else Path(self.resnet_weights).name
        return {"window_s": self.window_s, "rate_hz": self.rate_hz, "steps": self.steps,
                "tolerance_s": self.tolerance_s, "radius_m": self.radius_m,
                "max_people": self.max_people, "fov_deg": self.fov_deg, "rear_fov_deg": rear,
                "occupancy_size_m": self.occupancy_size_m, "occupancy_px": self.occupancy_px,
                "all_prompts": self.all_prompts, "resnet_weights": weights}


# ================================================================================ reading MCAP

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


class _Messages:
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

    def take(self, keep: np.ndarray) -> "_Messages":
        return _Messages(self.pub[keep], self.seq[keep], self._src[keep], self._offset[keep],
                         self._length[keep], self._buffers)

    @classmethod
    def collect(cls, parts: list[tuple]) -> "_Messages":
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


class _Recording:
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

    def all_messages(self, kind_or_topic: str) -> _Messages:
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
        return _Messages.collect(pieces)

    def window(self, kinds: tuple[str, ...], wall_lo: int, wall_hi: int,
               time_scale: float) -> dict[str, _Messages]:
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
        return {k: _Messages.collect(found[k]) for k in kinds}


# ============================================================================= active time


@dataclass(frozen=True)
class Segment:
    """A stretch of running (unpaused) time: wall [wall0, wall0 + duration], active from active0."""

    wall0: int
    active0: int
    duration: int
    task_index: int


class Timeline:
    """Maps between wall time and session active time, from the engine's effects."""

    def __init__(self, segments: list[Segment]):
        self.segments = segments
        self._wall0 = np.array([s.wall0 for s in segments], dtype=np.int64)
        self._active0 = np.array([s.active0 for s in segments], dtype=np.int64)
        self._dur = np.array([s.duration for s in segments], dtype=np.int64)

    @classmethod
    def from_effects(cls, effects: list[dict]) -> "Timeline":
        """Running from task_started or resume until pause, task_ended or session_ended. The
        duration is the engine's active time between the two, so a stretch the engine did not
        count (the time between a crash and the last logged event) is left out."""
        segments: list[Segment] = []
        start: tuple[int, int, int] | None = None
        task = -1
        for effect in effects:
            kind = effect.get("kind")
            due, active = int(effect["due"]), int(effect["active"])
            if kind == "task_started":
                task = int(effect.get("task_index", task + 1))
            if kind in ("task_started", "resume"):
                if start is None:
                    start = (due, active, task)
            elif kind in ("pause", "task_ended", "session_ended"):
                if start is not None:
                    wall0, active0, t = start
                    duration = max(0, min(active - active0, due - wall0))
                    segments.append(Segment(wall0, active0, duration, t))
                    start = None
        if start is not None:  # still running when the recording stops
            wall0, active0, t = start
            segments.append(Segment(wall0, active0, 2**62 - wall0, t))
        return cls(segments)

    def to_active(self, wall: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(active time, segment index or -1 in paused time) of each wall time."""
        wall = np.asarray(wall, dtype=np.int64)
        if not self.segments:
            return np.zeros_like(wall), np.full(wall.shape, -1, np.int64)
        idx = np.searchsorted(self._wall0, wall, side="right") - 1
        safe = np.clip(idx, 0, None)
        ok = (idx >= 0) & (wall <= self._wall0[safe] + self._dur[safe])
        active = self._active0[safe] + (wall - self._wall0[safe])
        return np.where(ok, active, 0), np.where(ok, idx, -1)

    def to_wall(self, active: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(wall time, segment index or -1) of each active time. An active time at a pause maps to
        the moment the pause began (the end of the earlier segment)."""
        active = np.asarray(active, dtype=np.int64)
        if not self.segments:
            return np.full(active.shape, -1, np.int64), np.full(active.shape, -1, np.int64)
        idx = np.searchsorted(self._active0, active, side="left") - 1
        safe = np.clip(idx, 0, None)
        ok = (idx >= 0) & (active <= self._active0[safe] + self._dur[safe])
        # At the very start of a segment with nothing running before it.
        nxt = np.clip(idx + 1, 0, len(self.segments) - 1)
        at_start = ~ok & (self._active0[nxt] == active)
        idx = np.where(ok, idx, np.where(at_start, nxt, -1))
        safe = np.clip(idx, 0, None)
        wall = self._wall0[safe] + (active - self._active0[safe])
        return np.where(idx >= 0, wall, -1), idx


# ============================================================================= resampling


def _wrap(angle):
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


@dataclass
class _Brackets:
    """For each step: the samples it is made of (a, b, weight of b) and whether it has data."""

    a: np.ndarray
    b: np.ndarray
    w: np.ndarray
    ok: np.ndarray
    prev: np.ndarray  # the latest sample at or before the step within tolerance, or -1

    def needed(self) -> list[int]:
        used = np.concatenate([self.a[self.ok], self.b[self.ok], self.prev[self.prev >= 0]])
        return sorted(set(used.tolist()))


def brackets(t: np.ndarray, seg: np.ndarray, steps: np.ndarray, step_ok: np.ndarray,
             tol: int) -> _Brackets:
    """Linear interpolation between the samples around each step when both are within `tol`
    and in the same running segment (never across a pause or a task change); otherwise the
    nearer one within `tol`; otherwise the step has no data."""
    n, count = len(t), len(steps)
    if n == 0:
        z = np.zeros(count, np.int64)
        return _Brackets(z, z, np.zeros(count), np.zeros(count, bool), np.full(count, -1))
    left = np.searchsorted(t, steps, side="right") - 1
    right = left + 1
    lc, rc = np.clip(left, 0, n - 1), np.clip(right, 0, n - 1)
    left_ok = (left >= 0) & (steps - t[lc] <= tol) & step_ok
    right_ok = (right < n) & (t[rc] - steps <= tol) & step_ok
    both = left_ok & right_ok & (seg[lc] == seg[rc])
    span = np.where(both, t[rc] - t[lc], 1)
    w = np.where(both, (steps - t[lc]) / np.maximum(span, 1), 0.0)
    nearer_right = right_ok & (~left_ok | ((t[rc] - steps) < (steps - t[lc])))
    a = np.where(both, lc, np.where(nearer_right, rc, lc))
    b = np.where(both, rc, a)
    ok = left_ok | right_ok
    prev = np.where(left_ok, lc, -1)
    return _Brackets(a, b, w, ok, prev)


def _lerp(values: np.ndarray, br: _Brackets) -> np.ndarray:
    w = br.w.reshape((-1,) + (1,) * (values.ndim - 1))
    return values[br.a] * (1 - w) + values[br.b] * w


def _lerp_angle(values: np.ndarray, br: _Brackets) -> np.ndarray:
    a = values[br.a]
    return _wrap(a + br.w * _wrap(values[br.b] - a))


# ============================================================================= samples


@dataclass
class Sample:
    """One row of the dataset: features (arrays over the window's steps), labels, metadata."""

    meta: dict[str, Any]
    ratings: dict[str, int]
    low: dict[str, bool]
    arrays: dict[str, np.ndarray]


@dataclass
class SessionInfo:
    id: str
    study_id: str
    study_toml: str
    mode: str
    seed: int
    time_scale: float
    participant_id: str
    participant_code: str
    status: str
    recording_column: str | None
    prompts: list  # storage.db.PromptRow, in the order they opened
    ratings: dict[str, dict[str, int]]  # prompt id -> question id -> rating


@dataclass
class Source:
    session_id: str
    path: Path
    status: str = "pending"
    sha256: str | None = None
    size: int | None = None


def group_layout(options: ExportOptions, *, resnet: bool) -> dict[str, dict]:
    """Every feature array: per-sample shape, dtype, names, units and frame (for the manifest)."""
    t, k, px = options.steps, options.max_people, options.occupancy_px
    pose = ["x", "y", "cos_theta", "sin_theta"]
    layout = {
        "step_wall_ns": {"shape": [t], "dtype": "int64", "units": "ns, server clock",
                         "frame": None, "names": None,
                         "description": "wall time of each step; -1 where the step has no "
                                        "running time (before the session started)"},
        "facial": {"shape": [t, 73], "dtype": "float32", "names": list(FACIAL_FEATURES),
                   "units": "as the SRanipal SDK gives them (mm for gaze origin and pupil "
                            "diameter, unit vectors, 0..1 for openness, pupil position and "
                            "blend shapes)", "frame": "headset (SDK)",
                   "mask": "facial_mask"},
        "facial_mask": {"shape": [t, 73], "dtype": "bool", "names": None, "units": None,
                        "frame": None, "description": "True where the value is data: eye "
                        "features need eye_valid, lip features lip_valid"},
        "participant_pose": {"shape": [t, 4], "dtype": "float32",
                             "names": [f"participant_pose_{n}" for n in pose],
                             "units": "m, m, 1, 1", "frame": "robot (x forward, y left)",
                             "mask": "participant_pose_mask"},
        "participant_pose_mask": {"shape": [t], "dtype": "bool"},
        "nearby_agents_pose": {"shape": [t, k, 4], "dtype": "float32",
                               "names": [f"nearby_agents_pose_{n}" for n in pose],
                               "units": "m, m, 1, 1", "frame": "robot (x forward, y left)",
                               "mask": "nearby_agents_mask",
                               "description": f"other pedestrians within {options.radius_m} m "
                                              f"of the robot (and the field of view, if set), "
                                              f"nearest first, padded to {k}"},
        "nearby_agents_mask": {"shape": [t, k], "dtype": "bool"},
        "nearby_agents_count": {"shape": [t], "dtype": "int16", "units": "people",
                                "description": "how many qualified before the padding or cut "
                                               f"to {k}; -1 where unknown"},
        "goal": {"shape": [t, 2], "dtype": "float32", "names": ["goal_x", "goal_y"],
                 "units": "m", "frame": "robot (x forward, y left)", "mask": "goal_mask"},
        "goal_mask": {"shape": [t], "dtype": "bool"},
        "gaze_direction": {"shape": [t, 3], "dtype": "float32",
                           "names": ["gaze_direction_x", "gaze_direction_y", "gaze_direction_z"],
                           "units": "unit vector", "frame": "robot (x forward, y left, z up)",
                           "mask": "gaze_direction_mask"},
        "gaze_direction_mask": {"shape": [t], "dtype": "bool"},
        "occupancy": {"shape": [t, px, px], "dtype": "int8",
                      "units": "occupancy 0 (free) .. 100 (occupied), -1 unknown or off the map",
                      "frame": f"robot: {options.occupancy_size_m} m square centred on it, "
                               f"row 0 the far front, column 0 the far left",
                      "mask": "occupancy_mask"},
        "occupancy_mask": {"shape": [t], "dtype": "bool"},
        "robot_pose": {"shape": [t, 3], "dtype": "float32",
                       "names": ["robot_x", "robot_y", "robot_yaw"], "units": "m, m, rad",
                       "frame": "map", "mask": "robot_pose_mask",
                       "description": "not a model feature: for renderings and checks"},
        "robot_pose_mask": {"shape": [t], "dtype": "bool"},
    }
    if resnet:
        layout["map_resnet18"] = {
            "shape": [t, occ.EMBEDDING_DIM], "dtype": "float32",
            "names": [f"map_resnet18_{i:03d}" for i in range(occ.EMBEDDING_DIM)],
            "units": None, "frame": None, "mask": "occupancy_mask",
            "description": "ResNet-18 global-average-pool output of the occupancy crop (grey "
                           "image: free white, occupied black, unknown 0.5; 224 x 224 bilinear; "
                           "ImageNet normalisation)"}
    for spec in layout.values():
        spec.setdefault("names", None)
        spec.setdefault("units", None)
        spec.setdefault("frame", None)
    return layout


FEATURE_GROUPS = {
    "facial": ["facial", "facial_mask"],
    "spatial": ["participant_pose", "participant_pose_mask", "nearby_agents_pose",
                "nearby_agents_mask", "nearby_agents_count"],
    "goal": ["goal", "goal_mask"],
    "occupancy": ["occupancy", "occupancy_mask", "map_resnet18"],
    "gaze": ["gaze_direction", "gaze_direction_mask"],
    "reference": ["robot_pose", "robot_pose_mask", "step_wall_ns"],
}


_decode_json = json.JSONDecoder().decode


def _finite(values: tuple) -> tuple:
    if not all(map(math.isfinite, values)):
        raise ValueError("a value is not finite")
    return values


class _Stream:
    """One stream's messages in a window, decoded lazily (only the samples a step needs)."""

    def __init__(self, kind: str, messages: _Messages, timeline: Timeline, lo: int, hi: int,
                 parse: Callable[[Any], Any]):
        self.kind = kind
        active, seg = timeline.to_active(messages.pub)
        # Paused time is not in a window; nor is anything after the prompt opened.
        keep = (seg >= 0) & (active >= lo) & (active <= hi)
        self.t = active[keep]
        self.seg = seg[keep]
        self.messages = messages.take(keep)
        self.parse = parse
        self.decoded: dict[int, Any] = {}
        self.damaged = 0

    def resolve(self, steps: np.ndarray, step_ok: np.ndarray, tol: int) -> _Brackets:
        """Brackets over the samples that decode; a damaged sample is dropped and the steps
        around it are bracketed again."""
        while True:
            br = brackets(self.t, self.seg, steps, step_ok, tol)
            bad = []
            for i in br.needed():
                if i in self.decoded:
                    continue
                try:
                    self.decoded[i] = self.parse(_decode_json(self.messages.payload(i)))
                except (ValueError, KeyError, TypeError, IndexError, AttributeError):
                    bad.append(i)
            if not bad:
                return br
            self.damaged += len(bad)
            keep = np.ones(len(self.t), bool)
            keep[bad] = False
            remap = np.cumsum(keep) - 1
            self.t, self.seg = self.t[keep], self.seg[keep]
            self.messages = self.messages.take(keep)
            self.decoded = {int(remap[i]): v for i, v in self.decoded.items() if keep[i]}

    def values(self, width: int) -> np.ndarray:
        """Decoded samples as rows (NaN where not decoded: no step uses them)."""
        out = np.full((len(self.t) if len(self.t) else 1, width), np.nan)
        for i, v in self.decoded.items():
            out[i] = v
        return out


def _parse_pose(d) -> tuple:
    return _finite((float(d["x"]), float(d["y"]), float(d["yaw"])))


def _parse_gaze(d) -> tuple:
    return _finite((float(d["yaw"]), float(d.get("pitch", 0.0)),
                    1.0 if d.get("valid", True) else 0.0))


def _parse_face(d) -> tuple:
    values = d["values"]
    if len(values) != N_FACE:
        raise ValueError(f"{len(values)} facial values, not {N_FACE}")
    return _finite((*map(float, values), 1.0 if d.get("eye_valid", True) else 0.0,
                    1.0 if d.get("lip_valid", True) else 0.0))


def _parse_agents(d):
    agents = d["agents"]
    ids = [str(a["id"]) for a in agents]
    poses = np.array([(float(a["x"]), float(a["y"]), float(a["yaw"])) for a in agents],
                     dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(poses).all():
        raise ValueError("a pedestrian pose is not finite")
    return ids, poses


def _parse_goal(d) -> tuple:
    return _finite((float(d["x"]), float(d["y"])))


class Exporter:
    """Reads a data folder and yields samples; collects warnings and the source recordings."""

    def __init__(self, data_dir: Path, options: ExportOptions = ExportOptions(), *,
                 sessions: list[str] | None = None, warn: Warn | None = None,
                 database_url: str | None = None):
        self.data_dir = Path(data_dir)
        # The server's database: SEAN_TOGETHER_DATABASE_URL (PostgreSQL) or the data folder's
        # SQLite file, as `sean-together serve` chooses it.
        self.database_url = database_url or os.environ.get("SEAN_TOGETHER_DATABASE_URL")
        self.options = options
        self.warnings: list[str] = []
        self._warn_out = warn if warn is not None else (lambda m: print(f"warning: {m}",
                                                                          file=sys.stderr))
        self.sources: list[Source] = []
        self.skipped_sessions: list[dict] = []
        self.skipped_samples: list[str] = []
        self.session_infos = self._load_sessions(sessions)
        self.studies: dict[str, Any] = {}
        self.question_ids = self._question_ids()
        self.encoder = None
        if options.resnet_weights is not None:
            self.encoder = occ.ResNet18Encoder(Path(options.resnet_weights))

    def warn(self, message: str) -> None:
        self.warnings.append(message)
        self._warn_out(message)

    # -- the database ----------------------------------------------------------------------

    def _load_sessions(self, wanted: list[str] | None) -> list[SessionInfo]:
        from storage.db import Database

        if self.database_url:
            db = Database(self.database_url)
        else:
            db_path = self.data_dir / "sean-together.db"
            if not db_path.exists():
                raise ExportError(f"no database at {db_path}")
            db = Database(f"sqlite:///{db_path}")
        try:
            rows = db.list_sessions()
            by_id = {r.id: r for r in rows}
            if wanted:
                unknown = [s for s in wanted if s not in by_id]
                if unknown:
                    raise ExportError(f"not in the database: {', '.join(unknown)}")
                rows = [by_id[s] for s in dict.fromkeys(wanted)]
            rows = sorted(rows, key=lambda r: (r.created_at, r.id))
            infos = []
            for row in rows:
                participant = db.get_participant(participant_id=row.participant_id)
                prompts = sorted(db.prompts(session_id=row.id),
                                 key=lambda p: (p.opened_at_ns, p.prompt_id))
                if not self.options.all_prompts:
                    prompts = [p for p in prompts if p.outcome == "answered"]
                ratings: dict[str, dict[str, int]] = {}
                for answer in db.answers(session_id=row.id):
                    ratings.setdefault(answer.prompt_id, {})[answer.question_id] = answer.rating
                infos.append(SessionInfo(
                    row.id, row.study_id, row.study_toml, row.mode, row.seed, row.time_scale,
                    row.participant_id, participant.code if participant else "", row.status,
                    row.recording, prompts, ratings))
            return infos
        finally:
            db.close()

    def _study(self, info: SessionInfo):
        from protocol.study import parse_study

        key = hashlib.sha256(info.study_toml.encode()).hexdigest()
        if key not in self.studies:
            self.studies[key] = parse_study(info.study_toml, source=f"session {info.id}")
        return self.studies[key]

    def _question_ids(self) -> list[str]:
        ids: list[str] = []
        for info in self.session_infos:
            for q in self._study(info).questions:
                if q.id not in ids:
                    ids.append(q.id)
        return ids

    def expected_samples(self) -> int:
        return sum(len(info.prompts) for info in self.session_infos)

    def recording_paths(self, info: SessionInfo) -> list[Path]:
        """`<id>.mcap`, then the parts after restarts, `<id>.1.mcap`, `<id>.2.mcap`, ..."""
        directory = self.data_dir / "recordings"
        paths = []
        first = directory / f"{info.id}.mcap"
        if first.exists():
            paths.append(first)
        numbered = []
        for path in directory.glob(f"{info.id}.*.mcap"):
            middle = path.name[len(info.id) + 1:-len(".mcap")]
            if middle.isdigit():
                numbered.append((int(middle), path))
        paths += [p for _, p in sorted(numbered)]
        if not paths and info.recording_column and Path(info.recording_column).exists():
            paths.append(Path(info.recording_column))
        return paths

    # -- samples ---------------------------------------------------------------------------

    def samples(self) -> Iterator[Sample]:
        for info in self.session_infos:
            yield from self._session_samples(info)

    def _skip(self, info: SessionInfo, reason: str) -> None:
        self.warn(f"session {info.id}: {reason}; its {len(info.prompts)} samples are skipped")
        self.skipped_sessions.append({"session_id": info.id, "reason": reason,
                                      "prompts": len(info.prompts)})

    def _session_samples(self, info: SessionInfo) -> Iterator[Sample]:
        if not info.prompts:
            return
        try:
            prepared = self._prepare(info)
        except Exception as exc:  # data no rule above foresaw: this session, not the export
            self._skip(info, f"cannot be read ({type(exc).__name__}: {exc})")
            return
        if prepared is None:
            return
        recording, study, timeline, state, started = prepared
        label = f"session {info.id}"
        damaged = {k: 0 for k in KINDS}
        with_data = {k: 0 for k in KINDS}
        try:
            for prompt in info.prompts:
                try:
                    sample = self._sample(info, prompt, study, recording, timeline, state,
                                          started, damaged, with_data)
                except Exception as exc:
                    self.warn(f"{label}: prompt {prompt.prompt_id} cannot be exported "
                              f"({type(exc).__name__}: {exc}); skipped")
                    self.skipped_samples.append(f"{info.id}/{prompt.prompt_id}")
                    continue
                yield sample
            for kind in KINDS:
                extra = state[kind].damaged if kind in state and state[kind] else 0
                if damaged[kind] + extra:
                    self.warn(f"{label}: stream {kind}: {damaged[kind] + extra} damaged messages "
                              f"skipped; the steps that needed them are masked if no other "
                              f"sample was close enough")
                if recording.streams.get(kind) and not with_data[kind]:
                    self.warn(f"{label}: stream {kind}: no data in any window; "
                              f"{_AFFECTED[kind]} masked")
        finally:
            recording.close()

    def _prepare(self, info: SessionInfo):
        """Open a session's recording and read what every window needs: the timeline of
        running time, the state streams. None if the session is skipped."""
        label = f"session {info.id}"
        paths = self.recording_paths(info)
        sources = [Source(info.id, p) for p in paths]
        self.sources.extend(sources)
        for source in sources:
            source.size, source.sha256 = _sha256(source.path)
        if not paths:
            self._skip(info, "no recording found")
            return None
        if info.status not in ("ended", "interrupted", "created"):
            self.warn(f"{label}: has not ended (status {info.status}); its recording may be "
                      f"incomplete")
        recording = _Recording(paths, self.warn, label)
        try:
            for source in sources:
                source.status = recording.part_status.get(source.path, "unreadable")
            if not recording.parts:
                self._skip(info, "no part of its recording can be read")
                recording.close()
                return None
            effects = self._effects(info, recording, label)
            timeline = Timeline.from_effects(effects)
            if not timeline.segments:
                self._skip(info, "no running time in its effects")
                recording.close()
                return None
            started = next((int(e["due"]) for e in effects if e.get("kind") == "task_started"),
                           timeline.segments[0].wall0)
            for kind in KINDS:
                if not recording.streams.get(kind):
                    self.warn(f"{label}: stream {kind}: not in the recording; "
                              f"{_AFFECTED[kind]} masked")
            study = self._study(info)
            # The database and the effects must agree on when each prompt opened.
            walls, _ = timeline.to_wall(np.array([int(p.active_ns) for p in info.prompts]))
            off = [p.prompt_id for p, w in zip(info.prompts, walls.tolist())
                   if abs(w - int(p.due_ns)) > 1_000_000]
            if off:
                self.warn(f"{label}: {len(off)} prompts ({', '.join(off[:3])}) are due at "
                          f"other times in the database than their active time in the recorded "
                          f"effects; their windows follow the effects")
            state = {k: _StateStream(recording.all_messages(k), k) if recording.streams.get(k)
                     else None for k in STATE_KINDS}
        except BaseException:
            recording.close()
            raise
        return recording, study, timeline, state, started

    def _effects(self, info: SessionInfo, recording: _Recording, label: str) -> list[dict]:
        effects = []
        damaged = 0
        if recording.effects_channel:
            messages = recording.all_messages(EFFECTS_TOPIC)
            for i in range(len(messages)):
                try:
                    effect = _decode_json(messages.payload(i))
                    int(effect["due"]), int(effect["active"]), effect["kind"]
                    effects.append(effect)
                except (ValueError, KeyError, TypeError, AttributeError):
                    damaged += 1
        if damaged:
            self.warn(f"{label}: {EFFECTS_TOPIC}: {damaged} damaged messages skipped")
        paused = {(e.get("prompt") or {}).get("id") for e in effects if e["kind"] == "pause"}
        missing = [p.prompt_id for p in info.prompts if p.prompt_id not in paused]
        if not effects or damaged or missing:
            problem = ("not in the recording" if not effects else
                       f"without the pauses of {', '.join(missing[:3])}"
                       f"{' ...' if len(missing) > 3 else ''}" if missing else "damaged")
            # The engine is deterministic: its effects follow from the logged events.
            try:
                replayed = self._effects_from_log(info)
            except Exception as exc:  # an event log the engine refuses: keep what was recorded
                replayed = []
                problem += f" (and the event log cannot be replayed: {exc})"
            if replayed:
                self.warn(f"{label}: {EFFECTS_TOPIC} {problem}; pauses taken from the database's "
                          f"event log instead")
                effects = replayed
            else:
                self.warn(f"{label}: {EFFECTS_TOPIC} {problem}, and the database has no event "
                          f"log to rebuild them; windows use the effects that were recorded")
        # Stable: effects of one step share their due and keep the engine's order.
        return sorted(effects, key=lambda e: int(e["due"]))

    def _effects_from_log(self, info: SessionInfo) -> list[dict]:
        from protocol.engine import EVENT_ADAPTER, Engine
        from storage.db import Database

        db = Database(f"sqlite:///{self.data_dir / 'sean-together.db'}")
        try:
            engine = Engine(self._study(info), info.seed)
            out = []
            for row in db.events(session_id=info.id, engine_only=True):
                event = EVENT_ADAPTER.validate_python(json.loads(row.payload))
                out.extend(effect.model_dump() for effect in engine.handle(event))
            return out
        finally:
            db.close()

    def _sample(self, info: SessionInfo, prompt, study, recording: _Recording,
                timeline: Timeline, state: dict, started: int, damaged: dict,
                with_data: dict) -> Sample:
        opt = self.options
        T, tol = opt.steps, opt.tolerance_ns
        end = int(prompt.active_ns)
        steps = end - opt.step_ns * np.arange(T - 1, -1, -1, dtype=np.int64)
        step_ok = steps >= 0
        wall, step_seg = timeline.to_wall(np.where(step_ok, steps, 0))
        step_ok &= step_seg >= 0
        wall = np.where(step_ok, wall, -1)
        first = steps[0] - tol
        lo_wall, _ = timeline.to_wall(np.array([max(first, 0)]))
        lo_wall = int(lo_wall[0]) if lo_wall[0] >= 0 else timeline.segments[0].wall0
        hi_wall = int(prompt.due_ns)
        messages = recording.window(WINDOW_KINDS, lo_wall, hi_wall, info.time_scale)
        parsers = {"robot_pose": _parse_pose, "participant_pose": _parse_pose,
                   "pedestrians": _parse_agents, "gaze": _parse_gaze, "face": _parse_face}
        streams = {k: _Stream(k, messages[k], timeline, first, end, parsers[k])
                   for k in WINDOW_KINDS}
        br = {k: s.resolve(steps, step_ok, tol) for k, s in streams.items()}
        for k, s in streams.items():
            damaged[k] += s.damaged
            if br[k].ok.any():
                with_data[k] += 1

        arrays: dict[str, np.ndarray] = {"step_wall_ns": wall.astype(np.int64)}
        # The robot: every robot-frame feature needs its pose at the step.
        robot = np.full((T, 3), np.nan)
        r_ok = br["robot_pose"].ok
        if r_ok.any():
            v = streams["robot_pose"].values(3)
            robot[:, :2] = _lerp(v[:, :2], br["robot_pose"])
            robot[:, 2] = _lerp_angle(v[:, 2], br["robot_pose"])
        robot[~r_ok] = np.nan
        arrays["robot_pose"] = robot.astype(np.float32)
        arrays["robot_pose_mask"] = r_ok.copy()
        cos_r, sin_r = np.cos(robot[:, 2]), np.sin(robot[:, 2])

        def to_robot(x, y):
            dx, dy = x - robot[:, 0], y - robot[:, 1]
            return cos_r * dx + sin_r * dy, -sin_r * dx + cos_r * dy

        # Participant.
        part = np.full((T, 4), np.nan)
        p_ok = br["participant_pose"].ok & r_ok
        if p_ok.any():
            v = streams["participant_pose"].values(3)
            xy = _lerp(v[:, :2], br["participant_pose"])
            yaw = _lerp_angle(v[:, 2], br["participant_pose"])
            rx, ry = to_robot(xy[:, 0], xy[:, 1])
            rel = yaw - robot[:, 2]
            part = np.stack([rx, ry, np.cos(rel), np.sin(rel)], axis=1)
            part[~p_ok] = np.nan
        arrays["participant_pose"] = part.astype(np.float32)
        arrays["participant_pose_mask"] = p_ok

        # Gaze: yaw and pitch in the map frame; valid is discrete (the latest sample's flag).
        gaze = np.full((T, 3), np.nan)
        g_br = br["gaze"]
        g_ok = g_br.ok & r_ok
        if g_ok.any():
            v = streams["gaze"].values(3)
            yaw = _lerp_angle(v[:, 0], g_br) - robot[:, 2]
            pitch = _lerp(v[:, 1], g_br)
            valid_src = np.where(g_br.prev >= 0, g_br.prev, g_br.a)
            g_ok &= v[valid_src, 2] > 0.5
            gaze = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw),
                             np.sin(pitch)], axis=1)
            gaze[~g_ok] = np.nan
        arrays["gaze_direction"] = gaze.astype(np.float32)
        arrays["gaze_direction_mask"] = g_ok

        # Face: 73 values, linear; eye_valid / lip_valid discrete.
        face = np.full((T, N_FACE), np.nan)
        f_mask = np.zeros((T, N_FACE), bool)
        f_br = br["face"]
        if f_br.ok.any():
            v = streams["face"].values(N_FACE + 2)
            face = _lerp(v[:, :N_FACE], f_br)
            flag_src = np.where(f_br.prev >= 0, f_br.prev, f_br.a)
            eye = f_br.ok & (v[flag_src, N_FACE] > 0.5)
            lip = f_br.ok & (v[flag_src, N_FACE + 1] > 0.5)
            f_mask[:, :N_EYE] = eye[:, None]
            f_mask[:, N_EYE:] = lip[:, None]
            face[~f_mask] = np.nan
        arrays["facial"] = face.astype(np.float32)
        arrays["facial_mask"] = f_mask

        # Other pedestrians.
        arrays.update(self._agents(streams["pedestrians"], br["pedestrians"], robot, r_ok))

        # Goal and occupancy: state, the latest message at or before the step.
        goal = np.full((T, 2), np.nan)
        goal_ok = np.zeros(T, bool)
        if state["goal"] is not None:
            values, ok = state["goal"].at(wall, step_ok & r_ok, _parse_goal, 2)
            gx, gy = to_robot(values[:, 0], values[:, 1])
            goal_ok = ok
            goal = np.stack([gx, gy], axis=1)
            goal[~goal_ok] = np.nan
            if goal_ok.any():
                with_data["goal"] += 1
        arrays["goal"] = goal.astype(np.float32)
        arrays["goal_mask"] = goal_ok

        px = opt.occupancy_px
        grid_img = np.full((T, px, px), occ.UNKNOWN, np.int8)
        o_ok = np.zeros(T, bool)
        if state["occupancy"] is not None:
            grids, o_ok = state["occupancy"].grids_at(wall, step_ok & r_ok)
            for g in sorted(set(i for i in grids.tolist() if i >= 0)):
                rows = np.flatnonzero(grids == g)
                grid_img[rows] = occ.crop(state["occupancy"].grid(g), robot[rows],
                                          size_m=opt.occupancy_size_m, px=px)
            if o_ok.any():
                with_data["occupancy"] += 1
        arrays["occupancy"] = grid_img
        arrays["occupancy_mask"] = o_ok
        if self.encoder is not None:
            emb = np.full((T, occ.EMBEDDING_DIM), np.nan, np.float32)
            if o_ok.any():
                emb[o_ok] = self.encoder.embed(grid_img[o_ok])
            arrays["map_resnet18"] = emb

        ratings = info.ratings.get(prompt.prompt_id, {}) if prompt.outcome == "answered" else {}
        low = {q.id: q.is_low(ratings[q.id]) for q in study.questions if q.id in ratings}
        meta = {
            "sample_id": f"{info.id}/{prompt.prompt_id}",
            "session_id": info.id,
            "prompt_id": prompt.prompt_id,
            "participant_id": info.participant_id,
            "participant_code": info.participant_code,
            "study_id": info.study_id,
            "mode": info.mode,
            "task_index": int(prompt.task_index),
            "phase": prompt.phase,
            "behaviour_before": prompt.from_behaviour,
            "behaviour_after": prompt.to_behaviour,
            "outcome": prompt.outcome or "open",
            "session_time_s": (int(prompt.due_ns) - started) / NS,
            "active_time_s": int(prompt.active_ns) / NS,
            "task_time_s": int(prompt.t_ns) / NS,
            "prompt_due_ns": int(prompt.due_ns),
        }
        return Sample(meta, ratings, low, arrays)

    def _agents(self, stream: _Stream, br: _Brackets, robot: np.ndarray,
                r_ok: np.ndarray) -> dict[str, np.ndarray]:
        """Other pedestrians at each step in the robot frame: within the radius (and field of
        view), nearest first (ties by id), padded or cut to max_people."""
        opt = self.options
        T, K = opt.steps, opt.max_people
        poses = np.full((T, K, 4), np.nan)
        mask = np.zeros((T, K), bool)
        count = np.full(T, -1, np.int16)
        rows, names = [], []  # per agent of each step: (step, x, y, yaw) in the map frame
        for k in np.flatnonzero(br.ok & r_ok).tolist():
            ids_a, pa = stream.decoded[int(br.a[k])]
            pos = pa
            w = float(br.w[k])
            if w > 0 and br.b[k] != br.a[k] and len(ids_a):
                ids_b, pb = stream.decoded[int(br.b[k])]
                where_b = {pid: i for i, pid in enumerate(ids_b)}
                j = np.array([where_b.get(pid, -1) for pid in ids_a])
                both = j >= 0
                if both.any():
                    pos = pa.copy()
                    other = pb[j[both]]
                    pos[both, :2] = pa[both, :2] * (1 - w) + other[:, :2] * w
                    pos[both, 2] = _wrap(pa[both, 2] + w * _wrap(other[:, 2] - pa[both, 2]))
            count[k] = 0
            if len(ids_a):
                rows.append(np.column_stack([np.full(len(ids_a), k), pos]))
                names.extend(ids_a)
        if not rows:
            return {"nearby_agents_pose": poses.astype(np.float32), "nearby_agents_mask": mask,
                    "nearby_agents_count": count}
        table = np.concatenate(rows)
        step = table[:, 0].astype(np.int64)
        rx, ry, ryaw = robot[step, 0], robot[step, 1], robot[step, 2]
        c, s = np.cos(ryaw), np.sin(ryaw)
        dx, dy = table[:, 1] - rx, table[:, 2] - ry
        x, y = c * dx + s * dy, -s * dx + c * dy
        dist = np.hypot(x, y)
        keep = dist <= opt.radius_m
        if opt.fov_deg is not None:
            rear_deg = opt.rear_fov_deg if opt.rear_fov_deg is not None else opt.fov_deg
            bearing = np.abs(np.arctan2(y, x))
            keep &= ((bearing <= math.radians(opt.fov_deg) / 2)
                     | (bearing >= math.pi - math.radians(rear_deg) / 2))
        idx = np.flatnonzero(keep)
        id_rank = np.unique(np.array(names, dtype=object)[idx].astype(str), return_inverse=True)[1]
        order = idx[np.lexsort((id_rank, dist[idx], step[idx]))]
        steps_kept = step[order]
        per_step = np.bincount(steps_kept, minlength=T)
        count[per_step > 0] = per_step[per_step > 0]
        first = np.concatenate([[0], np.cumsum(per_step)[:-1]])
        slot = np.arange(len(order)) - first[steps_kept]
        take = slot < K
        o, st, sl = order[take], steps_kept[take], slot[take]
        rel = table[o, 3] - ryaw[o]
        poses[st, sl] = np.column_stack([x[o], y[o], np.cos(rel), np.sin(rel)])
        mask[st, sl] = True
        return {"nearby_agents_pose": poses.astype(np.float32), "nearby_agents_mask": mask,
                "nearby_agents_count": count}


_AFFECTED = {
    "robot_pose": "every robot-frame feature (spatial, goal, occupancy, gaze)",
    "participant_pose": "participant_pose",
    "pedestrians": "nearby_agents_pose",
    "gaze": "gaze_direction",
    "face": "facial",
    "occupancy": "occupancy",
    "goal": "goal",
}


class _StateStream:
    """A sparse stream whose latest message holds until the next one (goal, occupancy)."""

    def __init__(self, messages: _Messages, kind: str):
        self.kind = kind
        self.pub = messages.pub
        self.messages = messages
        self._decoded: dict[int, Any] = {}
        self._bad: set[int] = set()
        self.damaged = 0

    def _decode(self, i: int, parse) -> Any:
        if i in self._decoded:
            return self._decoded[i]
        if i in self._bad:
            return None
        try:
            value = parse(_decode_json(self.messages.payload(i)))
        except (ValueError, KeyError, TypeError, IndexError, AttributeError):
            self._bad.add(i)
            self.damaged += 1
            return None
        self._decoded[i] = value
        return value

    def _latest(self, wall: np.ndarray, ok: np.ndarray, parse) -> np.ndarray:
        """Index of the latest decodable message at or before each wall time, or -1."""
        idx = np.searchsorted(self.pub, wall, side="right") - 1
        idx = np.where(ok, idx, -1)
        out = idx.copy()
        for k, i in enumerate(idx.tolist()):
            while i >= 0 and self._decode(i, parse) is None:
                i -= 1  # a damaged message: the one before it still holds
            out[k] = i
        return out

    def at(self, wall, ok, parse, width) -> tuple[np.ndarray, np.ndarray]:
        idx = self._latest(wall, ok, parse)
        values = np.full((len(idx), width), np.nan)
        for k, i in enumerate(idx.tolist()):
            if i >= 0:
                values[k] = self._decoded[i]
        return values, idx >= 0

    def grids_at(self, wall, ok) -> tuple[np.ndarray, np.ndarray]:
        idx = self._latest(wall, ok, occ.Grid.from_message)
        return idx, idx >= 0

    def grid(self, i: int) -> occ.Grid:
        return self._decoded[i]


def _sha256(path: Path) -> tuple[int | None, str | None]:
    try:
        digest = hashlib.sha256()
        with open(path, "rb") as handle:
            while block := handle.read(1 << 20):
                digest.update(block)
        return path.stat().st_size, digest.hexdigest()
    except OSError:
        return None, None


# =============================================================================== writing


META_FIELDS = {  # name -> numpy dtype kind ("U": fixed-width text sized to the longest value)
    "sample_id": "U", "session_id": "U", "prompt_id": "U", "participant_id": "U",
    "participant_code": "U", "study_id": "U", "mode": "U", "task_index": "int16", "phase": "U",
    "behaviour_before": "U", "behaviour_after": "U", "outcome": "U", "session_time_s": "float64",
    "active_time_s": "float64", "task_time_s": "float64", "prompt_due_ns": "int64",
}


class DatasetWriter:
    """Appends samples to raw per-array files, then writes .npy files and the manifest.

    Bounded memory: a sample's arrays go to disk as they come; only the small metadata and label
    columns are kept until the end. Everything is written under OUT/.partial and moved into place
    at the end, so an interrupted export leaves no half-written dataset behind."""

    def __init__(self, out: Path, layout: dict[str, dict], question_ids: list[str], *,
                 force: bool = False):
        self.out = Path(out)
        if self.out.exists() and any(self.out.iterdir()) and not force:
            what = "already holds an export" if (self.out / "manifest.json").exists() else \
                "is not empty"
            raise ExportError(f"{self.out} {what}; pass --force to replace it")
        self.layout = layout
        self.question_ids = question_ids
        self.tmp = self.out / ".partial"
        if self.tmp.exists():
            shutil.rmtree(self.tmp)
        (self.tmp / "features").mkdir(parents=True)
        self._raw = {name: open(self.tmp / "features" / f"{name}.raw", "wb") for name in layout}
        self.meta: dict[str, list] = {name: [] for name in META_FIELDS}
        self.ratings: list[list[int]] = []
        self.low: list[list[int]] = []
        self.count = 0

    def append(self, sample: Sample) -> None:
        for name, spec in self.layout.items():
            array = sample.arrays[name]
            expected = tuple(spec["shape"])
            if array.shape != expected or array.dtype != np.dtype(spec["dtype"]):
                raise AssertionError(f"{name}: {array.shape} {array.dtype}, expected {expected} "
                                     f"{spec['dtype']}")
            self._raw[name].write(np.ascontiguousarray(array).tobytes())
        for name in META_FIELDS:
            self.meta[name].append(sample.meta[name])
        self.ratings.append([sample.ratings.get(q, 0) for q in self.question_ids])
        self.low.append([(1 if sample.low[q] else 0) if q in sample.low else -1
                         for q in self.question_ids])
        self.count += 1

    def finish(self, manifest: dict) -> None:
        n = self.count
        for name, spec in self.layout.items():
            self._raw[name].close()
            raw = self.tmp / "features" / f"{name}.raw"
            _raw_to_npy(raw, self.tmp / "features" / f"{name}.npy", (n, *spec["shape"]),
                        np.dtype(spec["dtype"]))
        (self.tmp / "labels").mkdir()
        q = len(self.question_ids)
        np.save(self.tmp / "labels" / "ratings.npy",
                np.array(self.ratings, dtype=np.int8).reshape(n, q))
        np.save(self.tmp / "labels" / "low.npy", np.array(self.low, dtype=np.int8).reshape(n, q))
        (self.tmp / "meta").mkdir()
        for name, kind in META_FIELDS.items():
            values = self.meta[name]
            if kind == "U":
                width = max([len(v) for v in values] + [1])
                array = np.array(values, dtype=f"<U{width}").reshape(n)
            else:
                array = np.array(values, dtype=kind).reshape(n)
            np.save(self.tmp / "meta" / f"{name}.npy", array)
        with open(self.tmp / "manifest.json", "w", encoding="utf-8") as handle:
            json.dump(manifest, handle, indent=2, sort_keys=False)
            handle.write("\n")
        for sub in ("features", "labels", "meta"):
            target = self.out / sub
            if target.exists():
                shutil.rmtree(target)
            (self.tmp / sub).rename(target)
        os.replace(self.tmp / "manifest.json", self.out / "manifest.json")
        shutil.rmtree(self.tmp, ignore_errors=True)

    def abort(self) -> None:
        for handle in self._raw.values():
            handle.close()
        shutil.rmtree(self.tmp, ignore_errors=True)


def _raw_to_npy(raw: Path, target: Path, shape: tuple, dtype: np.dtype) -> None:
    expected = int(np.prod(shape)) * dtype.itemsize
    if raw.stat().st_size != expected:
        raise AssertionError(f"{raw.name}: {raw.stat().st_size} bytes, expected {expected}")
    with open(target, "wb") as out:
        np.lib.format.write_array_header_1_0(out, {"descr": np.lib.format.dtype_to_descr(dtype),
                                                   "fortran_order": False, "shape": shape})
        with open(raw, "rb") as src:
            shutil.copyfileobj(src, out, 1 << 20)
    raw.unlink()


# ========================================================================= the whole export


class Progress:
    """A progress bar on stderr: redrawn in place on a terminal, a line per tenth otherwise."""

    def __init__(self, total: int, *, enabled: bool = True, stream=None, label: str = "export"):
        self.total, self.enabled, self.label = max(total, 0), enabled, label
        self.stream = stream or sys.stderr
        self.done = 0
        self.started = time.monotonic()
        self._tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last_tenth = -1

    def update(self, done: int, note: str = "") -> None:
        self.done = done
        if not self.enabled:
            return
        frac = done / self.total if self.total else 1.0
        elapsed = time.monotonic() - self.started
        if self._tty:
            width = 30
            bar = "#" * int(frac * width) + "-" * (width - int(frac * width))
            self.stream.write(f"\r{self.label} [{bar}] {done}/{self.total} samples "
                              f"{elapsed:5.1f} s {note[:40]:<40}")
            self.stream.flush()
        elif int(frac * 10) > self._last_tenth:
            self._last_tenth = int(frac * 10)
            self.stream.write(f"{self.label}: {done}/{self.total} samples ({elapsed:.1f} s)\n")
            self.stream.flush()

    def close(self) -> None:
        if self.enabled and self._tty:
            self.stream.write("\n")
            self.stream.flush()


@dataclass
class ExportReport:
    out: Path
    samples: int
    sessions: int
    skipped_sessions: list[dict]
    warnings: list[str]
    manifest: dict = field(repr=False)


def export_dataset(data_dir: Path, out: Path, options: ExportOptions = ExportOptions(), *,
                   sessions: list[str] | None = None, progress: bool = True,
                   warn: Warn | None = None, force: bool = False,
                   database_url: str | None = None,
                   on_progress: Callable[[int, int], None] | None = None) -> ExportReport:
    """Export a data folder (database + recordings) to OUT; see docs/dataset.md.
    `on_progress(done, total)` is called after every sample (the console's progress bar)."""
    exporter = Exporter(data_dir, options, sessions=sessions, warn=warn,
                        database_url=database_url)
    layout = group_layout(options, resnet=exporter.encoder is not None)
    writer = DatasetWriter(out, layout, exporter.question_ids, force=force)
    bar = Progress(exporter.expected_samples(), enabled=progress)
    stats = _Stats(exporter.question_ids, layout)
    try:
        for sample in exporter.samples():
            writer.append(sample)
            stats.add(sample)
            bar.update(writer.count, sample.meta["session_id"])
            if on_progress is not None:
                on_progress(writer.count, bar.total)
        bar.close()
        manifest = build_manifest(exporter, layout, stats, writer.count)
        writer.finish(manifest)
    except BaseException:
        bar.close()
        writer.abort()
        raise
    return ExportReport(Path(out), writer.count, len(stats.sessions),
                        exporter.skipped_sessions, exporter.warnings, manifest)


class _Stats:
    def __init__(self, question_ids: list[str], layout: dict):
        self.question_ids = question_ids
        self.hist = {q: [0] * 5 for q in question_ids}
        self.low = {q: 0 for q in question_ids}
        self.masks = {name: [0, 0] for name, spec in layout.items() if name.endswith("_mask")}
        self.participants: set[str] = set()
        self.sessions: set[str] = set()
        self.phases: dict[str, int] = {}

    def add(self, sample: Sample) -> None:
        for q, r in sample.ratings.items():
            if q in self.hist and 1 <= r <= 5:
                self.hist[q][r - 1] += 1
        for q, is_low in sample.low.items():
            self.low[q] += int(is_low)
        for name in self.masks:
            m = sample.arrays[name]
            self.masks[name][0] += int(m.sum())
            self.masks[name][1] += int(m.size)
        self.participants.add(sample.meta["participant_code"] or sample.meta["participant_id"])
        self.sessions.add(sample.meta["session_id"])
        phase = sample.meta["phase"]
        self.phases[phase] = self.phases.get(phase, 0) + 1


def build_manifest(exporter: Exporter, layout: dict, stats: _Stats, count: int) -> dict:
    options = exporter.options
    studies = {}
    for info in exporter.session_infos:
        study = exporter._study(info)
        key = hashlib.sha256(info.study_toml.encode()).hexdigest()
        studies.setdefault(key, {
            "study_id": info.study_id, "name": study.name, "toml_sha256": key,
            "questions": [{"id": q.id, "text": q.text, "anchors": list(q.anchors),
                           "low_ratings": list(q.low_ratings)} for q in study.questions],
            "sessions": []})["sessions"].append(info.id)
    features = {}
    for name, spec in layout.items():
        entry = {"file": f"features/{name}.npy", "shape": ["N", *spec["shape"]],
                 "dtype": spec["dtype"]}
        for key in ("names", "units", "frame", "mask", "description"):
            if spec.get(key) is not None:
                entry[key] = spec[key]
        features[name] = entry
    groups = {g: [n for n in names if n in layout] for g, names in FEATURE_GROUPS.items()}
    return {
        "format": "sean-together-dataset",
        "format_version": FORMAT_VERSION,
        "samples": count,
        "options": options.as_dict(),
        "time": {
            "steps": options.steps,
            "step_s": 1 / options.rate_hz,
            "step_offsets_s": [round(-(options.steps - 1 - k) / options.rate_hz, 9)
                               for k in range(options.steps)],
            "rule": "step k is at active time (prompt active) - (steps-1-k)/rate: the last step is "
                    "the moment the prompt opened; active time stands still while paused, so a "
                    "window is 8 s of unpaused time and may reach back across an earlier pause",
        },
        "resampling": {
            "continuous": "linear between the samples around the step, both within tolerance "
                          "and in the same running stretch (never across a pause or a task "
                          "change); else the nearer sample within tolerance; else masked",
            "angles": "yaw interpolated along the shorter arc",
            "discrete": "the latest sample at or before the step, within tolerance (eye_valid, "
                        "lip_valid, gaze valid)",
            "state": "goal and occupancy: the latest message at or before the step, of any age",
            "tolerance_s": options.tolerance_s,
            "sample_time": "publish_time: the capture time mapped to the server clock",
            "no_look_ahead": "nothing captured after the prompt opened is used",
            "masked_values": "NaN in float arrays, -1 in occupancy, False in the masks",
        },
        "feature_groups": groups,
        "features": features,
        "labels": {
            "question_ids": exporter.question_ids,
            "ratings": {"file": "labels/ratings.npy", "shape": ["N", len(exporter.question_ids)],
                        "dtype": "int8", "values": "1-5; 0 where the question was not asked "
                        "(or the prompt not answered)"},
            "low": {"file": "labels/low.npy", "shape": ["N", len(exporter.question_ids)],
                    "dtype": "int8", "values": "1 low (poor performance), 0 medium-to-high, -1 "
                    "no rating"},
            "binary_rule": "low = the rating is in the question's low_ratings, from the study "
                           "each session ran (see studies)",
        },
        "meta": {name: {"file": f"meta/{name}.npy",
                        "dtype": "text" if kind == "U" else kind} for name, kind in
                 META_FIELDS.items()},
        "studies": list(studies.values()),
        "counts": {
            "samples": count,
            "sessions": len(stats.sessions),
            "participants": len(stats.participants),
            "phases": dict(sorted(stats.phases.items())),
            "ratings": {q: {str(r + 1): n for r, n in enumerate(h)} for q, h in stats.hist.items()},
            "low": stats.low,
            "mask_fraction_valid": {name: (round(v / t, 6) if t else None)
                                    for name, (v, t) in stats.masks.items()},
        },
        "sources": [{"session_id": s.session_id, "path": _rel(s.path, exporter.data_dir),
                     "bytes": s.size, "sha256": s.sha256, "status": s.status}
                    for s in exporter.sources],
        "skipped_sessions": exporter.skipped_sessions,
        "skipped_samples": exporter.skipped_samples,
        "warnings": exporter.warnings,
    }


def _rel(path: Path, base: Path) -> str:
    try:
        return Path(path).resolve().relative_to(Path(base).resolve()).as_posix()
    except ValueError:
        return str(path)
