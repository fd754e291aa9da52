"""Pause timing and answer acknowledgement under load, against a bare baseline in the same run.

N sessions (10 by default) in real mode, each with a world client streaming VR-shaped frames at
the VR rate (60 Hz: robot, participant, pedestrians, face, gaze at 120 Hz; one batch per tick)
and a phone that answers every prompt at once. The same clients run against each server:

  bare           a plain `websockets` server doing only the hot path: parse each batch, write
                 its frames to a zstd MCAP file, commit answers to SQLite (WAL, as ours), send a
                 pause from a timer
  sean-together  the real server (`sean-together serve`, time scale 1), on a study with short
                 behaviours so that many pauses happen in a few seconds
  bare on uvicorn  (`--bare-on-uvicorn`) the bare server's hot path served as ours is: uvicorn
                 as `serve` configures it and a FastAPI websocket route. It differs from bare in
                 its event loop too (uvloop, where bare runs on the standard library's): what
                 the transport alone costs needs bare on uvloop as well (docs/timing.md,
                 "Seventh pass")

Measured, in ms:
  pause late     = the world receives the pause - the pause was due
  answer-to-ack  = the phone receives `answer_ack` - it sent the answer (the phone's clock)
  prompt latency = the phone receives the prompt - the engine opened it (ours only)
Receive times are mapped to each server's clock with a ping burst (protocol.clocksync) first.
Goals: p99 pause lateness and p99 answer-to-ack each within 1.25x of the bare server's, no frame
lost. The verdict needs both the median of the rounds' ratios and the ratio of every round's
samples together within the goal (that one is given with the bootstrap's 90 % interval, within
the run: runs differ more).
`--load K` streams K times the VR rate.

The sessions start spread over one prompt cycle (`--start spread`, the default), as a lab's
sessions start at their own times, or all at once (`--start together`): then every session
pauses, and is answered, within the same few milliseconds as all the others, so a due pause
waits behind the other sessions' steps, a protocol step being some 10 times the work of the bare
server's (a decision, a transaction of up to five statements, the recording, the consoles).

Run: .venv/bin/python bench/prompt_latency.py [--sessions 10] [--prompts 30] [--load 1]
         [--rounds 3] [--start spread|together] [--also ../main] [--bare-on-uvicorn]
         (--also: the server of another checkout, before/after)
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import json
import os
import signal
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from fastapi import FastAPI, WebSocket  # at the top: the route's annotation is resolved here
from starlette.websockets import WebSocketState
from websockets.asyncio.client import connect

from clients.simulator.load import STREAMS, TICK_NS, fast_switching_study, tick_frames
from protocol.clocksync import ClockEstimator, Estimate, Probe
from server.process import ServerProcess, free_port

TOKEN = "bench-token"
GOAL = 1.25  # ours / bare, for the p99 of pause lateness and of answer-to-ack
BARE_GAPS_S = (0.7, 0.4)  # active time between a resume and the next pause, alternating


# ------------------------------------------------------------------------------ the clients


async def server_clock(ws) -> Estimate:
    """This process's clock against the server's (protocol.clocksync), so that receive times are
    compared with the server's times on one clock: the wall clock and the server's monotonic
    reference drift apart (NTP slews the former), by milliseconds over a run."""
    probes = []
    for i in range(16):
        t0 = time.time_ns()
        await ws.send(json.dumps({"type": "ping", "id": i, "t0": t0}))
        while (pong := json.loads(await ws.recv()))["type"] != "pong":
            pass
        probes.append(Probe(t0, pong["t1"], pong["t2"], time.time_ns()))
    return ClockEstimator().add_burst(probes)


class Session:
    """One session's world and phone: the world streams frames and notes pauses, the phone
    answers each prompt at once and notes how long the acknowledgement took."""

    def __init__(self, world, phone, clock: Estimate, *, prompts: int, load: float):
        self.world, self.phone, self.clock = world, phone, clock
        self.prompts, self.period = prompts, TICK_NS / 1e9 / load
        self.pauses: list[tuple[int, int]] = []  # (due, received), server clock
        self.opened: list[tuple[int, int]] = []  # (opened_at, received), server clock
        self.acks: list[tuple[int, float]] = []  # (sent, ms), this process's clock
        self.sent = 0
        self.streaming = True
        self.drained = asyncio.Event()  # the world's last ping is answered

    async def run(self) -> None:
        """Until the last prompt is answered; then every frame sent has been handled."""
        self.reader = asyncio.create_task(self._world_reader())
        streamer = asyncio.create_task(self._stream())
        await self._phone()
        self.streaming = False
        await streamer
        await self.world.send(json.dumps({"type": "ping", "id": -1, "t0": 0}))
        await asyncio.wait_for(self.drained.wait(), 30)  # the pong follows every frame

    async def _stream(self) -> None:
        seqs = {name: 0 for name, _ in STREAMS}
        t = time.time_ns()
        loop = asyncio.get_running_loop()
        next_at = loop.time()
        while self.streaming:
            frames = tick_frames(seqs, t)
            t += TICK_NS
            await self.world.send(json.dumps({"type": "frames", "frames": frames}))
            self.sent += len(frames)
            next_at += self.period
            await asyncio.sleep(max(0.0, next_at - loop.time()))

    async def _world_reader(self) -> None:
        async for raw in self.world:
            received = self.clock.to_server(time.time_ns())
            msg = json.loads(raw)
            if msg["type"] == "pause":
                self.pauses.append((msg["due"], received))
            elif msg["type"] == "pong" and msg["id"] == -1:
                self.drained.set()
            elif msg["type"] == "session_ended":
                return

    async def _phone(self) -> None:
        sent_at = None
        async for raw in self.phone:
            now = time.time_ns()
            msg = json.loads(raw)
            if msg["type"] == "prompt":
                prompt = msg["prompt"]
                self.opened.append((prompt["opened_at"], self.clock.to_server(now)))
                sent_at = time.time_ns()
                await self.phone.send(
                    json.dumps(
                        {
                            "type": "answer",
                            "prompt_id": prompt["id"],
                            "tapped_at": sent_at,
                            "ratings": {q["id"]: 3 for q in prompt["questions"]},
                        }
                    )
                )
            elif msg["type"] == "answer_ack" and sent_at is not None:
                self.acks.append((sent_at, (now - sent_at) / 1e6))
                sent_at = None
                if len(self.acks) >= self.prompts:
                    return


async def hello(ws, role: str, token: str) -> None:
    await ws.send(json.dumps({"type": "hello", "version": 1, "role": role, "token": token}))
    assert json.loads(await ws.recv())["type"] == "welcome"


# -------------------------------------------------------------------------------- the targets


class Ours:
    name = "sean-together"

    def __init__(self, tmp: Path, checkout: Path | None = None):
        """`checkout`: run the server from that source tree instead (to compare branches)."""
        self.checkout = checkout
        if checkout is not None:
            self.name = f"sean-together at {checkout}"
        env = {"PYTHONPATH": str(checkout)} if checkout else None
        self.server = ServerProcess(
            tmp / self.name.replace("/", "_"), time_scale=1.0, token=TOKEN, extra_env=env
        )
        self.server.data_dir.mkdir(parents=True)

    def __enter__(self) -> Ours:
        here = os.getcwd()
        if self.checkout is not None:
            os.chdir(self.checkout)  # `python -m` puts the working directory first on the path
        try:
            self.server.start()
        finally:
            os.chdir(here)
        study = self.server.api("POST", "/api/studies", text_body=fast_switching_study())
        self.study_id = study["id"]
        self.pid = self.server.proc.pid
        return self

    def __exit__(self, *exc) -> None:
        self.server.stop()

    async def open(self) -> tuple[str, object, object]:
        api = self.server.api
        sid = api("POST", "/api/sessions", {"mode": "real", "study_id": self.study_id})["id"]
        creds = api("GET", f"/api/sessions/{sid}/credentials")
        world = await connect(self.server.ws_url, max_size=None)
        phone = await connect(self.server.ws_url)
        await hello(world, "world", creds["world_token"])
        await hello(phone, "phone", creds["phone_token"])
        await world.send(
            json.dumps(
                {"type": "announce", "streams": [{"name": n, "kind": k} for n, k in STREAMS]}
            )
        )
        return sid, world, phone

    async def start(self, sid: str) -> None:
        await asyncio.to_thread(self.server.api, "POST", f"/api/sessions/{sid}/start")

    def stalls(self) -> int | None:
        """Times the server's event loop was blocked 100 ms or more (server/loopwatch.py; None
        for a checkout from before it)."""
        loop = self.server.api("GET", "/api/health").get("loop")
        return None if loop is None else loop["stalls"]

    async def end(self, sid: str) -> int:
        """Ends the session; the frames it recorded."""
        api = self.server.api
        health = await asyncio.to_thread(api, "GET", f"/api/sessions/{sid}/streams")
        await asyncio.to_thread(api, "POST", f"/api/sessions/{sid}/end")
        return sum(s["count"] for s in health["streams"])


class Bare:
    name = "bare"
    flag = "--bare-server"

    def __init__(self, tmp: Path):
        self.dir = tmp / self.name.replace(" ", "_")
        self.dir.mkdir()
        self.port = free_port()

    def __enter__(self) -> Bare:
        self.proc = subprocess.Popen(
            [sys.executable, __file__, self.flag, str(self.port), str(self.dir)],
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self.proc.stdout.readline().strip() == "ready"
        self.pid = self.proc.pid
        self.count = 0
        return self

    def __exit__(self, *exc) -> None:
        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(timeout=30)

    async def open(self) -> tuple[str, object, object]:
        sid = str(self.count)
        self.count += 1
        url = f"ws://127.0.0.1:{self.port}"
        world = await connect(url, max_size=None)
        phone = await connect(url)
        await hello(world, "world", sid)
        await hello(phone, "phone", sid)
        return sid, world, phone

    async def start(self, sid: str) -> None:
        async with connect(f"ws://127.0.0.1:{self.port}") as ws:
            await ws.send(json.dumps({"type": "start", "session": sid}))
            await ws.recv()

    def stalls(self) -> None:
        return None  # not watched

    async def end(self, sid: str) -> int:
        async with connect(f"ws://127.0.0.1:{self.port}") as ws:
            await ws.send(json.dumps({"type": "end", "session": sid}))
            return json.loads(await ws.recv())["frames"]


class BareOnUvicorn(Bare):
    """The bare server's hot path on our transport and event loop (`--bare-on-uvicorn`)."""

    name = "bare on uvicorn"
    flag = "--bare-asgi-server"


async def measure(target, sessions: int, prompts: int, load: float, spread_s: float) -> dict:
    """Steady state: every session is created and connected first, then they start, `spread_s`
    apart in all (0: one after the other at once), and stream until their last prompt is
    answered; then the frames are counted and the sessions ended. Creating, starting or ending a
    session takes the loop for a few ms, which is not what this measures: pauses, prompts and
    answers before the last session has started are not counted."""
    opened = [await target.open() for _ in range(sessions)]
    cpu, stalls = cpu_seconds(target.pid), target.stalls()
    runs = []
    for _, world, phone in opened:
        clock = await server_clock(world)
        runs.append(Session(world, phone, clock, prompts=prompts, load=load))
    tasks = [asyncio.create_task(run.run()) for run in runs]
    loop = asyncio.get_running_loop()
    first = loop.time()
    for i, (sid, _, _) in enumerate(opened):
        await asyncio.sleep(max(0.0, first + i * spread_s / sessions - loop.time()))
        await target.start(sid)
    # Starting a session is a REST call and a step on our server, a task on the bare one: what
    # is due before the last start is done is not counted (`--start together`: nothing is).
    settled = time.time_ns()
    await asyncio.gather(*tasks)
    cpu = cpu_seconds(target.pid) - cpu
    if stalls is not None:
        stalls = target.stalls() - stalls
    recorded = 0
    for sid, _, _ in opened:
        recorded += await target.end(sid)
    for run, (_, world, phone) in zip(runs, opened):
        await asyncio.wait_for(run.reader, 10)
        await world.close()
        await phone.close()
    n = [min(len(r.pauses), len(r.opened)) for r in runs]
    since = [r.clock.to_server(settled) for r in runs]  # on each session's server clock
    return {
        "late": [
            (rec - due) / 1e6 for r, t in zip(runs, since) for due, rec in r.pauses if due > t
        ],
        "ack": [ms for r in runs for sent, ms in r.acks if sent > settled],
        "latency": [
            (rec - o) / 1e6 for r, k, t in zip(runs, n, since) for o, rec in r.opened[:k] if o > t
        ],
        "sent": sum(r.sent for r in runs),
        "recorded": recorded,
        "cpu": cpu,
        "stalls": stalls,
    }


# ------------------------------------------------------------------------------- the bare server


def bare_hot_path(directory: Path):
    """The baseline's hot path: (the handler of one websocket, what finishes the files). The
    socket needs `recv()`, `send(text)` and `async for`, as a `websockets` connection has."""
    from mcap.writer import Writer

    db = sqlite3.connect(directory / "bare.db", isolation_level=None)
    db.execute("PRAGMA journal_mode=WAL")
    db.execute("PRAGMA synchronous=NORMAL")
    db.execute(
        "CREATE TABLE answer (session TEXT, prompt TEXT, question TEXT, rating INTEGER,"
        " tapped_at INTEGER, received_at INTEGER)"
    )
    sessions: dict[str, dict] = {}

    def session(sid: str) -> dict:
        if sid not in sessions:
            out = open(directory / f"{sid}.mcap", "wb")
            writer = Writer(out)
            writer.start(profile="", library="baseline")
            sessions[sid] = {
                "out": out,
                "writer": writer,
                "channels": {},
                "frames": 0,
                "world": None,
                "phone": None,
                "answered": asyncio.Event(),
                "schema": writer.register_schema(name="frame", encoding="jsonschema", data=b"{}"),
                "timer": None,
            }
        return sessions[sid]

    async def timer(s: dict, sid: str) -> None:
        due, n = time.time_ns() + int(BARE_GAPS_S[0] * 1e9), 0
        while True:
            await asyncio.sleep(max(0.0, (due - time.time_ns()) / 1e9))
            now = time.time_ns()
            s["answered"].clear()
            prompt_id = f"{sid}-{n}"
            await s["world"].send(json.dumps({"type": "pause", "reason": "prompt", "due": due}))
            await s["phone"].send(
                json.dumps(
                    {
                        "type": "prompt",
                        "prompt": {
                            "id": prompt_id,
                            "opened_at": now,
                            "questions": [{"id": q} for q in ("q1", "q2", "q3")],
                        },
                    }
                )
            )
            await s["answered"].wait()
            await s["world"].send(json.dumps({"type": "resume", "due": time.time_ns()}))
            n += 1
            due = time.time_ns() + int(BARE_GAPS_S[n % 2] * 1e9)

    async def handler(ws) -> None:
        first = json.loads(await ws.recv())
        if first["type"] in ("start", "end"):
            s = sessions[first["session"]]
            if first["type"] == "start":
                s["timer"] = asyncio.create_task(timer(s, first["session"]))
                await ws.send(json.dumps({"type": "started"}))
            else:
                s["timer"].cancel()
                for peer in (s["world"], s["phone"]):
                    await peer.send(json.dumps({"type": "session_ended"}))
                await ws.send(json.dumps({"type": "ended", "frames": s["frames"]}))
            return
        sid, role = first["token"], first["role"]
        s = session(sid)
        s[role] = ws
        await ws.send(json.dumps({"type": "welcome"}))
        writer, channels = s["writer"], s["channels"]
        async for raw in ws:
            now = time.time_ns()
            msg = json.loads(raw)
            kind = msg["type"]
            if kind == "frames":
                for frame in msg["frames"]:
                    cid = channels.get(frame["stream"])
                    if cid is None:
                        cid = channels[frame["stream"]] = writer.register_channel(
                            topic=frame["stream"], message_encoding="json", schema_id=s["schema"]
                        )
                    writer.add_message(
                        cid,
                        log_time=now,
                        data=json.dumps(frame["data"]).encode(),
                        publish_time=frame["t"],
                        sequence=frame["seq"],
                    )
                    s["frames"] += 1
            elif kind == "ping":
                await ws.send(
                    json.dumps(
                        {
                            "type": "pong",
                            "id": msg["id"],
                            "t0": msg["t0"],
                            "t1": now,
                            "t2": time.time_ns(),
                        }
                    )
                )
            elif kind == "answer":
                with db:
                    db.executemany(
                        "INSERT INTO answer VALUES (?, ?, ?, ?, ?, ?)",
                        [
                            (sid, msg["prompt_id"], q, r, msg["tapped_at"], now)
                            for q, r in msg["ratings"].items()
                        ],
                    )
                await ws.send(
                    json.dumps(
                        {"type": "answer_ack", "prompt_id": msg["prompt_id"], "duplicate": False}
                    )
                )
                s["answered"].set()

    def finish() -> None:
        for s in sessions.values():
            s["writer"].finish()
            s["out"].close()
        db.close()

    return handler, finish


async def bare_server(port: int, directory: Path) -> None:
    """The baseline: the hot path and nothing else, on a plain `websockets` server."""
    from websockets.asyncio.server import serve

    handler, finish = bare_hot_path(directory)
    stop = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
    # No compression, as ours (server/cli.py): the same hot path on both sides.
    async with serve(handler, "127.0.0.1", port, max_size=None, compression=None):
        print("ready", flush=True)
        await stop.wait()
    finish()


class _StarletteSocket:
    """A Starlette websocket as the hot path's handler takes a socket."""

    def __init__(self, ws):
        self.ws = ws

    async def recv(self) -> str:
        return await self.ws.receive_text()

    async def send(self, text: str) -> None:
        await self.ws.send_text(text)

    def __aiter__(self):
        return self.ws.iter_text()  # ends when the client goes


def bare_asgi_server(port: int, directory: Path) -> None:
    """The same hot path served as ours is: uvicorn as `sean-together serve` configures it
    (its event loop, `websockets-sansio`, no compression), a FastAPI websocket route."""
    import uvicorn

    handler, finish = bare_hot_path(directory)
    app = FastAPI()

    @app.websocket("/")
    async def endpoint(ws: WebSocket) -> None:
        await ws.accept()
        await handler(_StarletteSocket(ws))
        if ws.client_state is WebSocketState.CONNECTED:  # as `websockets` closes it: 1000
            await ws.close()

    config = uvicorn.Config(
        app,
        host="127.0.0.1",
        port=port,
        ws="websockets-sansio",
        ws_max_size=8 * 1024 * 1024,
        ws_per_message_deflate=False,
        log_level="warning",
        lifespan="off",
        timeout_graceful_shutdown=5,
    )

    async def run() -> None:
        server = uvicorn.Server(config)  # stops on SIGTERM
        serving = asyncio.create_task(server.serve())
        while not server.started:
            if serving.done():
                serving.result()  # raises what stopped it
                raise RuntimeError("uvicorn stopped before it started")
            await asyncio.sleep(0.01)
        print("ready", flush=True)
        await serving

    # uvicorn stops on SIGTERM, then raises it again with the handler it found: a handler that
    # does nothing, so that the files are finished, as the bare server's are.
    signal.signal(signal.SIGTERM, lambda *_: None)
    with asyncio.Runner(loop_factory=config.get_loop_factory()) as runner:
        runner.run(run())
    finish()


# ------------------------------------------------------------------------------------ the report


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (Linux)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def p99(values: list[float]) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(0.99 * (len(ordered) - 1))))]


def row(name: str, values: list[float]) -> str:
    if not values:
        return f"{name:>15} {'-':>8} {'-':>8} {'-':>8}"
    return f"{name:>15} {statistics.median(values):>8.2f} {p99(values):>8.2f} {max(values):>8.2f}"


def pooled_ratio(ours: list[float], bare: list[float], *, draws: int = 2000) -> tuple[float, ...]:
    """The p99 of `ours` over the p99 of `bare`, every round's samples together, and its 90 %
    interval by the bootstrap (each side resampled with replacement, `draws` times; a fixed
    seed): one round's p99 is the sixth-worst of some 600 answers, and moves from run to run."""
    rng = np.random.default_rng(0)
    a, b = np.asarray(ours), np.asarray(bare)
    ratios = np.percentile(rng.choice(a, (draws, a.size)), 99, axis=1) / np.percentile(
        rng.choice(b, (draws, b.size)), 99, axis=1
    )
    low, high = np.percentile(ratios, [5, 95])
    return float(np.percentile(a, 99) / np.percentile(b, 99)), float(low), float(high)


def report(m: dict) -> None:
    lost = m["sent"] - m["recorded"]
    per_frame = m["cpu"] / max(m["recorded"], 1) * 1e6
    print(
        f"  {m['name']}: frames sent {m['sent']}, recorded {m['recorded']}, lost {lost}; "
        f"server CPU {m['cpu']:.1f} s ({per_frame:.0f} us per frame)"
        + ("" if m["stalls"] is None else f"; event loop blocked >= 100 ms: {m['stalls']} times")
    )
    print(row("pause late", m["late"]))
    print(row("answer-to-ack", m["ack"]))
    if m["latency"]:
        print(row("prompt latency", m["latency"]))


def _label(name: str) -> str:
    return "ours" if name.startswith(Ours.name) else name


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--bare-server":
        asyncio.run(bare_server(int(sys.argv[2]), Path(sys.argv[3])))
        return 0
    if len(sys.argv) > 1 and sys.argv[1] == "--bare-asgi-server":
        bare_asgi_server(int(sys.argv[2]), Path(sys.argv[3]))
        return 0
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sessions", type=int, default=10)
    parser.add_argument("--prompts", type=int, default=30, help="prompts per session")
    parser.add_argument("--load", type=float, default=1.0, help="frame rate, x the VR rate")
    parser.add_argument(
        "--rounds", type=int, default=3, help="bare and ours this many times, in alternating order"
    )
    parser.add_argument(
        "--start",
        choices=("spread", "together"),
        default="spread",
        help="spread: the sessions start over one prompt cycle of the bare server, as sessions "
        "of a lab start at their own times; together: at once, so that every session pauses and "
        "is answered in the same few milliseconds as the others",
    )
    parser.add_argument(
        "--also",
        type=Path,
        action="append",
        default=[],
        metavar="CHECKOUT",
        help="also measure the server of another source tree (before/after)",
    )
    parser.add_argument(
        "--bare-on-uvicorn",
        action="store_true",
        help="also measure the bare server's hot path served by uvicorn and FastAPI, as ours is",
    )
    args = parser.parse_args()
    print(
        f"{args.sessions} sessions, {args.prompts} prompts each, {360 * args.load:.0f} "
        f"frames/s per session (cores: {os.cpu_count()})"
    )
    spread_s = sum(BARE_GAPS_S) if args.start == "spread" else 0.0
    start = f"over {spread_s:.1f} s" if spread_s else "together"
    print(f"sessions start {start} (--start {args.start})")
    print(f"{'ms':>15} {'median':>8} {'p99':>8} {'max':>8}")
    makers = [Bare, Ours] + [functools.partial(Ours, checkout=c.resolve()) for c in args.also]
    if args.bare_on_uvicorn:
        makers.append(BareOnUvicorn)
    ratios: dict[str, list[tuple[float, ...]]] = {}
    lost: dict[str, int] = {}
    pooled: dict[str, dict[str, list[float]]] = {}  # every round's samples, per server
    for n in range(args.rounds):
        results = {}
        with tempfile.TemporaryDirectory() as tmp:
            for make in makers if n % 2 == 0 else makers[::-1]:
                with make(Path(tmp)) as target:
                    results[target.name] = asyncio.run(
                        measure(target, args.sessions, args.prompts, args.load, spread_s)
                    )
                    results[target.name]["name"] = target.name
        for name, m in results.items():
            for k in ("late", "ack"):
                pooled.setdefault(name, {}).setdefault(k, []).extend(m[k])
        bare = results.pop("bare")
        print(f"round {n + 1} (load average {os.getloadavg()[0]:.1f})")
        report(bare)
        for name, ours in results.items():
            ratio = tuple(
                pick(ours[k]) / pick(bare[k])
                for pick in (p99, statistics.median)
                for k in ("late", "ack")
            )
            ratios.setdefault(name, []).append(ratio)
            lost[name] = lost.get(name, 0) + ours["sent"] - ours["recorded"]
            report(ours)
            print(
                f"    {_label(name)} / bare at p99: pause late {ratio[0]:.2f}, answer-to-ack "
                f"{ratio[1]:.2f} (at the median: {ratio[2]:.2f}, {ratio[3]:.2f})"
            )
    for name, values in ratios.items():
        late, ack, late_median, ack_median = (
            statistics.median(r[i] for r in values) for i in range(4)
        )
        late_all, ack_all = (
            pooled_ratio(pooled[name][k], pooled["bare"][k]) for k in ("late", "ack")
        )
        # Met on both: with two rounds the median is their mean, and one round in which the
        # bare server stalled (a 33 ms p99 has been seen) would pass a server that missed.
        ok = max(late, ack, late_all[0], ack_all[0]) <= GOAL and lost[name] == 0
        print(
            f"{name}, median over {args.rounds} rounds, {_label(name)} / bare at p99: pause late "
            f"{late:.2f}, answer-to-ack {ack:.2f}; frames lost {lost[name]}; at the median: "
            f"pause late {late_median:.2f}, answer-to-ack {ack_median:.2f}"
        )
        print(
            f"  every round's samples together, {_label(name)} / bare at p99 [90 % interval]: "
            f"pause late "
            f"{late_all[0]:.2f} [{late_all[1]:.2f}, {late_all[2]:.2f}], answer-to-ack "
            f"{ack_all[0]:.2f} [{ack_all[1]:.2f}, {ack_all[2]:.2f}]"
        )
        if _label(name) == "ours":  # the goal is ours; the other baseline is a reference
            print(
                f"  goal (p99 <= {GOAL} x the bare server's, in the median of the rounds and in "
                f"every round's samples together; nothing lost): {'met' if ok else 'NOT met'}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
