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
from collections.abc import Callable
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

    def call_at(self, deadline: int, callback: Callable[[], object]) -> Timer:
        """Call `callback` on the running event loop once `now() >= deadline` (at the loop's
        next turn if it is already). No task, no future: a due deadline runs in the loop turn
        where the timer fires, which is what keeps a due pause from waiting behind other work."""
        ...


class Timer(Protocol):
    def cancel(self) -> None:
        """The callback will not be called (a no-op once it has been)."""
        ...


class _LoopTimer:
    """ServerClock.call_at: the loop's timer, set again when it fires early (its resolution)."""

    __slots__ = ("_clock", "_deadline", "_callback", "_loop", "_handle")

    def __init__(self, clock: ServerClock, deadline: int, callback: Callable[[], object]):
        self._clock, self._deadline, self._callback = clock, deadline, callback
        self._loop = asyncio.get_running_loop()
        self._handle: asyncio.Handle | None = None
        self._set()

    def _set(self) -> None:
        left = self._deadline - self._clock.now()
        if left <= 0:
            self._handle = self._loop.call_soon(self._callback)
        else:
            self._handle = self._loop.call_later(self._clock.real_seconds(left), self._fire)

    def _fire(self) -> None:
        if self._deadline - self._clock.now() > 0:
            self._set()
        else:
            self._handle = None
            self._callback()

    def cancel(self) -> None:
        if self._handle is not None:
            self._handle.cancel()
            self._handle = None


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

    def call_at(self, deadline: int, callback: Callable[[], object]) -> Timer:
        return _LoopTimer(self, deadline, callback)


class ManualClock:
    """Time moves only when a test says so: `advance(ns)` or `jump_to(t)`.

    Sleepers whose deadline is reached wake on their own event loop, so a test thread may drive
    the clock of an app that runs in another thread (FastAPI's TestClient). Time never goes back.
    """

    time_scale = 1.0

    def __init__(self, start: int = 1_800_000_000_000_000_000):
        self._now = start
        self._lock = threading.Lock()
        # (deadline, order, loop, what to wake: a sleeper's future or a call_at's timer)
        self._sleepers: list[
            tuple[int, int, asyncio.AbstractEventLoop, asyncio.Future | _ManualTimer]
        ] = []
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
        for _, _, loop, waiter in due:
            loop.call_soon_threadsafe(_wake, waiter)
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
            self._forget(future)
            raise

    def call_at(self, deadline: int, callback: Callable[[], object]) -> Timer:
        loop = asyncio.get_running_loop()
        timer = _ManualTimer(self, callback)
        with self._lock:
            if deadline > self._now:
                heapq.heappush(self._sleepers, (deadline, next(self._order), loop, timer))
                return timer
        loop.call_soon(_wake, timer)
        return timer

    def _forget(self, waiter: object) -> None:
        with self._lock:
            self._sleepers = [s for s in self._sleepers if s[3] is not waiter]
            heapq.heapify(self._sleepers)

    @property
    def next_wakeup(self) -> int | None:
        """The earliest deadline anyone sleeps until, or None: lets a test jump straight to it."""
        with self._lock:
            return self._sleepers[0][0] if self._sleepers else None


class _ManualTimer:
    __slots__ = ("_clock", "_callback", "cancelled", "fired")

    def __init__(self, clock: ManualClock, callback: Callable[[], object]):
        self._clock, self._callback = clock, callback
        self.cancelled = self.fired = False

    def fire(self) -> None:
        if not (self.cancelled or self.fired):
            self.fired = True
            self._callback()

    def cancel(self) -> None:
        if not (self.cancelled or self.fired):
            self.cancelled = True
            self._clock._forget(self)  # noqa: SLF001 - its own clock


def _wake(waiter: asyncio.Future | _ManualTimer) -> None:
    if isinstance(waiter, _ManualTimer):
        waiter.fire()
    elif not waiter.done():
        waiter.set_result(None)
