"""Session runners: the asyncio shell around the sans-I/O session core (server/session_core.py).

The core decides; the runner does: it commits a step to the database, and only once the commit has
succeeded makes it the core's state, records it and sends its messages. Everything happens
synchronously on the event loop, with no await between the decision and the commit, so events are
serialised without a lock and nothing is acknowledged before it is committed. A commit that fails
leaves the session exactly as it was before the event (`CommitFailed`; docs/server.md, "Atomic
steps"). An answer's acknowledgement leaves right after its commit, and the rest of its step in
the loop's next turn, ahead of anything else the session does (`perform`, `settle`). One timer on
the clock it was given holds the engine's next deadline (never polls) and feeds it a tick.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from array import array
from collections import deque
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ValidationError

from protocol.engine import (
    EVENT_ADAPTER,
    Effect,
    EngineState,
    Event,
    PauseSession,
    Phase,
    Presence,
    Tick,
)
from protocol.messages import (
    CLOSE_REPLACED,
    CLOSE_TOO_SLOW,
    MAX_STREAMS,
    STREAM_DATA,
    AnswerMsg,
    ClientInfo,
    ClockReport,
    ErrorCode,
    Frames,
    Predictions,
    RobotStatusMsg,
    Role,
    SessionState,
    StreamHealth,
    StreamInfo,
    StreamKind,
    WorldSnapshot,
)
from protocol.study import Study
from protocol.wire import mapped_time_problem
from server.clock import Clock, Timer
from server.errors import ServerError
from server.prediction import PredictionProcess, SessionPrediction
from server.session_core import (
    AnswerInput,
    ClientError,
    LogLine,
    SessionCore,
    Step,
)
from storage.db import Database, SessionRow
from storage.layout import DataLayout
from storage.model import LiveModel
from storage.recorder import Recorder

log = logging.getLogger("sean_together.runner")

SEND_QUEUE = 4096  # messages a client may fall behind before it is dropped
SILENT_AFTER_NS = 1_000_000_000  # a stream silent this long (session time) is flagged
RETRY_AFTER_FAILURE_S = 0.05  # a timer step whose commit failed is retried after this (real s)

__all__ = ["ClientError", "CommitFailed", "Connection", "SessionRunner"]


class CommitFailed(ServerError):
    """The database did not take a step: nothing of it happened (the session goes on)."""


@dataclass(eq=False)  # compared and hashed by identity: consoles live in a set
class Connection:
    """One websocket client. `send` never waits: messages go to the outbox, which the socket
    writes out (server/ws.py `Socket`); a client that falls too far behind is dropped."""

    role: Role
    session_id: str
    name: str
    close: Callable[[int, str], Any]  # schedules closing the socket
    wake: Callable[[], Any] = lambda: None  # tells the socket's writer that the outbox has more
    push: Callable[[], Any] = lambda: None  # sends the outbox now (a timer's step: `perform`)
    outbox: deque = field(default_factory=deque)  # text, or a function that makes it at send time
    streams: dict[str, StreamKind] = field(default_factory=dict)
    offset: int = 0  # server clock = client clock + offset (+ drift since `clock_at`)
    clock_at: int = 0
    drift: float = 0.0  # ppm / 1e6
    rtt: int | None = None
    clock_synced: bool = False
    dropped: bool = False
    last_heard: int = field(default_factory=time.monotonic_ns)  # real time of the last receive
    expired: bool = False  # closed for silence: what it sends from now on is dropped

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
        if len(self.outbox) >= SEND_QUEUE:
            self.dropped = True
            log.warning("dropping slow %s client of session %s", self.role, self.session_id)
            self.close(CLOSE_TOO_SLOW, "client too slow")
            return
        self.outbox.append(text)
        self.wake()


# Each stream kind's check, straight to its validator (BaseModel.model_validate's wrapper is a
# microsecond a frame on the hot path); the model built is dropped.
_VALIDATE = {
    kind: model.__pydantic_validator__.validate_python for kind, model in STREAM_DATA.items()
}

_RECENT = 4096  # receive times kept per stream, for the rate (a power of two)
_LATENCIES = 512  # receive - capture times kept per stream (a power of two)


class StreamStats:
    """Live health of one stream: rate, last message age, sequence gaps, latency. The recent
    receive times and latencies are rings of int64 (36 KB a stream; Python ints in a deque took
    five times that)."""

    __slots__ = (
        "name",
        "kind",
        "role",
        "count",
        "last_seq",
        "gaps",
        "missing",
        "last_at",
        "_recent",
        "_latencies",
    )

    def __init__(self, name: str, kind: StreamKind, role: Role):
        self.name, self.kind, self.role = name, kind, role
        self.count = self.gaps = self.missing = 0
        self.last_seq: int | None = None
        self.last_at: int | None = None
        self._recent = array("q", bytes(8 * _RECENT))
        self._latencies = array("q", bytes(8 * _LATENCIES))

    def add(self, seq: int, received: int, captured: int) -> None:
        if self.last_seq is not None and seq > self.last_seq + 1:
            self.gaps += 1
            self.missing += seq - self.last_seq - 1
        self.last_seq = seq if self.last_seq is None else max(seq, self.last_seq)
        i = self.count
        self._recent[i & (_RECENT - 1)] = received
        self._latencies[i & (_LATENCIES - 1)] = received - captured
        self.count = i + 1
        self.last_at = received

    def report(self, now: int, window: int = 2_000_000_000) -> StreamHealth:
        recent = np.frombuffer(self._recent, dtype=np.int64)[: min(self.count, _RECENT)]
        in_window = int(np.count_nonzero(now - recent <= window))
        age = None if self.last_at is None else now - self.last_at
        ordered = np.sort(
            np.frombuffer(self._latencies, dtype=np.int64)[: min(self.count, _LATENCIES)]
        )
        n = len(ordered)
        return StreamHealth(
            stream=self.name,
            kind=self.kind,
            client=self.role,
            count=self.count,
            rate_hz=round(in_window / (window / 1e9), 2),
            last_age_ms=None if age is None else round(age / 1e6, 1),
            silent=age is None or age > SILENT_AFTER_NS,
            gaps=self.gaps,
            missing=self.missing,
            latency_ms_median=round(int(ordered[n // 2]) / 1e6, 3) if n else None,
            latency_ms_p99=round(int(ordered[int(0.99 * (n - 1))]) / 1e6, 3) if n else None,
        )


class SessionRunner:
    def __init__(
        self,
        *,
        row: SessionRow,
        study: Study,
        state: EngineState,
        db: Database,
        clock: Clock,
        layout: DataLayout,
        console_hz: float = 10.0,
    ):
        self.id = row.id
        self.row = row
        self.mode = row.mode
        self.study = study
        self.db = db
        self.clock = clock
        self.console_period = 1.0 / console_hz
        self.core = SessionCore(
            session_id=row.id,
            study=study,
            seed=row.seed,
            mode=row.mode,
            state=state,
            seq=db.next_seq(session_id=row.id),
            answered={
                p.prompt_id for p in db.prompts(session_id=row.id) if p.outcome == "answered"
            },
        )
        self.connections: dict[Role, Connection] = {}  # world, robot, phone
        self.consoles: set[Connection] = set()
        self.robot_status: RobotStatusMsg | None = None  # the robot's latest, while connected
        self.latest: dict[str, dict] = {}  # stream name -> latest data, for the console
        self.stats: dict[str, StreamStats] = {}
        self.occupancy: dict | None = None  # the latest occupancy map, and how often it changed
        self.map_version = 0
        self._timer: Timer | None = None  # the engine's next deadline (`_arm`)
        self._retry: asyncio.TimerHandle | None = None
        self._unsettled: Step | None = None  # replied to; the rest waits a turn (`perform`)
        self._started = self._stopped = False
        self._tasks: list[asyncio.Task] = []
        self.prediction: SessionPrediction | None = None  # live prediction (server/prediction.py)
        self.prediction_off: Predictions | None = None  # its model could not be loaded again
        self.recorder = Recorder(
            layout.next_recording_part(row.id),
            metadata={
                "session_id": row.id,
                "study_id": row.study_id,
                "mode": row.mode,
                "seed": row.seed,
                "time_scale": row.time_scale,
                "participant_id": row.participant_id,
                "study_toml": row.study_toml,
            },
        )
        if row.recording is None:
            db.update_session(session_id=row.id, recording=str(self.recorder.path))

    @property
    def state(self) -> EngineState:
        return self.core.state

    @property
    def ended(self) -> bool:
        return self.core.ended

    @property
    def world(self) -> Connection | None:
        return self.connections.get(Role.WORLD)

    @property
    def robot(self) -> Connection | None:
        return self.connections.get(Role.ROBOT)

    @property
    def phone(self) -> Connection | None:
        return self.connections.get(Role.PHONE)

    # -- lifecycle ------------------------------------------------------------------------

    def start_tasks(self) -> None:
        self._started = True
        self._arm()
        self._tasks = [
            asyncio.create_task(self._console_loop(), name=f"console-{self.id}"),
            asyncio.create_task(self._flusher(), name=f"flush-{self.id}"),
        ]

    async def _flusher(self) -> None:
        """Bound what a crash can lose: frames reach the file within about half a second."""
        while not self.ended:
            await asyncio.sleep(0.25)
            if not self.ended:
                self.recorder.maybe_flush()

    def start_prediction(
        self,
        model: LiveModel,
        path: Path,
        *,
        history: Sequence[Path] = (),
        predicted: Collection[str] = (),
        history_effects: Sequence[dict] = (),
        process: PredictionProcess,
    ) -> SessionPrediction:
        """Predict the study's questions live with `model` (checked to fit by the caller), in
        the server's prediction `process`; `history`, `predicted` and `history_effects`: a
        session rebuilt after a restart (SessionPrediction)."""
        self.prediction = SessionPrediction(
            self,
            model,
            path,
            process=process,
            history=history,
            predicted=predicted,
            history_effects=history_effects,
        )
        self.prediction.start()
        return self.prediction

    def _complete_recording(self) -> None:
        """At the session's end: the recording completed now, or, with live prediction, as soon
        as the prediction process's last windows are recorded (in a task: perform is sync)."""
        if self.prediction is None:
            self.recorder.close()
        else:
            self.prediction.finish(then=self.recorder.close)

    async def shutdown(self) -> None:
        self.settle()
        if self.prediction is not None:  # the process's last windows, then record them here
            await self.prediction.stop()
        self._stopped = True
        for timer in (self._timer, self._retry):
            if timer is not None:
                timer.cancel()
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            try:
                await task
            except (asyncio.CancelledError, Exception):
                pass
        self.settle()  # an answer acknowledged while this awaited: its records go in first
        self.recorder.close()

    def _arm(self) -> None:
        """Set the one timer for the engine's next deadline (replacing any): it runs the tick
        in the loop turn in which it fires (no task to wake: every hop through the loop is a
        wait behind whatever else is ready, ~0.2 ms per busy session)."""
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if self.ended or self._stopped or not self._started:
            return
        deadline = self.core.next_deadline()
        if deadline is not None:
            self._timer = self.clock.call_at(deadline, self._deadline_reached)

    def _deadline_reached(self) -> None:
        self._timer = None
        if self.ended or self._stopped:
            return
        try:
            self.apply(Tick(at=self.clock.now()))
        except Exception as exc:  # noqa: BLE001 - a fault here must not stop the schedule
            if not isinstance(exc, CommitFailed):  # a storage fault is logged by perform
                log.exception("session %s: timer step failed", self.id)
            # Retried with the engine as it was, after a moment (real time).
            self._retry = asyncio.get_running_loop().call_later(RETRY_AFTER_FAILURE_S, self._arm)
            return
        self._arm()

    # -- performing steps -------------------------------------------------------------------

    def perform(self, step: Step, reply_to: Connection | None = None) -> None:
        """Commit a step; if the database takes it, make it the session's and carry it out: its
        reply (to `reply_to`), its messages, its records. Raises CommitFailed (logged, nothing
        done) when the commit fails.

        A step with a reply (an answer's `answer_ack`) sends the reply at once and leaves the
        rest for the loop's next turn (`settle`): the acknowledgements of answers that arrive
        together all leave before any of their steps' messages and records are even made. The
        session's order holds: whatever the session does next (a step, a client coming or
        going, frames, shutdown) settles first, so nothing of a later step is sent or recorded
        before what an earlier one left. A timer's step has no reply and is carried out at once."""
        self.settle()
        commit = step.commit
        if commit is not None:
            try:
                self.db.commit_step(
                    session_id=self.id,
                    seq=commit.seq,
                    kind=commit.kind,
                    at_ns=commit.at_ns,
                    payload=commit.payload,
                    engine_event=commit.engine_event,
                    opened=list(commit.opened),
                    closed=list(commit.closed),
                    answers=list(commit.answers),
                    session_values=commit.session_values,
                )
            except Exception as exc:  # noqa: BLE001 - any storage fault; the session goes on
                log.exception(
                    "session %s: the commit of %s (seq %d) failed; the session is as "
                    "it was before it",
                    self.id,
                    commit.kind,
                    commit.seq,
                )
                raise CommitFailed(f"{commit.kind} not stored: {type(exc).__name__}") from exc
        self.core.accept(step)
        if reply_to is not None and step.reply is not None:
            reply_to.send(step.reply)
            reply_to.push()  # the acknowledgement leaves now, in this loop turn
            self._unsettled = step
            asyncio.get_running_loop().call_soon(self.settle)
            return
        self._carry_out(step)

    def settle(self) -> None:
        """Carry out the step whose reply has gone and whose rest waits (`perform`). A fault
        here is logged: the step is committed and acknowledged, and the session goes on."""
        step = self._unsettled
        if step is None:
            return
        self._unsettled = None
        try:
            self._carry_out(step)
        except Exception:  # noqa: BLE001 - what the database holds stands
            log.exception("session %s: carrying out a committed step failed", self.id)

    def _carry_out(self, step: Step) -> None:
        """A committed step's messages (each client's leave now: `Connection.push`; the
        consoles' with their writers), closes and records, then its end and the timer: those
        even when a message or a record fails (the session's schedule must go on, and its
        recording be completed at its end; the fault is raised after them)."""
        try:
            self._send_and_record(step)
        finally:
            if step.ended:
                self._complete_recording()  # ready for export at once, or once predictions are in
                try:
                    self.db.update_session(session_id=self.id, ended_at=datetime.now(UTC))
                except Exception:  # noqa: BLE001 - the end itself is committed; this is a detail
                    log.exception("session %s: storing ended_at failed", self.id)
            if step.state is not None:
                self._arm()  # the schedule may have changed

    def _send_and_record(self, step: Step) -> None:
        commit = step.commit
        pushed: list[Connection] = []
        for send in step.sends:  # the participants' and the robot's first: a pause is due now
            if send.to is Role.CONSOLE:
                continue
            if (conn := self.connections.get(send.to)) is not None:
                conn.send(send.message)
                if conn not in pushed:
                    pushed.append(conn)
        for conn in pushed:
            conn.push()
        for send in step.sends:  # then the consoles', with their writers
            if send.to is Role.CONSOLE:
                self._to_consoles(send.message)
        for close in step.closes:
            if close.to is Role.CONSOLE:
                targets = list(self.consoles)
            else:
                targets = [self.connections.get(close.to)]
            for conn in targets:
                if conn is not None:
                    conn.close(close.code, close.reason)
        rec = self.recorder
        for item in step.records:
            if isinstance(item, LogLine):
                rec.write_log(item.text, log_time=item.log_time, stamp=item.stamp)
            else:
                rec.write(
                    item.topic,
                    log_time=item.log_time,
                    message=item.message,
                    publish_time=item.publish_time,
                )
                if self.prediction is not None and item.topic == "/protocol/effects":
                    self.prediction.effect(item.message)
        if self.prediction is not None and commit is not None:
            for row in commit.answers:
                self.prediction.answered(row.prompt_id, {row.question_id: row.rating})
        if commit is not None and step.records:
            # Protocol events are rare and precious: to the writer thread at once (it writes
            # them within milliseconds, off the loop), after the writers that this step woke
            # have sent its messages (their callbacks are queued first). The database already
            # holds the event itself.
            asyncio.get_running_loop().call_soon(rec.flush_nowait)

    def apply(self, event: Event) -> list[Effect]:
        """Step the engine with an event and perform it. Raises IllegalEvent (nothing changes)
        when the engine refuses the event, CommitFailed when the commit fails."""
        step = self.core.event(event)
        if step is None:
            return []
        self.perform(step)
        return list(step.effects)

    def note(self, *, kind: str, text: str, data: dict | None = None) -> int:
        """A server note in the event log and the recording (not replayed by the engine)."""
        at = self.clock.now()
        self.perform(self.core.note(kind=kind, text=text, at=at, data=data))
        return at

    def _to_consoles(self, message: BaseModel) -> None:
        if self.consoles:
            text = message.model_dump_json()
            for conn in list(self.consoles):
                conn.send_text(text)

    # -- messages to clients ----------------------------------------------------------------

    def state_message(self, role: Role) -> SessionState:
        return self.core.state_for(role, self.clock.now())

    async def _console_loop(self) -> None:
        """Throttled world snapshots for consoles: ingest never waits for a viewer."""
        while not self.ended:
            await asyncio.sleep(self.console_period)
            if self.consoles:  # also when nothing arrives: that is what "silent" is about
                self.settle()  # the consoles hear an earlier step's messages first
                self._to_consoles(
                    WorldSnapshot(
                        at=self.clock.now(),
                        streams=dict(self.latest),
                        health=self.stream_health(),
                        clients=self.clients(),
                        map_version=self.map_version,
                        robot=self.robot_status,
                        predictions=(
                            self.prediction.snapshot() if self.prediction else self.prediction_off
                        ),
                    )
                )

    # -- client input -------------------------------------------------------------------------

    def attach(self, conn: Connection) -> None:
        self.settle()  # what an earlier step left goes first (`perform`)
        if conn.role is Role.CONSOLE:
            self.consoles.add(conn)
            return
        previous = self.connections.get(conn.role)
        if previous is not None:
            previous.close(CLOSE_REPLACED, "replaced by a new connection")
        self.connections[conn.role] = conn
        self.core.connected.add(conn.role)
        if conn.role is Role.ROBOT:
            self.robot_status = None  # the new robot's own status replaces the old one's
        for message in self.core.catch_up(conn.role, self.clock.now()):
            conn.send(message)
        self._presence(
            conn,
            connected=True,
            text=f"{conn.role.value} connected ({conn.name})",
            data={"role": conn.role.value, "client": conn.name},
        )

    def detach(self, conn: Connection) -> None:
        self.settle()
        if conn.role is Role.CONSOLE:
            self.consoles.discard(conn)
            return
        if self.connections.get(conn.role) is not conn:
            return  # already replaced
        del self.connections[conn.role]
        self.core.connected.discard(conn.role)
        if conn.role is Role.ROBOT:
            self.robot_status = None
        if not self.ended:
            self._presence(
                conn,
                connected=False,
                text=f"{conn.role.value} disconnected",
                data={"role": conn.role.value},
            )

    def _presence(self, conn: Connection, *, connected: bool, text: str, data: dict) -> None:
        """Log a client's coming or going, and tell the engine if it is the answering client.
        A storage fault here is logged and does not cost the client its connection."""
        kind = "client_connected" if connected else "client_disconnected"
        try:
            self.note(kind=kind, text=text, data=data)
        except CommitFailed:
            pass  # logged by perform; the presence below is the engine's and matters more
        try:
            step = self.core.presence(conn.role, connected=connected, at=self.clock.now())
            if step is not None:
                self.perform(step)
        except CommitFailed:
            pass

    def announce(self, conn: Connection, streams: list[StreamInfo]) -> list[ClientError]:
        """Take the announced streams; a stream another role announced first stays its own
        (`stream_taken`), the others of the message are taken."""
        added = {info.name for info in streams} - self.stats.keys()
        if len(self.stats) + len(added) > MAX_STREAMS:  # each one is a channel of the recording
            raise ClientError(
                ErrorCode.INVALID_MESSAGE,
                f"a session has at most {MAX_STREAMS} streams; {len(self.stats)} are announced",
            )
        self.settle()
        taken, errors = self.core.announce(conn.role, streams)
        for info in taken:
            conn.streams[info.name] = info.kind
            self.recorder.add_stream(info.name, info.kind)
            if info.name not in self.stats:
                self.stats[info.name] = StreamStats(info.name, info.kind, conn.role)
        return errors

    def frames(self, conn: Connection, msg: Frames) -> list[ClientError]:
        """The hot path: validate, map the clock, record. Bad frames are reported, good ones
        kept."""
        if self._unsettled is not None:
            self.settle()  # an earlier step's records and effects go first (`perform`)
        if self.ended:
            raise ClientError(ErrorCode.SESSION_NOT_RUNNING, "the session has ended")
        now = self.clock.now()
        errors: list[ClientError] = []
        rec, latest, to_server, stats = self.recorder, self.latest, conn.to_server, self.stats
        validate = _VALIDATE
        feed: list | None = [] if self.prediction is not None else None  # (kind, t, JSON bytes)
        for frame in msg.frames:
            kind = conn.streams.get(frame.stream)
            if kind is None:
                errors.append(
                    ClientError(
                        ErrorCode.STREAM_NOT_ANNOUNCED, f"stream {frame.stream!r} was not announced"
                    )
                )
                continue
            try:
                validate[kind](frame.data)
            except ValidationError as exc:
                errors.append(
                    ClientError(
                        ErrorCode.INVALID_FRAME,
                        f"{frame.stream} seq {frame.seq}: {_first_error(exc)}",
                    )
                )
                continue
            captured = to_server(frame.t)
            problem = mapped_time_problem("t", captured, now)
            if problem is not None:
                errors.append(
                    ClientError(
                        ErrorCode.INVALID_FRAME, f"{frame.stream} seq {frame.seq}: {problem}"
                    )
                )
                continue
            packed = rec.write_frame(
                frame.stream, seq=frame.seq, log_time=now, publish_time=captured, data=frame.data
            )
            stats[frame.stream].add(frame.seq, now, captured)
            if feed is not None:
                feed.append((kind, captured, packed))
            if kind is StreamKind.OCCUPANCY:  # large and rare: consoles fetch it by REST
                self.occupancy = frame.data
                self.map_version += 1
            elif kind is not StreamKind.FACE:
                latest[frame.stream] = frame.data
        if feed:
            self.prediction.predictor.frames(feed)
        rec.maybe_flush()
        return errors

    def recorder_health(self) -> dict:
        waits = sorted(self.recorder.flush_latencies)
        return {
            "messages": self.recorder.messages,
            "flushes": len(waits),
            "disk_wait_ms_p99": round(waits[int(0.99 * (len(waits) - 1))] / 1e6, 1)
            if waits
            else None,
            "disk_wait_ms_max": round(waits[-1] / 1e6, 1) if waits else None,
        }

    def stream_health(self) -> list[StreamHealth]:
        now = self.clock.now()
        return [stats.report(now) for stats in self.stats.values()]

    def clients(self) -> list[ClientInfo]:
        real_now = time.monotonic_ns()
        return [
            ClientInfo(
                role=c.role,
                client=c.name,
                clock_synced=c.clock_synced,
                offset_ms=c.offset / 1e6,
                rtt_ms=None if c.rtt is None else c.rtt / 1e6,
                drift_ppm=c.drift * 1e6,
                last_heard_ms=round((real_now - c.last_heard) / 1e6, 1),
            )
            for c in (self.world, self.robot, self.phone, *self.consoles)
            if c is not None
        ]

    def clock_report(self, conn: Connection, msg: ClockReport) -> None:
        """Adopt a client's clock estimate, and record it so the mapping can be redone offline."""
        self.settle()
        conn.offset, conn.rtt, conn.clock_synced = msg.offset, msg.rtt, True
        conn.drift = msg.drift_ppm * 1e-6 if msg.at is not None else 0.0
        conn.clock_at = msg.at or 0
        if not self.ended:
            self.recorder.write_clock(
                conn.role.value, log_time=self.clock.now(), message=msg.model_dump(mode="json")
            )

    def answer(self, conn: Connection, msg: AnswerMsg) -> None:
        """Commit an answer, then acknowledge it, first of the messages it makes (ClientError
        for a refusal, CommitFailed when the database did not take it: nothing is
        acknowledged, the client sends it again)."""
        now, tapped = self.clock.now(), conn.to_server(msg.tapped_at)
        problem = mapped_time_problem("tapped_at", tapped, now)
        if problem is not None:  # nothing outside what storage holds (protocol/wire.py)
            raise ClientError(ErrorCode.INVALID_MESSAGE, problem)
        step = self.core.answer(
            AnswerInput(role=conn.role, msg=msg, tapped_at_server=tapped), at=now
        )
        self.perform(step, reply_to=conn)

    def goal_reached(self, conn: Connection, task_index: int) -> None:
        self.perform(self.core.goal_reached(conn.role, task_index, at=self.clock.now()))

    def robot_report(self, conn: Connection, msg: RobotStatusMsg) -> None:
        """Keep the robot's latest status (for the console) and record every one."""
        self.settle()
        if self.ended:
            raise ClientError(ErrorCode.SESSION_NOT_RUNNING, "the session has ended")
        if self.robot is conn:
            self.robot_status = msg
        now = self.clock.now()
        stamp = conn.to_server(msg.t)
        self.recorder.write(
            "/robot/status",
            log_time=now,
            publish_time=stamp if 0 <= stamp < 2**63 else now,
            message={**msg.model_dump(mode="json"), "received_at": now},
        )


def _first_error(exc: ValidationError) -> str:
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err["loc"])
    return f"{loc}: {err['msg']}" if loc else err["msg"]


def recovery_pause(runner: SessionRunner) -> None:
    """After a restart, a session that was running is paused at its last logged event: the
    experimenter resumes it (or ends it) from the console."""
    state = runner.state
    if state.phase is Phase.RUNNING:
        runner.apply(PauseSession(at=state.last_at))
    if runner.state.answerer_connected:  # nobody is connected to a fresh server
        runner.apply(Presence(at=runner.clock.now(), connected=False))
    runner.note(
        kind="recovered",
        text="server restarted; session rebuilt from its event log",
        data={"phase": runner.state.phase.value},
    )


def events_from_log(db: Database, session_id: str) -> list[Event]:
    return [
        EVENT_ADAPTER.validate_python(json.loads(row.payload))
        for row in db.events(session_id=session_id, engine_only=True)
    ]
