"""Clock synchronisation accuracy: a client whose clock is off by +3.217 s and drifts 50 ppm,
with asymmetric delay spikes (50-300 ms on 10 % of messages, as Wi-Fi power saving does).

The client estimates its offset with protocol.clocksync (bursts of pings, min-RTT probe, drift
fit) and streams frames stamped with its own clock; the server maps them to its clock. Truth is
this host's clock, which the server's clock (time scale 1) follows to microseconds. Printed: the
error of the mapped timestamps in the recording, median / p99 / max. Goal: p99 < 1 ms.

Run: .venv/bin/python bench/clock_sync.py [--seconds 20]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path

from mcap.reader import make_reader
from websockets.asyncio.client import connect

from protocol.clocksync import ClockEstimator, Probe
from server.process import ServerProcess

OFFSET_NS = 3_217_000_000
DRIFT = 50e-6


class SkewedClock:
    """A client clock: offset and drifting against this host's clock."""

    def __init__(self, offset_ns: int = OFFSET_NS, drift: float = DRIFT):
        self._origin = time.time_ns()
        self.offset, self.drift = offset_ns, drift

    def now(self) -> int:
        true = time.time_ns()
        return true + self.offset + round((true - self._origin) * self.drift)


async def run_skewed_client(
    ws_url: str,
    token: str,
    *,
    seconds: float,
    burst_every_s: float = 1.0,
    probes: int = 8,
    spike_rate: float = 0.1,
    seed: int = 0,
) -> dict[int, int]:
    """Stream frames for `seconds`; return {seq: true capture time} of the frames sent after the
    first clock estimate."""
    rng = random.Random(seed)
    clock = SkewedClock()
    estimator = ClockEstimator()
    truth: dict[int, int] = {}
    synced = asyncio.Event()

    def spike() -> float:
        return rng.uniform(0.05, 0.3) if rng.random() < spike_rate else 0.0

    async with connect(ws_url) as ws:
        await ws.send(
            json.dumps(
                {
                    "type": "hello",
                    "version": 1,
                    "role": "world",
                    "token": token,
                    "client": "skewed-clock-bench",
                }
            )
        )
        assert json.loads(await ws.recv())["type"] == "welcome"
        await ws.send(
            json.dumps(
                {
                    "type": "announce",
                    "streams": [{"name": "robot_pose", "kind": "robot_pose", "rate_hz": 50}],
                }
            )
        )
        pongs: asyncio.Queue = asyncio.Queue()

        async def reader():
            async for raw in ws:
                message = json.loads(raw)
                if message["type"] == "pong":
                    await asyncio.sleep(spike())  # a late downlink: t3 is read late
                    await pongs.put((message, clock.now()))

        async def syncer():
            ping_id = 0
            while True:
                burst = []
                for _ in range(probes):
                    ping_id += 1
                    t0 = clock.now()
                    await asyncio.sleep(spike())  # a late uplink: sent after t0
                    await ws.send(json.dumps({"type": "ping", "id": ping_id, "t0": t0}))
                    pong, t3 = await pongs.get()
                    burst.append(Probe(pong["t0"], pong["t1"], pong["t2"], t3))
                estimate = estimator.add_burst(burst)
                await ws.send(
                    json.dumps(
                        {
                            "type": "clock",
                            "offset": estimate.offset,
                            "rtt": estimate.rtt,
                            "drift_ppm": estimate.drift_ppm,
                            "at": estimate.at,
                        }
                    )
                )
                synced.set()
                await asyncio.sleep(burst_every_s)

        async def streamer():
            seq = 0
            await synced.wait()
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                t = clock.now()
                truth[seq] = time.time_ns()
                await asyncio.sleep(spike())
                await ws.send(
                    json.dumps(
                        {
                            "type": "frames",
                            "frames": [
                                {
                                    "stream": "robot_pose",
                                    "seq": seq,
                                    "t": t,
                                    "data": {"x": 0.0, "y": 0.0, "yaw": 0.0},
                                }
                            ],
                        }
                    )
                )
                seq += 1
                await asyncio.sleep(0.02)

        tasks = [asyncio.create_task(reader()), asyncio.create_task(syncer())]
        try:
            await streamer()
        finally:
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
    return truth


def mapping_errors(recording: Path, truth: dict[int, int]) -> list[float]:
    """|mapped - true| capture time (ms) for every frame in the recording."""
    errors = []
    with open(recording, "rb") as handle:
        for _, _, message in make_reader(handle).iter_messages(topics=["/world/robot_pose"]):
            errors.append(abs(message.publish_time - truth[message.sequence]) / 1e6)
    return errors


def measure(seconds: float, seed: int = 0) -> list[float]:
    with tempfile.TemporaryDirectory() as tmp:
        server = ServerProcess(Path(tmp), time_scale=1.0, token="bench").start()
        try:
            session = server.api("POST", "/api/sessions", {"mode": "vr"})
            creds = server.api("GET", f"/api/sessions/{session['id']}/credentials")
            truth = asyncio.run(
                run_skewed_client(server.ws_url, creds["world_token"], seconds=seconds, seed=seed)
            )
            final = server.api("POST", f"/api/sessions/{session['id']}/end")
            return mapping_errors(Path(final["recording"]), truth)
        finally:
            server.stop()


def p99(values: list[float]) -> float:
    ordered = sorted(values)
    return ordered[int(0.99 * (len(ordered) - 1))]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0)
    args = parser.parse_args()
    errors = measure(args.seconds)
    print(
        f"client clock +{OFFSET_NS / 1e9:.3f} s, {DRIFT * 1e6:.0f} ppm drift, 10 % of messages "
        f"delayed 50-300 ms; {len(errors)} frames over {args.seconds:.0f} s"
    )
    print(
        f"mapped timestamp error: median {statistics.median(errors):.3f} ms, "
        f"p99 {p99(errors):.3f} ms, max {max(errors):.3f} ms "
        f"(goal p99 < 1 ms: {'met' if p99(errors) < 1 else 'NOT met'})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
