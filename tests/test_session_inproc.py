"""Whole sessions in-process (tests/inproc.py): the real app, database and recorder on a manual
clock, with world, robot and phone clients over TestClient websockets. What the live-server tests
check at 60x in tens of seconds, here in well under a second of session work each."""

from __future__ import annotations

import json
from collections import Counter

import pytest
from mcap.reader import make_reader

from protocol.engine import EVENT_ADAPTER, Engine, Phase
from protocol.study import default_study_text, parse_study
from server.clock import ManualClock
from tests.inproc import RATINGS, SECOND, running_app

BEHAVIOURS = ("nav_stack", "spinning", "wrong_way")


@pytest.fixture
def app(tmp_path):
    with running_app(tmp_path / "data") as app:
        yield app


def answer_open_prompt(app, sid, answerer, kind: str) -> str:
    """Answer the prompt that is open now, as the answering client; return its id."""
    prompt_id = app.hub.runner(sid).state.prompt.id
    message = answerer.expect(kind)
    shown = message["prompt"]
    assert shown["id"] == prompt_id
    answerer.send(
        {
            "type": "answer",
            "prompt_id": prompt_id,
            "ratings": RATINGS,
            "tapped_at": app.clock.now() - 5_000_000,
        }
    )
    assert answerer.expect("answer_ack", prompt_id=prompt_id)["duplicate"] is False
    return prompt_id


def tick_until_prompt(app, sid) -> None:
    while app.hub.runner(sid).state.phase is not Phase.PROMPTING:
        app.tick(sid)


def run_session(app, mode: str) -> tuple[str, dict]:
    """A whole session: tasks 1-3 end at the goal after two prompts, task 4 at its time limit
    with every prompt answered; the robot reports the goals."""
    sid, creds = app.session(mode, seed=11, participant_code="SIM")
    answerer_role = "world" if mode == "vr" else "phone"
    world = app.connect("world", creds["world_token"])
    robot = app.connect("robot", creds["robot_token"])
    phone = app.connect("phone", creds["phone_token"])
    answerer = world if mode == "vr" else phone
    kind = "pause" if mode == "vr" else "prompt"
    robot.send({"type": "announce", "streams": [{"name": "robot_pose", "kind": "robot_pose"}]})
    robot.send(
        {
            "type": "frames",
            "frames": [
                {
                    "stream": "robot_pose",
                    "seq": n,
                    "t": app.clock.now(),
                    "data": {"x": float(n), "y": 0.0, "yaw": 0.0},
                }
                for n in range(5)
            ],
        }
    )
    robot.ping()
    app.api("POST", f"/api/sessions/{sid}/start")
    answered = []
    for task in range(4):
        robot.expect("task_started", task_index=task)
        while True:
            state = app.hub.runner(sid).state
            if state.task_index != task or state.phase is Phase.ENDED:
                break
            if state.phase is Phase.PROMPTING:
                answered.append(answer_open_prompt(app, sid, answerer, kind))
                if task < 3 and len(answered) % 2 == 0:
                    robot.send({"type": "goal_reached", "task_index": task, "t": app.clock.now()})
                    robot.expect("task_ended", task_index=task)
            else:
                app.tick(sid)
    for client in (world, robot, phone):
        client.expect("session_ended")
    return sid, {
        "answered": answered,
        "world": world,
        "robot": robot,
        "phone": phone,
        "answerer": answerer_role,
    }


@pytest.mark.parametrize("mode", ["vr", "real"])
def test_a_whole_session_answers_every_prompt_once_and_its_log_replays(app, mode):
    sid, run = run_session(app, mode)
    final = app.api("GET", f"/api/sessions/{sid}")
    assert final["status"] == "ended" and final["ended_reason"] == "completed"

    prompts = app.api("GET", f"/api/sessions/{sid}/prompts")
    assert [p["prompt_id"] for p in prompts] == run["answered"]
    assert all(p["outcome"] == "answered" for p in prompts)
    for p in prompts:
        assert sorted(a["question_id"] for a in p["answers"]) == [
            "competence",
            "intention",
            "surprise",
        ]
        assert {a["role"] for a in p["answers"]} == {run["answerer"]}
        assert all(a["tapped_at_ns"] == a["received_at_ns"] - 5_000_000 for a in p["answers"])
    assert len(prompts) > 10  # the last task ran its 240 s to the limit

    # The event log alone rebuilds the final state.
    events = app.api("GET", f"/api/sessions/{sid}/events")
    assert [e["seq"] for e in events] == list(range(len(events)))
    study = parse_study(default_study_text())
    state = Engine.replay(
        study,
        final["seed"],
        [EVENT_ADAPTER.validate_python(e["payload"]) for e in events if e["engine"]],
    ).state
    assert state.phase is Phase.ENDED and state.prompt_count == len(prompts)
    assert state.active == final["state"]["active"] and state.task_index == 3
    ends = [e["payload"]["kind"] for e in events if e["kind"] == "goal_reached"]
    assert len(ends) == 3

    # Who heard what: the phone never a behaviour, the robot never a question.
    for message in run["phone"].seen:
        assert not any(name in json.dumps(message) for name in BEHAVIOURS), message
    robot_kinds = Counter(m["type"] for m in run["robot"].seen)
    assert not {"prompt", "answer_ack", "state"} & set(robot_kinds)
    assert robot_kinds["pause"] == len(prompts) and robot_kinds["task_started"] == 4
    assert all(m["prompt"] is None for m in run["robot"].seen if m["type"] == "pause")
    world_pauses = [m for m in run["world"].seen if m["type"] == "pause"]
    assert all((m["prompt"] is not None) == (mode == "vr") for m in world_pauses)

    # The recording has every protocol message and every frame.
    with open(final["recording"], "rb") as handle:
        reader = make_reader(handle)
        counts = {
            reader.get_summary().channels[cid].topic: n
            for cid, n in reader.get_summary().statistics.channel_message_counts.items()
        }
        kinds = Counter(
            json.loads(m.data)["kind"]
            for _, _, m in reader.iter_messages(topics=["/protocol/effects"])
        )
    assert counts["/protocol/prompts"] == counts["/protocol/answers"] == len(prompts)
    assert counts["/world/robot_pose"] == 5
    assert kinds["task_started"] == kinds["task_ended"] == 4 and kinds["session_ended"] == 1


def test_a_stopped_server_rebuilds_the_session_from_its_log_and_it_goes_on(tmp_path):
    data = tmp_path / "data"
    with running_app(data) as first:
        sid, creds = first.session("vr", seed=9)
        world = first.connect("world", creds["world_token"])
        first.api("POST", f"/api/sessions/{sid}/start")
        answered = []
        for _ in range(2):
            tick_until_prompt(first, sid)
            answered.append(answer_open_prompt(first, sid, world, "pause"))
        first.clock.advance(SECOND)
        before = first.state(sid)
        assert before["phase"] == "running"
        stopped_at = first.clock.now()
    with running_app(data, clock=ManualClock(start=stopped_at + 3600 * SECOND)) as again:
        state = again.state(sid)
        assert (state["phase"], state["task_index"], state["prompts_answered"]) == ("paused", 0, 2)
        # Paused at its last logged event (the world's leaving, as the server stopped): the
        # hour the server was down is not active time.
        assert state["active"] == before["active"] == 49 * SECOND
        events = again.api("GET", f"/api/sessions/{sid}/events")
        assert events[-1]["kind"] == "recovered" and not events[-1]["engine"]
        assert [e["seq"] for e in events] == list(range(len(events)))
        prompts = again.api("GET", f"/api/sessions/{sid}/prompts")
        assert [p["prompt_id"] for p in prompts if p["outcome"] == "answered"] == answered
        world = again.connect("world", creds["world_token"])
        assert world.expect("pause")["reason"] == "experimenter"  # the catch-up
        again.api("POST", f"/api/sessions/{sid}/resume")
        world.expect("resume")
        tick_until_prompt(again, sid)
        later = answer_open_prompt(again, sid, world, "pause")
        assert int(later[1:]) == int(answered[-1][1:]) + 1
        again.api("POST", f"/api/sessions/{sid}/end")
    parts = sorted(p.name for p in (data / "recordings").glob(f"{sid}*.mcap"))
    assert parts == [f"{sid}.1.mcap", f"{sid}.mcap"]


def test_a_session_that_cannot_be_rebuilt_keeps_its_data_and_the_others_come_back(tmp_path, caplog):
    """One damaged row (here: its study text no longer parses) must not stop the server."""
    from sqlalchemy import update

    from storage.db import Database, SessionRow

    data = tmp_path / "data"
    with running_app(data) as first:
        good, _ = first.session("vr", seed=3)
        bad, _ = first.session("vr", seed=4)
        first.api("POST", f"/api/sessions/{good}/start")
    db = Database(f"sqlite:///{data / 'sean-together.db'}")
    with db.engine.begin() as connection:
        connection.execute(
            update(SessionRow).where(SessionRow.id == bad).values(study_toml="not = [a study")
        )
    db.close()
    with caplog.at_level("ERROR", logger="sean_together.hub"), running_app(data) as again:
        assert again.state(good)["phase"] == "paused"  # rebuilt and paused for the experimenter
        assert again.api("GET", f"/api/sessions/{bad}")["id"] == bad  # its record is there
        again.api("POST", f"/api/sessions/{bad}/start", status=409)  # but it does not run
    assert any(
        bad in r.getMessage() and "cannot be rebuilt" in r.getMessage() for r in caplog.records
    )
    db = Database(f"sqlite:///{data / 'sean-together.db'}")
    assert db.get_session(session_id=bad).study_toml == "not = [a study"  # left as stored
    db.close()
