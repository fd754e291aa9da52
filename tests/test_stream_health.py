"""Live stream health: rate, last message age, gaps, latency; silent streams are flagged."""

from __future__ import annotations

import asyncio

from tests.wsclient import Client


async def test_stream_health_shows_rates_gaps_and_silence(live_server):
    sid = live_server.api("POST", "/api/sessions", {"mode": "vr"})["id"]
    creds = live_server.api("GET", f"/api/sessions/{sid}/credentials")
    world = await Client.open(live_server.ws_url, role="world", token=creds["world_token"])
    await world.send({"type": "announce", "streams": [
        {"name": "robot_pose", "kind": "robot_pose", "rate_hz": 60},
        {"name": "gaze", "kind": "gaze", "rate_hz": 120}]})
    await world.send({"type": "clock", "offset": 1_500_000, "rtt": 200_000, "drift_ppm": 0.0})
    server_now = live_server.api("GET", "/api/health", auth=False)["server_time"]
    frames = [{"stream": "robot_pose", "seq": seq, "t": server_now - 1_500_000,
               "data": {"x": 0.0, "y": 0.0, "yaw": 0.0}} for seq in [0, 1, 2, 5, 6, 10]]
    await world.send({"type": "frames", "frames": frames})
    await world.send({"type": "ping", "id": 1, "t0": 0})
    await world.expect("pong")  # the frames before it have been handled
    health = live_server.api("GET", f"/api/sessions/{sid}/streams")
    pose = next(s for s in health["streams"] if s["stream"] == "robot_pose")
    gaze = next(s for s in health["streams"] if s["stream"] == "gaze")
    assert (pose["count"], pose["gaps"], pose["missing"]) == (6, 2, 5)
    assert pose["rate_hz"] == 3.0  # 6 frames in the last 2 s of session time
    assert pose["latency_ms_median"] is not None and pose["latency_ms_median"] >= 0
    assert gaze["silent"] and gaze["count"] == 0  # announced, never sent
    (client,) = health["clients"]
    assert client["role"] == "world" and client["clock_synced"] and client["offset_ms"] == 1.5
    # 1 s of session time is 25 ms at x40: the robot stream goes silent.
    await asyncio.sleep(0.2)
    pose = next(s for s in live_server.api("GET", f"/api/sessions/{sid}/streams")["streams"]
                if s["stream"] == "robot_pose")
    assert pose["silent"] and pose["last_age_ms"] > 1000


async def test_a_console_connects_and_gets_state_and_live_snapshots(live_server):
    sid = live_server.api("POST", "/api/sessions", {"mode": "vr"})["id"]
    from tests.wsclient import Client as _Client
    from websockets.asyncio.client import connect

    ws = await connect(f"{live_server.ws_url}?session={sid}")
    console = _Client(ws)
    await console.send({"type": "hello", "version": 1, "role": "console",
                        "token": live_server.token})
    welcome = await console.expect("welcome")
    assert welcome["role"] == "console" and welcome["state"]["phase"] == "idle"
    snapshot = await console.expect("world")  # ten times a second, even with nothing streaming
    assert snapshot["map_version"] == 0 and snapshot["clients"] == [
        {"role": "console", "client": "", "clock_synced": False, "offset_ms": 0.0,
         "rtt_ms": None, "drift_ppm": 0.0}]
    live_server.api("POST", f"/api/sessions/{sid}/start")
    assert (await console.expect("log", kind="task_started"))["data"]["task_index"] == 0
    assert (await console.expect("state"))["state"]["phase"] == "running"
