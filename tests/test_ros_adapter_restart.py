"""The adapter across a server crash: the robot holds while the server is gone and goes on after
the experimenter resumes the rebuilt session (real DDS between processes, a real server killed
with SIGKILL and started again on the same port and data); a SIGTERM then stops the adapter and
leaves the robot standing."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

from server.process import ServerProcess, free_port
from tests.ros_helpers import ROOT, read_jsonl, ros_env, wait_for
from tests.servers import EXPERIMENTER_TOKEN
from tests.timeouts import TIMEOUT_SCALE, timeout

PARAMS = '[topics]\npose = "/odom"\npose_type = "odometry"\n'


def test_the_robot_holds_through_a_server_crash_and_goes_on_after_the_resume(tmp_path):
    data, port = tmp_path / "data", free_port()
    data.mkdir()

    def server() -> ServerProcess:
        return ServerProcess(
            data, time_scale=1.0, token=EXPERIMENTER_TOKEN, port=port, timeout_scale=TIMEOUT_SCALE
        ).start()

    first = server()
    # The default study: its first pause comes after 36 s, so the test sees only the crash.
    sid = first.api("POST", "/api/sessions", {"mode": "real", "seed": 2})["id"]
    token = first.api("GET", f"/api/sessions/{sid}/credentials")["robot_token"]
    (tmp_path / "params.toml").write_text(PARAMS)
    env = ros_env(tmp_path, 1)
    base_log, adapter_log = tmp_path / "base.jsonl", tmp_path / "adapter.jsonl"
    nodes = subprocess.Popen(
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
    adapter = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "server.cli",
            "ros-adapter",
            "--server",
            first.base_url,
            "--token",
            token,
            "--params",
            str(tmp_path / "params.toml"),
            "--event-log",
            str(adapter_log),
            "--json",
        ],
        env=env,
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=open(tmp_path / "adapter.err", "wb"),
    )
    second = None
    try:

        def ready() -> bool:
            matched = [e for e in read_jsonl(adapter_log) if e["event"] == "subscribers"]
            return (
                any(e["event"] == "clock" for e in read_jsonl(adapter_log))
                and bool(matched)
                and matched[-1]["base"] >= 1
                and matched[-1]["goal"] >= 1
            )

        wait_for(ready, 30, "clock sync and the ROS nodes matched")
        first.api("POST", f"/api/sessions/{sid}/start")
        wait_for(
            lambda: any(e["event"] == "cmd" and e["linear"] > 0.1 for e in read_jsonl(base_log)),
            10,
            "the robot driving",
        )
        time.sleep(1.0)
        killed = time.time_ns()
        first.kill()
        time.sleep(1.5)
        second = server()
        wait_for(
            lambda: sum(e["event"] == "welcome" for e in read_jsonl(adapter_log)) >= 2,
            20,
            "the adapter back in the session",
        )
        rejoined = [e for e in read_jsonl(adapter_log) if e["event"] == "welcome"][1]
        assert rejoined["phase"] in ("paused", "prompting")  # rebuilt, for the experimenter
        time.sleep(0.5)
        second.api("POST", f"/api/sessions/{sid}/resume")
        wait_for(
            lambda: any(
                e["event"] == "cmd" and e["linear"] > 0.1 and e["wall_ns"] > rejoined["wall_ns"]
                for e in read_jsonl(base_log)
            ),
            15,
            "the robot driving again",
        )
        time.sleep(0.3)
        stopped = time.time_ns()
        adapter.send_signal(signal.SIGTERM)  # as a launch file or systemd stops it
        out, _ = adapter.communicate(timeout=timeout(20))
        time.sleep(0.3)
    finally:
        for proc in (adapter, nodes):
            if proc.poll() is None:
                proc.terminate()
            proc.wait(timeout=10)
        for s in (first, second):
            if s is not None:
                s.stop()

    assert adapter.returncode == 0, (tmp_path / "adapter.err").read_text()[-2000:]
    result = json.loads(out.decode().strip().splitlines()[-1])
    assert result["reconnects"] >= 1 and result["faults"] == []
    assert result["stop_reason"] == "interrupted"
    log = read_jsonl(adapter_log)
    resumed = next(
        e["arrived_ns"]
        for e in log
        if e["event"] == "resume" and e["wall_ns"] > rejoined["wall_ns"]
    )
    base = read_jsonl(base_log)
    outage = [e for e in base if e["event"] == "cmd" and killed + 10**8 <= e["wall_ns"] < resumed]
    # Nothing but zeros from the crash to the resume, repeated at the hold rate (10 Hz).
    assert all(c["linear"] == 0 and c["angular"] == 0 for c in outage)
    assert len(outage) >= 3  # repeated (at hold_rate_hz), not sent once
    lights = [e for e in base if e["event"] == "light"]
    assert any(not e["g"] and killed <= e["wall_ns"] < resumed for e in lights)  # red
    assert lights[-1]["r"] == 1.0 and lights[-1]["wall_ns"] >= stopped  # red at the stop
    last = [e for e in base if e["event"] == "cmd" and e["wall_ns"] >= stopped]
    assert last and last[-1]["linear"] == last[-1]["angular"] == 0  # the robot left standing
    assert any(e["g"] == 1.0 and e["wall_ns"] >= resumed for e in lights)  # green after it
    # The planner got its goal again after the rejoin (the adapter had stopped the robot).
    goals = [e for e in log if e["event"] == "goal" and e["wall_ns"] > rejoined["wall_ns"]]
    assert goals and (goals[0]["x"], goals[0]["y"]) == (26.0, 16.0)
