"""The export's feature pipeline on a live session: a bounded buffer of the frames and effects
as they arrive, and the window ending at any recent active time, computed by the very code
that exports a recording (`features.resampled_window`, `features.window_features`).

Feeding is cheap (two list appends per frame, nothing parsed: each frame is held as the JSON
bytes its recording has, and a window decodes, with the export's decoder, the few samples its
steps use) and the buffer keeps only what a window can still reach: the last window's worth of
active time (and what came since, during a pause), and the latest state message (goal,
occupancy) before it. Frames are stored by publish time alone and mapped to active time when a
window is made, so a frame that arrives before the effect that pauses its time is still placed
right. A buffer is one thread's (the server's prediction process feeds and reads it: the event
loop sends it the frames in batches, `server.prediction.PredictionProcess`).
"""

from __future__ import annotations

from array import array
from collections.abc import Callable, Iterable
from itertools import compress
from typing import Any

import numpy as np
from pydantic_core import to_json

from storage import occupancy as occ
from storage.export.features import resampled_window, window_features
from storage.export.options import NS, ExportOptions
from storage.export.recording import STATE_KINDS, WINDOW_KINDS, decode_json
from storage.export.resample import StateStream
from storage.export.timeline import Timeline, window_steps

_MARGIN_S = 2.0  # active time kept beyond a window and its tolerance


def pack(data: Any) -> bytes:
    """A frame's data as the recorder writes it (`storage.recorder.Recorder.write_frame`)."""
    return to_json(data)


def unpack(packed: bytes) -> Any:
    """A frame's data back, decoded as the export decodes a recording's message."""
    return decode_json(packed.decode())


class BufferedFrames:
    """A stream's frames from the buffer, sorted by publish time (arrival order among equals,
    as a recording's file order): `storage.export.resample.Frames`. Each frame's data is held
    packed (its recording's JSON bytes, which the cyclic collector never walks) and unpacked
    when a step uses it; what a parser made of it is kept for the next window (`decode`)."""

    def __init__(self, pub: np.ndarray, data: list[bytes], parsed: dict[int, tuple]):
        self.pub = pub
        self._data = data
        self._parsed = parsed

    def __len__(self) -> int:
        return len(self.pub)

    def take(self, keep: np.ndarray) -> BufferedFrames:
        kept = np.flatnonzero(keep) if keep.dtype == bool else keep
        if kept.size and kept[-1] - kept[0] + 1 == kept.size:  # one run: a slice
            data = self._data[int(kept[0]) : int(kept[-1]) + 1]
        elif keep.dtype == bool:
            data = list(compress(self._data, keep.tolist()))
        else:
            data = [self._data[i] for i in kept.tolist()]
        return BufferedFrames(self.pub[kept], data, self._parsed)

    def load(self, i: int) -> Any:
        return unpack(self._data[i])

    def decode(self, i: int, parse: Callable[[Any], Any]) -> Any:
        packed = self._data[i]
        hit = self._parsed.get(id(packed))
        if hit is not None and hit[0] is packed and hit[1] == parse:  # a bound method: ==
            return hit[2]
        value = parse(unpack(packed))  # a parser's error is the caller's to handle
        self._parsed[id(packed)] = (packed, parse, value)
        return value


class _Column:
    """One stream's frames in arrival order, and what windows parsed of them (by the packed
    data's identity, which the column keeps alive)."""

    __slots__ = ("pub", "data", "parsed", "ordered")

    def __init__(self):
        self.pub = array("q")  # int64 publish times: numpy reads them without a conversion
        self.data: list[bytes] = []
        self.parsed: dict[int, tuple] = {}
        self.ordered = True  # arrival order is publish-time order (frames of a stream come so)

    def times(self) -> np.ndarray:
        return np.frombuffer(self.pub, dtype=np.int64).copy()

    def __bool__(self) -> bool:
        return len(self.pub) > 0

    def frames(self, lo: int | None = None, hi: int | None = None) -> BufferedFrames:
        """The frames published in [lo, hi], sorted: in the usual case a slice, found by
        bisection (a window's cost does not grow with the frames held)."""
        if self.ordered:
            pub = np.frombuffer(self.pub, dtype=np.int64)  # a view: released before returning
            a = 0 if lo is None else int(np.searchsorted(pub, lo, side="left"))
            b = len(pub) if hi is None else int(np.searchsorted(pub, hi, side="right"))
            taken = pub[a:b].copy()
            del pub
            return BufferedFrames(taken, self.data[a:b], self.parsed)
        pub = self.times()
        order = np.argsort(pub, kind="stable")
        pub = pub[order]
        a = 0 if lo is None else int(np.searchsorted(pub, lo, side="left"))
        b = len(pub) if hi is None else int(np.searchsorted(pub, hi, side="right"))
        return BufferedFrames(pub[a:b], [self.data[i] for i in order[a:b].tolist()], self.parsed)

    def drop(self, gone: np.ndarray) -> None:
        """Drop the frames `gone` marks (one flag per frame held)."""
        if not gone.any():
            return
        keep = np.flatnonzero(~gone)
        parsed = self.parsed
        if keep.size == 0 or keep[0] + keep.size == len(gone):  # the oldest go: a prefix
            n = len(gone) - keep.size
            if parsed:
                for packed in self.data[:n]:
                    parsed.pop(id(packed), None)
            del self.pub[:n]
            del self.data[:n]
            return
        pub = np.frombuffer(self.pub, dtype=np.int64)
        kept_pub = pub[keep]
        del pub
        self.pub = array("q", kept_pub.tobytes())
        if parsed:
            for i in np.flatnonzero(gone).tolist():
                parsed.pop(id(self.data[i]), None)
        self.data = [self.data[i] for i in keep.tolist()]
        self.ordered = bool(np.all(kept_pub[1:] >= kept_pub[:-1]))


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
        # The earliest active time a window still to be made ends at (`hold`): kept from trims.
        self._held: int | None = None
        self._size = 0
        self._trim_at = 4096
        self._horizon_ns = round((options.window_s + options.tolerance_s + _MARGIN_S) * NS)

    # -- feeding (no parsing, no numpy) -----------------------------------------------------

    def add_frame(self, kind: str, publish_time: int, data: Any) -> None:
        """A frame of a stream kind (`robot_pose`, `gaze`, ...; others are ignored): its
        publish time (the capture time on the server clock) and its JSON data."""
        self.add_frames(((kind, publish_time, pack(data)),))

    def add_frames(self, frames: Iterable[tuple[str, int, bytes | None]]) -> None:
        """Frames as (stream kind, publish time, data packed as the recording has it:
        `Recorder.write_frame`'s bytes, or `pack`); a frame without data (None: its recorder
        had closed) or of another kind is left out."""
        columns, latest = self._columns, self._latest
        n = 0
        for kind, publish_time, packed in frames:
            column = columns.get(kind)
            if column is None or packed is None:
                continue
            column.pub.append(publish_time)
            column.data.append(packed)
            last = latest.get(kind)
            if last is None or publish_time >= last:
                latest[kind] = publish_time
            else:
                column.ordered = False
            n += 1
        self._size += n

    def maintain(self) -> None:
        """Drop what no window can use any more, once the buffer has grown by half since the
        last time (the reader's to call, before its windows: amortised O(1) per frame)."""
        if self._size >= self._trim_at:
            self._trim()

    def hold(self, active: int | None) -> None:
        """Keep what a window ending at active time `active` reaches, however far behind the
        streams it lies (None: nothing held): a prompt still waiting for its window, e.g. one
        opened before a restart and read back from the recording."""
        self._held = active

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
        ending where the slowest stream is, or where the window held (`hold`) ends if that is
        earlier (a state keeps its latest such message), and frames of a continuous stream
        captured in paused time before the latest effect (final: the effects come in order).
        Amortised O(1) per frame: the next trim waits until the buffer has grown by half."""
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
            if self._held is not None:
                now = min(now, self._held)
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
