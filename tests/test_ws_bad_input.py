"""Bad input never takes the server down nor touches another connection; each case gets an
`error` with a stable code and the socket stays open. Bad tokens close with 4401/4403."""

from __future__ import annotations

import json

import pytest
from websockets.exceptions import ConnectionClosed

from protocol.messages import MAX_FRAMES_PER_MESSAGE, MAX_MESSAGE_BYTES, MAX_STREAMS
from tests.wsclient import Client, now_ns


def new_session(server, mode="vr"):
    session = server.api("POST", "/api/sessions", {"mode": mode, "participant_code": "P01"})
    creds = server.api("GET", f"/api/sessions/{session['id']}/credentials")
    return session, creds


async def world_and_bystander(server):
    _, creds = new_session(server)
    world = await Client.open(server.ws_url, role="world", token=creds["world_token"])
    _, other = new_session(server)
    bystander = await Client.open(server.ws_url, role="world", token=other["world_token"])
    await world.send(
        {
            "type": "announce",
            "streams": [{"name": "robot_pose", "kind": "robot_pose", "rate_hz": 60}],
        }
    )
    return world, bystander


FRAME = {"stream": "robot_pose", "seq": 0, "t": now_ns(), "data": {"x": 1.0, "y": 2.0, "yaw": 0.1}}

CASES = [
    ("{not json", "malformed_json"),
    (json.dumps({"type": "teleport"}), "unknown_type"),
    (json.dumps({"no": "type"}), "invalid_message"),
    (json.dumps([1, 2]), "invalid_message"),
    (json.dumps({"type": "answer", "prompt_id": "p0001"}), "invalid_message"),
    (
        json.dumps({"type": "frames", "frames": [{**FRAME, "stream": "lidar"}]}),
        "stream_not_announced",
    ),
    (json.dumps({"type": "frames", "frames": [{**FRAME, "data": {"x": "far"}}]}), "invalid_frame"),
    (
        json.dumps({"type": "frames", "frames": [FRAME] * (MAX_FRAMES_PER_MESSAGE + 1)}),
        "message_too_large",
    ),
    (
        json.dumps(
            {
                "type": "frames",
                "frames": [
                    {**FRAME, "data": {"x": 1, "y": 2, "yaw": 0, "pad": "x" * MAX_MESSAGE_BYTES}}
                ],
            }
        ),
        "message_too_large",
    ),
    (
        json.dumps(
            {
                "type": "answer",
                "prompt_id": "p0001",
                "ratings": {"competence": 3, "surprise": 3, "intention": 3},
                "tapped_at": now_ns(),
            }
        ),
        "session_not_running",
    ),
    (
        json.dumps(
            {
                "type": "answer",
                "prompt_id": "p0001",
                "ratings": {"competence": 9, "surprise": 3, "intention": 3},
                "tapped_at": 1,
            }
        ),
        "rating_out_of_range",
    ),
    (json.dumps({"type": "goal_reached", "task_index": 0, "t": 1}), "session_not_running"),
    (
        json.dumps({"type": "hello", "version": 1, "role": "world", "token": "x"}),
        "not_allowed_for_role",
    ),
]


@pytest.mark.parametrize("raw, code", CASES, ids=[c for _, c in CASES])
async def test_bad_message_gets_an_error_and_the_connection_lives_on(live_server, raw, code):
    world, bystander = await world_and_bystander(live_server)
    await world.send(raw)
    error = await world.expect("error")
    assert error["code"] == code, error
    assert error["message"]
    # The same socket still works, and so does another session's.
    await world.send({"type": "ping", "id": 7, "t0": now_ns()})
    assert (await world.expect("pong"))["id"] == 7
    await bystander.send({"type": "ping", "id": 8, "t0": now_ns()})
    assert (await bystander.expect("pong"))["id"] == 8
    assert live_server.api("GET", "/api/health", auth=False)["status"] == "ok"


async def test_a_good_frame_in_a_batch_with_bad_ones_is_kept(live_server):
    world, _ = await world_and_bystander(live_server)
    await world.send(
        {
            "type": "frames",
            "frames": [{**FRAME, "stream": "lidar"}, FRAME, {**FRAME, "seq": 1, "data": {"x": 1}}],
        }
    )
    codes = {(await world.expect("error"))["code"], (await world.expect("error"))["code"]}
    assert codes == {"stream_not_announced", "invalid_frame"}


async def test_phone_messages_not_allowed_for_its_role(live_server):
    _, creds = new_session(live_server, mode="real")
    phone = await Client.open(live_server.ws_url, role="phone", token=creds["phone_token"])
    await phone.send({"type": "frames", "frames": [FRAME]})
    assert (await phone.expect("error"))["code"] == "not_allowed_for_role"
    await phone.send({"type": "goal_reached", "task_index": 0, "t": 1})
    assert (await phone.expect("error"))["code"] == "not_allowed_for_role"


async def test_a_message_before_hello_is_refused_and_hello_still_works(live_server):
    _, creds = new_session(live_server)
    client = await Client.open(live_server.ws_url, role="world", token="", hello=False)
    await client.send({"type": "ping", "id": 1, "t0": 1})
    assert (await client.expect("error"))["code"] == "hello_required"
    await client.send(
        {"type": "hello", "version": 1, "role": "world", "token": creds["world_token"]}
    )
    assert (await client.expect("welcome"))["role"] == "world"


async def test_an_unsupported_version_is_refused(live_server):
    _, creds = new_session(live_server)
    client = await Client.open(live_server.ws_url, role="world", token="", hello=False)
    await client.send(
        {"type": "hello", "version": 99, "role": "world", "token": creds["world_token"]}
    )
    assert (await client.expect("error"))["code"] == "unsupported_version"
    with pytest.raises(ConnectionClosed) as info:
        await client.recv()
    assert info.value.rcvd.code == 4400


async def closed_code(server, hello: dict) -> int:
    client = await Client.open(server.ws_url, role="world", token="", hello=False)
    await client.send(hello)
    with pytest.raises(ConnectionClosed) as info:
        await client.recv()
    return info.value.rcvd.code


async def test_bad_or_missing_tokens_close_with_4401_and_wrong_roles_with_4403(live_server):
    _, creds = new_session(live_server)
    hello = {"type": "hello", "version": 1}
    assert await closed_code(live_server, {**hello, "role": "world", "token": ""}) == 4401
    assert (
        await closed_code(live_server, {**hello, "role": "world", "token": "st1.abc.def"}) == 4401
    )
    forged = creds["world_token"][:-2] + ("AA" if not creds["world_token"].endswith("AA") else "BB")
    assert await closed_code(live_server, {**hello, "role": "world", "token": forged}) == 4401
    # A phone's join token cannot act as the world, nor as the console.
    assert (
        await closed_code(live_server, {**hello, "role": "world", "token": creds["phone_token"]})
        == 4403
    )
    assert (
        await closed_code(live_server, {**hello, "role": "console", "token": creds["phone_token"]})
        == 4401
    )


def test_participant_tokens_are_refused_on_experimenter_endpoints(live_server):
    from server.process import HTTPError

    session, creds = new_session(live_server)
    other, _ = new_session(live_server)
    for token in (creds["phone_token"], creds["world_token"], "", "nonsense"):
        for method, path in [
            ("GET", "/api/sessions"),
            ("GET", f"/api/sessions/{session['id']}"),
            ("GET", f"/api/sessions/{other['id']}/credentials"),
            ("POST", f"/api/sessions/{session['id']}/start"),
            ("POST", "/api/sessions"),
        ]:
            with pytest.raises(HTTPError) as info:
                live_server.api(
                    method,
                    path,
                    {"mode": "vr"} if path == "/api/sessions" and method == "POST" else None,
                    auth=token or False,
                )
            assert info.value.status == 401 and info.value.body["detail"] == "invalid_token"
    # Nothing was started by any of those attempts.
    assert live_server.api("GET", f"/api/sessions/{session['id']}")["status"] == "created"


async def test_a_phone_token_only_joins_its_own_session(live_server):
    a, creds_a = new_session(live_server, mode="real")
    b, _ = new_session(live_server, mode="real")
    phone = await Client.open(live_server.ws_url, role="phone", token=creds_a["phone_token"])
    assert phone.welcome["session_id"] == a["id"] != b["id"]
    assert phone.welcome["participant_id"] == a["participant"]["id"]


# ---------------------------------------------------------------- hostile input (issue 10)
# Each of these closed the socket with 1011, or was accepted and stored, before the strict
# parse (protocol/wire.py). All on one socket: after each, the same socket answers a ping.

NAN_POSE = (
    '{"type":"frames","frames":[{"stream":"robot_pose","seq":5,"t":%d,'
    '"data":{"x":%s,"y":2.0,"yaw":0.1}}]}'
)
ANSWER = {
    "type": "answer",
    "prompt_id": "p0001",
    "tapped_at": now_ns(),
    "ratings": {"competence": 3, "surprise": 3, "intention": 3},
}
CLOCK = {"type": "clock", "offset": 0, "rtt": 1000, "drift_ppm": 0.0, "at": now_ns()}

HOSTILE = [
    (json.dumps({"type": 5}), "invalid_message"),
    (json.dumps({"type": ["frames"], "frames": []}), "invalid_message"),
    (json.dumps({"type": None}), "invalid_message"),
    ("[" * 300_000 + "]" * 300_000, "malformed_json"),
    ('{"type":"ping","id":' + "[" * 300_000 + "]" * 300_000 + ',"t0":1}', "malformed_json"),
    (NAN_POSE % (now_ns(), "NaN"), "invalid_frame"),
    (NAN_POSE % (now_ns(), "Infinity"), "invalid_frame"),
    (NAN_POSE % (now_ns(), "-Infinity"), "invalid_frame"),
    (NAN_POSE % (now_ns(), "1e400"), "invalid_frame"),
    (json.dumps({**CLOCK, "drift_ppm": "NaN"}).replace('"NaN"', "NaN"), "invalid_message"),
    (json.dumps({**CLOCK, "offset": 2**80}), "invalid_message"),
    (json.dumps({**CLOCK, "rtt": True}), "invalid_message"),
    (json.dumps({"type": "frames", "frames": [{**FRAME, "t": 2**70}]}), "invalid_message"),
    (json.dumps({"type": "frames", "frames": [{**FRAME, "t": -1}]}), "invalid_message"),
    (json.dumps({"type": "frames", "frames": [{**FRAME, "seq": 2**40}]}), "invalid_message"),
    (json.dumps({"type": "frames", "frames": [{**FRAME, "seq": 1.0}]}), "invalid_message"),
    (json.dumps({"type": "frames", "frames": [{**FRAME, "t": 1}]}), "invalid_frame"),  # 1970
    (
        json.dumps(
            {"type": "frames", "frames": [{**FRAME, "data": {"x": True, "y": 2, "yaw": 0}}]}
        ),
        "invalid_frame",
    ),
    (
        json.dumps({**ANSWER, "ratings": {**ANSWER["ratings"], "competence": True}}),
        "rating_out_of_range",
    ),
    (
        json.dumps({**ANSWER, "ratings": {**ANSWER["ratings"], "competence": "3"}}),
        "rating_out_of_range",
    ),
    (
        json.dumps({**ANSWER, "ratings": {**ANSWER["ratings"], "competence": 3.0}}),
        "rating_out_of_range",
    ),
    (json.dumps({**ANSWER, "tapped_at": 2**70}), "invalid_message"),
    (json.dumps({**ANSWER, "tapped_at": 1}), "invalid_message"),  # maps to 1970
    (json.dumps({"type": "goal_reached", "task_index": True, "t": 1}), "invalid_message"),
    (json.dumps({"type": "goal_reached", "task_index": 2**64, "t": 1}), "invalid_message"),
    (json.dumps({"type": "ping", "id": 2**64, "t0": 1}), "invalid_message"),
    (json.dumps({"type": "ping", "id": "1", "t0": 1}), "invalid_message"),
]


async def test_hostile_input_gets_an_error_the_socket_lives_and_nothing_bad_is_stored(
    server_factory,
):
    from tests.mcap_node import assert_node_reads_it_all

    server = server_factory(time_scale=1.0)
    session, creds = new_session(server)
    world = await Client.open(server.ws_url, role="world", token=creds["world_token"])
    await world.send(CLOCK)
    await world.send(
        {
            "type": "announce",
            "streams": [{"name": "robot_pose", "kind": "robot_pose", "rate_hz": 60}],
        }
    )
    for i, (raw, code) in enumerate(HOSTILE):
        await world.send(raw)
        error = await world.expect("error")
        assert error["code"] == code, (raw[:200], error)
        await world.send({"type": "ping", "id": i, "t0": now_ns()})
        assert (await world.expect("pong"))["id"] == i
    # Streams are channels of the recording: a session has at most MAX_STREAMS of them.
    await world.send(
        {
            "type": "announce",
            "streams": [{"name": f"s{i}", "kind": "gaze"} for i in range(MAX_STREAMS - 1)],
        }
    )
    await world.send({"type": "announce", "streams": [{"name": "one_more", "kind": "gaze"}]})
    error = await world.expect("error")
    assert error["code"] == "invalid_message" and f"at most {MAX_STREAMS}" in error["message"]
    # Binary frames, even of valid JSON: the protocol is UTF-8 JSON text.
    for raw in (json.dumps({"type": "ping", "id": 1, "t0": 1}).encode(), b"\xff\xfe\x00"):
        await world.ws.send(raw)
        error = await world.expect("error")
        assert error["code"] == "malformed_json" and "binary" in error["message"]
    await world.send({"type": "frames", "frames": [FRAME]})  # a good frame is still kept
    await world.send({"type": "ping", "id": -1, "t0": now_ns()})
    assert (await world.expect("pong"))["id"] == -1
    # Before hello, too; and hello still works after.
    client = await Client.open(server.ws_url, role="phone", token="", hello=False)
    await client.ws.send(b"\xc3\x28")
    assert (await client.expect("error"))["code"] == "malformed_json"
    await client.send(
        {"type": "hello", "version": 1, "role": "world", "token": creds["world_token"]}
    )
    assert (await client.expect("welcome"))["role"] == "world"  # replaces the first world
    # A text frame that is not UTF-8 is the websocket layer's to refuse: 1007, never 1011.
    await client.ws.send(b'{"type":"ping","id":1,"t0":1,"x":"\xff"}', text=True)
    with pytest.raises(ConnectionClosed) as info:
        await client.expect("never")
    assert info.value.rcvd.code == 1007
    await world.close()
    server.stop()
    log = server.log_path.read_text()
    assert "Traceback" not in log and "1011" not in log, log[-3000:]
    recording = server.data_dir / "recordings" / f"{session['id']}.mcap"
    result = assert_node_reads_it_all(recording)  # every message strict JSON (no NaN, no inf)
    assert result["indexed"]["channels"]["/world/robot_pose"]["count"] == 1


async def test_a_client_offering_permessage_deflate_gets_plain_frames(live_server):
    """The server declines compression (server/cli.py): the `websockets` client offers it by
    default, as browsers do, and must be answered without the extension."""
    from websockets.asyncio.client import connect

    async with connect(live_server.ws_url) as ws:  # compression="deflate", the default
        assert "permessage-deflate" in ws.request.headers.get("Sec-WebSocket-Extensions", "")
        assert ws.response.headers.get("Sec-WebSocket-Extensions") is None
        assert ws.protocol.extensions == []
