"""What the console reads from the session state instead of recomputing it (issue 11): the next
scheduled point and the controls allowed now; and the heartbeat that marks a silent client away.
In-process (tests/inproc.py), on a manual clock."""

from __future__ import annotations

import pytest

from tests.inproc import SECOND, Closed, running_app
from tests.studies import study_toml


@pytest.fixture
def app(tmp_path):
    with running_app(tmp_path / "data") as app:
        yield app


def console_state(app, sid) -> dict:
    return app.api("GET", f"/api/sessions/{sid}")["state"]


def test_the_state_says_what_comes_next_and_which_controls_the_engine_takes(app):
    study = app.api("POST", "/api/studies", text=study_toml(prompt={"timeout_s": 30.0}))["id"]
    sid, creds = app.session("real", study_id=study)
    phone = app.connect("phone", creds["phone_token"])
    state = console_state(app, sid)
    assert state["next"] is None and state["controls"] == ["start", "end", "abort"]
    started_at = app.clock.now()
    app.api("POST", f"/api/sessions/{sid}/start")
    state = console_state(app, sid)
    assert state["next"] == {
        "kind": "pause",
        "at_active": 36 * SECOND,
        "due": started_at + 36 * SECOND,
        "task_index": 0,
    }
    assert state["controls"] == ["pause", "next-task", "end", "abort"]
    app.tick(sid)
    opened = app.clock.now()
    state = console_state(app, sid)
    assert state["next"] == {
        "kind": "prompt_timeout",
        "at_active": 36 * SECOND,
        "due": opened + 30 * SECOND,
        "task_index": 0,
    }
    assert state["controls"] == ["skip", "next-task", "end", "abort"]
    app.api("POST", f"/api/sessions/{sid}/skip")
    assert console_state(app, sid)["next"]["kind"] == "switch"
    assert console_state(app, sid)["next"]["at_active"] == 40 * SECOND
    paused = app.api("POST", f"/api/sessions/{sid}/pause")["state"]
    assert paused["next"] is None and paused["controls"] == ["resume", "next-task", "end", "abort"]
    # Never a participant's: the phone's state and the world's carry no schedule.
    assert all(
        m["state"]["next"] is None and m["state"]["controls"] == []
        for m in phone.seen
        if m["type"] in ("state", "welcome")
    )
    world = app.connect("world", creds["world_token"])
    assert world.welcome["state"]["next"] is None and world.welcome["state"]["controls"] == []
    # The console's live `state` messages carry them too.
    console = app.console(sid)
    assert console.welcome["state"]["controls"] == paused["controls"]
    app.api("POST", f"/api/sessions/{sid}/resume")
    assert console.expect("state")["state"]["next"]["kind"] == "switch"
    app.api("POST", f"/api/sessions/{sid}/end")
    assert console_state(app, sid)["controls"] == []


def test_a_silent_client_is_closed_with_4410_and_marked_away(tmp_path):
    # 1 s: the robot's pings every 50 ms are far inside it even on a loaded machine.
    with running_app(tmp_path / "data", client_timeout_s=1.0) as app:
        sid, creds = app.session("real")
        phone = app.connect("phone", creds["phone_token"])
        console = app.console(sid)
        talker = app.connect("robot", creds["robot_token"])
        app.wait_for(lambda: app.hub.runner(sid).state.answerer_connected, what="phone there")
        with pytest.raises(Closed) as info:
            for _ in range(100):
                talker.ping()  # the robot keeps talking, every 50 ms
                phone.quiet(0.05)
        assert info.value.code == 4410
        runner = app.hub.runner(sid)
        assert not runner.state.answerer_connected and runner.phone is None
        assert runner.robot is not None  # still here: it kept talking
        events = app.api("GET", f"/api/sessions/{sid}/events")
        assert [e["payload"]["role"] for e in events if e["kind"] == "client_disconnected"] == [
            "phone"
        ]
        console.ping()  # consoles are never closed for silence
        talker.ping()
        clients = {c["role"]: c for c in app.api("GET", f"/api/sessions/{sid}/streams")["clients"]}
        assert set(clients) == {"robot", "console"} and clients["robot"]["last_heard_ms"] < 1000
