"""A watch on the event loop: every pause, prompt and acknowledgement waits for it, so a loop that
does not turn is a study whose timing is off. Nothing in the server should hold it for more than
a millisecond (docs/timing.md); when something does, the experimenter's log says for how long and
where, and `GET /api/health` counts it.

The loop beats (a callback every `period_s`); a thread looks at the last beat. A loop that has not
beaten for `threshold_s` is blocked: the thread logs the loop thread's stack at that moment (what
is holding it), and once the loop beats again, how long it was held. A watcher that itself wakes
late was held up too: the whole process was not scheduled, or native code kept the GIL; that is
said instead, since the loop's stack then shows only where it resumed.
"""

from __future__ import annotations

import asyncio
import logging
import sys
import threading
import time
import traceback
from dataclasses import dataclass

log = logging.getLogger("sean_together.loop")

THRESHOLD_S = 0.1  # a pause 100 ms late is visible in the data (a 5 Hz window step is 200 ms)
PERIOD_S = 0.02


@dataclass(frozen=True)
class LoopStats:
    stalls: int  # times the loop was held for THRESHOLD_S or more
    longest_ms: float  # the longest of them that has ended


class LoopWatch:
    def __init__(
        self,
        loop: asyncio.AbstractEventLoop,
        *,
        threshold_s: float = THRESHOLD_S,
        period_s: float = PERIOD_S,
    ):
        self._loop = loop
        self._threshold = threshold_s
        self._period = period_s
        self._beat = time.monotonic()
        self._loop_thread: int | None = None
        self._timer: asyncio.TimerHandle | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="loop-watch", daemon=True)
        self._lock = threading.Lock()
        self._stalls = 0
        self._longest = 0.0

    def start(self) -> None:
        """From the loop's own thread."""
        self._loop_thread = threading.get_ident()
        self._beat = time.monotonic()
        self._timer = self._loop.call_later(self._period, self._on_beat)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._timer is not None:
            self._timer.cancel()
        if self._thread.is_alive():
            self._thread.join()

    def stats(self) -> LoopStats:
        with self._lock:
            return LoopStats(self._stalls, round(self._longest * 1e3, 1))

    def _on_beat(self) -> None:
        self._beat = time.monotonic()
        if not self._stop.is_set():
            self._timer = self._loop.call_later(self._period, self._on_beat)

    def _watch(self) -> None:
        blocked_since: float | None = None  # the last beat before the stall under way
        held_up = False  # the watcher itself woke late during it
        woke = time.monotonic()
        while not self._stop.wait(self._period):
            now = time.monotonic()
            late = now - woke - self._period
            woke = now
            beat = self._beat
            if blocked_since is not None and beat > blocked_since:  # the loop turns again
                self._ended(max(0.0, beat - blocked_since - self._period), held_up)
                blocked_since, held_up = None, False
            lag = now - beat
            if lag < self._threshold + self._period:  # a beat is at most one period old
                continue
            if blocked_since is None:
                blocked_since = beat
                held_up = late >= self._threshold
                self._began(lag, held_up)
            elif late >= self._threshold:
                held_up = True

    def _began(self, lag: float, held_up: bool) -> None:
        with self._lock:
            self._stalls += 1
        if held_up:
            log.warning(
                "the server process was held up for %.0f ms (not scheduled by the system, or "
                "native code kept the GIL): every due pause waited",
                lag * 1e3,
            )
            return
        frame = sys._current_frames().get(self._loop_thread or -1)  # noqa: SLF001
        where = "".join(traceback.format_stack(frame)[-8:]) if frame is not None else "?"
        log.warning(
            "the event loop has been blocked for %.0f ms (every due pause waits), in:\n%s",
            lag * 1e3,
            where.rstrip(),
        )

    def _ended(self, length: float, held_up: bool) -> None:
        with self._lock:
            self._longest = max(self._longest, length)
        log.warning(
            "the event loop turns again after %.0f ms%s",
            length * 1e3,
            " (the process was held up)" if held_up else "",
        )
