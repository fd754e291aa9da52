"""Session runners: one per live session, driving the engine with the server clock.

Everything a runner decides happens synchronously on the event loop: engine step, database commit,
recording, then messages to clients. No await sits between the engine and the commit, so events
are serialised without a lock, and nothing is acknowledged before it is committed. A timer task
sleeps until the engine's next deadline (never polls) and feeds it a tick.
"""

from __future__ import annotations

import asyncio
import json
import logging
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from pydantic import BaseModel, ValidationError

from protocol.engine import (
    EVENT_ADAPTER, Answer, BehaviourSet, Effect, Engine, Event, GoalReached, Paused, PauseSession,
    Phase, Presence, PromptClosed, Prompt, Resumed, SessionEnded, TaskEnded, TaskStarted, Tick,
)
from protocol.errors import IllegalEvent
from protocol.messages import (
    STREAM_DATA, AnswerAck, AnswerMsg, BehaviourMsg, ClockReport, ErrorCode, Frames, LogMsg,
    PauseMsg, Pose, PromptClosedMsg, PromptMsg, PromptOpen, QuestionMsg, ResumeMsg, Role,
    SessionEndedMsg, SessionState, StateMsg, StreamKind, TaskEndedMsg, TaskStartedMsg,
    WorldSnapshot,
)
from protocol.study import RATING_MAX, RATING_MIN, Study
from protocol.wire import mapped_time_problem
from server.clock import ServerClock
from storage.db import AnswerRow, Database, PromptRow, SessionRow
from storage.recorder import Recorder

log = logging.getLogger("sean_together.runner")

SEND_QUEUE = 4096  # messages a client may fall behind before it is dropped

ENGINE_CODES = {
    "prompt_not_open": ErrorCode.PROMPT_NOT_OPEN,
    "rating_out_of_range": ErrorCode.RATING_OUT_OF_RANGE,
    "bad_ratings": ErrorCode.BAD_RATINGS,
    "stale_task": ErrorCode.STALE_TASK,
}


class ClientError(Exception):
    """A message the session cannot take; becomes an `error` reply, the socket lives on."""

    def __init__(self, code: ErrorCode, message: str):
        self.code = code
        super().__init__(message)


@dataclass(eq=False)  # compared and hashed by identity: consoles live in a set
class Connection:
    """One websocket client. `send` never waits: a client that falls too far behind is dropped."""

    role: Role
    session_id: str
    name: str
    close: Callable[[int, str], Any]  # schedules closing the socket
    queue: asyncio.Queue = field(default_factory=lambda: asyncio.Queue(SEND_QUEUE))
    streams: dict[str, StreamKind] = field(default_factory=dict)
    offset: int = 0  # server clock = client clock + offset (+ drift since `clock_at`)
    clock_at: int = 0
    drift: float = 0.0  # ppm / 1e6
    rtt: int | None = None
    clock_synced: bool = False
    dropped: bool = False

    def to_server(self, client_time: int) -> int:
        if self.drift:
            return client_time + self.offset + round(self.drift * (client_time - self.clock_at))
        return client_time + self.offset

    def send(self, message: BaseModel) -> None:
        self.send_text(message.model_dump_json())

    def send_text(self, text: str | Callable[[], str]) -> None:
        """Queue text, or a function the writer calls just before sending (for timestamps)."""
        if self.dropped:
            return
        try:
            self.queue.put_nowait(text)
        except asyncio.QueueFull:
            self.dropped = True
            log.warning("dropping slow %s client of session %s", self.role, self.session_id)
            self.close(1008, "client too slow")


class StreamStats:
    """Live health of one stream: rate, last message age, sequence gaps, latency."""

    __slots__ = ("name", "kind", "role", "count", "last_seq", "gaps", "missing", "last_at",
                 "recent", "latencies")

    def __init__(self, name: str, kind: StreamKind, role: Role):
        self.name, self.kind, self.role = name, kind, role
        self.count = self.gaps = self.missing = 0
        self.last_seq: int | None = None
        self.last_at: int | None = None
        self.recent: deque[int] = deque(maxlen=4096)  # receive times, for the rate
        self.latencies: deque[int] = deque(maxlen=512)  # receive - mapped capture time

    def add(self, seq: int, received: int, captured: int) -> None:
        if self.last_seq is not None and seq > self.last_seq + 1:
            self.gaps += 1
            self.missing += seq - self.last_seq - 1
        self.last_seq = seq if self.last_seq is None else max(seq, self.last_seq)
        self.count += 1
        self.last_at = received
        self.recent.append(received)
        self.latencies.append(received - captured)

    def report(self, now: int, window: int = 2_000_000_000) -> dict:
        recent = [t for t in self.recent if now - t <= window]
        age = None if self.last_at is None else now - self.last_at
        ordered = sorted(self.latencies)
        return {
            "stream": self.name, "kind": self.kind.value, "client": self.role.value,
            "count": self.count, "rate_hz": round(len(recent) / (window / 1e9), 2),
            "last_age_ms": None if age is None else round(age / 1e6, 1),
            "silent": age is None or age > SILENT_AFTER_NS,
            "gaps": self.gaps, "missing": self.missing,
            "latency_ms_median": round(ordered[len(ordered) // 2] / 1e6, 3) if ordered else None,
            "latency_ms_p99": round(ordered[int(0.99 * (len(ordered) - 1))] / 1e6, 3)
            if ordered else None,
        }


SILENT_AFTER_NS = 1_000_000_000  # a stream silent this long (session time) is flagged


def prompt_message(study: Study, prompt: Prompt) -> PromptMsg:
    return PromptMsg(
        id=prompt.id, task_index=prompt.task_index, phase=prompt.phase,
        opened_at=prompt.opened_at,
        questions=[QuestionMsg(id=q.id, text=q.text, anchors=list(q.anchors))
                   for q in study.questions if q.id in prompt.questions],
    )


class SessionRunner:
    def __init__(self, *, row: SessionRow, study: Study, engine: Engine, db: Database,
                 clock: ServerClock, recordings_dir: Path, console_hz: float = 10.0):
        self.id = row.id
        self.row = row
        self.mode = row.mode
        self.study = study
        self.engine = engine
        self.db = db
        self.clock = clock
        self.console_period = 1.0 / console_hz
        self.world: Connection | None = None
        self.phone: Connection | None = None
        self.consoles: set[Connection] = set()
        self.seq = db.next_seq(session_id=row.id)
        self.answered = {p.prompt_id for p in db.prompts(session_id=row.id)
                         if p.outcome == "answered"}
        self.latest: dict[str, dict] = {}  # stream name -> latest data, for the console
        self.stats: dict[str, StreamStats] = {}
        self.occupancy: dict | None = None  # the latest occupancy map, and how often it changed
        self.map_version = 0
        self._wake = asyncio.Event()
        self._tasks: list[asyncio.Task] = []
        self.recorder = Recorder(self._recording_path(recordings_dir, row.id), metadata={
            "session_id": row.id, "study_id": row.study_id, "mode": row.mode,
            "seed": row.seed, "time_scale": row.time_scale, "participant_id": row.participant_id,
            "study_toml": row.study_toml,
        })
        if row.recording is None:
            db.update_session(session_id=row.id, recording=str(self.recorder.path))

    @staticmethod
    def _recording_path(directory: Path, session_id: str) -> Path:
        """`<id>.mcap`, or `<id>.<n>.mcap` for the n-th part after a restart."""
        path, n = directory / f"{session_id}.mcap", 1
        while path.exists():
            path, n = directory / f"{session_id}.{n}.mcap", n + 1
        return path

    # -- lifecycle ------------------------------------------------------------------------

    def start_tasks(self) -> None:
        self._tasks = [asyncio.create_task(self._timer(), name=f"timer-{self.id}"),
                       asyncio.create_task(self._console_loop(), name=f"console-{self.id}"),
                       asyncio.create_task(self._flusher(), name=f"flush-{self.id}")]

    async def _flusher(self) -> None:
        """Bound what a crash can lose: frames reach the file within about half a second."""
        while not self.ended:
            await asyncio.sleep(0.25)
            if not self.ended:
                self.recorder.maybe_flush()

    @property
    def ended(self) -> bool:
        return self.engine.state.phase is Phase.ENDED

    async def shutdown(self) -> None:
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            try:
                await task
            except (asyncio.CancelledError, Exception):
                pass
        self.recorder.close()

    async def _timer(self) -> None:
        while not self.ended:
            self._wake.clear()
            deadline = self.engine.next_deadline()
            if deadline is None:
                await self._wake.wait()
                continue
            delay = self.clock.real_seconds(deadline - self.clock.now())
            if delay > 0:
                try:
                    await asyncio.wait_for(self._wake.wait(), delay)
                    continue  # something changed the schedule: look again
                except TimeoutError:
                    pass
            now = self.clock.now()
            if now < deadline:
                continue
            try:
                self.apply(Tick(at=now))
            except Exception:  # noqa: BLE001 - a fault here must not kill the session silently
                log.exception("session %s: timer step failed", self.id)
                await asyncio.sleep(0.05)

    def _answer_role(self) -> Role:
        return Role.WORLD if self.mode == "vr" else Role.PHONE

    # -- the one way state changes ----------------------------------------------------------

    def apply(self, event: Event, *, answer: tuple[Connection, AnswerMsg] | None = None) -> list[Effect]:
        """Step the engine, commit the event and its consequences, record, then notify clients.
        Raises IllegalEvent (nothing is stored) when the engine refuses the event."""
        effects = self.engine.handle(event)
        if isinstance(event, Tick) and not effects:
            return effects
        # A tick acknowledges nothing a client sent, and its effects follow from the log: a
        # replay after a crash decides the same pause with the same prompt id. So the world
        # hears of a due pause before the commit, not after it (the commit is most of the wait).
        early = isinstance(event, Tick)
        if early:
            self._dispatch(effects)
        opened, closed = [], []
        for effect in effects:
            if isinstance(effect, Paused) and effect.prompt is not None:
                p = effect.prompt
                opened.append(PromptRow(
                    session_id=self.id, prompt_id=p.id, task_index=p.task_index, phase=p.phase,
                    from_behaviour=p.from_behaviour, to_behaviour=p.to_behaviour,
                    switch_at_ns=p.switch_at, t_ns=p.t, active_ns=p.active, due_ns=p.due,
                    opened_at_ns=p.opened_at))
            elif isinstance(effect, PromptClosed):
                closed.append((effect.prompt_id, effect.due, effect.outcome))
        answers = []
        if answer is not None:
            conn, msg = answer
            for qid, rating in msg.ratings.items():
                answers.append(AnswerRow(
                    session_id=self.id, prompt_id=msg.prompt_id, question_id=qid, rating=rating,
                    tapped_at_client_ns=msg.tapped_at, tapped_at_ns=conn.to_server(msg.tapped_at),
                    received_at_ns=event.at, active_ns=self.engine.state.active, role=conn.role))
        state = self.engine.state
        values: dict[str, Any] = {"status": state.phase.value, "task_index": state.task_index}
        if any(isinstance(e, SessionEnded) for e in effects):
            values["ended_reason"] = state.ended_reason
        self.db.commit_step(
            session_id=self.id, seq=self.seq, kind=event.kind, at_ns=event.at,
            payload=EVENT_ADAPTER.dump_python(event, mode="json"), engine_event=True,
            opened=opened, closed=closed, answers=answers, session_values=values)
        self.seq += 1
        self._record(event, effects, answer)
        self.recorder.flush()  # protocol events are rare and precious: on disk at once
        if not early:
            self._dispatch(effects)
        if self.ended:
            self.recorder.close()  # complete the file now: it is ready for export at once
            self.db.update_session(session_id=self.id, ended_at=_utcnow())
        self._wake.set()
        return effects

    def note(self, *, kind: str, text: str, data: dict | None = None) -> int:
        """A server note in the event log and the recording (not replayed by the engine)."""
        at = self.clock.now()
        payload = {"text": text, "kind": kind, **(data or {})}
        self.db.commit_step(session_id=self.id, seq=self.seq, kind=kind, at_ns=at,
                            payload=payload, engine_event=False)
        self.seq += 1
        self.recorder.write("/session/notes", log_time=at, message=payload)
        self.recorder.write_log(f"{kind}: {text}", log_time=at)
        self._to_consoles(LogMsg(at=at, kind=kind, data=payload))
        return at

    def _record(self, event: Event, effects: list[Effect], answer) -> None:
        rec = self.recorder
        rec.write("/protocol/events", log_time=event.at,
                  message=EVENT_ADAPTER.dump_python(event, mode="json"))
        for effect in effects:
            rec.write("/protocol/effects", log_time=event.at, publish_time=effect.due,
                      message=effect.model_dump(mode="json"))
            rec.write_log(_describe(effect), log_time=event.at, stamp=effect.due)
            if isinstance(effect, Paused) and effect.prompt is not None:
                rec.write("/protocol/prompts", log_time=event.at, publish_time=effect.due,
                          message=prompt_message(self.study, effect.prompt).model_dump(mode="json"))
        if answer is not None:
            conn, msg = answer
            rec.write("/protocol/answers", log_time=event.at,
                      publish_time=conn.to_server(msg.tapped_at), message={
                          **msg.model_dump(mode="json"), "tapped_at_server": conn.to_server(msg.tapped_at),
                          "received_at": event.at, "role": conn.role.value, "duplicate": False})
            rec.write_log(f"answer {msg.prompt_id}: " + ", ".join(
                f"{q} {r}" for q, r in msg.ratings.items()), log_time=event.at)

    # -- messages to clients ----------------------------------------------------------------

    def state_message(self, role: Role) -> SessionState:
        s, now = self.engine.state, self.clock.now()
        task = self.study.tasks[s.task_index] if s.task_index >= 0 else None
        prompt = s.prompt
        show_prompt = prompt is not None and (
            role is Role.CONSOLE or (role is Role.WORLD) == (self.mode == "vr"))
        return SessionState(
            session_id=self.id, mode=self.mode, phase=s.phase.value, task_index=s.task_index,
            task_count=len(self.study.tasks), task_name=task.name if task else None,
            behaviour=s.behaviour if role is not Role.PHONE and s.task_index >= 0 else None,
            active=s.active_at(now), at=now,
            prompt=prompt_message(self.study, prompt) if show_prompt else None,
            prompts_answered=len(self.answered), ended_reason=s.ended_reason,
        )

    def _dispatch(self, effects: list[Effect]) -> None:
        world, phone = self.world, self.phone
        for effect in effects:
            if isinstance(effect, TaskStarted):
                msg = TaskStartedMsg(task_index=effect.task_index, name=effect.name,
                                     start=Pose(**effect.start.model_dump()),
                                     goal=Pose(**effect.goal.model_dump()), due=effect.due)
                self._send(world, msg)
            elif isinstance(effect, BehaviourSet):
                self._send(world, BehaviourMsg(task_index=effect.task_index,
                                               behaviour=effect.behaviour,
                                               previous=effect.previous, t=effect.t))
            elif isinstance(effect, Paused):
                if effect.prompt is None:
                    self._send(world, PauseMsg(reason="experimenter", due=effect.due))
                else:
                    pmsg = prompt_message(self.study, effect.prompt)
                    self._send(world, PauseMsg(reason="prompt", due=effect.due,
                                               prompt=pmsg if self.mode == "vr" else None))
                    if self.mode == "real":
                        self._send(phone, PromptOpen(prompt=pmsg))
            elif isinstance(effect, PromptClosed):
                if effect.outcome == "answered":
                    self.answered.add(effect.prompt_id)
                msg = PromptClosedMsg(prompt_id=effect.prompt_id, outcome=effect.outcome)
                self._send(world, msg)
                self._send(phone, msg)
            elif isinstance(effect, Resumed):
                self._send(world, ResumeMsg(due=effect.due))
            elif isinstance(effect, TaskEnded):
                msg = TaskEndedMsg(task_index=effect.task_index, reason=effect.reason)
                self._send(world, msg)
                self._send(phone, msg)
            elif isinstance(effect, SessionEnded):
                msg = SessionEndedMsg(reason=effect.reason)
                for conn in (world, phone, *self.consoles):
                    self._send(conn, msg)
            self._to_consoles(LogMsg(at=effect.due, kind=effect.kind,
                                     data=effect.model_dump(mode="json")))
        if phone is not None:
            self._send(phone, StateMsg(state=self.state_message(Role.PHONE)))
        if self.consoles:
            self._to_consoles(StateMsg(state=self.state_message(Role.CONSOLE)))
        if self.ended:
            for conn in (world, phone, *self.consoles):
                if conn is not None:
                    conn.close(1000, "session ended")

    @staticmethod
    def _send(conn: Connection | None, message: BaseModel) -> None:
        if conn is not None:
            conn.send(message)

    def _to_consoles(self, message: BaseModel) -> None:
        if self.consoles:
            text = message.model_dump_json()
            for conn in list(self.consoles):
                conn.send_text(text)

    async def _console_loop(self) -> None:
        """Throttled world snapshots for consoles: ingest never waits for a viewer."""
        while not self.ended:
            await asyncio.sleep(self.console_period)
            if self.consoles:  # also when nothing arrives: that is what "silent" is about
                self._to_consoles(WorldSnapshot(at=self.clock.now(), streams=dict(self.latest),
                                                health=self.stream_health(),
                                                clients=self.clients(),
                                                map_version=self.map_version))

    # -- client input -------------------------------------------------------------------------

    def attach(self, conn: Connection) -> None:
        if conn.role is Role.CONSOLE:
            self.consoles.add(conn)
            return
        previous = self.world if conn.role is Role.WORLD else self.phone
        if previous is not None:
            previous.close(4409, "replaced by a new connection")
        if conn.role is Role.WORLD:
            self.world = conn
            self._catch_up(conn)
        else:
            self.phone = conn
        self.note(kind="client_connected", text=f"{conn.role.value} connected ({conn.name})",
                  data={"role": conn.role.value, "client": conn.name})
        if conn.role is self._answer_role() and not self.ended:
            self.apply(Presence(at=self.clock.now(), connected=True))

    def _catch_up(self, conn: Connection) -> None:
        """A world that (re)connects mid-task learns where things are: the task, the current
        behaviour and, if the interaction is paused, the pause."""
        s, now = self.engine.state, self.clock.now()
        if s.phase not in (Phase.RUNNING, Phase.PROMPTING, Phase.PAUSED):
            return
        task = self.study.tasks[s.task_index]
        conn.send(TaskStartedMsg(task_index=s.task_index, name=task.name,
                                 start=Pose(**task.start.model_dump()),
                                 goal=Pose(**task.goal.model_dump()), t=s.task_time_at(now)))
        conn.send(BehaviourMsg(task_index=s.task_index, behaviour=s.behaviour,
                               previous=s.sequence[s.segment - 1] if s.segment else None,
                               t=s.segment_start))
        if s.phase is Phase.PROMPTING:
            conn.send(PauseMsg(reason="prompt", due=s.prompt.due, prompt=prompt_message(
                self.study, s.prompt) if self.mode == "vr" else None))
        elif s.phase is Phase.PAUSED:
            conn.send(PauseMsg(reason="experimenter", due=s.last_at or now))

    def detach(self, conn: Connection) -> None:
        if conn.role is Role.CONSOLE:
            self.consoles.discard(conn)
            return
        if self.world is conn:
            self.world = None
        elif self.phone is conn:
            self.phone = None
        else:
            return  # already replaced
        if not self.ended:
            self.note(kind="client_disconnected", text=f"{conn.role.value} disconnected",
                      data={"role": conn.role.value})
            if conn.role is self._answer_role():
                self.apply(Presence(at=self.clock.now(), connected=False))

    def announce(self, conn: Connection, streams) -> None:
        if self.ended:
            raise ClientError(ErrorCode.SESSION_NOT_RUNNING, "the session has ended")
        for info in streams:
            conn.streams[info.name] = info.kind
            self.recorder.add_stream(info.name, info.kind)
            if info.name not in self.stats:
                self.stats[info.name] = StreamStats(info.name, info.kind, conn.role)

    def frames(self, conn: Connection, msg: Frames) -> list[ClientError]:
        """The hot path: validate, map the clock, record. Bad frames are reported, good ones kept."""
        if self.ended:
            raise ClientError(ErrorCode.SESSION_NOT_RUNNING, "the session has ended")
        now = self.clock.now()
        errors: list[ClientError] = []
        rec, latest, to_server, stats = self.recorder, self.latest, conn.to_server, self.stats
        for frame in msg.frames:
            kind = conn.streams.get(frame.stream)
            if kind is None:
                errors.append(ClientError(ErrorCode.STREAM_NOT_ANNOUNCED,
                                          f"stream {frame.stream!r} was not announced"))
                continue
            try:
                STREAM_DATA[kind].model_validate(frame.data)
            except ValidationError as exc:
                errors.append(ClientError(ErrorCode.INVALID_FRAME, f"{frame.stream} seq "
                                          f"{frame.seq}: {_first_error(exc)}"))
                continue
            captured = to_server(frame.t)
            problem = mapped_time_problem("t", captured, now)
            if problem is not None:
                errors.append(ClientError(ErrorCode.INVALID_FRAME,
                                          f"{frame.stream} seq {frame.seq}: {problem}"))
                continue
            rec.write_frame(frame.stream, seq=frame.seq, log_time=now, publish_time=captured,
                            data=frame.data)
            stats[frame.stream].add(frame.seq, now, captured)
            if kind is StreamKind.OCCUPANCY:  # large and rare: consoles fetch it by REST
                self.occupancy = frame.data
                self.map_version += 1
            elif kind is not StreamKind.FACE:
                latest[frame.stream] = frame.data
        rec.maybe_flush()
        return errors

    def recorder_health(self) -> dict:
        waits = sorted(self.recorder.flush_latencies)
        return {"messages": self.recorder.messages, "flushes": len(waits),
                "disk_wait_ms_p99": round(waits[int(0.99 * (len(waits) - 1))] / 1e6, 1)
                if waits else None,
                "disk_wait_ms_max": round(waits[-1] / 1e6, 1) if waits else None}

    def stream_health(self) -> list[dict]:
        now = self.clock.now()
        return [stats.report(now) for stats in self.stats.values()]

    def clients(self) -> list[dict]:
        return [{"role": c.role.value, "client": c.name, "clock_synced": c.clock_synced,
                 "offset_ms": c.offset / 1e6, "rtt_ms": None if c.rtt is None else c.rtt / 1e6,
                 "drift_ppm": c.drift * 1e6}
                for c in (self.world, self.phone, *self.consoles) if c is not None]

    def clock_report(self, conn: Connection, msg: ClockReport) -> None:
        """Adopt a client's clock estimate, and record it so the mapping can be redone offline."""
        conn.offset, conn.rtt, conn.clock_synced = msg.offset, msg.rtt, True
        conn.drift = msg.drift_ppm * 1e-6 if msg.at is not None else 0.0
        conn.clock_at = msg.at or 0
        if not self.ended:
            self.recorder.write_clock(conn.role.value, log_time=self.clock.now(),
                                      message=msg.model_dump(mode="json"))

    def answer(self, conn: Connection, msg: AnswerMsg) -> AnswerAck:
        expected_role = self._answer_role()
        if conn.role is not expected_role:
            raise ClientError(ErrorCode.NOT_ALLOWED_FOR_ROLE,
                              f"in {self.mode} mode the {expected_role.value} client answers")
        for qid, rating in msg.ratings.items():
            if not RATING_MIN <= rating <= RATING_MAX:
                raise ClientError(ErrorCode.RATING_OUT_OF_RANGE,
                                  f"{qid}: rating {rating} is outside 1-5")
        problem = mapped_time_problem("tapped_at", conn.to_server(msg.tapped_at), self.clock.now())
        if problem is not None:
            raise ClientError(ErrorCode.INVALID_MESSAGE, problem)
        if msg.prompt_id in self.answered:
            now = self.clock.now()
            self.recorder.write("/protocol/answers", log_time=now, message={
                **msg.model_dump(mode="json"), "tapped_at_server": conn.to_server(msg.tapped_at),
                "received_at": now, "role": conn.role.value, "duplicate": True})
            return AnswerAck(prompt_id=msg.prompt_id, duplicate=True)
        event = Answer(at=self.clock.now(), prompt_id=msg.prompt_id, ratings=msg.ratings)
        self._engine_call(event, answer=(conn, msg))
        return AnswerAck(prompt_id=msg.prompt_id, duplicate=False)

    def goal_reached(self, task_index: int) -> None:
        self._engine_call(GoalReached(at=self.clock.now(), task_index=task_index))

    def _engine_call(self, event: Event, **kwargs) -> None:
        try:
            self.apply(event, **kwargs)
        except IllegalEvent as exc:
            code = ENGINE_CODES.get(exc.code)
            if code is None:
                code = (ErrorCode.SESSION_NOT_RUNNING if exc.phase in ("idle", "ended")
                        else ErrorCode.NOT_ALLOWED_NOW)
            raise ClientError(code, exc.reason) from None


def _describe(effect: Effect) -> str:
    """One line per engine effect, for Foxglove's Log panel."""
    if isinstance(effect, BehaviourSet):
        return f"task {effect.task_index + 1}: behaviour {effect.behaviour}"
    if isinstance(effect, Paused):
        if effect.prompt is None:
            return "paused by the experimenter"
        p = effect.prompt
        return (f"pause {p.phase} switch {p.from_behaviour} -> {p.to_behaviour}: prompt {p.id}")
    if isinstance(effect, PromptClosed):
        return f"prompt {effect.prompt_id} {effect.outcome}"
    if isinstance(effect, Resumed):
        return "resumed"
    if isinstance(effect, TaskStarted):
        return f"task {effect.task_index + 1} ({effect.name}) started"
    if isinstance(effect, TaskEnded):
        return f"task {effect.task_index + 1} ended: {effect.reason}"
    return f"session ended: {effect.reason}"


def _utcnow():
    from datetime import datetime, timezone

    return datetime.now(timezone.utc)


def _first_error(exc: ValidationError) -> str:
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err["loc"])
    return f"{loc}: {err['msg']}" if loc else err["msg"]


def recovery_pause(runner: SessionRunner) -> None:
    """After a restart, a session that was running is paused at its last logged event: the
    experimenter resumes it (or ends it) from the console."""
    state = runner.engine.state
    if state.phase is Phase.RUNNING:
        runner.apply(PauseSession(at=state.last_at))
    if runner.engine.state.answerer_connected:  # nobody is connected to a fresh server
        runner.apply(Presence(at=runner.clock.now(), connected=False))
    runner.note(kind="recovered", text="server restarted; session rebuilt from its event log",
                data={"phase": runner.engine.state.phase.value})


def events_from_log(db: Database, session_id: str) -> list[Event]:
    return [EVENT_ADAPTER.validate_python(json.loads(row.payload))
            for row in db.events(session_id=session_id, engine_only=True)]
