"""Prompt latency and pause timing error on loopback, with 1 and with 10 concurrent sessions.

  prompt latency  = phone receives the prompt - the engine opened it (server clock)
  pause error     = world receives the pause  - the pause was due (scheduled active time)
  engine lateness = the engine opened it      - it was due (timer wake-up only)

The server runs at real speed (time scale 1) on a study with short behaviours so that many pauses
happen in a few seconds; phones answer at once. Targets: p99 latency < 20 ms, p99 error < 5 ms.
Receive times are mapped to the server's clock with a ping burst (protocol.clocksync) first.

Run: .venv/bin/python bench/prompt_latency.py [--prompts N] [--sessions 1,10]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

from websockets.asyncio.client import connect

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from protocol.clocksync import ClockEstimator, Estimate, Probe  # noqa: E402
from protocol.study import default_study_text  # noqa: E402
from server.launcher import ServerProcess  # noqa: E402

TOKEN = "bench-token"


def fast_study() -> str:
    text = default_study_text()
    for old, new in [("duration_s = 40.0", "duration_s = 1.2"), ("duration_s = 20.0", "duration_s = 1.0"),
                     ("before_s = 4.0", "before_s = 0.3"), ("after_s = 8.0", "after_s = 0.4"),
                     ("max_duration_s = 240.0", "max_duration_s = 100000.0"),
                     ('name = "sean-together-default"', 'name = "bench-fast-switching"')]:
        text = text.replace(old, new)
    return text


async def open_session(server: ServerProcess, study_id: str):
    session = server.api("POST", "/api/sessions", {"mode": "real", "study_id": study_id})
    creds = server.api("GET", f"/api/sessions/{session['id']}/credentials")
    world = await connect(server.ws_url)
    phone = await connect(server.ws_url)
    for ws, role, token in ((world, "world", creds["world_token"]),
                            (phone, "phone", creds["phone_token"])):
        await ws.send(json.dumps({"type": "hello", "version": 1, "role": role, "token": token}))
        assert json.loads(await ws.recv())["type"] == "welcome"
    return session["id"], world, phone, await server_clock(world)


async def server_clock(ws) -> Estimate:
    """This process's clock against the server's (protocol.clocksync), so that receive times are
    compared with the server's times on one clock: the wall clock and the server's monotonic
    reference drift apart (NTP slews the former), by milliseconds over a run."""
    probes = []
    for i in range(16):
        t0 = time.time_ns()
        await ws.send(json.dumps({"type": "ping", "id": i, "t0": t0}))
        pong = json.loads(await ws.recv())
        probes.append(Probe(t0, pong["t1"], pong["t2"], time.time_ns()))
    return ClockEstimator().add_burst(probes)


async def run_session(world, phone, clock: Estimate, prompts: int) -> dict[str, list[float]]:
    pauses: list[tuple[int, int]] = []  # (due, received)
    opened: list[tuple[int, int]] = []  # (opened_at, received)

    async def world_loop():
        async for raw in world:
            received = clock.to_server(time.time_ns())
            msg = json.loads(raw)
            if msg["type"] == "pause":
                pauses.append((msg["due"], received))
            if msg["type"] == "session_ended":
                return

    async def phone_loop():
        async for raw in phone:
            received = clock.to_server(time.time_ns())
            msg = json.loads(raw)
            if msg["type"] == "prompt":
                prompt = msg["prompt"]
                opened.append((prompt["opened_at"], received))
                await phone.send(json.dumps({
                    "type": "answer", "prompt_id": prompt["id"], "tapped_at": time.time_ns(),
                    "ratings": {q["id"]: 3 for q in prompt["questions"]}}))
                if len(opened) >= prompts:
                    return

    world_task = asyncio.create_task(world_loop())
    await phone_loop()
    n = min(len(pauses), len(opened))
    return world_task, {
        "latency": [(r - o) / 1e6 for o, r in opened[:n]],
        "error": [(r - d) / 1e6 for d, r in pauses[:n]],
        "lateness": [(o - d) / 1e6 for (d, _), (o, _) in zip(pauses[:n], opened[:n])],
    }


async def measure(server: ServerProcess, study_id: str, sessions: int, prompts: int) -> dict:
    """Steady state: every session is created and connected first, then all start together;
    they are ended after the last prompt (creating or ending a session takes the event loop for
    a few ms, which is not what this measures)."""
    opened = [await open_session(server, study_id) for _ in range(sessions)]
    runs = [asyncio.create_task(run_session(w, p, c, prompts)) for _, w, p, c in opened]
    for sid, _, _, _ in opened:
        await asyncio.to_thread(server.api, "POST", f"/api/sessions/{sid}/start")
    results = await asyncio.gather(*runs)
    for sid, _, _, _ in opened:
        await asyncio.to_thread(server.api, "POST", f"/api/sessions/{sid}/end")
    for (world_task, _), (_, world, phone, _) in zip(results, opened):
        await asyncio.wait_for(world_task, 10)
        await world.close()
        await phone.close()
    return {k: [v for _, r in results for v in r[k]] for k in ("latency", "error", "lateness")}


def p99(values: list[float]) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(0.99 * (len(ordered) - 1))))]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--prompts", type=int, default=40, help="prompts per session")
    parser.add_argument("--sessions", default="1,10")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        server = ServerProcess(Path(tmp), time_scale=1.0, token=TOKEN).start()
        try:
            study_id = server.api("POST", "/api/studies", text_body=fast_study())["id"]
            print(f"{'sessions':>8} {'prompts':>7} | {'latency ms':>21} | {'pause error ms':>21} |"
                  f" {'engine late ms':>21}")
            print(f"{'':>8} {'':>7} | {'median':>10} {'p99':>10} | {'median':>10} {'p99':>10} |"
                  f" {'median':>10} {'p99':>10}")
            ok = True
            for count in (int(x) for x in args.sessions.split(",")):
                m = asyncio.run(measure(server, study_id, count, args.prompts))
                print(f"{count:>8} {len(m['latency']):>7} | "
                      f"{statistics.median(m['latency']):>10.3f} {p99(m['latency']):>10.3f} | "
                      f"{statistics.median(m['error']):>10.3f} {p99(m['error']):>10.3f} | "
                      f"{statistics.median(m['lateness']):>10.3f} {p99(m['lateness']):>10.3f}")
                ok &= p99(m["latency"]) < 20 and p99(m["error"]) < 5
            print(f"targets (p99 latency < 20 ms, p99 pause error < 5 ms): "
                  f"{'met' if ok else 'NOT met'}")
        finally:
            server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
