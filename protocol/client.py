"""What every Python client of the server needs besides the messages: the client's clock (the
server's time scale, anchored at the first welcome), the websocket URL of a server address, and
a clock-sync burst with its report. The simulator (clients/simulator) and the ROS adapter
(clients/ros_adapter) both use them."""

from __future__ import annotations

import asyncio
import time
import urllib.parse
from collections.abc import Awaitable, Callable

from protocol.clocksync import Estimate, Probe
from protocol.messages import ClockReport, Ping, Pong

CLOCK_PROBES = 5  # pings per burst
PONG_TIMEOUT_S = 2.0  # a pong later than this is left out of the burst
PROBE_GAP_S = 0.02
MAX_DRIFT_PPM = 1000.0  # the most ClockReport accepts; more means a jump, not a drift


class AnchoredClock:
    """Client time: anchored at the first welcome's `server_time`, so that frame times start
    close to the server's, then monotonic at the server's time scale (demos and tests run it
    faster, like the server's clock)."""

    def __init__(self) -> None:
        self._base: int | None = None
        self._mono = 0
        self.scale = 1.0

    @property
    def anchored(self) -> bool:
        return self._base is not None

    def anchor(self, server_time: int, scale: float) -> None:
        if self._base is None:
            self._base, self._mono, self.scale = server_time, time.monotonic_ns(), scale
        elif scale != self.scale:  # the server came back with another scale: go on from now
            self._base, self._mono, self.scale = self.now(), time.monotonic_ns(), scale

    def now(self) -> int:
        if self._base is None:
            raise RuntimeError("the clock is anchored at the first welcome")
        return self._base + int((time.monotonic_ns() - self._mono) * self.scale)


def websocket_url(server: str) -> str:
    """ws://HOST:PORT/ws from http://HOST:PORT, ws://HOST:PORT or either with /ws (https and wss
    give wss). ValueError for anything else."""
    if "://" not in server:
        server = "http://" + server
    parts = urllib.parse.urlsplit(server)
    scheme = {"http": "ws", "https": "wss", "ws": "ws", "wss": "wss"}.get(parts.scheme)
    if scheme is None or not parts.netloc:
        raise ValueError(f"not a server URL: {server!r}")
    path = parts.path.rstrip("/")
    if not path.endswith("/ws"):
        path += "/ws"
    return urllib.parse.urlunsplit((scheme, parts.netloc, path, "", ""))


async def ping_burst(
    send: Callable[[Ping], Awaitable[bool]],
    now: Callable[[], int],
    pongs: dict[int, asyncio.Future[tuple[Pong, int]]],
    next_id: Callable[[], int],
) -> list[Probe] | None:
    """CLOCK_PROBES pings, one at a time, each stamped with the client's `now()`: the probes of
    the pongs that came (the client's reader resolves `pongs[id]` with the pong and its receive
    time). None when a send fails: the connection is gone."""
    loop = asyncio.get_running_loop()
    probes = []
    for _ in range(CLOCK_PROBES):
        ping_id = next_id()
        fut = loop.create_future()
        pongs[ping_id] = fut
        if not await send(Ping(id=ping_id, t0=now())):
            return None
        try:
            pong, t3 = await asyncio.wait_for(fut, PONG_TIMEOUT_S)
        except TimeoutError:
            pongs.pop(ping_id, None)
            continue
        probes.append(Probe(t0=pong.t0, t1=pong.t1, t2=pong.t2, t3=t3))
        await asyncio.sleep(PROBE_GAP_S)
    return probes


def clock_report(estimate: Estimate) -> ClockReport:
    """The report of an estimate, within what the server accepts."""
    return ClockReport(
        offset=estimate.offset,
        rtt=max(0, estimate.rtt),
        at=estimate.at,
        drift_ppm=min(MAX_DRIFT_PPM, max(-MAX_DRIFT_PPM, estimate.drift_ppm)),
    )
