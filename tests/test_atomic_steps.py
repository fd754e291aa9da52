"""Atomic steps (issue 10): a commit that fails leaves the session as it was before the event.

In-process (tests/inproc.py), with a fault injected into the real database's commits: for an
answer, a tick and an experimenter control. Nothing is sent or recorded, the sender is told, the
failure is logged, and once storage is back the next event commits normally.
"""

from __future__ import annotations

import json
import logging

import pytest
from mcap.reader import make_reader

from tests.inproc import RATINGS, CommitFaults, running_app


@pytest.fixture
def app(tmp_path):
    with running_app(tmp_path / "data") as app:
        yield app


def recorded(path: str, topic: str) -> list[dict]:
    with open(path, "rb") as handle:
        return [json.loads(m.data) for _, _, m in make_reader(handle).iter_messages(topics=[topic])]


def test_an_answer_whose_commit_fails_is_not_taken_and_a_resend_is(app, caplog):
    sid, creds = app.session("vr", seed=4)
    world = app.connect("world", creds["world_token"])
    app.api("POST", f"/api/sessions/{sid}/start")
    app.to_next_deadline(sid)
    prompt = world.expect("pause")["prompt"]
    faults = CommitFaults(app.hub.db)
    faults.fail = 1
    answer = {
        "type": "answer",
        "prompt_id": prompt["id"],
        "ratings": RATINGS,
        "tapped_at": app.clock.now(),
    }
    runner = app.hub.runner(sid)
    before = runner.state
    with caplog.at_level(logging.ERROR, logger="sean_together.runner"):
        world.send(answer)
        error = world.expect("error")
    assert (error["code"], error["ref"]) == ("internal", "answer")
    assert faults.failed == ["answer"]
    assert any("commit of answer" in r.getMessage() for r in caplog.records)
    assert runner.state is before  # exactly the state before the event
    assert world.quiet(0.1) == []  # no prompt_closed, no resume, no ack
    prompts = app.api("GET", f"/api/sessions/{sid}/prompts")
    assert [(p["outcome"], p["answers"]) for p in prompts] == [(None, [])]
    assert "answer" not in [e["kind"] for e in app.api("GET", f"/api/sessions/{sid}/events")]
    # Storage is back: the client's resent answer is taken, once.
    world.send(answer)
    # Acknowledged first (the message the client waits for), then the prompt's close.
    assert world.recv()["type"] == "answer_ack"
    assert world.seen[-1] == {"type": "answer_ack", "prompt_id": prompt["id"], "duplicate": False}
    assert world.expect("prompt_closed")["outcome"] == "answered"
    prompts = app.api("GET", f"/api/sessions/{sid}/prompts")
    assert prompts[0]["outcome"] == "answered" and len(prompts[0]["answers"]) == 3
    app.api("POST", f"/api/sessions/{sid}/end")
    answers = recorded(app.api("GET", f"/api/sessions/{sid}")["recording"], "/protocol/answers")
    assert [(a["prompt_id"], a["duplicate"]) for a in answers] == [(prompt["id"], False)]


def test_a_tick_whose_commit_fails_pauses_nobody_and_is_retried(app, caplog):
    sid, creds = app.session("vr", seed=4)
    world = app.connect("world", creds["world_token"])
    robot = app.connect("robot", creds["robot_token"])
    app.api("POST", f"/api/sessions/{sid}/start")
    world.expect("behaviour")
    robot.expect("behaviour")
    faults = CommitFaults(app.hub.db)
    faults.fail = 10**9  # until storage comes back
    with caplog.at_level(logging.ERROR, logger="sean_together.runner"):
        app.to_next_deadline(sid)
        app.wait_for(lambda: len(faults.failed) >= 3, what="three failed ticks")
        assert world.quiet(0.05) == [] and robot.quiet(0.05) == []
        assert app.state(sid)["phase"] == "running"
        assert app.api("GET", f"/api/sessions/{sid}/prompts") == []
        faults.fail = 0  # storage is back: the next retry commits, the pause reaches both
        pause = world.expect("pause")
    assert len(faults.failed) >= 3 and set(faults.failed) == {"tick"}
    assert sum("commit of tick" in r.getMessage() for r in caplog.records) == len(faults.failed)
    assert pause["prompt"]["id"] == "p0001"
    assert robot.expect("pause")["prompt"] is None
    assert [p["prompt_id"] for p in app.api("GET", f"/api/sessions/{sid}/prompts")] == ["p0001"]
    app.api("POST", f"/api/sessions/{sid}/end")
    effects = recorded(app.api("GET", f"/api/sessions/{sid}")["recording"], "/protocol/effects")
    assert [e["kind"] for e in effects].count("pause") == 1


def test_a_control_whose_commit_fails_gets_503_and_changes_nothing(app):
    sid, creds = app.session("real", seed=4)
    robot = app.connect("robot", creds["robot_token"])
    app.api("POST", f"/api/sessions/{sid}/start")
    robot.expect("behaviour")
    faults = CommitFaults(app.hub.db)
    faults.fail = 1
    detail = app.api("POST", f"/api/sessions/{sid}/pause", status=503)["detail"]
    assert detail == "storage_unavailable"
    assert app.state(sid)["phase"] == "running" and robot.quiet(0.05) == []
    events = [e["kind"] for e in app.api("GET", f"/api/sessions/{sid}/events")]
    assert "pause" not in events
    # A note fails the same way, then everything works again.
    faults.fail = 1
    assert (
        app.api("POST", f"/api/sessions/{sid}/notes", {"text": "x"}, status=503)["detail"]
        == "storage_unavailable"
    )
    assert app.api("POST", f"/api/sessions/{sid}/pause")["state"]["phase"] == "paused"
    assert robot.expect("pause")["reason"] == "experimenter"
    events = app.api("GET", f"/api/sessions/{sid}/events")
    assert [e["seq"] for e in events] == list(range(len(events)))  # no gap, no hole
    assert [e["kind"] for e in events].count("pause") == 1


def test_a_client_whose_connection_note_fails_keeps_its_connection(app):
    sid, creds = app.session("vr")
    faults = CommitFaults(app.hub.db)
    faults.fail = 2  # the client_connected note and the presence event
    world = app.connect("world", creds["world_token"])
    assert faults.failed == ["client_connected", "presence"]
    world.ping()  # still served
    app.api("POST", f"/api/sessions/{sid}/start")
    assert world.expect("task_started")["task_index"] == 0


def test_a_value_the_database_cannot_hold_fails_the_commit_not_the_session(app):
    """A real commit failure, no injected fault: a tap time beyond SQLite's int64. (Stricter
    parsing may refuse it before it reaches the database: `invalid_message`; either way the
    connection lives, nothing is stored and the prompt stays open for the good answer.)"""
    sid, creds = app.session("vr", seed=4)
    world = app.connect("world", creds["world_token"])
    app.api("POST", f"/api/sessions/{sid}/start")
    app.tick(sid)
    prompt = world.expect("pause")["prompt"]
    world.send(
        {"type": "answer", "prompt_id": prompt["id"], "ratings": RATINGS, "tapped_at": 2**70}
    )
    assert world.expect("error")["code"] in ("internal", "invalid_message")
    assert app.hub.runner(sid).state.prompt.id == prompt["id"]
    world.send(
        {
            "type": "answer",
            "prompt_id": prompt["id"],
            "ratings": RATINGS,
            "tapped_at": app.clock.now(),
        }
    )
    assert world.expect("answer_ack", prompt_id=prompt["id"])["duplicate"] is False
    (stored,) = app.api("GET", f"/api/sessions/{sid}/prompts")
    assert stored["outcome"] == "answered" and len(stored["answers"]) == 3
