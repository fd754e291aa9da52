"""The cost of live prediction: ingest throughput with prediction on versus off, and its latency.

Two real servers in one run, the same VR-shaped clients of bench/ingest.py (frames as fast as the
server takes them), each client a session that has been started (so its tasks run and windows
come due): one server without a model, one started with `--model` (the paper's 100 trees per
question, trained on a synthetic export shaped as live windows are). Printed: frames per second
on both and their ratio (goal: within 10 %), and the prediction latency, the window's end to its
record on /prediction/<question> (server clock), p50/p99 under that load and with one session
whose world sends in real time (60 Hz) on an otherwise idle server (goal: p99 < 100 ms).

The load's frames are stamped with the clock (`--stamps clock`, the default): each 8 s window
then holds the frames sent in those 8 s, 20-30 times a VR session's, so every window does a
real window's work (every step bracketed and decoded, every feature, the trees) and more. With
`--stamps ahead` they are a VR session's 60 Hz stamps in fast forward, whose capture times run
ahead of the clock by far more than a window: every window but the first finds no frames, and
the "on" server only pays for feeding the buffer (docs/prediction.md, "Cost").

CPU per recorded frame is read from /proc over each run: the server's loop thread (its main
thread), its other threads (the recorder's writer, a baseline's prediction threads) and its child
processes (the prediction process), and their total. `--also DIR` runs a baseline tree's "on"
server in the same rounds (e.g. `git archive` of main, unpacked in /tmp), next to this tree's.

Run: .venv/bin/python bench/live_prediction.py [--clients 4] [--seconds 8] [--rounds 2]
    [--stamps clock|ahead] [--also DIR]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from websockets.asyncio.client import connect

from clients.simulator.load import STREAMS, TICK_NS, TOKEN, drive, join_as_world, tick_frames
from server.process import ServerProcess
from storage.mcapfile import read_records


def start_when_connected(server: ServerProcess, sessions: list[str], deadline_s: float) -> None:
    """Start each session once its world has connected (as an experimenter would)."""
    waiting, deadline = set(sessions), time.monotonic() + deadline_s
    while waiting and time.monotonic() < deadline:
        for sid in list(waiting):
            events = server.api("GET", f"/api/sessions/{sid}/events")
            if any(e["kind"] == "client_connected" for e in events):
                server.api("POST", f"/api/sessions/{sid}/start")
                waiting.discard(sid)
        time.sleep(0.05)


def latencies(recordings: Path) -> tuple[list[float], list[float]]:
    """Of every periodic prediction recorded under `recordings`: its latency_ms (the window's
    end to its record), and the time from when its frames were in (the first frame captured
    after the window's end has arrived in every stream, by the recording's log times) to its
    record. The two differ when ingest runs behind: frames arrive seconds after their capture
    when the load sends faster than the server takes them."""
    out, after_in = [], []
    for path in sorted(recordings.glob("*.mcap")):
        _, stream = read_records(path)
        frames: dict[str, tuple[list[int], list[int]]] = {}
        records = []
        for channel, message in stream:
            topic = channel.topic
            if topic.startswith("/world/"):
                pub, log = frames.setdefault(topic, ([], []))
                pub.append(message.publish_time)
                log.append(message.log_time)
            elif topic.startswith("/prediction/") and topic != "/prediction/inputs":
                record = json.loads(message.data)
                if record["prompt_id"] is None:
                    out.append(record["latency_ms"])
                    records.append((record["window_end"], message.log_time))
        arrival = []  # per stream: publish times sorted, and the earliest arrival from each on
        for pub, log in frames.values():
            order = np.argsort(pub, kind="stable")
            first = np.minimum.accumulate(np.asarray(log)[order][::-1])[::-1]
            arrival.append((np.asarray(pub)[order], first))
        for end, logged in records:
            ready = max(
                (
                    int(first[i])
                    for pub, first in arrival
                    if (i := int(np.searchsorted(pub, end, side="right"))) < len(pub)
                ),
                default=end,
            )
            after_in.append(max(0, logged - max(ready, end)) / 1e6)
    return out, after_in


def _cpu_s(stat: Path) -> float | None:
    try:
        fields = stat.read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def children(pid: int) -> set[int]:
    """The processes a process started (from any of its threads)."""
    found: set[int] = set()
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return found
    for task in tasks:
        try:
            found |= {int(c) for c in (task / "children").read_text().split()}
        except OSError:
            pass
    return found


def cpu_snapshot(pid: int) -> dict[str, float] | None:
    """CPU seconds (user + system) so far: the server's loop thread (its main thread), its other
    threads, and its child processes (the prediction process); None off Linux. Unlike frames
    per second, CPU per frame does not move much with a neighbour's load on a shared machine."""
    whole = _cpu_s(Path(f"/proc/{pid}/stat"))
    if whole is None:
        return None
    loop = _cpu_s(Path(f"/proc/{pid}/task/{pid}/stat")) or 0.0
    kids = sum(_cpu_s(Path(f"/proc/{c}/stat")) or 0.0 for c in children(pid))
    return {"loop": loop, "threads": whole - loop, "worker": kids}


def cpu_per_frame(before: dict | None, after: dict | None, frames: int) -> dict | None:
    """Microseconds a recorded frame cost, per part and in all (the server and its prediction
    process: a worker process started during the run counts from zero)."""
    if before is None or after is None or not frames:
        return None
    per = {k: (after[k] - before.get(k, 0.0)) / frames * 1e6 for k in after}
    per["total"] = sum(per.values())
    return per


def run(
    tmp: Path,
    name: str,
    clients: int,
    seconds: float,
    model: Path | None,
    stamp_now: bool,
    code: Path | None = None,
) -> dict:
    """One server's run; `code`: the source tree it runs (a baseline's), else this one's."""
    env = {"SEAN_TOGETHER_MODEL": str(model)} if model else {}
    if code is not None:
        env["PYTHONPATH"] = str(code)
    server = ServerProcess(
        tmp / name, time_scale=1.0, token=TOKEN, extra_env=env, timeout_scale=6.0
    )
    server.data_dir.mkdir(parents=True)
    here = Path.cwd()
    if code is not None:  # `python -m` puts the working directory first on the path
        os.chdir(code)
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
        starter = threading.Thread(target=start_when_connected, args=(server, sessions, 30))
        starter.start()
        cpu_before = cpu_snapshot(server.proc.pid)
        sent, took = drive(server.ws_url, tokens, seconds, stamp_now=stamp_now)
        cpu_after = cpu_snapshot(server.proc.pid)
        starter.join()
        health = [server.api("GET", f"/api/sessions/{sid}/streams") for sid in sessions]
        recorded = sum(s["count"] for h in health for s in h["streams"])
        for sid in sessions:
            server.api("POST", f"/api/sessions/{sid}/end")
    finally:
        server.stop()
    return {
        "sent": sent,
        "recorded": recorded,
        "fps": recorded / took,
        "cpu": cpu_per_frame(cpu_before, cpu_after, recorded),
        "latency_ms": latencies(server.data_dir / "recordings") if model else ([], []),
    }


async def paced_world(ws_url: str, token: str, seconds: float) -> None:
    """A world sending a VR session's frames in real time: a 60 Hz tick stamped with now."""
    async with connect(ws_url, max_size=None) as ws:
        await join_as_world(ws, token, "paced-bench")
        seqs = {name: 0 for name, _ in STREAMS}
        started = time.monotonic()
        n = 0
        while time.monotonic() - started < seconds:
            await ws.send(
                json.dumps({"type": "frames", "frames": tick_frames(seqs, time.time_ns())})
            )
            n += 1
            await asyncio.sleep(max(0.0, started + n * TICK_NS / 1e9 - time.monotonic()))


def run_paced(
    tmp: Path, seconds: float, model: Path, code: Path | None = None
) -> tuple[list[float], list[float]]:
    env = {"SEAN_TOGETHER_MODEL": str(model)}
    if code is not None:
        env["PYTHONPATH"] = str(code)
    server = ServerProcess(
        tmp / ("paced-also" if code else "paced"),
        time_scale=1.0,
        token=TOKEN,
        extra_env=env,
        timeout_scale=6.0,
    )
    server.data_dir.mkdir(parents=True)
    here = Path.cwd()
    if code is not None:
        os.chdir(code)
    try:
        server.start()
    finally:
        os.chdir(here)
    try:
        sid = server.api("POST", "/api/sessions", {"mode": "vr"})["id"]
        token = server.api("GET", f"/api/sessions/{sid}/credentials")["world_token"]
        starter = threading.Thread(target=start_when_connected, args=(server, [sid], 30))
        starter.start()
        asyncio.run(paced_world(server.ws_url, token, seconds))
        starter.join()
        server.api("POST", f"/api/sessions/{sid}/end")
    finally:
        server.stop()
    return latencies(server.data_dir / "recordings")


def merged(results: list[dict]) -> dict:
    fps = sorted(r["fps"] for r in results)
    cpu = None
    if all(r["cpu"] is not None for r in results):  # the median run's, by its total
        cpu = sorted((r["cpu"] for r in results), key=lambda c: c["total"])[len(results) // 2]
    return {
        "sent": sum(r["sent"] for r in results),
        "recorded": sum(r["recorded"] for r in results),
        "fps": sum(fps) / len(fps),
        "runs": [round(f) for f in fps],
        "cpu": cpu,
        "latency_ms": tuple([x for r in results for x in r["latency_ms"][i]] for i in (0, 1)),
    }


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * (len(ordered) - 1) + 0.5))]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--rounds", type=int, default=2, help="off/on pairs (default 2)")
    parser.add_argument(
        "--stamps",
        choices=["clock", "ahead"],
        default="clock",
        help="the load's capture times: the clock's (default) or 60 Hz apart in fast forward",
    )
    parser.add_argument(
        "--also",
        type=Path,
        metavar="DIR",
        help="a baseline source tree (e.g. a `git archive` of main): its prediction-on server "
        "runs in the same rounds, next to this tree's, against the same prediction-off server",
    )
    args = parser.parse_args()
    from storage.synthetic import synthetic_live_model

    kinds = ["off", "on", *(["on (also)"] if args.also else [])]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        started = time.monotonic()
        model = synthetic_live_model(tmp / "model", trees=100)
        print(
            f"model: nav+facial, 100 trees x 3 questions ({model.stat().st_size / 1e6:.1f} MB, "
            f"made in {time.monotonic() - started:.0f} s); load average {os.getloadavg()[0]:.1f}",
            flush=True,
        )
        # Off and on alternate, so that a neighbour's load on this machine falls on all.
        runs: dict[str, list[dict]] = {k: [] for k in kinds}
        now = args.stamps == "clock"
        for i in range(args.rounds):
            for kind in kinds:
                code = args.also.resolve() if kind == "on (also)" else None
                runs[kind].append(
                    run(
                        tmp,
                        f"{kind.split()[0]}{len(runs[kind])}{'b' if code else ''}",
                        args.clients,
                        args.seconds,
                        None if kind == "off" else model,
                        now,
                        code,
                    )
                )
            print(f"round {i + 1}: load average {os.getloadavg()[0]:.1f}", flush=True)
        results = {k: merged(runs[k]) for k in kinds}
        paced = {"on": run_paced(tmp, args.seconds, model)}
        if args.also:
            paced["on (also)"] = run_paced(tmp, args.seconds, model, args.also.resolve())
    print(
        f"{args.clients} sessions, {args.rounds} x {args.seconds:.0f} s each way, VR-shaped "
        f"frames as fast as taken, stamped {args.stamps} (cores: {os.cpu_count()})"
        + (f"; 'also': {args.also}" if args.also else "")
    )
    off = results["off"]
    for kind, r in results.items():
        print(
            f"prediction {kind:<9}: {r['fps']:>8.0f} frames/s, mean of {r['runs']}  (sent "
            f"{r['sent']}, recorded {r['recorded']}, lost {r['sent'] - r['recorded']})"
        )
    for kind in kinds[1:]:
        ratio = results[kind]["fps"] / off["fps"]
        print(
            f"ratio {kind}/off {ratio:.3f} (goal >= 0.90: {'met' if ratio >= 0.9 else 'NOT met'})"
        )
    print("CPU per recorded frame, us (median run): loop thread + other threads + child processes")
    for kind, r in results.items():
        c = r["cpu"]
        if c is not None:
            print(
                f"  {kind:<9}: {c['total']:5.1f} = loop {c['loop']:.1f} + threads "
                f"{c['threads']:.1f} + prediction process {c['worker']:.1f}; off/this "
                f"{off['cpu']['total'] / c['total']:.3f}"
            )
    print(f"(load average now {os.getloadavg()[0]:.1f})")
    # The goal is on the prediction's own latency: from the window's end, or from when its
    # frames were in if they came later (an ingest that runs behind a load sent faster than it
    # takes frames: its frames arrive seconds after their capture, prediction or not).
    rows = [(f"{k}, under that load", results[k]["latency_ms"]) for k in kinds[1:]]
    rows += [(f"{k}, one real-time session", lat) for k, lat in paced.items()]
    for label, (lat, after_in) in rows:
        if not lat:
            print(f"latency {label}: no predictions recorded")
            continue
        p99 = percentile(after_in, 0.99)
        print(
            f"latency {label}: {len(lat)} predictions; window end to record p50 "
            f"{percentile(lat, 0.5):.1f} ms, p99 {percentile(lat, 0.99):.1f} ms; from its frames "
            f"in to record p50 {percentile(after_in, 0.5):.1f} ms, p99 {p99:.1f} ms, max "
            f"{max(after_in):.1f} ms (goal p99 < 100 ms: {'met' if p99 < 100 else 'NOT met'})"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
