"""Live stream health: rate, last message age, gaps, latency; silent streams are flagged; the
console's snapshots. In-process (tests/inproc.py): silence comes when the test moves the clock."""

from __future__ import annotations

import pytest

from tests.inproc import SECOND, running_app


@pytest.fixture
def app(tmp_path):
    with running_app(tmp_path / "data") as app:
        yield app


def test_stream_health_shows_rates_gaps_and_silence(app):
    sid, creds = app.session("vr")
    world = app.connect("world", creds["world_token"])
    world.send(
        {
            "type": "announce",
            "streams": [
                {"name": "robot_pose", "kind": "robot_pose", "rate_hz": 60},
                {"name": "gaze", "kind": "gaze", "rate_hz": 120},
            ],
        }
    )
    world.send({"type": "clock", "offset": 1_500_000, "rtt": 200_000, "drift_ppm": 0.0})
    t = app.clock.now() - 1_500_000  # on the world's clock: captured exactly now
    world.send(
        {
            "type": "frames",
            "frames": [
                {
                    "stream": "robot_pose",
                    "seq": seq,
                    "t": t,
                    "data": {"x": 0.0, "y": 0.0, "yaw": 0.0},
                }
                for seq in [0, 1, 2, 5, 6, 10]
            ],
        }
    )
    world.ping()  # the frames before it have been handled
    health = app.api("GET", f"/api/sessions/{sid}/streams")
    pose = next(s for s in health["streams"] if s["stream"] == "robot_pose")
    gaze = next(s for s in health["streams"] if s["stream"] == "gaze")
    assert (pose["count"], pose["gaps"], pose["missing"]) == (6, 2, 5)
    assert pose["rate_hz"] == 3.0  # 6 frames in the last 2 s of session time
    assert pose["latency_ms_median"] == pose["latency_ms_p99"] == 0.0
    assert pose["last_age_ms"] == 0.0 and not pose["silent"]
    assert gaze["silent"] and gaze["count"] == 0  # announced, never sent
    (client,) = health["clients"]
    assert client["role"] == "world" and client["clock_synced"] and client["offset_ms"] == 1.5
    assert health["recorder"]["messages"] >= 6
    app.clock.advance(SECOND)  # exactly 1 s: not yet silent
    pose = app.api("GET", f"/api/sessions/{sid}/streams")["streams"][0]
    assert not pose["silent"] and pose["last_age_ms"] == 1000.0
    app.clock.advance(1)
    pose = app.api("GET", f"/api/sessions/{sid}/streams")["streams"][0]
    assert pose["silent"] and pose["rate_hz"] == 3.0
    app.clock.advance(SECOND)  # out of the 2 s window
    assert app.api("GET", f"/api/sessions/{sid}/streams")["streams"][0]["rate_hz"] == 0.0


def test_a_console_connects_and_gets_state_and_live_snapshots(app):
    sid, _ = app.session("vr")
    console = app.console(sid)
    assert console.welcome["role"] == "console" and console.welcome["state"]["phase"] == "idle"
    snapshot = console.expect("world")  # ten times a second, even with nothing streaming
    assert snapshot["map_version"] == 0 and snapshot["robot"] is None
    (console_info,) = snapshot["clients"]
    heard = console_info.pop("last_heard_ms")
    assert console_info == {
        "role": "console",
        "client": "inproc",
        "clock_synced": False,
        "offset_ms": 0.0,
        "rtt_ms": None,
        "drift_ppm": 0.0,
    }
    assert 0 <= heard < 5000  # real ms since its hello
    app.api("POST", f"/api/sessions/{sid}/start")
    assert console.expect("log", kind="task_started")["data"]["task_index"] == 0
    assert console.expect("state")["state"]["phase"] == "running"


def test_a_new_occupancy_map_bumps_the_version_and_is_served_by_rest(app):
    sid, creds = app.session("real")
    robot = app.connect("robot", creds["robot_token"])
    robot.send({"type": "announce", "streams": [{"name": "map", "kind": "occupancy"}]})
    grid = {
        "resolution": 0.5,
        "width": 2,
        "height": 1,
        "origin": {"x": 0, "y": 0, "yaw": 0},
        "data": [0, 100],
    }
    robot.send(
        {
            "type": "frames",
            "frames": [{"stream": "map", "seq": 0, "t": app.clock.now(), "data": grid}],
        }
    )
    robot.ping()
    served = app.api("GET", f"/api/sessions/{sid}/map")
    assert served == {"version": 1, "occupancy": grid}
    console = app.console(sid)
    snapshot = console.expect("world")
    assert snapshot["map_version"] == 1 and "map" not in snapshot["streams"]


def test_the_health_rings_keep_the_latest_receive_times_and_latencies_past_their_size():
    from protocol.messages import Role, StreamKind
    from server.runner import _LATENCIES, _RECENT, StreamStats

    stats = StreamStats("gaze", StreamKind.GAZE, Role.WORLD)
    period = SECOND // 120
    n = 3 * _RECENT + 17  # the rings wrap: what they report is the latest frames only
    for i in range(n):
        received = i * period
        stats.add(i, received, received - (i % 1000) * 1000)  # latency i % 1000 us
    now = (n - 1) * period
    report = stats.report(now)
    in_window = sum(1 for i in range(n - _RECENT, n) if now - i * period <= 2 * SECOND)
    assert report.count == n and report.rate_hz == round(in_window / 2.0, 2)
    assert 119 <= report.rate_hz <= 121
    latest = sorted((i % 1000) * 1000 for i in range(n - _LATENCIES, n))
    assert report.latency_ms_median == round(latest[len(latest) // 2] / 1e6, 3)
    assert report.latency_ms_p99 == round(latest[int(0.99 * (len(latest) - 1))] / 1e6, 3)
    assert report.gaps == 0 and not report.silent
