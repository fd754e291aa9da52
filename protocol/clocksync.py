"""Clock offset estimation against the server, as Lab Streaming Layer does it. Pure: no clock reads.

A client sends short bursts of `ping`s; each `pong` gives four times: t0 (client send), t1 (server
receive), t2 (server send), t3 (client receive). Per burst the probe with the smallest round-trip
time wins (delay spikes, as from Wi-Fi power saving, only ever lengthen the round trip, so they
lose), and its offset is ((t1 - t0) + (t2 - t3)) / 2 with server = client + offset. A least-squares
line through the recent bursts' offsets against client time tracks drift.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True)
class Probe:
    t0: int
    t1: int
    t2: int
    t3: int

    @property
    def rtt(self) -> int:
        return (self.t3 - self.t0) - (self.t2 - self.t1)

    @property
    def offset(self) -> float:
        return ((self.t1 - self.t0) + (self.t2 - self.t3)) / 2

    @property
    def midpoint(self) -> float:
        return (self.t0 + self.t3) / 2


@dataclass(frozen=True)
class Estimate:
    """server_time = client_time + offset + drift * (client_time - at)."""

    offset: int  # ns, valid at client time `at`
    at: int  # client clock (ns)
    rtt: int  # the best round trip of the last burst (ns)
    drift_ppm: float

    def to_server(self, client_time: int) -> int:
        return client_time + self.offset + round(self.drift_ppm * 1e-6 * (client_time - self.at))


class ClockEstimator:
    def __init__(self, *, bursts_kept: int = 12, min_span_ns: int = 2_000_000_000):
        self._bursts: deque[Probe] = deque(maxlen=bursts_kept)
        self._min_span = min_span_ns  # fit drift only over at least this much client time

    def add_burst(self, probes: list[Probe]) -> Estimate | None:
        """Take one burst's probes; return the new estimate (None if the burst was empty)."""
        valid = [p for p in probes if p.rtt >= 0]
        if not valid:
            return self.estimate()
        self._bursts.append(min(valid, key=lambda p: p.rtt))
        return self.estimate()

    def estimate(self) -> Estimate | None:
        if not self._bursts:
            return None
        latest = self._bursts[-1]
        xs = [b.midpoint for b in self._bursts]
        ys = [b.offset for b in self._bursts]
        drift = 0.0
        if len(xs) >= 3 and xs[-1] - xs[0] >= self._min_span:
            mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
            var = sum((x - mx) ** 2 for x in xs)
            drift = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / var if var else 0.0
            offset = my + drift * (latest.midpoint - mx)  # the fitted line, at the latest burst
        else:
            offset = latest.offset
        return Estimate(
            offset=round(offset), at=round(latest.midpoint), rtt=latest.rtt, drift_ppm=drift * 1e6
        )
