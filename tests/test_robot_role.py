"""The robot role (docs/robot.md), against a real server with real websocket clients."""

from __future__ import annotations

import asyncio
import json
import math

import pytest
from mcap.reader import make_reader
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from tests.servers import LiveServer
from tests.studies import study_toml
from tests.timeouts import timeout
from tests.wsclient import RATINGS, Client, now_ns

NEVER_TO_ROBOT = {"prompt", "answer_ack", "state"}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """One server for the module (a session per test): x40, the first pause 0.9 s after start."""
    data = tmp_path_factory.mktemp("robot")
    live = LiveServer(data, time_scale=40.0).start()
    yield live
    live.stop()


def study(server, overrides: dict[str, object]) -> str:
    return server.api("POST", "/api/studies", text_body=study_toml(overrides))["id"]


def new_session(server, mode: str, *, slow: bool = False) -> tuple[str, dict]:
    """At x40 the first pause comes 0.9 s after the start; the next one 0.85 s after its resume
    (a 30 s after-pause), or, `slow`, not for 10 s (what a test must do in between is not a race
    on a loaded machine)."""
    if slow:
        study_id = study(server, {"behaviours.nav_stack.duration_s": 400.0})
    else:
        study_id = study(
            server,
            {
                "behaviours.spinning.duration_s": 60.0,
                "behaviours.wrong_way.duration_s": 60.0,
                "pauses.after_s": 30.0,
            },
        )
    sid = server.api("POST", "/api/sessions", {"mode": mode, "seed": 5, "study_id": study_id})["id"]
    return sid, server.api("GET", f"/api/sessions/{sid}/credentials")


class Recorded(Client):
    """A client that keeps every message it reads, to check what it was never sent."""

    seen: list[dict]

    async def recv(self, seconds: float = 5.0) -> dict:
        message = await super().recv(seconds)
        self.__dict__.setdefault("seen", []).append(message)
        return message


async def open_console(server, sid: str) -> Client:
    console = Client(await connect(f"{server.ws_url}?session={sid}"))
    await console.send({"type": "hello", "version": 1, "role": "console", "token": server.token})
    await console.expect("welcome")
    return console


def status(**fields) -> dict:
    return {
        "type": "robot_status",
        "light": "green",
        "behaviour": "nav_stack",
        "paused": False,
        "task_index": 0,
        "distance_to_start": 0.25,
        "distance_to_goal": 28.8,
        "t": now_ns(),
        **fields,
    }


async def closed_code(client: Client) -> int:
    try:
        while True:
            await client.recv(10)
    except ConnectionClosed as exc:
        return exc.rcvd.code


async def test_the_robot_has_its_own_token_and_the_roles_do_not_mix(server):
    sid, creds = new_session(server, "vr")
    assert {"world_token", "robot_token", "phone_token"} <= set(creds)
    assert len({creds["world_token"], creds["robot_token"], creds["phone_token"]}) == 3
    robot = await Client.open(server.ws_url, role="robot", token=creds["robot_token"])
    assert robot.welcome["role"] == "robot" and robot.welcome["session_id"] == sid
    for role, token in [
        ("robot", creds["world_token"]),
        ("world", creds["robot_token"]),
        ("robot", creds["phone_token"]),
    ]:
        client = await Client.open(server.ws_url, role=role, token=token, hello=False)
        await client.send({"type": "hello", "version": 1, "role": role, "token": token})
        assert await closed_code(client) == 4403, (role, token)
    # A robot may not answer; a second robot replaces the first.
    await robot.send(
        {"type": "answer", "prompt_id": "p0001", "ratings": RATINGS, "tapped_at": now_ns()}
    )
    error = await robot.expect("error")
    assert (error["code"], error["ref"]) == ("not_allowed_for_role", "answer")
    again = await Client.open(server.ws_url, role="robot", token=creds["robot_token"])
    assert await closed_code(robot) == 4409
    await again.close()


async def test_in_vr_the_robot_hears_the_schedule_and_never_a_question(server):
    sid, creds = new_session(server, "vr")
    world = await Client.open(server.ws_url, role="world", token=creds["world_token"])
    robot = await Recorded.open(server.ws_url, role="robot", token=creds["robot_token"])
    assert robot.welcome["state"]["prompt"] is None
    server.api("POST", f"/api/sessions/{sid}/start")
    started = await robot.expect("task_started")
    assert (started["task_index"], started["start"]["x"], started["goal"]["x"]) == (0, 2.0, 26.0)
    assert (await robot.expect("behaviour"))["behaviour"] == "nav_stack"
    pause = await robot.expect("pause")
    assert pause["reason"] == "prompt" and pause["prompt"] is None
    world_pause = await world.expect("pause")
    assert world_pause["prompt"]["id"]  # the world shows the questions, the robot stops
    prompt_id = world_pause["prompt"]["id"]
    await world.send(
        {"type": "answer", "prompt_id": prompt_id, "ratings": RATINGS, "tapped_at": now_ns()}
    )
    await world.expect("answer_ack", prompt_id=prompt_id)
    closed = await robot.expect("prompt_closed")
    assert (closed["prompt_id"], closed["outcome"]) == (prompt_id, "answered")
    await robot.expect("resume")
    # An experimenter pause reaches the robot too, and its resume.
    server.api("POST", f"/api/sessions/{sid}/pause")
    assert (await robot.expect("pause"))["reason"] in ("experimenter", "prompt")
    server.api("POST", f"/api/sessions/{sid}/end")
    assert (await robot.expect("task_ended"))["reason"] == "session_ended"
    assert (await robot.expect("session_ended"))["reason"] == "experimenter"
    assert await closed_code(robot) == 1000
    kinds = {m["type"] for m in robot.seen}
    assert not kinds & NEVER_TO_ROBOT, kinds
    assert all(m.get("prompt") is None for m in robot.seen if m["type"] == "pause")


async def test_in_real_mode_the_phone_asks_and_the_robot_stops(server):
    sid, creds = new_session(server, "real")
    robot = await Recorded.open(server.ws_url, role="robot", token=creds["robot_token"])
    phone = await Client.open(server.ws_url, role="phone", token=creds["phone_token"])
    server.api("POST", f"/api/sessions/{sid}/start")
    await robot.expect("task_started")
    pause = await robot.expect("pause")
    assert pause["reason"] == "prompt" and pause["prompt"] is None
    prompt = (await phone.expect("prompt"))["prompt"]
    await phone.send(
        {"type": "answer", "prompt_id": prompt["id"], "ratings": RATINGS, "tapped_at": now_ns()}
    )
    await phone.expect("answer_ack", prompt_id=prompt["id"])
    assert (await robot.expect("prompt_closed"))["prompt_id"] == prompt["id"]
    await robot.expect("resume")
    server.api("POST", f"/api/sessions/{sid}/end")
    await robot.expect("session_ended")
    assert not {m["type"] for m in robot.seen} & NEVER_TO_ROBOT


async def test_a_robot_that_connects_mid_prompt_catches_up_without_the_prompt(server):
    sid, creds = new_session(server, "vr")
    world = await Client.open(server.ws_url, role="world", token=creds["world_token"])
    server.api("POST", f"/api/sessions/{sid}/start")
    await world.expect("pause")
    robot = await Recorded.open(server.ws_url, role="robot", token=creds["robot_token"])
    state = robot.welcome["state"]
    assert (state["phase"], state["behaviour"], state["prompt"]) == ("prompting", "nav_stack", None)
    started = await robot.expect("task_started")
    assert started["task_index"] == 0 and started["t"] > 0
    assert (await robot.expect("behaviour"))["behaviour"] == "nav_stack"
    pause = await robot.expect("pause")
    assert pause["reason"] == "prompt" and pause["prompt"] is None
    server.api("POST", f"/api/sessions/{sid}/abort")


async def test_while_a_robot_is_connected_only_the_robot_reports_the_goal(server):
    sid, creds = new_session(server, "vr", slow=True)
    world = await Client.open(server.ws_url, role="world", token=creds["world_token"])
    robot = await Client.open(server.ws_url, role="robot", token=creds["robot_token"])
    server.api("POST", f"/api/sessions/{sid}/start")
    await world.expect("task_started", task_index=0)
    await world.send({"type": "goal_reached", "task_index": 0, "t": now_ns()})
    error = await world.expect("error")
    assert (error["code"], error["ref"]) == ("not_allowed_for_role", "goal_reached")
    await robot.send({"type": "goal_reached", "task_index": 0, "t": now_ns()})
    ended = await robot.expect("task_ended", task_index=0)
    assert ended["reason"] == "goal_reached"
    await robot.expect("task_started", task_index=1)
    # A second report for the task that already ended is the engine's refusal.
    await robot.send({"type": "goal_reached", "task_index": 0, "t": now_ns()})
    assert (await robot.expect("error"))["code"] in ("stale_task", "not_allowed_now")
    # Without a robot the world reports it, as before.
    await robot.close()
    await world.expect("task_started", task_index=1)
    for _ in range(100):
        clients = server.api("GET", f"/api/sessions/{sid}/streams")["clients"]
        if all(c["role"] != "robot" for c in clients):
            break
        await asyncio.sleep(0.02)
    await world.send({"type": "goal_reached", "task_index": 1, "t": now_ns()})
    assert (await world.expect("task_ended", task_index=1))["reason"] == "goal_reached"
    server.api("POST", f"/api/sessions/{sid}/abort")


async def test_a_stream_belongs_to_the_role_that_announced_it_first(server):
    sid, creds = new_session(server, "vr")
    world = await Client.open(server.ws_url, role="world", token=creds["world_token"])
    robot = await Client.open(server.ws_url, role="robot", token=creds["robot_token"])
    await world.send(
        {"type": "announce", "streams": [{"name": "robot_pose", "kind": "robot_pose"}]}
    )
    await world.send({"type": "ping", "id": 1, "t0": 0})
    await world.expect("pong")
    await robot.send(
        {
            "type": "announce",
            "streams": [
                {"name": "robot_pose", "kind": "robot_pose"},
                {"name": "pedestrians", "kind": "pedestrians"},
            ],
        }
    )
    error = await robot.expect("error")
    assert (error["code"], error["ref"]) == ("stream_taken", "announce")
    assert "robot_pose" in error["message"] and "world" in error["message"]
    t = now_ns()
    await robot.send(
        {
            "type": "frames",
            "frames": [
                {
                    "stream": "robot_pose",
                    "seq": 0,
                    "t": t,
                    "data": {"x": 1.0, "y": 2.0, "yaw": 0.0},
                },
                {"stream": "pedestrians", "seq": 0, "t": t, "data": {"agents": []}},
            ],
        }
    )
    assert (await robot.expect("error"))["code"] == "stream_not_announced"
    await robot.send({"type": "ping", "id": 2, "t0": 0})
    await robot.expect("pong")
    streams = server.api("GET", f"/api/sessions/{sid}/streams")["streams"]
    owners = {s["stream"]: (s["client"], s["count"]) for s in streams}
    assert owners == {"robot_pose": ("world", 0), "pedestrians": ("robot", 1)}
    server.api("POST", f"/api/sessions/{sid}/abort")


BAD_STATUS = [
    ("NaN", '"distance_to_goal": NaN'),
    ("Infinity", '"distance_to_goal": Infinity'),
    ("1e400", '"distance_to_goal": 1e400'),
    ("negative", '"distance_to_goal": -0.5'),
    ("bool distance", '"distance_to_goal": true'),
    ("string distance", '"distance_to_goal": "3.0"'),
]


async def test_robot_status_is_strict_kept_for_the_console_and_recorded(server):
    sid, creds = new_session(server, "real")
    robot = await Client.open(server.ws_url, role="robot", token=creds["robot_token"])
    console = await open_console(server, sid)
    for name, fragment in BAD_STATUS:
        text = json.dumps(status()).replace('"distance_to_goal": 28.8', fragment)
        assert fragment in text
        await robot.send(text)
        error = await robot.expect("error")
        assert (error["code"], error["ref"]) == ("invalid_message", "robot_status"), name
    for bad in [{"light": "blue"}, {"paused": 1}, {"task_index": True}, {"t": 1.5}, {"extra": 1}]:
        await robot.send(status(**bad))
        assert (await robot.expect("error"))["code"] == "invalid_message", bad
    missing = status()
    del missing["distance_to_start"]
    await robot.send(missing)
    assert (await robot.expect("error"))["code"] == "invalid_message"
    sent = [
        status(distance_to_start=None, distance_to_goal=None, behaviour=None, task_index=-1),
        status(light="red", paused=True, distance_to_start=0.0, distance_to_goal=3),
    ]
    for message in sent:
        await robot.send(message)
    await robot.send({"type": "ping", "id": 1, "t0": 0})
    await robot.expect("pong")  # both statuses are handled; no error came before the pong
    latest = {k: v for k, v in sent[-1].items() if k != "type"}
    for _ in range(50):
        snapshot = await console.expect("world")
        if snapshot["robot"] is not None:
            break
    assert {k: snapshot["robot"][k] for k in latest} == {**latest, "distance_to_goal": 3.0}
    roles = [c["role"] for c in snapshot["clients"]]
    assert "robot" in roles and "console" in roles
    health = server.api("GET", f"/api/sessions/{sid}/streams")
    assert [c["role"] for c in health["clients"] if c["role"] == "robot"] == ["robot"]
    server.api("POST", f"/api/sessions/{sid}/end")
    recording = server.api("GET", f"/api/sessions/{sid}")["recording"]
    with open(recording, "rb") as handle:
        recorded = [
            json.loads(m.data)
            for _, _, m in make_reader(handle).iter_messages(topics=["/robot/status"])
        ]
    assert [(r["light"], r["distance_to_goal"]) for r in recorded] == [
        ("green", None),
        ("red", 3.0),
    ]
    assert all(r["received_at"] > 0 and not math.isnan(r["t"]) for r in recorded)


async def test_the_console_stops_showing_a_robot_that_left(server):
    sid, creds = new_session(server, "real")
    robot = await Client.open(server.ws_url, role="robot", token=creds["robot_token"])
    console = await open_console(server, sid)
    await robot.send(status())
    for _ in range(50):
        if (await console.expect("world"))["robot"] is not None:
            break
    await robot.close()
    for _ in range(int(timeout(50))):
        snapshot = await console.expect("world")
        if snapshot["robot"] is None:
            break
    assert snapshot["robot"] is None
    assert "robot" not in [c["role"] for c in snapshot["clients"]]
    server.api("POST", f"/api/sessions/{sid}/abort")
