"""The export's feature pipeline on a live session: a bounded buffer of the frames and effects
as they arrive, and the window ending at any recent active time, computed by the very code
that exports a recording (`features.resampled_window`, `features.window_features`).

Feeding is cheap (two list appends per frame, nothing parsed: a window decodes the few samples
its steps use) and the buffer keeps only what a window can still reach: the last window's
worth of active time (and what came since, during a pause), and the latest state message (goal,
occupancy) before it. Frames are
stored by publish time alone and mapped to active time when a window is made, so a frame that
arrives before the effect that pauses its time is still placed right.
"""

from __future__ import annotations

import marshal
import threading
from array import array
from collections.abc import Callable
from typing import Any

import numpy as np

from storage import occupancy as occ
from storage.export.features import resampled_window, window_features
from storage.export.options import NS, ExportOptions
from storage.export.recording import STATE_KINDS, WINDOW_KINDS
from storage.export.resample import StateStream
from storage.export.timeline import Timeline, window_steps

_MARGIN_S = 2.0  # active time kept beyond a window and its tolerance


class BufferedFrames:
    """A stream's frames from the buffer, sorted by publish time (arrival order among equals,
    as a recording's file order): `storage.export.resample.Frames`. Each frame's data is held
    packed (`marshal`: bytes, which the cyclic collector never walks) and unpacked when a step
    uses it; what a parser made of it is kept for the next window (`decode`)."""

    def __init__(self, pub: np.ndarray, data: list[bytes], parsed: dict[int, tuple]):
        self.pub = pub
        self._data = data
        self._parsed = parsed

    def __len__(self) -> int:
        return len(self.pub)

    def take(self, keep: np.ndarray) -> BufferedFrames:
        return BufferedFrames(
            self.pub[keep], [d for d, k in zip(self._data, keep) if k], self._parsed
        )

    def load(self, i: int) -> Any:
        return marshal.loads(self._data[i])

    def decode(self, i: int, parse: Callable[[Any], Any]) -> Any:
        packed = self._data[i]
        hit = self._parsed.get(id(packed))
        if hit is not None and hit[0] is packed and hit[1] == parse:  # a bound method: ==
            return hit[2]
        value = parse(marshal.loads(packed))  # a parser's error is the caller's to handle
        self._parsed[id(packed)] = (packed, parse, value)
        return value


class _Column:
    """One stream's frames in arrival order, and what windows parsed of them (by the packed
    data's identity, which the column keeps alive). The feeder (the server's event loop) appends
    while the worker reads and trims: both under the column's lock, held for an append or a
    copy, never for a computation."""

    __slots__ = ("pub", "data", "parsed", "lock")

    def __init__(self):
        self.pub = array("q")  # int64 publish times: numpy reads them without a conversion
        self.data: list[bytes] = []
        self.parsed: dict[int, tuple] = {}  # the worker's alone
        self.lock = threading.Lock()

    def append(self, publish_time: int, packed: bytes) -> None:
        with self.lock:
            self.pub.append(publish_time)
            self.data.append(packed)

    def snapshot(self) -> tuple[np.ndarray, list[bytes]]:
        """The publish times and the data so far (copies: the column grows on)."""
        with self.lock:
            return np.frombuffer(self.pub, dtype=np.int64).copy(), list(self.data)

    def times(self) -> np.ndarray:
        with self.lock:
            return np.frombuffer(self.pub, dtype=np.int64).copy()

    def __bool__(self) -> bool:
        return len(self.pub) > 0

    def frames(self, lo: int | None = None, hi: int | None = None) -> BufferedFrames:
        pub, data = self.snapshot()
        order = np.argsort(pub, kind="stable")
        pub = pub[order]
        a = 0 if lo is None else int(np.searchsorted(pub, lo, side="left"))
        b = len(pub) if hi is None else int(np.searchsorted(pub, hi, side="right"))
        return BufferedFrames(pub[a:b], [data[i] for i in order[a:b].tolist()], self.parsed)

    def drop(self, gone: np.ndarray) -> None:
        """Drop the frames `gone` marks, of the first len(gone) (those appended since are
        kept)."""
        if gone.any():
            keep = np.flatnonzero(~gone)
            with self.lock:
                tail_pub = np.frombuffer(self.pub, dtype=np.int64)[len(gone) :].copy()
                kept_pub = np.frombuffer(self.pub, dtype=np.int64)[keep]
                self.pub = array("q", kept_pub.tobytes() + tail_pub.tobytes())
                self.data = [self.data[i] for i in keep.tolist()] + self.data[len(gone) :]
                held = set(map(id, self.data)) if self.parsed else set()
            if self.parsed:
                self.parsed = {k: v for k, v in self.parsed.items() if k in held}


class LiveBuffer:
    """A running session's recent frames and effects; `window(end, end_wall)` gives the feature
    arrays of the window ending at active time `end` (wall time `end_wall`, e.g. a prompt's
    active and due), as the export of the finished recording gives them."""

    def __init__(
        self, options: ExportOptions = ExportOptions(), encoder: occ.ResNet18Encoder | None = None
    ):
        self.options = options
        self.encoder = encoder
        self._columns = {kind: _Column() for kind in WINDOW_KINDS + STATE_KINDS}
        self._effects: list[dict] = []
        self._timeline: Timeline | None = None
        self._latest: dict[str, int] = {}  # kind -> the latest publish time fed
        self._size = 0
        self._trim_at = 4096
        self._horizon_ns = round((options.window_s + options.tolerance_s + _MARGIN_S) * NS)

    # -- feeding (the ingest path: no parsing, no numpy) ----------------------------------

    def add_frame(self, kind: str, publish_time: int, data: Any) -> None:
        """A frame of a stream kind (`robot_pose`, `gaze`, ...; others are ignored): its
        publish time (the capture time on the server clock) and its JSON data."""
        self.add_packed(kind, publish_time, marshal.dumps(data))

    def add_packed(self, kind: str, publish_time: int, packed: bytes) -> None:
        """`add_frame` with the data packed already (`marshal.dumps`, by the feeder). May be
        called from another thread than the one that computes windows (`maintain`, `window`):
        the server's event loop feeds, its prediction worker reads."""
        column = self._columns.get(kind)
        if column is None:
            return
        column.append(publish_time, packed)
        if publish_time > self._latest.get(kind, -1):
            self._latest[kind] = publish_time
        self._size += 1  # a count for when to trim: an increment lost to a race only delays it

    def maintain(self) -> None:
        """Drop what no window can use any more, once the buffer has grown by half since the
        last time (the reader's to call, before its windows: amortised O(1) per frame)."""
        if self._size >= self._trim_at:
            self._trim()

    def add_effect(self, effect: dict) -> None:
        """An engine effect as the recording has it (`kind`, `due`, `active`, ...)."""
        self._effects.append(effect)
        self._timeline = None

    # -- windows ---------------------------------------------------------------------------

    @property
    def timeline(self) -> Timeline:
        if self._timeline is None:
            ordered = sorted(self._effects, key=lambda e: int(e["due"]))  # stable, as exported
            self._timeline = Timeline.from_effects(ordered)
        return self._timeline

    def _streaming(self) -> dict[str, int]:
        """The latest publish time of each continuous stream that is still coming: one whose
        latest frame is more than a window behind the newest of any stream has stopped (a
        tracker lost, a stream the world no longer sends) and is waited for no more."""
        latest = {k: self._latest[k] for k in WINDOW_KINDS if k in self._latest}
        newest = max(latest.values(), default=0)
        return {k: p for k, p in latest.items() if p >= newest - self._horizon_ns}

    def ready(self, end_wall: int) -> bool:
        """Whether every stream still coming has shown a frame captured after `end_wall`: the
        frames of a window ending there are all in (frames of a stream arrive in order)."""
        return all(p > end_wall for p in self._streaming().values())

    def window(self, end: int, end_wall: int) -> dict[str, np.ndarray]:
        """The feature arrays (storage.export.features.group_layout) of the window ending at
        active time `end`, from the frames fed so far."""
        self.maintain()
        timeline = self.timeline
        if not timeline.segments:
            raise ValueError("no running time yet: no task has started")
        opt = self.options
        steps = window_steps(
            timeline,
            end,
            end_wall,
            count=opt.steps,
            step_ns=opt.step_ns,
            tolerance_ns=opt.tolerance_ns,
        )
        frames = {k: self._columns[k].frames(steps.lo_wall, steps.hi_wall) for k in WINDOW_KINDS}
        state = {
            k: StateStream(self._columns[k].frames(), k) if self._columns[k] else None
            for k in STATE_KINDS
        }
        return window_features(
            resampled_window(steps, frames, state, timeline, opt), opt, self.encoder
        )

    def __len__(self) -> int:
        """Frames held."""
        return sum(len(c.pub) for c in self._columns.values())

    def _trim(self) -> None:
        """Drop what no window can use any more: frames captured before the reach of a window
        ending where the slowest stream is (a state keeps its latest such message), and frames of
        a continuous stream captured in paused time before the latest effect (final: the
        effects come in order). Amortised O(1) per frame: the next trim waits until the buffer
        has grown by half."""
        timeline = self.timeline
        # Windows wait for the slowest stream (`ready`): keep what a window ending at its
        # latest frame reaches, not the fastest stream's, nor a state message's.
        latest = min(self._streaming().values(), default=0)
        segments = [s for s in timeline.segments if s.wall0 <= latest]
        if segments:
            # The active time of that frame, or where it stood when the latest pause or task
            # end stopped it.
            last = segments[-1]
            now = last.active0 + min(latest - last.wall0, last.duration)
            cut = int(timeline.to_wall(np.array([max(now - self._horizon_ns, 0)]))[0][0])
            settled = max(int(e["due"]) for e in self._effects)
            for kind, column in self._columns.items():
                pub = column.times()
                gone = pub < cut
                if kind in STATE_KINDS:
                    if gone.any():
                        gone[np.flatnonzero(pub == pub[gone].max())[-1]] = False
                else:
                    gone |= (pub < settled) & (timeline.to_active(pub)[1] < 0)
                column.drop(gone)
        self._size = len(self)
        self._trim_at = max(4096, self._size + self._size // 2)
