"""Active time: the running stretches of a session, and the map between wall and active time."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Segment:
    """A stretch of running (unpaused) time: wall [wall0, wall0 + duration], active from active0."""

    wall0: int
    active0: int
    duration: int
    task_index: int


class Timeline:
    """Maps between wall time and session active time, from the engine's effects."""

    def __init__(self, segments: list[Segment], *, stops_lost: int = 0):
        self.segments = segments
        self.stops_lost = stops_lost  # starts while running: effects lost before them
        self._wall0 = np.array([s.wall0 for s in segments], dtype=np.int64)
        self._active0 = np.array([s.active0 for s in segments], dtype=np.int64)
        self._dur = np.array([s.duration for s in segments], dtype=np.int64)

    @classmethod
    def from_effects(cls, effects: list[dict]) -> Timeline:
        """Running from task_started or resume until pause, task_ended or session_ended. The
        duration is the engine's active time between the two, so a stretch the engine did not
        count (the time between a crash and the last logged event) is left out.

        A start while running means the stop before it is not in the recording: a part cut
        short by a crash, whose rebuilt session resumes in the next part. The running stretch
        ended at the active time the new start names (the engine's, from its event log), so
        the same active time is never mapped to two wall times. What else the lost tail held
        (a pause and resume more) is not known here: `stops_lost` counts such starts, and the
        export then takes the effects from the event log."""
        segments: list[Segment] = []
        start: tuple[int, int, int] | None = None
        task = -1
        lost = 0

        def close(start: tuple[int, int, int], due: int, active: int) -> None:
            wall0, active0, t = start
            duration = max(0, min(active - active0, due - wall0))
            segments.append(Segment(wall0, active0, duration, t))

        for effect in effects:
            kind = effect.get("kind")
            due, active = int(effect["due"]), int(effect["active"])
            if kind in ("task_started", "resume"):
                if start is not None and (due, active) != start[:2]:
                    close(start, due, active)
                    start = None
                    lost += 1
                if kind == "task_started":
                    task = int(effect.get("task_index", task + 1))
                if start is None:
                    start = (due, active, task)
            elif kind in ("pause", "task_ended", "session_ended"):
                if start is not None:
                    close(start, due, active)
                    start = None
        if start is not None:  # still running when the recording stops
            wall0, active0, t = start
            segments.append(Segment(wall0, active0, 2**62 - wall0, t))
        return cls(segments, stops_lost=lost)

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

    def wall_ranges(self, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per segment, the wall times [first, last] that `to_active` maps into it at an
        active time within [lo, hi] (first > last: none), and its offset (wall time minus
        active time, in it): a segment holds the wall times from its start up to the next
        segment's start (exclusive: a later segment that starts at the same time takes them
        all) and to its own end, and its active time grows with them."""
        if not self.segments:
            z = np.zeros(0, np.int64)
            return z, z, z
        offset = self._wall0 - self._active0
        nxt = np.append(self._wall0[1:] - 1, np.int64(2**62))
        first = np.maximum(self._wall0, lo + offset)
        last = np.minimum(np.minimum(nxt, self._wall0 + self._dur), hi + offset)
        return first, last, offset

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


@dataclass(frozen=True)
class Steps:
    """A window's steps: their active time, running segment (-1: none) and wall time (-1: none),
    and the range of active and wall time its samples may come from."""

    active: np.ndarray
    seg: np.ndarray
    wall: np.ndarray
    first: int  # active: the first step minus the tolerance
    end: int  # active: the last step, the moment the prompt opened
    lo_wall: int
    hi_wall: int

    @property
    def ok(self) -> np.ndarray:
        return self.seg >= 0


def window_steps(
    timeline: Timeline, end: int, end_wall: int, *, count: int, step_ns: int, tolerance_ns: int
) -> Steps:
    """The `count` steps `step_ns` apart that end at active time `end` (wall `end_wall`). A step
    at a pause boundary is in the segment that ends there, at the moment the pause began."""
    active = end - step_ns * np.arange(count - 1, -1, -1, dtype=np.int64)
    wall, seg = timeline.to_wall(np.where(active >= 0, active, 0))
    seg = np.where(active >= 0, seg, -1)
    wall = np.where(seg >= 0, wall, -1)
    first = int(active[0]) - tolerance_ns
    lo_wall, _ = timeline.to_wall(np.array([max(first, 0)]))
    lo = int(lo_wall[0]) if lo_wall[0] >= 0 else timeline.segments[0].wall0
    return Steps(active, seg, wall, first, end, lo, end_wall)
