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

    def take(self, keep: np.ndarray) -> Frames: ...

    def load(self, i: int) -> Any:
        """Frame i's data, as the wire's JSON object; ValueError if it is not one."""

    def decode(self, i: int, parse: Callable[[Any], Any]) -> Any:
        """`parse(load(i))`, which a holder of the frames may keep for the next window."""


class Stream:
    """One stream's frames in a window, decoded lazily (only the samples a step needs)."""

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
        active, seg = timeline.to_active(messages.pub)
        # Paused time is not in a window; nor is anything after the prompt opened.
        keep = (seg >= 0) & (active >= lo) & (active <= hi)
        self.t = active[keep]
        self.seg = seg[keep]
        self.messages = messages.take(keep)
        self.parse = parse
        self.decoded: dict[int, Any] = {}
        self.damaged = 0

    def resolve(self, steps: np.ndarray, step_seg: np.ndarray, tol: int) -> Brackets:
        """Brackets over the samples that decode; a damaged sample is dropped and the steps
        around it are bracketed again."""
        while True:
            br = brackets(self.t, self.seg, steps, step_seg, tol)
            bad = []
            for i in br.needed():
                if i in self.decoded:
                    continue
                try:
                    self.decoded[i] = self.messages.decode(i, self.parse)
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
