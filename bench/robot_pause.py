"""How fast the ROS adapter stops the robot: from a `pause` message's arrival at the adapter to the
first zero velocity arriving at the base, a subscriber in another process (real DDS, loopback).

  stop latency  = the base receives the zero - the pause arrived at the adapter   (target < 50 ms)
  adapter part  = the adapter published the zero - the pause arrived
  ROS transport = the base receives a command - the adapter published it (every command of the
                  run: the baseline, the same path without the websocket and the executor)

Processes: a real server (time scale 1), the adapter (`sean-together ros-adapter`, its event log
gives arrival and publish times on the wall clock), the test base and planner (tests/ros_nodes;
the planner keeps commands flowing through the adapter, and never sends an exact zero, so the
first zero after a pause is the pause's). The experimenter pauses and resumes the running session
over REST, N times. DDS stays on this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, a domain
of its own).

Run: .venv/bin/python bench/robot_pause.py [--pauses N]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

from server.process import ServerProcess

# The checkout: the test helpers (tests.ros_nodes) are not installed, so their processes run here.
ROOT = Path(__file__).resolve().parent.parent

TOKEN = "bench-token"
NS_PER_MS = 1_000_000


def read_log(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q / 100 * (len(ordered) - 1)))]


def summary(name: str, values_ns: list[int]) -> str:
    ms = [v / NS_PER_MS for v in values_ns]
    return (
        f"{name:<14} n={len(ms):<5d} p50 {statistics.median(ms):7.2f} ms   "
        f"p99 {percentile(ms, 99):7.2f} ms   max {max(ms):7.2f} ms"
    )


def wait_for(predicate, seconds: float, what: str) -> None:
    deadline = time.monotonic() + seconds
    while not predicate():
        if time.monotonic() > deadline:
            raise SystemExit(f"bench: no {what} within {seconds} s")
        time.sleep(0.05)


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--pauses", type=int, default=60)
    parser.add_argument("--hold-s", type=float, default=0.15, help="each pause lasts this long")
    args = parser.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="robot-pause-"))
    env = dict(
        os.environ,
        ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
        ROS_DOMAIN_ID=str(random.Random(os.getpid()).randrange(20, 100)),
        ROS_LOG_DIR=str(tmp / "roslog"),
        PYTHONPATH=str(ROOT),
    )
    (tmp / "params.toml").write_text(
        '[topics]\npose = "/odom"\npose_type = "odometry"\n[goal]\ntolerance_m = 0.2\n'
    )
    server = ServerProcess(tmp / "data", time_scale=1.0, token=TOKEN)
    server.data_dir.mkdir(parents=True)
    procs: list[subprocess.Popen] = []
    adapter_log, base_log = tmp / "adapter.jsonl", tmp / "base.jsonl"
    try:
        server.start()
        # The default study: its first prompt comes after 36 s, so the run is all experimenter
        # pauses. The goal is far: the planner drives the whole time.
        sid = server.api("POST", "/api/sessions", {"mode": "real", "seed": 1})["id"]
        creds = server.api("GET", f"/api/sessions/{sid}/credentials")
        procs.append(
            subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "tests.ros_nodes",
                    "base",
                    "planner",
                    "--log",
                    str(base_log),
                    "--start",
                    "2.0",
                    "2.0",
                    "0.0",
                ],
                env=env,
                cwd=ROOT,
            )
        )
        procs.append(
            subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "server.cli",
                    "ros-adapter",
                    "--server",
                    server.base_url,
                    "--token",
                    creds["robot_token"],
                    "--params",
                    str(tmp / "params.toml"),
                    "--event-log",
                    str(adapter_log),
                ],
                env=env,
                cwd=ROOT,
                stdout=subprocess.DEVNULL,
                stderr=open(tmp / "adapter.err", "wb"),
            )
        )

        def ready() -> bool:
            events = read_log(adapter_log)
            matched = [e for e in events if e["event"] == "subscribers"]
            return (
                any(e["event"] == "clock" for e in events)
                and bool(matched)
                and matched[-1]["base"] >= 1
                and matched[-1]["goal"] >= 1
            )

        wait_for(ready, 60, "clock sync and DDS matching")
        server.api("POST", f"/api/sessions/{sid}/start")
        time.sleep(1.0)  # the planner gets its goal and drives
        for _ in range(args.pauses):
            server.api("POST", f"/api/sessions/{sid}/pause")
            time.sleep(args.hold_s)
            server.api("POST", f"/api/sessions/{sid}/resume")
            time.sleep(args.hold_s)
        time.sleep(0.5)
    finally:
        for proc in procs:
            proc.terminate()
        for proc in procs:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
        server.stop()

    events, base = read_log(adapter_log), read_log(base_log)
    received = [e for e in base if e["event"] == "cmd"]
    published = [e for e in events if e["event"] == "cmd_vel"]
    stop, inside = [], []
    for i, e in enumerate(events):
        if e["event"] != "pause":
            continue
        zero = next((c for c in events[i:] if c["event"] == "cmd_vel"), None)
        if zero is None or zero["linear"] != 0 or zero["angular"] != 0:
            raise SystemExit("bench: a pause whose first command out was not a zero")
        inside.append(zero["wall_ns"] - e["arrived_ns"])
        at_base = next(
            (
                c
                for c in received
                if c["wall_ns"] >= e["arrived_ns"] and c["linear"] == 0 and c["angular"] == 0
            ),
            None,
        )
        if at_base is None:
            raise SystemExit("bench: a pause's zero never reached the base")
        stop.append(at_base["wall_ns"] - e["arrived_ns"])
    # The planner's commands are floats that rarely repeat (never a zero): one that the adapter
    # published once names its own publish.
    counts = Counter((p["linear"], p["angular"]) for p in published)
    sent_at = {
        (p["linear"], p["angular"]): p["wall_ns"]
        for p in published
        if (p["linear"] or p["angular"]) and counts[(p["linear"], p["angular"])] == 1
    }
    transport = [
        r["wall_ns"] - sent_at[(r["linear"], r["angular"])]
        for r in received
        if (r["linear"], r["angular"]) in sent_at
    ]
    if len(stop) < args.pauses * 0.9:
        raise SystemExit(f"bench: only {len(stop)} of {args.pauses} pauses reached the adapter")
    load = os.getloadavg()[0]
    print(
        f"robot pause: {len(stop)} pauses, {len(published)} commands; load average "
        f"{load:.1f} on {os.cpu_count()} cores; data in {tmp}"
    )
    print(summary("stop latency", stop))
    print(summary("adapter part", inside))
    print(summary("ROS transport", transport))
    ratio = statistics.median(stop) / max(1, statistics.median(transport))
    p99 = percentile(stop, 99) / NS_PER_MS
    print(
        f"stop latency / ROS transport (p50): {ratio:.2f}; target p99 < 50 ms: "
        f"{'met' if p99 < 50 else 'NOT met'} ({p99:.2f} ms)"
    )
    return 0 if p99 < 50 else 1


if __name__ == "__main__":
    sys.exit(main())
