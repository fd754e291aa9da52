"""An answer's acknowledgement first, the rest of its step a loop turn later, in the session's order
(server/runner.py `perform` and `settle`; docs/timing.md, "Fourth pass").

The runners, their database and recorders are the real ones, on a manual clock; the clients are
connections whose `push` takes what the runner sends, as a socket that sends at once does
(server/ws.py `Socket.push`), so a test sees exactly which loop turn each message left in.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import pytest
from mcap.reader import make_reader

from protocol.engine import EndSession, PauseSession, StartSession
from protocol.messages import AnswerMsg, ClockReport, Frame, Frames, Role, StreamInfo
from server.auth import ExperimenterAuth, Tokens
from server.clock import ManualClock
from server.hub import DEFAULT_STUDY_ID, Hub
from server.runner import Connection, SessionRunner
from server.settings import Settings
from storage.db import Database
from tests.inproc import RATINGS

FOLLOW_UP = {  # what an answer makes each participant's client hear after its acknowledgement
    Role.PHONE: ["prompt_closed", "state"],
    Role.WORLD: ["prompt_closed", "resume"],
}


class Client:
    """A connection whose pushes are taken at once, in order (`sent`: the message types)."""

    def __init__(self, runner: SessionRunner, role: Role):
        self.conn = Connection(role=role, session_id=runner.id, name="test", close=self._close)
        self.conn.push = self._take
        self.conn.wake = self._take  # a console's writer task, without the hop
        self.messages: list[dict] = []
        self.closed: tuple[int, str] | None = None

    @property
    def sent(self) -> list[str]:
        return [m["type"] for m in self.messages]

    def _take(self) -> None:
        while self.conn.outbox:
            item = self.conn.outbox.popleft()
            self.messages.append(json.loads(item() if callable(item) else item))

    def _close(self, code: int, reason: str) -> None:
        self.closed = (code, reason)


class Lab:
    """Sessions in real mode on one hub, each with its world and phone connected."""

    def __init__(self, data_dir: Path):
        self.clock = ManualClock()
        self.db = Database(f"sqlite:///{data_dir / 'sean-together.db'}")
        self.hub = Hub(
            settings=Settings(data_dir=data_dir),
            db=self.db,
            clock=self.clock,
            auth=ExperimenterAuth("unused"),
            tokens=Tokens(b"k" * 32),
        )
        self.hub.ensure_default_study()

    def session(self) -> tuple[SessionRunner, Client, Client]:
        runner = self.hub.create_session(
            study_id=DEFAULT_STUDY_ID, mode="real", participant_code=None, seed=4
        )
        world, phone = Client(runner, Role.WORLD), Client(runner, Role.PHONE)
        runner.attach(world.conn)
        runner.attach(phone.conn)
        runner.apply(StartSession(at=self.clock.now()))
        return runner, world, phone

    async def open_prompts(self, *runners: SessionRunner) -> None:
        """Jump to the latest of their next deadlines: each opens its first prompt."""
        self.clock.jump_to(max(r.core.next_deadline() for r in runners))
        for _ in range(100):
            if all(r.state.prompt is not None for r in runners):
                return
            await asyncio.sleep(0)
        raise AssertionError("the prompts did not open")

    def answer(self, runner: SessionRunner, phone: Client) -> str:
        prompt = runner.state.prompt
        runner.answer(
            phone.conn,
            AnswerMsg(prompt_id=prompt.id, ratings=RATINGS, tapped_at=self.clock.now()),
        )
        return prompt.id

    async def close(self) -> None:
        for runner in self.hub.runners.values():
            await runner.shutdown()
        self.db.close()


@pytest.fixture
async def lab(tmp_path):
    lab = Lab(tmp_path)
    yield lab
    await lab.close()


def recorded(runner: SessionRunner, topic: str) -> list[dict]:
    with open(runner.recorder.path, "rb") as handle:
        return [json.loads(m.data) for _, _, m in make_reader(handle).iter_messages(topics=[topic])]


async def test_answers_that_arrive_together_are_all_acknowledged_before_any_follow_up(lab):
    sessions = [lab.session() for _ in range(3)]
    await lab.open_prompts(*(runner for runner, _, _ in sessions))
    for _, world, phone in sessions:
        world.messages.clear()
        phone.messages.clear()
    recorded_before = [runner.recorder.messages for runner, _, _ in sessions]
    for runner, _, phone in sessions:  # one loop turn, as the answers of one read of the sockets
        lab.answer(runner, phone)
    # Every acknowledgement has left; nothing else of any of the three steps has been made.
    assert [phone.sent for _, _, phone in sessions] == [["answer_ack"]] * 3
    assert [world.sent for _, world, _ in sessions] == [[]] * 3
    assert [runner.recorder.messages for runner, _, _ in sessions] == recorded_before
    await asyncio.sleep(0)  # the next turn: each step's messages and records
    assert [phone.sent for _, _, phone in sessions] == [["answer_ack", *FOLLOW_UP[Role.PHONE]]] * 3
    assert [world.sent for _, world, _ in sessions] == [FOLLOW_UP[Role.WORLD]] * 3
    assert all(
        runner.recorder.messages > before
        for (runner, _, _), before in zip(sessions, recorded_before)
    )


async def test_an_acknowledged_answer_is_in_the_database_before_the_rest_of_its_step(lab):
    """What waits for the next turn is made from the step, and the step from what the database
    holds: a crash before that turn loses messages and records that the database has."""
    runner, _, phone = lab.session()
    await lab.open_prompts(runner)
    prompt_id = lab.answer(runner, phone)
    assert phone.sent[-1] == "answer_ack"
    (prompt,) = lab.db.prompts(session_id=runner.id)
    assert (prompt.prompt_id, prompt.outcome) == (prompt_id, "answered")
    assert {(a.question_id, a.rating) for a in lab.db.answers(session_id=runner.id)} == set(
        RATINGS.items()
    )
    assert lab.db.events(session_id=runner.id)[-1].kind == "answer"
    assert lab.db.get_session(session_id=runner.id).status == "running"


def _control(lab: Lab, runner: SessionRunner, world: Client) -> None:
    runner.apply(PauseSession(at=lab.clock.now()))


def _frames(lab: Lab, runner: SessionRunner, world: Client) -> None:
    frame = Frame(stream="robot_pose", seq=0, t=lab.clock.now(), data={"x": 1, "y": 2, "yaw": 0})
    assert runner.frames(world.conn, Frames(frames=[frame])) == []


def _clock_report(lab: Lab, runner: SessionRunner, world: Client) -> None:
    runner.clock_report(world.conn, ClockReport(offset=0, rtt=1000))


@pytest.mark.parametrize("after", [_control, _frames, _clock_report], ids=lambda f: f.__name__)
async def test_what_the_session_does_next_waits_for_the_rest_of_the_answers_step(lab, after):
    runner, world, phone = lab.session()
    runner.announce(world.conn, [StreamInfo(name="robot_pose", kind="robot_pose")])
    await lab.open_prompts(runner)
    world.messages.clear()
    lab.answer(runner, phone)
    after(lab, runner, world)  # in the same loop turn as the answer
    assert world.sent[:2] == FOLLOW_UP[Role.WORLD]  # the answer's messages went first
    if after is _control:
        assert world.sent[2:] == ["pause"]
    runner.apply(EndSession(at=lab.clock.now()))
    await asyncio.sleep(0)
    events = [e["kind"] for e in recorded(runner, "/protocol/events")]
    later = ["pause", "end"] if after is _control else ["end"]
    assert events[events.index("answer") :] == ["answer", *later]
    effects = [e["kind"] for e in recorded(runner, "/protocol/effects")]
    closed = effects.index("prompt_closed")
    assert effects[closed : closed + 2] == ["prompt_closed", "resume"]


async def test_a_client_that_connects_before_the_rest_of_the_step_hears_it_once(lab):
    """The world that connects is told where the session is (its catch-up); the answer's
    resume went to the world it replaces, not to the new one on top of that."""
    runner, world, phone = lab.session()
    await lab.open_prompts(runner)
    world.messages.clear()
    lab.answer(runner, phone)
    again = Client(runner, Role.WORLD)
    runner.attach(again.conn)
    await asyncio.sleep(0)
    assert world.sent == FOLLOW_UP[Role.WORLD] and world.closed is not None
    assert again.sent == ["task_started", "behaviour"]


async def test_an_answer_acknowledged_while_the_session_shuts_down_is_recorded(lab):
    """`shutdown` awaits (the prediction's last windows, the session's tasks): an answer taken
    meanwhile is acknowledged, and its records must reach the file before it is completed."""
    during = 0
    for turns in range(4):  # the answer lands in each of the turns the shutdown awaits in
        runner, _, phone = lab.session()
        await lab.open_prompts(runner)
        shutdown = asyncio.create_task(runner.shutdown())
        for _ in range(turns):
            await asyncio.sleep(0)
        if shutdown.done():
            continue
        during += 1
        prompt_id = lab.answer(runner, phone)
        await shutdown
        assert phone.sent[-3:] == ["answer_ack", *FOLLOW_UP[Role.PHONE]]
        assert prompt_id in [a["prompt_id"] for a in recorded(runner, "/protocol/answers")]
        assert prompt_id in [a.prompt_id for a in lab.db.answers(session_id=runner.id)]
    assert during >= 2  # the shutdown did await, in more than the turn it started in


async def test_a_fault_in_the_rest_of_a_step_still_arms_the_sessions_next_deadline(lab):
    """The rest of an answer's step fails halfway (a record cannot be written): the fault is
    logged, and the session's schedule goes on (its timer for the next switch is armed), or the
    session would run with no pauses until something else stepped it."""
    runner, world, phone = lab.session()
    await lab.open_prompts(runner)
    write = runner.recorder.write
    failed: list[str] = []

    def failing_once(topic, **kwargs):
        if not failed:
            failed.append(topic)
            raise OSError("disk full")
        return write(topic, **kwargs)

    runner.recorder.write = failing_once
    lab.answer(runner, phone)
    await asyncio.sleep(0)
    assert failed and runner.state.prompt is None
    world.messages.clear()
    for _ in range(3):  # the switch, then the pause after it: by the timer alone
        deadline = runner.core.next_deadline()
        assert deadline is not None
        lab.clock.jump_to(deadline)
        for _ in range(100):
            await asyncio.sleep(0)
            if runner.state.prompt is not None or runner.core.next_deadline() != deadline:
                break
        if runner.state.prompt is not None:
            break
    assert runner.state.prompt is not None
    assert "pause" in world.sent


async def test_a_pause_leaves_before_its_steps_records_and_consoles(lab, monkeypatch):
    """A timer's step sends to the participants first (the pause is due now); the consoles'
    messages and the step's records are made after (server/runner.py `_send_and_record`)."""
    from server.session_core import SessionCore

    runner, world, _ = lab.session()
    console = Client(runner, Role.CONSOLE)
    runner.attach(console.conn)
    await asyncio.sleep(0)  # the console's catch-up
    order: list[str] = []
    for client in (world, console):  # what each takes, as it leaves

        def noted(client=client, take=client._take) -> None:
            before = len(client.messages)
            take()
            order.extend(f"{client.conn.role.value} {m['type']}" for m in client.messages[before:])

        client.conn.push = noted
    world.conn.wake = lambda: None  # the world's socket sends at `push`, the consoles' at once
    console.conn.wake = console.conn.push
    made = SessionCore._records

    def records(self, *args, **kwargs):
        order.append("records")
        return made(self, *args, **kwargs)

    monkeypatch.setattr(SessionCore, "_records", records)
    await lab.open_prompts(runner)
    pause = order.index("world pause")
    assert "records" in order[pause:] and "console state" in order[pause:]
    before = order[:pause]
    assert "records" not in before and not any(o.startswith("console") for o in before)
