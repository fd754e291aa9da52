"""Load for the benchmarks: fixed VR-shaped frames (one 60 Hz step of what a VR world sends), and
many worlds sending them as fast as a server takes them, from client processes of their own.

Unlike `world`, nothing here moves: the values are constant, so a benchmark measures the path of a
frame through the server, not the simulation.
"""

from __future__ import annotations

import asyncio
import json
import multiprocessing
import time
from typing import Any

from websockets.asyncio.client import connect

from protocol.study import default_study_text

# (stream name, stream kind) of a VR world: robot, participant, pedestrians, gaze, face.
STREAMS = [
    ("robot_pose", "robot_pose"),
    ("participant_pose", "participant_pose"),
    ("pedestrians", "pedestrians"),
    ("gaze", "gaze"),
    ("face", "face"),
]
TICK_NS = 16_666_667  # one 60 Hz step of simulated time
TOKEN = "bench-token"  # the experimenter token of the servers the load benchmarks start


def fast_switching_study() -> str:
    """The default study with short behaviours and pauses and no task end, so that the load
    benchmarks see many pauses and answers in a few seconds."""
    text = default_study_text()
    for old, new in [
        ("duration_s = 40.0", "duration_s = 1.2"),
        ("duration_s = 20.0", "duration_s = 1.0"),
        ("before_s = 4.0", "before_s = 0.3"),
        ("after_s = 8.0", "after_s = 0.4"),
        ("max_duration_s = 240.0", "max_duration_s = 100000.0"),
        ('name = "sean-together-default"', 'name = "bench-fast-switching"'),
    ]:
        if old not in text:
            raise ValueError(f"the default study no longer has {old!r}")
        text = text.replace(old, new)
    return text


def tick_frames(seqs: dict[str, int], t: int) -> list[dict[str, Any]]:
    """One 60 Hz step of a VR session at time `t` (ns): 6 frames (gaze at 120 Hz); `seqs` holds
    each stream's next sequence number and is advanced."""
    frames: list[dict[str, Any]] = []

    def add(stream: str, data: dict[str, Any]) -> None:
        frames.append({"stream": stream, "seq": seqs[stream], "t": t, "data": data})
        seqs[stream] += 1

    add("robot_pose", {"x": 1.25, "y": 3.5, "yaw": 0.3})
    add("participant_pose", {"x": 0.5, "y": 3.0, "yaw": 0.2, "head_yaw": 0.4})
    add(
        "pedestrians",
        {"agents": [{"id": f"p{i}", "x": i * 1.5, "y": 2.0, "yaw": 0.1} for i in range(5)]},
    )
    add("gaze", {"yaw": 0.31, "pitch": -0.05, "valid": True})
    add("gaze", {"yaw": 0.32, "pitch": -0.04, "valid": True})
    add("face", {"values": [round(0.01 * i, 3) for i in range(73)]})
    return frames


async def join_as_world(ws, token: str, client: str) -> None:
    """Hello as a session's world, its welcome, and the announce of a VR world's STREAMS."""
    await ws.send(
        json.dumps(
            {"type": "hello", "version": 1, "role": "world", "token": token, "client": client}
        )
    )
    await ws.recv()
    await ws.send(
        json.dumps({"type": "announce", "streams": [{"name": n, "kind": k} for n, k in STREAMS]})
    )


async def one_client(
    ws_url: str, token: str | None, seconds: float, batch_ticks: int, stamp_now: bool = False
) -> int:
    """Frames as fast as the server takes them. Stamped 60 Hz apart (a VR session in fast
    forward: its capture times run ahead of the clock), or, with `stamp_now`, spread over the
    time since the last message (capture times follow the clock; a window of time then holds
    as many frames as the load sends in it)."""
    sent = 0
    async with connect(ws_url, max_size=None, ping_interval=None) as ws:
        if token:
            await join_as_world(ws, token, "ingest-bench")
        seqs = {name: 0 for name, _ in STREAMS}
        t = time.time_ns()
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            frames = []
            if stamp_now:
                now = max(time.time_ns(), t + batch_ticks)  # capture times strictly increase
                for i in range(1, batch_ticks + 1):
                    frames += tick_frames(seqs, t + (now - t) * i // batch_ticks)
                t = now
            else:
                for _ in range(batch_ticks):
                    frames += tick_frames(seqs, t)
                    t += TICK_NS
            await ws.send(json.dumps({"type": "frames", "frames": frames}))
            sent += len(frames)
            await asyncio.sleep(0)  # let the connection answer the server's keepalive pings
        if token:  # the pong comes after every frame before it was handled
            await ws.send(json.dumps({"type": "ping", "id": 1, "t0": 0}))
            async for raw in ws:
                if json.loads(raw)["type"] == "pong":
                    break
    return sent


def client_process(args) -> int:
    ws_url, tokens, seconds, batch_ticks, stamp_now = args

    async def run():
        return sum(
            await asyncio.gather(
                *(one_client(ws_url, token, seconds, batch_ticks, stamp_now) for token in tokens)
            )
        )

    return asyncio.run(run())


def drive(
    ws_url: str,
    tokens: list[str | None],
    seconds: float,
    processes: int = 2,
    batch_ticks: int = 10,
    stamp_now: bool = False,
) -> tuple[int, float]:
    """All clients, split over `processes` client processes; (frames sent, seconds taken).
    `stamp_now`: capture times follow the clock (`one_client`)."""
    groups = [tokens[i::processes] for i in range(processes)]
    started = time.monotonic()
    with multiprocessing.get_context("spawn").Pool(processes) as pool:
        args = [(ws_url, g, seconds, batch_ticks, stamp_now) for g in groups]
        sent = sum(pool.map(client_process, args))
    return sent, time.monotonic() - started
