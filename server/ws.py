"""The websocket endpoint: hello and authentication, then parse, check the role, dispatch.

Errors in three layers: a bad message gets an `error` reply and the socket lives on; an
unexpected exception closes that one socket with 1011 and is logged; `finally` always detaches.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Coroutine
from typing import Any

from fastapi import APIRouter, WebSocket
from starlette.websockets import WebSocketDisconnect, WebSocketState

from protocol.messages import (
    ALLOWED,
    CLOSE_FORBIDDEN,
    CLOSE_HELLO_TIMEOUT,
    CLOSE_INTERNAL,
    CLOSE_SESSION_ENDED,
    CLOSE_SILENT,
    CLOSE_UNAUTHENTICATED,
    CLOSE_UNSUPPORTED,
    PROTOCOL_VERSION,
    Announce,
    AnswerMsg,
    ClockReport,
    ErrorCode,
    ErrorMsg,
    Frames,
    GoalReachedMsg,
    Hello,
    Ping,
    Pong,
    RobotStatusMsg,
    Role,
    SessionEndedMsg,
    Welcome,
)
from protocol.wire import WireError, parse_client_message
from server.hub import Hub
from server.runner import SEND_QUEUE, ClientError, CommitFailed, Connection, SessionRunner

log = logging.getLogger("sean_together.ws")
router = APIRouter()

_CLOSE = object()
REPLY_WAIT_S = 0.05  # how long a handler waits for a client that does not read (Socket)


class Socket:
    """A websocket and the one way out of its connection's outbox, in order: `flush` sends what
    the outbox holds, and only one flush runs at a time. A writer task flushes when woken (for
    messages that other clients' events and the timers queue); the task that handled a message
    sends its own replies at once (`reply`), without a hop through the loop: uvicorn's send does
    not suspend while the client reads, so an acknowledgement leaves in the same turn as the
    answer it acknowledges. A client that stops reading makes send wait (the transport's flow
    control): `reply` then gives up after `REPLY_WAIT_S` and leaves the rest to the writer task,
    so that the handler goes on reading what the client sends."""

    def __init__(self, ws: WebSocket):
        self.ws = ws
        self.conn: Connection | None = None
        self._writer: asyncio.Task | None = None
        self._pushing: asyncio.Future | None = None  # a push's flush that had to wait (`push`)
        self._ready = asyncio.Event()
        self._flushing = False
        self._stalled = False  # a reply found the client not reading: the writer sends
        self._done = False  # closed, or the peer is gone: nothing more is sent

    def bind(self, conn: Connection) -> None:
        self.conn = conn
        conn.wake = self._ready.set
        conn.push = self.push
        self._writer = asyncio.create_task(self._write())

    def close_now(self, code: int, reason: str) -> None:
        """Close without draining the outbox (the peer may be gone: nothing would drain it)."""
        self._done = True
        for task in (self._writer, self._pushing):
            if task is not None:
                task.cancel()
        asyncio.create_task(self._close(code, reason))

    def request_close(self, code: int, reason: str) -> None:
        """Close once what is queued before has been sent; a slow client is closed now."""
        conn = self.conn
        if len(conn.outbox) >= SEND_QUEUE:  # without draining its backlog
            self.close_now(code, reason)
            return
        conn.outbox.append((_CLOSE, code, reason))
        self._ready.set()

    async def _write(self) -> None:
        while not self._done:
            await self._ready.wait()
            self._ready.clear()
            await self.flush()
            if not self.conn.outbox:
                self._stalled = False  # the client reads again

    async def reply(self) -> None:
        """Send the outbox now, from the task that handled a message; if the client is not
        reading, stop waiting for it after REPLY_WAIT_S (nothing is lost: the writer task
        sends the rest)."""
        if self._stalled or self._flushing or self._done or not self.conn.outbox:
            return
        try:
            async with asyncio.timeout(REPLY_WAIT_S):  # a timer handle, not a task: no hop
                await self.flush()
        except TimeoutError:
            self._stalled = True
            self._ready.set()

    def push(self) -> None:
        """Send the outbox now, from a callback that is not a task (a timer's step): a due
        pause leaves in the turn its timer fired in, not one turn of the loop later behind
        every message that arrived meanwhile, which is where the writer task would send it.
        uvicorn's send does not suspend while the client reads, so the flush runs to its end
        here; if it does suspend (the client stopped reading), a task finishes it, and the
        outbox is as safe as with any flush. The first part runs in the caller's task, or in
        none: this holds because the send path awaits only its transport's `writable` event,
        nothing bound to a task (a timeout would be); the server runs uvicorn's
        websockets-sansio protocol for that reason (server/cli.py). It never raises: its caller
        has committed a step and goes on to record it; a send that fails unexpectedly closes
        this socket (1011)."""
        if self._stalled or self._flushing or self._done or not self.conn.outbox:
            return
        flush = self.flush()
        try:
            waiting_on = flush.send(None)
        except StopIteration:
            return
        except Exception:  # noqa: BLE001 - logged; this socket is closed, the step goes on
            self._push_failed()
            return
        self._pushing = asyncio.ensure_future(self._finish_push(flush, waiting_on))
        # Cancelled before its first step (a close in this same turn), the task never resumes
        # the flush: close it then, so that it lets go of the socket (`_flushing`) at once.
        self._pushing.add_done_callback(lambda _task: flush.close())

    async def _finish_push(self, flush: Coroutine[Any, Any, None], waiting_on: object) -> None:
        try:
            await _finish(flush, waiting_on)
        except Exception:  # noqa: BLE001 - as in push
            self._push_failed()

    def _push_failed(self) -> None:
        log.exception(
            "session %s: sending to the %s client failed",
            self.conn.session_id,
            self.conn.role.value,
        )
        self.close_now(CLOSE_INTERNAL, "internal error")

    async def flush(self) -> None:
        """Send everything in the outbox, unless another flush is under way (it takes what was
        added) or the socket is done. An item leaves the outbox once it is sent: a flush that
        is cancelled while it waits for the client loses nothing."""
        if self._flushing or self._done:
            return
        self._flushing = True
        outbox = self.conn.outbox
        try:
            while outbox:
                item = outbox[0]
                if isinstance(item, tuple) and item and item[0] is _CLOSE:
                    self._done = True
                    outbox.clear()
                    await self._close(item[1], item[2])
                    return
                await self.ws.send_text(item() if callable(item) else item)
                outbox.popleft()
        except (WebSocketDisconnect, RuntimeError, OSError) as exc:  # the peer is gone
            log.debug(
                "session %s: the %s client is gone (%r); %d queued message(s) dropped",
                self.conn.session_id,
                self.conn.role.value,
                exc,
                len(outbox),
            )
            self._done = True
            outbox.clear()
        finally:
            self._flushing = False

    async def _close(self, code: int, reason: str) -> None:
        if self.ws.client_state is WebSocketState.CONNECTED:
            try:
                await self.ws.close(code, reason)
            except (RuntimeError, OSError, WebSocketDisconnect):  # already closing, or gone
                pass

    async def stop(self) -> None:
        """Let what is queued (session_ended, a close) go out, for at most half a second."""
        if self._writer is None or self._writer.done():
            return
        loop = asyncio.get_running_loop()
        until = loop.time() + 0.5
        while not self._done and (self.conn.outbox or self._flushing):
            left = until - loop.time()
            if left <= 0:
                break
            if self._flushing:  # the writer's send is under way
                await asyncio.sleep(min(0.005, left))
                continue
            try:
                await asyncio.wait_for(self.flush(), left)
            except TimeoutError:
                break
        self._done = True
        for task in (self._writer, self._pushing):
            if task is not None:
                task.cancel()


async def _finish(coro: Coroutine[Any, Any, None], waiting_on: object) -> None:
    """Run to its end a coroutine whose first step ran outside any task and suspended on
    `waiting_on`, resuming it as its task would have (asyncio's Task.__step, in short)."""
    while True:
        try:
            if waiting_on is None:  # a bare yield: `await asyncio.sleep(0)`
                await asyncio.sleep(0)
            else:  # a future the coroutine marked as the one it blocks on: unmark it, as
                # Task.__step does (asyncio refuses to await a future left marked)
                waiting_on._asyncio_future_blocking = False  # type: ignore[attr-defined]
                await waiting_on  # type: ignore[misc]  # the coroutine reads its result
            resume, value = coro.send, None
        except BaseException as exc:  # noqa: BLE001 - cancelled: the coroutine is told
            resume, value = coro.throw, exc
        try:
            waiting_on = resume(value)  # type: ignore[operator]
        except StopIteration:
            return


async def _send_now(ws: WebSocket, message) -> None:
    await ws.send_text(message.model_dump_json())


@router.websocket("/ws")
async def websocket_endpoint(ws: WebSocket) -> None:
    hub: Hub = ws.app.state.hub
    await ws.accept()
    hello = await _receive_hello(ws, hub.settings.hello_timeout_s)
    if hello is None:
        return
    runner, participant_id = await _authenticate(ws, hub, hello)
    if runner is None:
        return
    sock = Socket(ws)
    conn = Connection(
        role=hello.role, session_id=runner.id, name=hello.client, close=sock.request_close
    )
    sock.bind(conn)
    participant = hub.db.get_participant(participant_id=participant_id) if participant_id else None
    conn.send(
        Welcome(
            role=hello.role,
            session_id=runner.id,
            participant_id=participant_id,
            participant_code=participant.code if participant else None,
            time_scale=hub.clock.time_scale,
            server_time=hub.clock.now(),
            state=runner.state_message(hello.role),
        )
    )
    if runner.ended:
        conn.send(SessionEndedMsg(reason=runner.state.ended_reason or "ended"))
        conn.close(CLOSE_SESSION_ENDED, "session ended")
        await sock.stop()
        return
    watchdog = None
    if conn.role is not Role.CONSOLE:
        watchdog = asyncio.create_task(_watch(runner, conn, sock, hub.settings.client_timeout_s))
    try:
        runner.attach(conn)
        await _serve(ws, sock, runner, conn)
    except WebSocketDisconnect:
        pass
    except Exception:  # noqa: BLE001
        log.exception("session %s: %s connection failed", runner.id, conn.role.value)
        conn.close(CLOSE_INTERNAL, "internal error")
    finally:
        if watchdog is not None:
            watchdog.cancel()
        runner.detach(conn)
        await sock.stop()


async def _watch(runner: SessionRunner, conn: Connection, sock: Socket, timeout: float) -> None:
    """Close a connection the server has heard nothing from for `timeout` real seconds, and mark
    its client away at once: a phone that silently left the Wi-Fi may never close its socket."""
    limit = int(timeout * 1e9)
    while True:
        left = conn.last_heard + limit - time.monotonic_ns()
        if left > 0:
            await asyncio.sleep(left / 1e9)
            continue
        conn.expired = True
        log.warning(
            "session %s: nothing from the %s client for %.1f s; closing it",
            runner.id,
            conn.role.value,
            timeout,
        )
        runner.detach(conn)
        sock.close_now(CLOSE_SILENT, f"nothing received for {timeout:g} s")
        return


async def _receive_hello(ws: WebSocket, timeout: float) -> Hello | None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while True:
        try:
            message = await asyncio.wait_for(ws.receive(), max(0.0, deadline - loop.time()))
        except TimeoutError:
            await ws.close(CLOSE_HELLO_TIMEOUT, "no hello")
            return None
        if message["type"] == "websocket.disconnect":
            return None
        raw = message.get("text")
        try:
            parsed = parse_client_message((message.get("bytes") or b"") if raw is None else raw)
        except WireError as exc:
            await _send_now(ws, exc.reply())
            continue
        if not isinstance(parsed, Hello):
            await _send_now(
                ws,
                ErrorMsg(
                    code=ErrorCode.HELLO_REQUIRED,
                    message="the first message must be hello",
                    ref=parsed.type,
                ),
            )
            continue
        if parsed.version != PROTOCOL_VERSION:
            await _send_now(
                ws,
                ErrorMsg(
                    code=ErrorCode.UNSUPPORTED_VERSION,
                    ref="hello",
                    message=f"this server speaks version {PROTOCOL_VERSION}",
                ),
            )
            await ws.close(CLOSE_UNSUPPORTED, "unsupported protocol version")
            return None
        return parsed


async def _authenticate(ws: WebSocket, hub: Hub, hello: Hello):
    """(runner, participant id) for a valid token, or close the socket with 4401/4403."""
    if hello.role is Role.CONSOLE:
        # Console tokens are the experimenter's; the session comes from the query string.
        if not hub.auth.check(hello.token):
            await ws.close(CLOSE_UNAUTHENTICATED, "invalid token")
            return None, None
        session_id = ws.query_params.get("session", "")
        participant_id = None
    else:
        claims = hub.tokens.verify(hello.token)
        if claims is None:
            await ws.close(CLOSE_UNAUTHENTICATED, "invalid token")
            return None, None
        if claims.role != hello.role.value:
            await ws.close(
                CLOSE_FORBIDDEN, f"this token does not grant the {hello.role.value} role"
            )
            return None, None
        session_id, participant_id = claims.session_id, claims.participant_id
    runner = hub.runner(session_id)
    if runner is None:
        row = hub.db.get_session(session_id=session_id)
        if row is None:
            await ws.close(CLOSE_FORBIDDEN, "no such session")
        else:  # ended before this server started: nothing more will happen in it
            await _send_now(ws, SessionEndedMsg(reason=row.ended_reason or "ended"))
            await ws.close(CLOSE_SESSION_ENDED, "session ended")
        return None, None
    return runner, participant_id


async def _serve(ws: WebSocket, sock: Socket, runner: SessionRunner, conn: Connection) -> None:
    allowed = ALLOWED[conn.role]
    clock = runner.clock
    while True:
        message = await ws.receive()
        if message["type"] == "websocket.disconnect" or conn.expired:
            return
        conn.last_heard = time.monotonic_ns()
        received = clock.now()
        raw = message.get("text")
        try:  # the one strict parse (protocol/wire.py): every refusal is an error reply
            msg = parse_client_message((message.get("bytes") or b"") if raw is None else raw)
        except WireError as exc:
            conn.send(exc.reply())
            continue
        if msg.type not in allowed:
            conn.send(
                ErrorMsg(
                    code=ErrorCode.NOT_ALLOWED_FOR_ROLE,
                    ref=msg.type,
                    message=f"a {conn.role.value} client may not send {msg.type!r}",
                )
            )
            continue
        try:
            _dispatch(runner, conn, msg, received)
        except ClientError as exc:
            conn.send(ErrorMsg(code=exc.code, message=str(exc), ref=msg.type))
        except CommitFailed as exc:  # logged by the runner; nothing of the message happened
            conn.send(
                ErrorMsg(
                    code=ErrorCode.INTERNAL,
                    ref=msg.type,
                    message=f"{exc}; nothing was stored, send it again",
                )
            )
        await sock.reply()  # the replies, now (see Socket)
        # receive() does not suspend while messages are queued: yield, so that one busy client
        # cannot starve the others, the timers and the flusher.
        await asyncio.sleep(0)


def _send_errors(conn: Connection, errors: list[ClientError], ref: str) -> None:
    seen = set()
    for error in errors:  # one reply per kind of problem and message, not one per item
        if (error.code, str(error)) not in seen:
            seen.add((error.code, str(error)))
            conn.send(ErrorMsg(code=error.code, message=str(error), ref=ref))


def _dispatch(runner: SessionRunner, conn: Connection, msg, received: int) -> None:
    if isinstance(msg, Frames):
        _send_errors(conn, runner.frames(conn, msg), "frames")
    elif isinstance(msg, Ping):
        clock = runner.clock
        # t2 is read by the writer just before the pong goes out.
        conn.send_text(
            lambda: Pong(id=msg.id, t0=msg.t0, t1=received, t2=clock.now()).model_dump_json()
        )
    elif isinstance(msg, ClockReport):
        runner.clock_report(conn, msg)
    elif isinstance(msg, AnswerMsg):
        runner.answer(conn, msg)  # its acknowledgement, once committed, goes out first
    elif isinstance(msg, RobotStatusMsg):
        runner.robot_report(conn, msg)
    elif isinstance(msg, GoalReachedMsg):
        runner.goal_reached(conn, msg.task_index)
    elif isinstance(msg, Announce):
        _send_errors(conn, runner.announce(conn, msg.streams), "announce")
