"""The socket's outbox (server/ws.py `Socket`): one way out, in order, and a handler that never
waits long for a client that stops reading.

The websocket here is a stand-in whose `send_text` can be held, as a transport that the client
has stopped reading holds uvicorn's send (its flow control); the rest is the real Socket and
Connection. The same paths run against real servers in every live test.
"""

from __future__ import annotations

import asyncio

import pytest
import uvloop
from starlette.websockets import WebSocketState

from protocol.messages import CLOSE_INTERNAL, CLOSE_TOO_SLOW, Role
from server.runner import SEND_QUEUE, Connection
from server.ws import REPLY_WAIT_S, Socket


class HeldSocket:
    """Sends go to `sent` while `reading` is set; otherwise they wait, as a paused transport."""

    def __init__(self):
        self.sent: list[str] = []
        self.reading = asyncio.Event()
        self.reading.set()
        self.client_state = WebSocketState.CONNECTED
        self.closed: tuple[int, str] | None = None

    async def send_text(self, text: str) -> None:
        await self.reading.wait()
        self.sent.append(text)

    async def close(self, code: int, reason: str) -> None:
        await self.reading.wait()
        self.closed = (code, reason)
        self.client_state = WebSocketState.DISCONNECTED


def socket_pair() -> tuple[HeldSocket, Socket, Connection]:
    ws = HeldSocket()
    sock = Socket(ws)  # type: ignore[arg-type]
    conn = Connection(role=Role.WORLD, session_id="se", name="t", close=sock.request_close)
    sock.bind(conn)
    return ws, sock, conn


async def test_a_reply_leaves_in_the_same_turn_and_in_order_with_what_was_queued_before():
    ws, sock, conn = socket_pair()
    conn.send_text("a")
    conn.send_text(lambda: "b, rendered when sent")
    await sock.reply()  # no await of the writer task: the handler sends them itself
    assert ws.sent == ["a", "b, rendered when sent"]
    conn.send_text("c")
    await asyncio.sleep(0)  # the writer's turn
    await asyncio.sleep(0)
    assert ws.sent == ["a", "b, rendered when sent", "c"] and not conn.outbox
    await sock.stop()


async def test_a_client_that_stops_reading_holds_the_handler_only_briefly_and_loses_nothing():
    ws, sock, conn = socket_pair()
    ws.reading.clear()  # the client stops reading: sends wait
    for i in range(5):
        conn.send_text(f"m{i}")
    loop = asyncio.get_running_loop()
    started = loop.time()
    await asyncio.wait_for(sock.reply(), 2)  # returns: the handler goes on reading the client
    assert loop.time() - started < REPLY_WAIT_S + 0.5
    assert ws.sent == [] and list(conn.outbox) == [f"m{i}" for i in range(5)]
    started = loop.time()
    await sock.reply()  # stalled: the next replies do not wait at all
    assert loop.time() - started < REPLY_WAIT_S / 2
    conn.send_text("m5")
    ws.reading.set()  # the client reads again: the writer sends everything, once, in order
    for _ in range(20):
        await asyncio.sleep(0)
    assert ws.sent == [f"m{i}" for i in range(6)] and not conn.outbox
    conn.send_text("m6")
    await sock.reply()  # and replies are sent at once again
    assert ws.sent[-1] == "m6"
    await sock.stop()


async def test_a_client_too_far_behind_is_dropped_and_the_close_goes_out_when_it_can():
    ws, sock, conn = socket_pair()
    ws.reading.clear()
    for i in range(SEND_QUEUE + 1):
        conn.send_text(str(i))
    assert conn.dropped
    conn.send_text("after")  # a dropped client is sent nothing more
    assert "after" not in conn.outbox
    ws.reading.set()
    for _ in range(20):
        await asyncio.sleep(0)
    assert ws.closed is not None and ws.closed[0] == CLOSE_TOO_SLOW
    await sock.stop()


async def test_a_push_sends_in_the_callers_turn_without_the_writer_task():
    ws, sock, conn = socket_pair()
    conn.send_text("pause")
    conn.send_text(lambda: "prompt, rendered when sent")
    conn.push()  # a plain call, as a timer's callback makes it: no await anywhere
    assert ws.sent == ["pause", "prompt, rendered when sent"] and not conn.outbox
    await sock.stop()


# A held push is finished by a task that resumes the flush as asyncio's own Task would; the
# server runs on uvloop (uvicorn picks it), the in-process tests on asyncio: both are checked.
LOOPS = {"asyncio": asyncio.run, "uvloop": uvloop.run}


async def turns(n: int = 5) -> None:
    """Let the loop run for a while: the held send's waiter is not done in the push's turn."""
    for _ in range(n):
        await asyncio.sleep(0)
    await asyncio.sleep(0.01)


@pytest.mark.parametrize("loop", LOOPS)
def test_a_push_to_a_client_that_stopped_reading_is_finished_later_in_order(loop):
    async def main():
        ws, sock, conn = socket_pair()
        ws.reading.clear()
        conn.send_text("m0")
        conn.send_text("m1")
        conn.push()  # the send waits on the client: the push returns, a task finishes it
        assert ws.sent == [] and list(conn.outbox) == ["m0", "m1"]
        await turns()  # the client reads nothing for a while
        conn.send_text("m2")
        conn.push()  # a flush is under way: it takes m2 too
        await sock.reply()  # so is a reply's
        await turns()
        assert ws.sent == [] and list(conn.outbox) == ["m0", "m1", "m2"]  # nothing lost
        ws.reading.set()
        await turns()
        assert ws.sent == ["m0", "m1", "m2"] and not conn.outbox
        conn.send_text("m3")
        conn.push()  # and the next push sends at once again
        assert ws.sent[-1] == "m3"
        await sock.stop()

    LOOPS[loop](main())


@pytest.mark.parametrize("loop", LOOPS)
@pytest.mark.parametrize("when", ["in the same turn", "while the send waits"])
def test_closing_a_socket_stops_a_waiting_push(loop, when):
    async def main():
        ws, sock, conn = socket_pair()
        ws.reading.clear()
        conn.send_text("m0")
        conn.push()
        pushing = sock._pushing  # noqa: SLF001 - the task that finishes the push
        assert pushing is not None and not pushing.done()
        if when == "while the send waits":
            await turns()
        sock.close_now(CLOSE_TOO_SLOW, "client too slow")
        await turns()
        assert pushing.cancelled()
        assert not sock._flushing  # noqa: SLF001 - the flush let go of the socket
        assert ws.sent == []  # the peer got nothing more once the socket was closed

    LOOPS[loop](main())


class BrokenSocket(HeldSocket):
    """A send that fails in a way the outbox does not expect (not a disconnect)."""

    async def send_text(self, text: str) -> None:
        await self.reading.wait()
        raise ValueError("broken")


@pytest.mark.parametrize("loop", LOOPS)
@pytest.mark.parametrize("held", [False, True])  # failing at once, or once the client reads
def test_a_push_whose_send_fails_closes_that_socket_and_does_not_raise(loop, held):
    async def main():
        ws = BrokenSocket()
        sock = Socket(ws)  # type: ignore[arg-type]
        conn = Connection(role=Role.PHONE, session_id="se", name="t", close=sock.request_close)
        sock.bind(conn)
        if held:
            ws.reading.clear()
        conn.send_text("prompt")
        conn.push()  # the step that queued it goes on: push never raises
        if held:
            await turns()
        ws.reading.set()
        await turns()
        assert ws.closed == (CLOSE_INTERNAL, "internal error")
        await sock.stop()

    LOOPS[loop](main())
