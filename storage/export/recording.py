"""A session's recording for the export: all its parts as one, the streams by kind, and the
messages of a stream within a time range, read through storage.mcapfile."""

from __future__ import annotations

import json
from collections import OrderedDict
from pathlib import Path

import numpy as np

from storage.export.options import NS, Warn
from storage.mcapfile import MESSAGE_HEADER_BYTES, Chunk, LoadedChunk, McapFile, McapReadError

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

# Frames captured inside a window may be logged slightly before it (clock mapping error).
_EARLY_S = 0.5
_CACHE_BYTES = 32 * 2**20  # decompressed chunks kept for the next window

RecordingError = McapReadError  # a recording part cannot be read at all
decode_json = json.JSONDecoder().decode


class Messages:
    """Messages of one stream sorted by publish time: times, and where each undecoded JSON
    payload lies (which chunk's records, at which offset)."""

    def __init__(self, pub, seq, src, offset, length, buffers):
        self.pub, self.seq = pub, seq
        self._src, self._offset, self._length = src, offset, length
        self._buffers = buffers

    def __len__(self) -> int:
        return len(self.pub)

    def data(self, i: int) -> bytes:
        """Message i's JSON payload, as recorded."""
        o = int(self._offset[i])
        return bytes(
            self._buffers[int(self._src[i])][
                o + MESSAGE_HEADER_BYTES : o + 9 + int(self._length[i])
            ]
        )

    def load(self, i: int):
        """Message i's JSON payload, decoded."""
        return decode_json(self.data(i).decode())

    def decode(self, i: int, parse):
        """Message i parsed (each window of the export parses its own)."""
        return parse(self.load(i))

    def take(self, keep: np.ndarray) -> Messages:
        return Messages(
            self.pub[keep],
            self.seq[keep],
            self._src[keep],
            self._offset[keep],
            self._length[keep],
            self._buffers,
        )

    @classmethod
    def collect(cls, parts: list[tuple]) -> Messages:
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
        self.parts: list[McapFile] = []
        self.part_status: dict[Path, str] = {}
        for path in paths:
            try:
                part = McapFile(path)
            except (OSError, RecordingError) as exc:
                warn(f"{label}: recording {path.name} cannot be read ({exc}); skipped")
                self.part_status[path] = f"unreadable: {exc}"
                continue
            if not part.indexed:
                warn(
                    f"{label}: {path.name} has no readable summary ({part.summary_error}); "
                    f"reading what is there without the index"
                )
                for problem in part.problems:
                    warn(f"{label}: {path.name} {problem}")
            self.parts.append(part)
            self.part_status[path] = "read" if part.indexed else "read without index (no summary)"
        # (part number, chunk) of every part, by start time.
        self.chunks = sorted(
            ((n, c) for n, p in enumerate(self.parts) for c in p.chunks),
            key=lambda nc: (nc[1].start, nc[0], nc[1].order),
        )
        # Chunks sorted by start; their ends are only nearly sorted (the recovery pause is logged
        # back in time), so search the running maximum of the ends.
        ends = np.array([c.end for _, c in self.chunks], dtype=np.uint64)
        self._ends_max = np.maximum.accumulate(ends) if len(ends) else ends
        self._cache: OrderedDict[tuple[int, int], LoadedChunk | None] = OrderedDict()
        self._cached_bytes = 0
        self.streams: dict[str, dict[int, int]] = {}  # kind -> {part number: channel id}
        self.effects_channel: dict[int, int] = {}
        for number, part in enumerate(self.parts):
            for cid, channel in sorted(part.channels.items()):
                topic = channel.topic
                if topic == EFFECTS_TOPIC:
                    self.effects_channel[number] = cid
                    continue
                if not topic.startswith("/world/"):
                    continue
                kind = _SCHEMA_KIND.get(part.schema_name(cid)) or topic.removeprefix("/world/")
                if kind not in KINDS:
                    continue
                # Two streams of one kind: the one named after the kind wins (the usual names).
                current = self.streams.setdefault(kind, {})
                if number not in current or topic == f"/world/{kind}":
                    current[number] = cid
        self._bad_chunks: set[tuple[int, int]] = set()
        self._ranks_of: dict[str, np.ndarray] = {}
        self._wanted = set(self.effects_channel.values()) | {
            cid for streams in self.streams.values() for cid in streams.values()
        }

    def close(self) -> None:
        for part in self.parts:
            part.close()

    def _load(self, number: int, chunk: Chunk) -> LoadedChunk | None:
        key = (number, chunk.order)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        part = self.parts[number]
        try:
            loaded = part.load(chunk, self._wanted)
        except Exception as exc:  # a damaged chunk costs its messages, not the export
            if key not in self._bad_chunks:
                self._bad_chunks.add(key)
                self.warn(
                    f"{self.label}: {part.path.name}: chunk at byte {chunk.offset} "
                    f"unreadable ({exc}); its messages are missing"
                )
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

    def all_messages(self, kind_or_topic: str) -> Messages:
        """Every message of a (sparse) stream or topic, in every part."""
        channels = self._channel_of(kind_or_topic)
        pieces = []
        for rank, (number, chunk) in enumerate(self.chunks):
            cid = channels.get(number)
            if cid is None or not chunk.has(cid):
                continue
            loaded = self._load(number, chunk)
            if loaded is None:
                continue
            got = loaded.headers(cid)
            if got is not None:
                offsets, length, seq, pub = got
                # Copy out just these records: a whole chunk per message would add up over a
                # session (bounded memory).
                parts = [
                    loaded.records[o : o + 9 + n] for o, n in zip(offsets.tolist(), length.tolist())
                ]
                compact = np.cumsum([0] + [len(b) for b in parts[:-1]]).astype(np.int64)
                pieces.append((rank, b"".join(parts), compact, length, seq, pub))
        return Messages.collect(pieces)

    def _ranks(self, kind: str) -> np.ndarray:
        """Positions in `chunks` of the chunks that hold a stream's messages."""
        ranks = self._ranks_of.get(kind)
        if ranks is None:
            channels = self._channel_of(kind)
            ranks = self._ranks_of[kind] = np.array(
                [
                    rank
                    for rank, (number, chunk) in enumerate(self.chunks)
                    if number in channels and chunk.has(channels[number])
                ],
                dtype=np.int64,
            )
        return ranks

    def window(self, kinds: tuple[str, ...], wall_lo: int, wall_hi: int) -> dict[str, Messages]:
        """Messages of each stream captured (publish time) within [wall_lo, wall_hi].

        The chunks that hold a stream are visited in log-time order from just before wall_lo
        until one of its frames was captured after wall_hi (frames of a stream arrive in order),
        however late they were delivered; a stream that stopped has no chunks left to visit."""
        early = int(_EARLY_S * NS)
        pending = {k for k in kinds if self._channel_of(k)}
        found: dict[str, list] = {k: [] for k in kinds}
        # Every chunk before `first` ends before the window.
        first = int(
            np.searchsorted(self._ends_max, np.uint64(max(wall_lo - early, 0)), side="left")
        )
        ranks = [self._ranks(k) for k in pending]
        candidates = np.unique(np.concatenate(ranks)) if ranks else np.zeros(0, np.int64)
        for rank in candidates[np.searchsorted(candidates, first) :].tolist():
            if not pending:
                break
            number, chunk = self.chunks[rank]
            if chunk.end < wall_lo - early:
                continue
            channels = [(k, self._channel_of(k).get(number)) for k in sorted(pending)]
            todo = [(k, cid) for k, cid in channels if cid is not None and chunk.has(cid)]
            if not todo:
                continue
            loaded = self._load(number, chunk)
            if loaded is None:
                continue
            for kind, cid in todo:
                got = loaded.headers(cid, wall_lo - early)
                if got is None:
                    continue
                offsets, length, seq, pub = got
                if (pub > wall_hi).any():
                    pending.discard(kind)
                keep = (pub >= wall_lo) & (pub <= wall_hi)
                if keep.any():
                    found[kind].append(
                        (rank, loaded.records, offsets[keep], length[keep], seq[keep], pub[keep])
                    )
        return {k: Messages.collect(found[k]) for k in kinds}
