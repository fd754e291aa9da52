"""Clocks: the server's reference clock, and a manual one for tests (trio's `MockClock` is the
model). The session shell takes the clock it is given and reads time only through it.

Both speak Unix-epoch nanoseconds and never go backwards. The server clock is anchored once to the
wall clock and then driven by the monotonic clock, so an NTP step during a session cannot make time
jump; with a time scale K (demos and tests) it runs K times faster.
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import threading
import time
from typing import Protocol


class Clock(Protocol):
    """What the session shell needs of a clock."""

    time_scale: float

    def now(self) -> int:
        """The clock's time (ns)."""
        ...

    async def sleep_until(self, deadline: int) -> None:
        """Return once `now() >= deadline` (at once if it is already)."""
        ...


class ServerClock:
    def __init__(self, time_scale: float = 1.0, *, not_before: int = 0):
        """`not_before`: the latest time already on record. A server restarted after running a
        fast (scaled) clock must not go back in time, so it starts just after that."""
        self.time_scale = time_scale
        self._wall0 = max(time.time_ns(), not_before + 1)
        self._mono0 = time.monotonic_ns()

    def now(self) -> int:
        elapsed = time.monotonic_ns() - self._mono0
        if self.time_scale == 1.0:
            return self._wall0 + elapsed
        return self._wall0 + int(elapsed * self.time_scale)

    def real_seconds(self, clock_ns: int) -> float:
        """How many real seconds `clock_ns` of this clock's time take."""
        return clock_ns / 1e9 / self.time_scale

    async def sleep_until(self, deadline: int) -> None:
        # The loop's timer can fire a little early (its resolution); sleep again for the rest.
        while (left := deadline - self.now()) > 0:
            await asyncio.sleep(self.real_seconds(left))


class ManualClock:
    """Time moves only when a test says so: `advance(ns)` or `jump_to(t)`.

    Sleepers whose deadline is reached wake on their own event loop, so a test thread may drive
    the clock of an app that runs in another thread (FastAPI's TestClient). Time never goes back.
    """

    time_scale = 1.0

    def __init__(self, start: int = 1_800_000_000_000_000_000):
        self._now = start
        self._lock = threading.Lock()
        self._sleepers: list[tuple[int, int, asyncio.AbstractEventLoop, asyncio.Future]] = []
        self._order = itertools.count()

    def now(self) -> int:
        return self._now

    def advance(self, ns: int) -> int:
        if ns < 0:
            raise ValueError(f"a clock does not go back ({ns} ns)")
        return self.jump_to(self._now + ns)

    def jump_to(self, t: int) -> int:
        with self._lock:
            if t < self._now:
                raise ValueError(f"a clock does not go back (from {self._now} to {t})")
            self._now = t
            due = []
            while self._sleepers and self._sleepers[0][0] <= t:
                due.append(heapq.heappop(self._sleepers))
        for _, _, loop, future in due:
            loop.call_soon_threadsafe(_wake, future)
        return t

    async def sleep_until(self, deadline: int) -> None:
        loop = asyncio.get_running_loop()
        future = loop.create_future()
        with self._lock:
            if deadline <= self._now:
                return
            heapq.heappush(self._sleepers, (deadline, next(self._order), loop, future))
        try:
            await future
        except asyncio.CancelledError:  # leave the heap (rare; the heap stays small)
            with self._lock:
                self._sleepers = [s for s in self._sleepers if s[3] is not future]
                heapq.heapify(self._sleepers)
            raise

    @property
    def next_wakeup(self) -> int | None:
        """The earliest deadline anyone sleeps until, or None: lets a test jump straight to it."""
        with self._lock:
            return self._sleepers[0][0] if self._sleepers else None


def _wake(future: asyncio.Future) -> None:
    if not future.done():
        future.set_result(None)
