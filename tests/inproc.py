"""In-process test harness: the real app under FastAPI's TestClient, on a manual clock.

The app, its database (SQLite in a temporary folder), its runners and recorders are the real ones;
only the process boundary and the wall clock are gone. Time moves when a test says so
(`app.clock.advance`), so a whole session runs in milliseconds and nothing waits on a timer.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import anyio
from fastapi.testclient import TestClient
from sqlalchemy.exc import OperationalError
from starlette.websockets import WebSocketDisconnect

from server.app import create_app
from server.clock import ManualClock
from server.hub import Hub
from server.settings import Settings
from tests.servers import EXPERIMENTER_TOKEN
from tests.timeouts import timeout

SECOND = 1_000_000_000
RATINGS = {"competence": 4, "surprise": 2, "intention": 5}


class Closed(Exception):
    def __init__(self, code: int, reason: str):
        self.code, self.reason = code, reason
        super().__init__(f"closed {code} {reason}")


class WS:
    """One websocket client of the in-process app, with timeouts on every read."""

    def __init__(self, session, *, role: str):
        self.session = session
        self.role = role
        self.seen: list[dict] = []
        self.welcome: dict | None = None

    def send(self, message: dict | str) -> None:
        self.session.send_text(message if isinstance(message, str) else json.dumps(message))

    def recv(self, seconds: float = 5.0) -> dict:
        # TestClient's own receive() has no timeout; a missing message must fail, not hang.
        stream = self.session._send_rx  # noqa: SLF001 - the session's outgoing ASGI messages

        async def receive():
            with anyio.fail_after(timeout(seconds)):
                return await stream.receive()

        message = self.session.portal.call(receive)
        if message["type"] == "websocket.close":
            raise Closed(message.get("code", 1000), message.get("reason", ""))
        parsed = json.loads(message["text"])
        self.seen.append(parsed)
        return parsed

    def expect(self, type_: str, seconds: float = 5.0, **fields) -> dict:
        """Read until a message of `type_` (matching `fields`) arrives."""
        deadline = time.monotonic() + timeout(seconds)
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(
                    f"{self.role}: no {type_} {fields} within {seconds} s; "
                    f"seen {[m['type'] for m in self.seen[-10:]]}"
                )
            message = self.recv(left)
            if message["type"] == type_ and all(message.get(k) == v for k, v in fields.items()):
                return message

    def quiet(self, seconds: float = 0.1) -> list[dict]:
        """Everything that arrives within `seconds` (to check that nothing was sent)."""
        got = []
        try:
            while True:
                got.append(self.recv(seconds))
        except TimeoutError:
            return got

    def closed_code(self, seconds: float = 5.0) -> int:
        try:
            while True:
                self.recv(seconds)
        except Closed as exc:
            return exc.code

    def ping(self) -> None:
        """A round trip: everything this client sent before is handled when it returns."""
        self.send({"type": "ping", "id": 1, "t0": 0})
        self.expect("pong")

    def close(self) -> None:
        self.session.close()


class App:
    """The app with its TestClient, its manual clock, and REST helpers."""

    def __init__(self, client: TestClient, clock: ManualClock, data_dir: Path):
        self.client = client
        self.clock = clock
        self.data_dir = data_dir
        self._sessions: list = []

    @property
    def hub(self) -> Hub:
        return self.client.app.state.hub

    def api(
        self,
        method: str,
        path: str,
        body: Any = None,
        *,
        status: int | None = None,
        token: str | None = EXPERIMENTER_TOKEN,
        text: str | None = None,
        raw: bool = False,
    ):
        """One request; asserts its status (any 2xx by default); the JSON body, or the response
        itself with `raw`."""
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        if text is not None:
            response = self.client.request(
                method, path, content=text, headers={**headers, "Content-Type": "text/plain"}
            )
        else:
            response = self.client.request(method, path, json=body, headers=headers)
        if status is not None:
            assert response.status_code == status, (response.status_code, response.text)
        else:
            assert response.is_success, (response.status_code, response.text)
        return response if raw else response.json()

    def session(self, mode: str, **body) -> tuple[str, dict]:
        sid = self.api("POST", "/api/sessions", {"mode": mode, **body})["id"]
        return sid, self.api("GET", f"/api/sessions/{sid}/credentials")

    def connect(self, role: str, token: str, *, session_id: str | None = None) -> WS:
        path = "/ws" + (f"?session={session_id}" if session_id else "")
        session = self.client.websocket_connect(path)
        session.__enter__()
        self._sessions.append(session)
        ws = WS(session, role=role)
        ws.send({"type": "hello", "version": 1, "role": role, "token": token, "client": "inproc"})
        ws.welcome = ws.expect("welcome")
        return ws

    def console(self, session_id: str) -> WS:
        return self.connect("console", EXPERIMENTER_TOKEN, session_id=session_id)

    def state(self, sid: str) -> dict:
        return self.api("GET", f"/api/sessions/{sid}")["state"]

    def to_next_deadline(self, sid: str) -> int:
        """Jump the clock to the session's next scheduled point; return how far it went."""
        deadline = self.hub.runner(sid).core.next_deadline()
        assert deadline is not None, "nothing is scheduled"
        step = max(0, deadline - self.clock.now())
        self.clock.advance(step)
        return step

    def tick(self, sid: str) -> int:
        """Jump to the session's next scheduled point and wait until the runner has taken it;
        return the point's time."""
        runner = self.hub.runner(sid)
        deadline = runner.core.next_deadline()
        assert deadline is not None, "nothing is scheduled"
        self.clock.advance(max(0, deadline - self.clock.now()))
        self.wait_for(
            lambda: (runner.state.last_at or 0) >= deadline, what=f"the tick at {deadline}"
        )
        return deadline

    def wait_for(
        self, condition: Callable[[], Any], seconds: float = 5.0, what: str = "the condition"
    ):
        """Wait (real time) until `condition()` is truthy; return its value."""
        deadline = time.monotonic() + timeout(seconds)
        while True:
            value = condition()
            if value:
                return value
            if time.monotonic() > deadline:
                raise AssertionError(f"{what} did not hold within {seconds} s")
            time.sleep(0.002)

    def close_all(self) -> None:
        for session in reversed(self._sessions):
            try:
                session.__exit__(None, None, None)
            except (WebSocketDisconnect, RuntimeError, Closed):
                pass


@contextmanager
def running_app(
    data_dir: Path, *, clock: ManualClock | None = None, **settings: Any
) -> Iterator[App]:
    """The app on `data_dir`, started (lifespan run) and stopped around the block."""
    data_dir.mkdir(parents=True, exist_ok=True)
    clock = clock or ManualClock()
    app = create_app(
        Settings(data_dir=data_dir, experimenter_token=EXPERIMENTER_TOKEN, **settings), clock=clock
    )
    with TestClient(app) as client:
        harness = App(client, clock, data_dir)
        try:
            yield harness
        finally:
            harness.close_all()


class CommitFaults:
    """Test-only fault hook: the database's next `fail` commits raise as a database that has gone
    away does (sqlalchemy's OperationalError), before anything is written. Installed on one
    Database instance; `storage.db` itself is untouched."""

    def __init__(self, db):
        self._real = db.commit_step
        self.fail = 0
        self.failed: list[str] = []  # the kinds whose commit failed
        db.commit_step = self._commit_step

    def _commit_step(self, **kwargs):
        if self.fail:
            self.fail -= 1
            self.failed.append(kwargs["kind"])
            raise OperationalError("COMMIT", {}, Exception("disk I/O error (injected)"))
        return self._real(**kwargs)
