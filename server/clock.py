"""The server's reference clock: Unix-epoch nanoseconds, advancing monotonically.

Anchored once to the wall clock and then driven by the monotonic clock, so an NTP step during a
session cannot make time jump. With a time scale K (demos and tests) it runs K times faster.
"""

from __future__ import annotations

import time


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
