"""Property-based fuzzing of the websocket protocol: messages generated from the wire protocol's
own JSON Schema, mutated (tests/wire_fuzz.py), sent to a live server on every role.

After each one: the server replied exactly the `error` the protocol's parse function predicts
(or, for a valid message, at most errors of the session's own), or closed with a documented code
(never 1011); the same connection still answers a ping; `/api/health` is up; the server log has
no traceback. At the end every recording of the fuzzed sessions is read with @mcap/core and
every message of every channel parsed strictly; the foxglove.* ones validate against Foxglove's
schemas. `SEAN_TOGETHER_FUZZ_EXAMPLES` sets the examples per role (`make fuzz`: thousands).
"""

from __future__ import annotations

import asyncio
import itertools
import json

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from websockets.exceptions import ConnectionClosed

from protocol.messages import ErrorCode, Role, StreamKind
from tests.jsonschema_strategy import from_schema
from tests.mcap_node import assert_node_reads_it_all
from tests.strict_mcap import assert_strict_and_foxglove_valid
from tests.wire_fuzz import EXAMPLES, SCHEMA, Sending, oracle, sendings
from tests.wsclient import Client, now_ns

ROLES = [role.value for role in Role]  # the robot too, once the server has the role
CODES = {code.value for code in ErrorCode}
PARSE_CODES = {"malformed_json", "unknown_type", "hello_required"}  # never for a valid message
# Closes a client can cause (docs/wire-protocol.md): 1000 the session ended (a fuzzed
# goal_reached can finish the last task), 1007 a text frame that is not UTF-8, 4409 replaced,
# 4410 silent too long (a slow shrink).
DOCUMENTED_CLOSES = {1000, 1007, 4409, 4410}
STREAMS = {kind.value: from_schema(SCHEMA["stream_data"][kind.value]) for kind in StreamKind}


class Peer:
    """One client of a role, on a session of its own, reopened when the server closes it."""

    def __init__(self, server, role: str):
        self.server, self.role = server, role
        self.client: Client | None = None
        self.pings = itertools.count(1)
        self.sessions: list[str] = []

    async def open(self) -> None:
        server = self.server
        mode = "real" if self.role == "phone" else "vr"
        session = server.api("POST", "/api/sessions", {"mode": mode, "participant_code": "F1"})
        self.sessions.append(session["id"])
        creds = server.api("GET", f"/api/sessions/{session['id']}/credentials")
        if self.role == "console":
            self.client = await Client.open(
                f"{server.ws_url}?session={session['id']}", role="console", token=server.token
            )
        else:
            self.client = await Client.open(
                server.ws_url, role=self.role, token=creds[f"{self.role}_token"]
            )
        server.api("POST", f"/api/sessions/{session['id']}/start")
        if self.role in ("world", "robot"):
            await self.client.send({"type": "clock", "offset": 0, "rtt": 1000, "at": now_ns()})
            await self.client.send(
                {"type": "announce", "streams": [{"name": name, "kind": name} for name in STREAMS]}
            )

    async def check(self, sending: Sending) -> None:
        ws = self.client.ws
        try:
            if isinstance(sending.data, bytes):
                await ws.send(sending.data, text=sending.text)
            else:
                await ws.send(sending.data)
            ping = next(self.pings)
            await self.client.send({"type": "ping", "id": ping, "t0": now_ns()})
            errors = []
            while True:
                message = await self.client.recv(10)
                if message["type"] == "error":
                    errors.append(message)
                elif message["type"] == "pong" and message["id"] == ping:
                    break
        except ConnectionClosed as closed:
            code = closed.rcvd.code if closed.rcvd else None
            assert code in DOCUMENTED_CLOSES, (self.role, sending, code)
            if sending.close is not None:
                assert code == sending.close, (self.role, sending, code)
            await self.open()
            return
        assert sending.close is None, (self.role, sending, "the socket stayed open")
        codes = [e["code"] for e in errors]
        assert set(codes) <= CODES, (self.role, sending, errors)
        assert all(e["message"] for e in errors), errors
        if sending.expect is not None:
            assert codes == [sending.expect], (self.role, sending, errors)
        else:
            assert not set(codes) & PARSE_CODES, (self.role, sending, errors)

    def healthy(self) -> None:
        assert self.server.api("GET", "/api/health", auth=False)["status"] == "ok"
        log = self.server.log_path.read_text(errors="replace")
        assert "Traceback" not in log, log[-4000:]


def fuzz(peer: Peer, loop: asyncio.AbstractEventLoop) -> None:
    @settings(
        max_examples=EXAMPLES,
        deadline=None,
        derandomize=False,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(sendings(STREAMS if peer.role in ("world", "robot") else None))
    def one(sending: Sending) -> None:
        loop.run_until_complete(peer.check(sending))
        peer.healthy()

    loop.run_until_complete(peer.open())
    one()
    loop.run_until_complete(peer.client.close())


def test_fuzzed_messages_on_every_role_get_an_error_or_a_documented_close(server_factory):
    server = server_factory(time_scale=1.0)
    loop = asyncio.new_event_loop()
    peers = [Peer(server, role) for role in ROLES]
    try:
        for peer in peers:
            fuzz(peer, loop)
    finally:
        loop.close()
    server.stop()
    log = server.log_path.read_text(errors="replace")
    assert "Traceback" not in log and " 1011" not in log, log[-4000:]
    # Every recorded message is strict JSON, and Foxglove's schemas accept its foxglove.* ones.
    recordings = sorted((server.data_dir / "recordings").glob("*.mcap"))
    assert len(recordings) >= len(ROLES)
    files = assert_strict_and_foxglove_valid(*recordings)  # one Node process for them all
    frames = sum(
        entry["count"]
        for channels in files.values()
        for topic, entry in channels.items()
        if topic.startswith("/world/")
    )
    assert frames > 0, "no fuzzed frame reached a recording: the fuzz is too weak"
    assert_node_reads_it_all(recordings[0])  # and complete, with consistent counts


# In-process, many more examples for the same price: the parse function's own contract.


@settings(max_examples=EXAMPLES * 2, deadline=None, suppress_health_check=list(HealthCheck))
@given(sendings(STREAMS))
def test_the_parse_function_only_ever_raises_wire_errors(sending):
    # Drawing a sending runs the parse function on it (the oracle): anything but a WireError
    # would surface here, and the codes it gives are the protocol's.
    assert sending.expect is None or sending.expect in CODES


@settings(max_examples=EXAMPLES * 3, deadline=None, suppress_health_check=list(HealthCheck))
@given(from_schema(SCHEMA["client_to_server"]))
def test_every_message_the_published_schema_allows_is_parsed(message):
    assert oracle(json.dumps(message)) is None, message


@settings(max_examples=EXAMPLES * 3, deadline=None, suppress_health_check=list(HealthCheck))
@given(
    st.sampled_from([k for k in StreamKind if k is not StreamKind.OCCUPANCY]).flatmap(
        lambda kind: st.tuples(st.just(kind), STREAMS[kind.value])
    )
)
def test_all_stream_data_the_published_schema_allows_is_valid(kind_and_data):
    from protocol.messages import STREAM_DATA

    kind, data = kind_and_data  # occupancy also needs width * height cells: not in JSON Schema
    STREAM_DATA[kind].model_validate(data)
