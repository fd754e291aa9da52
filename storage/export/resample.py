"""Resampling a stream onto a window's steps: brackets, linear and angular interpolation, and the
lazily decoded streams of a window (continuous and state)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from storage import occupancy as occ
from storage.export.timeline import Timeline


def wrap(angle):
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


@dataclass
class Brackets:
    """For each step: the samples it is made of (a, b, weight of b) and whether it has data."""

    a: np.ndarray
    b: np.ndarray
    w: np.ndarray
    ok: np.ndarray
    prev: np.ndarray  # the latest sample at or before the step within tolerance, or -1

    def needed(self) -> list[int]:
        used = np.concatenate([self.a[self.ok], self.b[self.ok], self.prev[self.prev >= 0]])
        return sorted(set(used.tolist()))


def brackets(
    t: np.ndarray, seg: np.ndarray, steps: np.ndarray, step_seg: np.ndarray, tol: int
) -> Brackets:
    """Linear interpolation between the samples around each step when both are within `tol`;
    otherwise the nearer one within `tol`; otherwise the step has no data.

    A step only takes samples of its own running segment (`step_seg`, -1 for a step without
    running time): never across a pause or a task change, so that a step's wall time is the time
    of the values it holds even where the world went on during the pause (the real world does).
    A step exactly at a pause boundary belongs to the segment that ends there."""
    n, count = len(t), len(steps)
    if n == 0:
        z = np.zeros(count, np.int64)
        return Brackets(z, z, np.zeros(count), np.zeros(count, bool), np.full(count, -1))
    step_ok = step_seg >= 0
    # Samples are in time order, so segment by segment: the step's own are [seg_lo, seg_hi).
    # (Two segments meet at one active time, a pause's start and its resume: clamp to the
    # step's own instead of taking the sample at that time from the other.)
    seg_lo = np.searchsorted(seg, step_seg, side="left")
    seg_hi = np.searchsorted(seg, step_seg, side="right")
    left = np.minimum(np.searchsorted(t, steps, side="right") - 1, seg_hi - 1)
    right = np.maximum(left + 1, seg_lo)
    lc, rc = np.clip(left, 0, n - 1), np.clip(right, 0, n - 1)
    left_ok = (left >= seg_lo) & (steps - t[lc] <= tol) & step_ok
    right_ok = (right < seg_hi) & (t[rc] - steps <= tol) & step_ok
    both = left_ok & right_ok
    span = np.where(both, t[rc] - t[lc], 1)
    w = np.where(both, (steps - t[lc]) / np.maximum(span, 1), 0.0)
    nearer_right = right_ok & (~left_ok | ((t[rc] - steps) < (steps - t[lc])))
    a = np.where(both, lc, np.where(nearer_right, rc, lc))
    b = np.where(both, rc, a)
    ok = left_ok | right_ok
    prev = np.where(left_ok, lc, -1)
    return Brackets(a, b, w, ok, prev)


def lerp(values: np.ndarray, br: Brackets) -> np.ndarray:
    w = br.w.reshape((-1,) + (1,) * (values.ndim - 1))
    return values[br.a] * (1 - w) + values[br.b] * w


def lerp_angle(values: np.ndarray, br: Brackets) -> np.ndarray:
    a = values[br.a]
    return wrap(a + br.w * wrap(values[br.b] - a))


def finite(values: tuple) -> tuple:
    if not all(map(math.isfinite, values)):
        raise ValueError("a value is not finite")
    return values


class Frames(Protocol):
    """A stream's frames sorted by publish time, whatever holds them: a recording's messages
    (storage.export.recording.Messages) or a live session's buffer (storage.export.live)."""

    pub: np.ndarray

    def __len__(self) -> int: ...

    def take(self, keep: np.ndarray) -> Frames:
        """The frames `keep` names: a mask of them all, or their indices in ascending order."""

    def load(self, i: int) -> Any:
        """Frame i's data, as the wire's JSON object; ValueError if it is not one."""

    def decode(self, i: int, parse: Callable[[Any], Any]) -> Any:
        """`parse(load(i))`, which a holder of the frames may keep for the next window."""


def bracketing(
    pub: np.ndarray,
    ranges: tuple[np.ndarray, np.ndarray, np.ndarray],
    steps: np.ndarray,
    step_seg: np.ndarray,
    bad: frozenset[int] | set[int] = frozenset(),
) -> np.ndarray:
    """The frames that `brackets` can take for the steps, found by bisection on the publish
    times (sorted), ascending: for each step, the latest frame of its segment at or before it
    and the earliest after it, leaving out the frames `bad` names. A segment's frames are those
    published in [first, last] of it, where active time is the publish time less the
    segment's offset (`ranges`: `Timeline.wall_ranges`), so "at or before the step" is
    "published at or before the step's active time plus the offset". `brackets` over these
    frames alone gives what it gives over all the window's frames: what it takes for a step is
    the two frames around it in its own segment, nothing else."""
    first, last, offset = ranges
    ok = step_seg >= 0
    seg = step_seg[ok]
    if len(pub) == 0 or seg.size == 0:
        return np.zeros(0, np.int64)
    lo, hi = first[seg], last[seg]
    wall = steps[ok] + offset[seg]
    left = np.searchsorted(pub, np.minimum(hi, wall), side="right") - 1
    right = np.searchsorted(pub, np.maximum(lo, wall + 1), side="left")
    n = len(pub)
    if bad:  # a damaged frame is skipped: the next one out from the step stands in
        left, right = left.tolist(), right.tolist()
        for k in range(len(left)):
            while left[k] in bad:
                left[k] -= 1
            while right[k] in bad:
                right[k] += 1
        left, right = np.array(left, np.int64), np.array(right, np.int64)
    left_in = (left >= 0) & (pub[np.clip(left, 0, n - 1)] >= lo)
    right_in = (right < n) & (pub[np.clip(right, 0, n - 1)] <= hi)
    return np.unique(np.concatenate([left[left_in], right[right_in]]))


class Stream:
    """One stream's frames in a window, decoded lazily (only the samples a step needs).

    Of a window's frames, only those that bracket a step are mapped to active time and laid
    out (`bracketing`): at most two per step, however many frames the window holds."""

    def __init__(
        self,
        kind: str,
        messages: Frames,
        timeline: Timeline,
        lo: int,
        hi: int,
        parse: Callable[[Any], Any],
    ):
        self.kind = kind
        self.timeline = timeline
        self.all = messages
        # Paused time is not in a window; nor is anything after the prompt opened.
        self.ranges = timeline.wall_ranges(lo, hi)
        self.parse = parse
        self.t = np.zeros(0, np.int64)  # the bracketing frames' active times, once resolved
        self.seg = np.zeros(0, np.int64)
        self.messages = messages.take(np.zeros(0, np.int64))
        self.decoded: dict[int, Any] = {}  # by index into self.t
        self.damaged = 0

    def resolve(self, steps: np.ndarray, step_seg: np.ndarray, tol: int) -> Brackets:
        """Brackets over the samples that decode; a damaged sample is dropped and the steps
        around it are bracketed again."""
        timeline = self.timeline
        bad: set[int] = set()  # the window's frames that did not decode
        decoded: dict[int, Any] = {}  # by index into the window's frames
        while True:
            picked = bracketing(self.all.pub, self.ranges, steps, step_seg, bad)
            self.t, self.seg = timeline.to_active(self.all.pub[picked])
            self.messages = self.all.take(picked)
            self.decoded = {}
            br = brackets(self.t, self.seg, steps, step_seg, tol)
            failed = []
            for i in br.needed():
                j = int(picked[i])
                if j not in decoded:
                    try:
                        decoded[j] = self.messages.decode(i, self.parse)
                    except (ValueError, KeyError, TypeError, IndexError, AttributeError):
                        failed.append(j)
                        continue
                self.decoded[i] = decoded[j]
            if not failed:
                return br
            self.damaged += len(failed)
            bad.update(failed)

    def values(self, width: int) -> np.ndarray:
        """Decoded samples as rows (NaN where not decoded: no step uses them)."""
        out = np.full((len(self.t) if len(self.t) else 1, width), np.nan)
        for i, v in self.decoded.items():
            out[i] = v
        return out


class StateStream:
    """A sparse stream whose latest message holds until the next one (goal, occupancy)."""

    def __init__(self, messages: Frames, kind: str):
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
            value = self.messages.decode(i, parse)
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
