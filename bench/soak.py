"""Soak: many concurrent sessions at realistic rates for minutes, on a real server on loopback.

Each session has a world client streaming as the Unity bridge does (robot and participant pose
and the pedestrians at 60 Hz, gaze at 120 Hz, the 73 facial features at 60 Hz, batched once per
60 Hz tick), two experimenter consoles, and, in real-mode sessions (every other one), a phone.
The default study runs at real speed (time scale 1): pauses of 4 s before and 8 s after every
switch, prompts answered by the world (VR) or the phone (real) 0.5-2 s after they appear.

Prints, at the end:
  frames sent vs recorded   per session, from each recording's MCAP summary (target: 0 lost)
  prompt latency            answering client receives the prompt - the engine opened it
  pause timing error        world receives pause / resume - when it was due (server clock)
  server RSS and open fds   after the warm-up, then every 30 s, and at the end
  error replies             any `error` any client received (target: 0)

Receive times are mapped to the server's clock with a ping burst (protocol.clocksync). Not part
of `make test`: `make soak` runs it for 10 minutes; a busy machine can run it shorter.

Run: .venv/bin/python bench/soak.py [--minutes 10] [--sessions 20]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import statistics
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from protocol.clocksync import ClockEstimator, Estimate, Probe
from protocol.features import FACIAL_FEATURES
from server.process import ServerProcess

TOKEN = "soak-token"
TICK_HZ = 60
STREAMS = [
    ("robot_pose", "robot_pose", 60),
    ("participant_pose", "participant_pose", 60),
    ("pedestrians", "pedestrians", 60),
    ("gaze", "gaze", 120),
    ("face", "face", 60),
]


class Figures:
    def __init__(self):
        self.latency: list[float] = []  # ms
        self.pause_error: list[float] = []  # ms
        self.errors: Counter[str] = Counter()
        self.answers = 0
        self.console_messages = 0
        self.closed: Counter[str] = Counter()  # "role code reason" of every closed connection
        self.closed_at: list[float] = []  # monotonic


async def server_clock(ws) -> Estimate:
    probes = []
    for i in range(16):
        t0 = time.time_ns()
        await ws.send(json.dumps({"type": "ping", "id": i, "t0": t0}))
        while True:
            message = json.loads(await ws.recv())
            if message["type"] == "pong":
                break
        probes.append(Probe(t0, message["t1"], message["t2"], time.time_ns()))
    return ClockEstimator().add_burst(probes)


async def hello(url: str, role: str, token: str):
    ws = await connect(url, max_size=16 * 1024 * 1024)
    await ws.send(
        json.dumps(
            {"type": "hello", "version": 1, "role": role, "token": token, "client": "bench-soak"}
        )
    )
    welcome = json.loads(await ws.recv())
    assert welcome["type"] == "welcome", welcome
    return ws


class Session:
    def __init__(self, server: ServerProcess, index: int, figures: Figures):
        self.server, self.figures = server, figures
        self.mode = "real" if index % 2 else "vr"
        self.rng = random.Random(index)
        self.sent: Counter[str] = Counter()
        self.stop = asyncio.Event()
        self.drained: asyncio.Future | None = None

    async def open(self) -> None:
        server = self.server
        session = server.api(
            "POST", "/api/sessions", {"mode": self.mode, "participant_code": f"S{id(self) % 997}"}
        )
        self.id = session["id"]
        creds = server.api("GET", f"/api/sessions/{self.id}/credentials")
        self.world = await hello(server.ws_url, "world", creds["world_token"])
        self.clock = await server_clock(self.world)
        await self.world.send(
            json.dumps(
                {
                    "type": "clock",
                    "offset": self.clock.offset,
                    "rtt": max(0, self.clock.rtt),
                    "drift_ppm": 0.0,
                    "at": self.clock.at,
                }
            )
        )
        await self.world.send(
            json.dumps(
                {
                    "type": "announce",
                    "streams": [
                        {"name": name, "kind": kind, "rate_hz": rate}
                        for name, kind, rate in STREAMS
                    ],
                }
            )
        )
        self.phone = None
        if self.mode == "real":
            self.phone = await hello(server.ws_url, "phone", creds["phone_token"])
        self.consoles = [
            await hello(f"{server.ws_url}?session={self.id}", "console", TOKEN) for _ in range(2)
        ]

    def tasks(self) -> list[asyncio.Task]:
        tasks = [asyncio.create_task(self._stream()), asyncio.create_task(self._world())]
        if self.phone is not None:
            tasks += [asyncio.create_task(self._phone()), asyncio.create_task(self._heartbeat())]
        tasks += [asyncio.create_task(self._console(ws)) for ws in self.consoles]
        return tasks

    def _received(self) -> int:
        return self.clock.to_server(time.time_ns())

    async def _stream(self) -> None:
        """Frames at 60 Hz ticks: every pose stream and face once, gaze twice, one message."""
        period = 1 / TICK_HZ
        seq = Counter()
        face = [round(self.rng.random(), 4) for _ in FACIAL_FEATURES]
        start = time.monotonic()
        tick = 0
        while not self.stop.is_set():
            t = time.time_ns()
            a = tick / TICK_HZ
            pose = {"x": round(a % 30, 4), "y": 1.5, "yaw": round(a % 6, 4)}
            frames = [
                {"stream": "robot_pose", "data": pose},
                {"stream": "participant_pose", "data": {**pose, "head_yaw": 0.1}},
                {
                    "stream": "pedestrians",
                    "data": {
                        "agents": [
                            {"id": f"p{i}", "x": float(i), "y": 2.0, "yaw": 0.0} for i in range(4)
                        ]
                    },
                },
                {"stream": "face", "data": {"values": face, "eye_valid": True, "lip_valid": True}},
                {"stream": "gaze", "data": {"yaw": 0.2, "pitch": 0.0, "valid": True}},
                {"stream": "gaze", "data": {"yaw": 0.21, "pitch": 0.0, "valid": True}},
            ]
            for frame in frames:
                frame["seq"], frame["t"] = seq[frame["stream"]], t
                seq[frame["stream"]] += 1
            frames[-2]["t"] = t - 8_333_333  # the two gaze samples of this tick, 120 Hz apart
            try:
                await self.world.send(json.dumps({"type": "frames", "frames": frames}))
            except ConnectionClosed:
                return  # counted by the world's reader
            for frame in frames:
                self.sent[frame["stream"]] += 1
            tick += 1
            delay = start + tick * period - time.monotonic()
            await asyncio.sleep(max(0.0, delay))

    async def _heartbeat(self) -> None:
        """The phone page pings every 2 s (clock probes, and the server's silence timeout)."""
        n = 0
        while not self.stop.is_set():
            await asyncio.sleep(2.0)
            n += 1
            try:
                await self.phone.send(json.dumps({"type": "ping", "id": n, "t0": time.time_ns()}))
            except ConnectionClosed:
                return

    async def _answer_later(self, ws, prompt: dict) -> None:
        await asyncio.sleep(self.rng.uniform(0.5, 2.0))
        try:
            await ws.send(
                json.dumps(
                    {
                        "type": "answer",
                        "prompt_id": prompt["id"],
                        "tapped_at": time.time_ns(),
                        "ratings": {q["id"]: self.rng.randint(1, 5) for q in prompt["questions"]},
                    }
                )
            )
        except ConnectionClosed:
            pass

    def _common(self, message: dict) -> None:
        if message["type"] == "error":
            self.figures.errors[message["code"]] += 1
            print(f"  error in {self.id}: {message}", file=sys.stderr)
        elif message["type"] == "answer_ack":
            self.figures.answers += 1

    def _closed(self, role: str, ws) -> None:
        if not self.stop.is_set():
            reason = ws.close_reason or ""
            self.figures.closed[f"{role} {ws.close_code} {reason}".strip()] += 1
            self.figures.closed_at.append(time.monotonic())

    async def _world(self) -> None:
        try:
            await self._world_messages()
        except ConnectionClosed:
            pass
        finally:
            self._closed("world", self.world)
            if self.drained is not None and not self.drained.done():
                self.drained.set_result(False)

    async def _world_messages(self) -> None:
        async for raw in self.world:
            received = self._received()
            message = json.loads(raw)
            self._common(message)
            if message["type"] == "pong" and message["id"] == -1:
                self.drained.set_result(True)
            if message["type"] in ("pause", "resume") and message.get("due"):
                self.figures.pause_error.append((received - message["due"]) / 1e6)
            if message["type"] == "pause" and message.get("prompt"):
                prompt = message["prompt"]
                self.figures.latency.append((received - prompt["opened_at"]) / 1e6)
                asyncio.create_task(self._answer_later(self.world, prompt))

    async def _phone(self) -> None:
        try:
            await self._phone_messages()
        except ConnectionClosed:
            pass
        finally:
            self._closed("phone", self.phone)

    async def _phone_messages(self) -> None:
        async for raw in self.phone:
            received = self._received()
            message = json.loads(raw)
            self._common(message)
            if message["type"] == "prompt":
                prompt = message["prompt"]
                self.figures.latency.append((received - prompt["opened_at"]) / 1e6)
                asyncio.create_task(self._answer_later(self.phone, prompt))

    async def _console(self, ws) -> None:
        try:
            async for raw in ws:
                self.figures.console_messages += 1
                self._common(json.loads(raw))
        except ConnectionClosed:
            pass
        finally:
            self._closed("console", ws)

    async def drain(self) -> float | None:
        """Seconds until the server has read everything this world sent (a ping's pong: the
        server handles a connection's messages in order); None if the world is gone."""
        self.drained = asyncio.get_running_loop().create_future()
        started = time.monotonic()
        try:
            await self.world.send(json.dumps({"type": "ping", "id": -1, "t0": time.time_ns()}))
        except ConnectionClosed:
            return None
        return time.monotonic() - started if await self.drained else None

    async def close(self) -> None:
        for ws in (self.world, self.phone, *self.consoles):
            if ws is not None:
                await ws.close()


def proc_figures(pid: int) -> tuple[float, int]:
    """(RSS in MiB, open file descriptors) of a process, from /proc."""
    with open(f"/proc/{pid}/status") as status:
        rss = next(int(line.split()[1]) for line in status if line.startswith("VmRSS:"))
    return rss / 1024, len(os.listdir(f"/proc/{pid}/fd"))


def recorded_counts(path: Path) -> Counter[str]:
    from mcap.reader import make_reader

    with open(path, "rb") as handle:
        summary = make_reader(handle).get_summary()
    topics = {cid: ch.topic for cid, ch in summary.channels.items()}
    return Counter(
        {
            topics[cid].removeprefix("/world/"): n
            for cid, n in summary.statistics.channel_message_counts.items()
            if topics[cid].startswith("/world/")
        }
    )


def pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return (
        ordered[min(len(ordered) - 1, int(round(q * (len(ordered) - 1))))]
        if ordered
        else float("nan")
    )


async def soak(server: ServerProcess, sessions: int, minutes: float) -> int:
    figures = Figures()
    pid = server.proc.pid
    base = proc_figures(pid)
    runs = [Session(server, i, figures) for i in range(sessions)]
    for run in runs:
        await run.open()
    tasks = [task for run in runs for task in run.tasks()]
    for run in runs:
        await asyncio.to_thread(server.api, "POST", f"/api/sessions/{run.id}/start")
    started = time.monotonic()
    duration = minutes * 60
    warm_after = min(60.0, duration / 5)
    await asyncio.sleep(warm_after)
    warm = proc_figures(pid)
    print(
        f"server before load: RSS {base[0]:.1f} MiB, {base[1]} fds; "
        f"warm ({warm_after:.0f} s): RSS {warm[0]:.1f} MiB, {warm[1]} fds",
        flush=True,
    )
    while time.monotonic() - started < duration:
        await asyncio.sleep(min(30.0, max(0.0, duration - (time.monotonic() - started))))
        rss, fds = proc_figures(pid)
        streams = await asyncio.to_thread(server.api, "GET", f"/api/sessions/{runs[0].id}/streams")
        lag = (
            max((s["latency_ms_p99"] or 0) for s in streams["streams"])
            if streams["streams"]
            else float("nan")
        )
        print(
            f"  {time.monotonic() - started:6.0f} s: RSS {rss:.1f} MiB, {fds} fds, "
            f"receive - capture p99 {lag:.0f} ms, "
            f"{len(figures.latency)} prompts, {figures.answers} answers acked, "
            f"errors {sum(figures.errors.values())}",
            flush=True,
        )
    end = proc_figures(pid)
    elapsed = time.monotonic() - started
    for run in runs:
        run.stop.set()
    # Everything sent reaches the server before its session ends: how long that takes is the
    # backlog the server had at the end (ingest falling behind shows here, not as loss).
    drains = [d for d in await asyncio.gather(*(run.drain() for run in runs)) if d is not None]
    for run in runs:
        await asyncio.to_thread(server.api, "POST", f"/api/sessions/{run.id}/end")
    for run in runs:
        await run.close()
    for task in tasks:
        task.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)

    sent = recorded = lost_sessions = 0
    for run in runs:
        row = server.api("GET", f"/api/sessions/{run.id}")
        counts = recorded_counts(Path(row["recording"]))
        s, r = sum(run.sent.values()), sum(counts[name] for name in run.sent)
        sent, recorded = sent + s, recorded + r
        if counts != run.sent:
            lost_sessions += 1
            print(f"  {run.id}: sent {dict(run.sent)} recorded {dict(counts)}")
    rate, target = sent / elapsed, sessions * sum(r for _, _, r in STREAMS)
    print(
        f"\n{sessions} sessions ({sessions - sessions // 2} VR, {sessions // 2} real), "
        f"{elapsed / 60:.1f} min, {rate:.0f} frames/s sent in all (target {target}: "
        f"{rate / target:.0%})"
    )
    if drains:
        print(
            f"backlog at the end (last frame sent to the server having read it), "
            f"{len(drains)} worlds: max {max(drains):.2f} s, median "
            f"{statistics.median(drains):.2f} s"
        )
    print(f"connections closed during the run: {dict(figures.closed) or 'none'}")
    if figures.closed_at:
        print(
            f"  the first after {min(figures.closed_at) - started:.0f} s, the last after "
            f"{max(figures.closed_at) - started:.0f} s"
        )
    print(
        f"frames sent {sent}, recorded {recorded}, lost {sent - recorded} "
        f"({lost_sessions} sessions with a difference)"
    )
    print(
        f"prompts {len(figures.latency)}, answers acked {figures.answers}; "
        f"prompt latency ms p50 {pct(figures.latency, 0.5):.2f} p99 "
        f"{pct(figures.latency, 0.99):.2f}"
    )
    print(
        f"pause/resume timing error ms ({len(figures.pause_error)}): p50 "
        f"{pct(figures.pause_error, 0.5):.2f} p99 {pct(figures.pause_error, 0.99):.2f}"
    )
    print(
        f"server RSS MiB: before load {base[0]:.1f}, warm {warm[0]:.1f}, end {end[0]:.1f} "
        f"(growth once warm {end[0] - warm[0]:+.1f}); open fds warm {warm[1]}, end {end[1]}"
    )
    print(
        f"console messages received {figures.console_messages}; error replies "
        f"{dict(figures.errors) or 0}"
    )
    log = server.log_path.read_text(errors="replace")
    tracebacks = log.count("Traceback")
    print(f"server log: {tracebacks} tracebacks")
    ok = sent == recorded and not figures.errors and not tracebacks and not figures.closed
    print(f"0 lost, 0 errors, no traceback: {'yes' if ok else 'NO'}")
    return 0 if ok else 1


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--sessions", type=int, default=20)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        server = ServerProcess(Path(tmp), time_scale=1.0, token=TOKEN).start()
        try:
            return asyncio.run(soak(server, args.sessions, args.minutes))
        finally:
            server.stop()


if __name__ == "__main__":
    sys.exit(main())
