"""The adapter without a server, on real DDS: the robot holds; a SIGTERM stops it cleanly."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from tests.conftest import timeout

ROOT = Path(__file__).resolve().parent.parent


def test_an_unreachable_server_holds_the_robot_and_sigterm_stops_with_a_zero(tmp_path):
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               ROS_DOMAIN_ID=str(30 + (os.getpid() + 23) % 60),
               ROS_LOG_DIR=str(tmp_path / "roslog"), PYTHONPATH=str(ROOT))
    listener_log, adapter_log = tmp_path / "listener.jsonl", tmp_path / "adapter.jsonl"
    listener = subprocess.Popen([sys.executable, "-m", "tests.ros_nodes", "listener", "--log",
                                 str(listener_log)], env=env, cwd=ROOT)
    adapter = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "ros-adapter", "--server", "http://127.0.0.1:9",
         "--token", "no-server-here", "--event-log", str(adapter_log), "--json"],
        env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + timeout(30)
        while time.monotonic() < deadline:  # the base's subscriber matched, and 2 s of holding
            matched = [json.loads(line) for line in adapter_log.read_text().splitlines()
                       if '"subscribers"' in line] if adapter_log.exists() else []
            if matched and matched[-1]["base"] >= 1:
                break
            time.sleep(0.1)
        time.sleep(2.0)
        signalled = time.time_ns()
        adapter.send_signal(signal.SIGTERM)
        out, _ = adapter.communicate(timeout=timeout(10))
        time.sleep(0.5)
    finally:
        for proc in (adapter, listener):
            if proc.poll() is None:
                proc.terminate()
            proc.wait(timeout=10)
    assert adapter.returncode == 0
    assert json.loads(out.decode().strip().splitlines()[-1])["stop_reason"] == "interrupted"
    cmds = [e for e in map(json.loads, listener_log.read_text().splitlines())
            if e["event"] == "cmd"]
    assert cmds and all(c["linear"] == 0 and c["angular"] == 0 for c in cmds)
    held = [c for c in cmds if signalled - 2 * 10**9 <= c["wall_ns"] < signalled]
    assert 10 <= len(held) <= 30  # the zero repeated at hold_rate_hz (10 Hz) while it waits
    assert any(c["wall_ns"] >= signalled for c in cmds), "no zero velocity at the stop"
