"""Ingest throughput: N simulated VR clients against the real server, and against a bare baseline.

The full path (websocket, validation, clock mapping, MCAP with Foxglove copies and 0.5 s flushes)
versus a plain `websockets` server that only parses the JSON and writes each frame to MCAP.
Both are fed by the same clients, in client processes of their own, in the same run: VR-shaped
frames (robot, participant, pedestrians, gaze x2, face with 73 values) sent as fast as the server
takes them. Printed: frames per second for both and their ratio, frames lost, the receive-to-disk
wait (p99 over flushes), the server's CPU time per frame, and the real server's rate with 20
console viewers connected. Goal: ratio >= 0.8, nothing lost.

Run: .venv/bin/python bench/ingest.py [--clients 8] [--seconds 10] [--rounds 3] [--also ../main]
(--also: the server of another checkout too, for before/after in the same run)
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from websockets.asyncio.client import connect

from clients.simulator.load import TOKEN, drive
from server.process import ServerProcess, free_port

# ---------------------------------------------------------------------------- the baseline

BASELINE = r"""
import asyncio, json, signal, sys, time
from mcap.writer import Writer
from websockets.asyncio.server import serve

port, path = int(sys.argv[1]), sys.argv[2]
out = open(path, "wb")
writer = Writer(out)
writer.start(profile="", library="baseline")
schema = writer.register_schema(name="frame", encoding="jsonschema", data=b"{}")
channels = {}
count = 0

async def handler(ws):
    global count
    async for raw in ws:
        now = time.time_ns()
        for frame in json.loads(raw)["frames"]:
            cid = channels.get(frame["stream"])
            if cid is None:
                cid = channels[frame["stream"]] = writer.register_channel(
                    topic=frame["stream"], message_encoding="json", schema_id=schema)
            writer.add_message(cid, log_time=now, data=json.dumps(frame["data"]).encode(),
                               publish_time=frame["t"], sequence=frame["seq"])
            count += 1

async def main():
    stop = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
    # No compression, as ours (server/cli.py): the same hot path on both sides.
    async with serve(handler, "127.0.0.1", port, max_size=None, compression=None):
        print("ready", flush=True)
        await stop.wait()
    writer.finish()
    out.close()
    print(count, flush=True)

asyncio.run(main())
"""


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (Linux): on a shared machine, CPU per frame
    says more about the cost of the hot path than frames per second."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_baseline(clients: int, seconds: float, tmp: Path) -> dict:
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-c", BASELINE, str(port), str(tmp / "base.mcap")],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout.readline().strip() == "ready"
    cpu = cpu_seconds(proc.pid)
    sent, took = drive(f"ws://127.0.0.1:{port}", [None] * clients, seconds)
    time.sleep(0.5)
    cpu = cpu_seconds(proc.pid) - cpu
    proc.send_signal(signal.SIGTERM)
    received = int(proc.stdout.readline())
    proc.wait(timeout=30)
    return {"sent": sent, "recorded": received, "took": took, "cpu": cpu}


def run_real(
    clients: int, seconds: float, tmp: Path, consoles: int = 0, checkout: Path | None = None
) -> dict:
    """`checkout`: the server of another source tree (to compare branches)."""
    server = ServerProcess(
        tmp / f"real{consoles}-{checkout is not None}",
        time_scale=1.0,
        token=TOKEN,
        extra_env={"PYTHONPATH": str(checkout)} if checkout else None,
    )
    server.data_dir.mkdir(parents=True)
    here = os.getcwd()
    if checkout is not None:
        os.chdir(checkout)  # `python -m` puts the working directory first on the path
    try:
        server.start()
    finally:
        os.chdir(here)
    try:
        sessions = [
            server.api("POST", "/api/sessions", {"mode": "vr"})["id"] for _ in range(clients)
        ]
        tokens = [
            server.api("GET", f"/api/sessions/{sid}/credentials")["world_token"] for sid in sessions
        ]
        viewers = (
            subprocess.Popen(
                [
                    sys.executable,
                    __file__,
                    "--viewers",
                    server.ws_url,
                    ",".join(sessions),
                    str(consoles),
                ]
            )
            if consoles
            else None
        )
        cpu = cpu_seconds(server.proc.pid)
        sent, took = drive(server.ws_url, tokens, seconds)
        cpu = cpu_seconds(server.proc.pid) - cpu
        health = [server.api("GET", f"/api/sessions/{sid}/streams") for sid in sessions]
        recorded = sum(s["count"] for h in health for s in h["streams"])
        waits = [h["recorder"]["disk_wait_ms_p99"] for h in health if h["recorder"]["flushes"]]
        for sid in sessions:
            server.api("POST", f"/api/sessions/{sid}/end")
        if viewers:
            viewers.terminate()
            viewers.wait()
        return {
            "sent": sent,
            "recorded": recorded,
            "took": took,
            "cpu": cpu,
            "disk_wait_p99_ms": max(waits) if waits else None,
        }
    finally:
        server.stop()


async def _viewers(ws_url: str, sessions: list[str], count: int) -> None:
    """Console viewers that read every message, as many open consoles would."""

    async def viewer(session):
        async with connect(f"{ws_url}?session={session}") as ws:
            await ws.send(
                json.dumps({"type": "hello", "version": 1, "role": "console", "token": TOKEN})
            )
            async for _ in ws:
                pass

    await asyncio.gather(
        *(viewer(sessions[i % len(sessions)]) for i in range(count)), return_exceptions=True
    )


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--viewers":
        asyncio.run(_viewers(sys.argv[2], sys.argv[3].split(","), int(sys.argv[4])))
        return 0
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument(
        "--rounds",
        type=int,
        default=1,
        help="measure everything this many times, in alternating order",
    )
    parser.add_argument(
        "--also",
        type=Path,
        action="append",
        default=[],
        metavar="CHECKOUT",
        help="also measure the server of another source tree (before/after)",
    )
    parser.add_argument("--no-consoles", action="store_true", help="skip the run with consoles")
    args = parser.parse_args()
    n, secs = args.clients, args.seconds
    runs = [
        ("bare baseline", lambda tmp: run_baseline(n, secs, tmp)),
        ("sean-together", lambda tmp: run_real(n, secs, tmp)),
    ]
    if not args.no_consoles:
        runs.append(("  + 20 consoles", lambda tmp: run_real(n, secs, tmp, consoles=20)))
    for checkout in args.also:
        runs.append(
            (f"at {checkout}", functools.partial(run_real, n, secs, checkout=checkout.resolve()))
        )
    print(f"{n} clients, {secs:.0f} s each, VR-shaped frames (cores: {os.cpu_count()})")
    ratios: dict[str, list[float]] = {}
    lost = 0
    for r in range(args.rounds):
        results = {}
        with tempfile.TemporaryDirectory() as tmp:
            for name, run in runs if r % 2 == 0 else runs[::-1]:
                results[name] = run(Path(tmp))
        print(f"round {r + 1} (load average {os.getloadavg()[0]:.1f})")
        base = results["bare baseline"]
        base_fps = base["recorded"] / base["took"]
        for name, m in results.items():
            fps, lost_here = m["recorded"] / m["took"], m["sent"] - m["recorded"]
            per_frame = m["cpu"] / max(m["recorded"], 1) * 1e6
            wait = (
                f"; receive-to-disk p99 {m['disk_wait_p99_ms']} ms"
                if m.get("disk_wait_p99_ms") is not None
                else ""
            )
            print(
                f"{name:>15}: {fps:>7.0f} frames/s, ratio {fps / base_fps:.2f} (sent "
                f"{m['sent']}, recorded {m['recorded']}, lost {lost_here}); server CPU "
                f"{per_frame:.1f} us per frame{wait}"
            )
            if name != "bare baseline":
                ratios.setdefault(name, []).append(fps / base_fps)
                lost += lost_here
    for name, values in ratios.items():
        ratio = statistics.median(values)
        print(
            f"{name.strip()}: median ratio {ratio:.2f} over {args.rounds} round(s) "
            f"(goal >= 0.8, nothing lost: {'met' if ratio >= 0.8 and not lost else 'NOT met'})"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
