"""What every Python client of the server needs besides the messages: the client's clock (the
server's time scale, anchored at the first welcome) and the websocket URL of a server address.
The simulator (clients/simulator) and the ROS adapter (clients/ros_adapter) both use them."""

from __future__ import annotations

import time
import urllib.parse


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
