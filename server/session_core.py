"""The session core, sans-I/O: what a live session decides, as plain data.

The engine's state and the session's bookkeeping go in, events go in (with the time at which they
happened), and a `Step` comes out: what to commit to the database, what to record, what to send to
which role, which connections to close, and the reply to the client whose message caused it. The
core reads no clock, opens no socket, touches no database or file; `server/runner.py` is the thin
asyncio shell that performs a step, the way `websockets` splits its sans-I/O `Protocol` from its
asyncio connection.

A step is computed on the current state and changes nothing; the shell commits it and only then
calls `accept(step)`, which swaps in the step's state. So a commit that fails leaves the core
exactly as it was before the event (docs/server.md, "Atomic steps").

Who hears what (`fan_out`):

| effect | world | robot | phone | console |
| --- | --- | --- | --- | --- |
| task_started | yes | yes | | log |
| behaviour | yes | yes | never | log |
| pause (prompt) | pause, with the prompt in VR | pause, never a prompt | prompt (real) | log |
| pause (experimenter) | pause | pause | | log |
| prompt_closed, task_ended | yes | yes | yes | log |
| resume | yes | yes | | log |
| session_ended | yes | yes | yes | yes |

After the effects of a step the phone and the consoles get the new `state` (the phone's without the
behaviour). A prompt never names the behaviours it brackets (`PromptMsg` has no such field), and no
message to the phone carries a behaviour name.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

from pydantic import BaseModel

from protocol.engine import (
    EVENT_ADAPTER,
    Answer,
    BehaviourSet,
    Effect,
    EngineState,
    Event,
    GoalReached,
    Paused,
    Phase,
    Presence,
    Prompt,
    PromptClosed,
    Resumed,
    SessionEnded,
    TaskEnded,
    TaskStarted,
    Tick,
    allowed_events,
    next_deadline,
    next_point,
)
from protocol.engine import step as engine_step
from protocol.errors import IllegalEvent
from protocol.messages import (
    CLOSE_SESSION_ENDED,
    CONTROLS,
    AnswerAck,
    AnswerMsg,
    BehaviourMsg,
    ErrorCode,
    LogMsg,
    NextPoint,
    PauseMsg,
    Pose,
    PromptClosedMsg,
    PromptMsg,
    PromptOpen,
    QuestionMsg,
    ResumeMsg,
    Role,
    SessionEndedMsg,
    SessionState,
    StateMsg,
    StreamInfo,
    TaskEndedMsg,
    TaskStartedMsg,
)
from protocol.study import Study
from server.errors import ServerError
from storage.db import AnswerBase, PromptBase

PARTICIPANT_ROLES = (Role.WORLD, Role.ROBOT, Role.PHONE)  # one connection each; consoles: many
# The experimenter's controls: REST route name -> the engine event kind it sends.
CONTROL_EVENTS = {
    "start": "start",
    "pause": "pause",
    "resume": "resume",
    "skip": "skip",
    "next-task": "next_task",
    "end": "end",
    "abort": "abort",
}
assert tuple(CONTROL_EVENTS) == CONTROLS


def controls(phase: Phase) -> list[str]:
    """The controls the engine's transition table takes in `phase`, in CONTROLS order."""
    allowed = allowed_events(phase)
    return [route for route, kind in CONTROL_EVENTS.items() if kind in allowed]


def next_point_message(study: Study, state: EngineState) -> NextPoint | None:
    point = next_point(study, state)
    if point is None:
        return None
    return NextPoint(
        kind=point.kind, at_active=point.at_active, due=point.due, task_index=point.task_index
    )


# ----------------------------------------------------------------------------------- refusals


class ClientError(ServerError):
    """A message the session cannot take; becomes an `error` reply, the socket lives on."""

    def __init__(self, code: ErrorCode, message: str):
        self.code = code
        super().__init__(message)


@dataclass(frozen=True)
class Refusal:
    """How one engine refusal is told: on the wire (`code`) and over HTTP (409 `detail`)."""

    code: ErrorCode
    detail: str
    message: str


# The one table from the engine's refusal codes (protocol.errors.IllegalEvent.code) to the wire's
# error codes and the REST API's 409 details. "not_allowed" (no transition for this event in this
# phase) depends on the phase: see `refusal`.
REFUSALS: dict[str, tuple[ErrorCode, str]] = {
    "prompt_not_open": (ErrorCode.PROMPT_NOT_OPEN, "prompt_not_open"),
    "rating_out_of_range": (ErrorCode.RATING_OUT_OF_RANGE, "rating_out_of_range"),
    "bad_ratings": (ErrorCode.BAD_RATINGS, "bad_ratings"),
    "stale_task": (ErrorCode.STALE_TASK, "stale_task"),
    "task_already_ending": (ErrorCode.NOT_ALLOWED_NOW, "task_already_ending"),
    "time_went_backwards": (ErrorCode.INTERNAL, "time_went_backwards"),
}


def refusal(exc: IllegalEvent) -> Refusal:
    known = REFUSALS.get(exc.code)
    if known is not None:
        return Refusal(known[0], known[1], exc.reason)
    code = (
        ErrorCode.SESSION_NOT_RUNNING
        if exc.phase in (Phase.IDLE, Phase.ENDED)
        else ErrorCode.NOT_ALLOWED_NOW
    )
    return Refusal(code, f"not_allowed_while_{exc.phase}", exc.reason)


def client_error(exc: IllegalEvent) -> ClientError:
    r = refusal(exc)
    return ClientError(r.code, r.message)


# ------------------------------------------------------------------------------------ actions


@dataclass(frozen=True)
class Send:
    """A message to the connection of a role (`Role.CONSOLE`: to every console)."""

    to: Role
    message: BaseModel


@dataclass(frozen=True)
class Close:
    to: Role
    code: int
    reason: str


@dataclass(frozen=True)
class Record:
    """One message for the recording (`storage.recorder.Recorder.write`)."""

    topic: str
    log_time: int
    message: dict[str, Any]
    publish_time: int | None = None


@dataclass(frozen=True)
class LogLine:
    """One line for Foxglove's Log panel (`Recorder.write_log`)."""

    text: str
    log_time: int
    stamp: int | None = None


@dataclass(frozen=True)
class Commit:
    """One database transaction (`storage.db.Database.commit_step`'s arguments)."""

    seq: int
    kind: str
    at_ns: int
    payload: dict[str, Any]
    engine_event: bool
    opened: tuple[PromptBase, ...] = ()
    closed: tuple[tuple[str, int, str], ...] = ()
    answers: tuple[AnswerBase, ...] = ()
    session_values: dict[str, Any] | None = None


@dataclass(frozen=True)
class Then:
    """What a committed step does once its reply is out: its messages, closes and records.
    `records` may be the function that makes them: the shell asks for them after the step's
    messages have left (server/runner.py `_send_and_record`)."""

    sends: tuple[Send, ...] = ()
    closes: tuple[Close, ...] = ()
    # Compared as Step.records, the records made.
    records: tuple[Record | LogLine, ...] | Callable[[], tuple[Record | LogLine, ...]] = field(
        default=(), compare=False
    )


@dataclass(frozen=True)
class Step:
    """What one event, note or message makes the shell do, in this order: commit; then (if the
    commit succeeded) `accept`, reply, send, close, record. `reply` goes to the client that sent
    the message this step answers, ahead of the step's other messages: an acknowledgement is
    what that client waits for.

    `then` is what comes after the reply, or the function that makes it: an engine step's
    messages and records are made the first time they are asked for (`sends`, `closes`,
    `records`), so that the reply need not wait for them (server/runner.py `perform`). It is a
    function of the step's own values only, never of the core as it is later."""

    commit: Commit | None = None
    reply: BaseModel | None = None
    state: EngineState | None = None  # the engine's state once this step is committed
    effects: tuple[Effect, ...] = ()
    answered: frozenset[str] = frozenset()  # prompts this step closes as answered
    # A function of the fields above (and the session's fixed values): not compared.
    then: Then | Callable[[], Then] = field(default=Then(), compare=False)

    @cached_property
    def after(self) -> Then:
        """The messages, closes and records (made now if they were not yet)."""
        return self.then() if callable(self.then) else self.then

    @property
    def sends(self) -> tuple[Send, ...]:
        return self.after.sends

    @property
    def closes(self) -> tuple[Close, ...]:
        return self.after.closes

    @cached_property
    def records(self) -> tuple[Record | LogLine, ...]:
        records = self.after.records
        return records() if callable(records) else records

    @property
    def ended(self) -> bool:
        return any(isinstance(e, SessionEnded) for e in self.effects)


@dataclass(frozen=True)
class AnswerInput:
    """An answer message with what the shell knows about its sender."""

    role: Role
    msg: AnswerMsg
    tapped_at_server: int  # msg.tapped_at mapped to the server clock


# ------------------------------------------------------------------------------ messages out


def prompt_message(study: Study, prompt: Prompt) -> PromptMsg:
    """What a participant's client shows: the questions, never the behaviours."""
    return PromptMsg(
        id=prompt.id,
        task_index=prompt.task_index,
        phase=prompt.phase,
        opened_at=prompt.opened_at,
        questions=[
            QuestionMsg(id=q.id, text=q.text, anchors=list(q.anchors))
            for q in study.questions
            if q.id in prompt.questions
        ],
    )


def answer_role(mode: str) -> Role:
    """Who answers prompts: the VR world's overlay, or the phone in the real world."""
    return Role.WORLD if mode == "vr" else Role.PHONE


def fan_out(effect: Effect, *, study: Study, mode: str) -> list[Send]:
    """The messages one engine effect makes, and to whom (the table in the module docstring)."""
    sends: list[Send] = []

    def to(roles: Iterable[Role], message: BaseModel) -> None:
        sends.extend(Send(role, message) for role in roles)

    if isinstance(effect, TaskStarted):
        to(
            (Role.WORLD, Role.ROBOT),
            TaskStartedMsg(
                task_index=effect.task_index,
                name=effect.name,
                start=Pose(**effect.start.model_dump()),
                goal=Pose(**effect.goal.model_dump()),
                due=effect.due,
            ),
        )
    elif isinstance(effect, BehaviourSet):
        to(
            (Role.WORLD, Role.ROBOT),
            BehaviourMsg(
                task_index=effect.task_index,
                behaviour=effect.behaviour,
                previous=effect.previous,
                t=effect.t,
            ),
        )
    elif isinstance(effect, Paused) and effect.prompt is None:
        to((Role.WORLD, Role.ROBOT), PauseMsg(reason="experimenter", due=effect.due))
    elif isinstance(effect, Paused):
        shown = prompt_message(study, effect.prompt)
        to(
            (Role.WORLD,),
            PauseMsg(reason="prompt", due=effect.due, prompt=shown if mode == "vr" else None),
        )
        to((Role.ROBOT,), PauseMsg(reason="prompt", due=effect.due))
        if mode == "real":
            to((Role.PHONE,), PromptOpen(prompt=shown))
    elif isinstance(effect, PromptClosed):
        to(PARTICIPANT_ROLES, PromptClosedMsg(prompt_id=effect.prompt_id, outcome=effect.outcome))
    elif isinstance(effect, Resumed):
        to((Role.WORLD, Role.ROBOT), ResumeMsg(due=effect.due))
    elif isinstance(effect, TaskEnded):
        to(PARTICIPANT_ROLES, TaskEndedMsg(task_index=effect.task_index, reason=effect.reason))
    elif isinstance(effect, SessionEnded):
        to((*PARTICIPANT_ROLES, Role.CONSOLE), SessionEndedMsg(reason=effect.reason))
    sends.append(
        Send(
            Role.CONSOLE,
            LogMsg(at=effect.due, kind=effect.kind, data=effect.model_dump(mode="json")),
        )
    )
    return sends


def describe(effect: Effect) -> str:
    """One line per engine effect, for Foxglove's Log panel."""
    if isinstance(effect, BehaviourSet):
        return f"task {effect.task_index + 1}: behaviour {effect.behaviour}"
    if isinstance(effect, Paused):
        if effect.prompt is None:
            return "paused by the experimenter"
        p = effect.prompt
        return f"pause {p.phase} switch {p.from_behaviour} -> {p.to_behaviour}: prompt {p.id}"
    if isinstance(effect, PromptClosed):
        return f"prompt {effect.prompt_id} {effect.outcome}"
    if isinstance(effect, Resumed):
        return "resumed"
    if isinstance(effect, TaskStarted):
        return f"task {effect.task_index + 1} ({effect.name}) started"
    if isinstance(effect, TaskEnded):
        return f"task {effect.task_index + 1} ended: {effect.reason}"
    return f"session ended: {effect.reason}"


# ----------------------------------------------------------------------------------- the core


@dataclass
class SessionCore:
    """One session's decisions. Not thread-safe: one shell drives it."""

    session_id: str
    study: Study
    seed: int
    mode: str
    state: EngineState
    seq: int = 0  # the next event log number
    answered: set[str] = field(default_factory=set)
    connected: set[Role] = field(default_factory=set)  # world, robot, phone (not consoles)
    stream_owner: dict[str, Role] = field(default_factory=dict)
    # The session row's status columns as this core last committed them: a step writes only
    # those that changed (a behaviour switch changes none). None until the first commit.
    stored_values: dict[str, Any] | None = None

    @property
    def ended(self) -> bool:
        return self.state.phase is Phase.ENDED

    @property
    def answerer(self) -> Role:
        return answer_role(self.mode)

    def next_deadline(self) -> int | None:
        return next_deadline(self.study, self.state)

    def accept(self, step: Step) -> None:
        """The step is committed: make it the core's state."""
        if step.commit is not None:
            self.seq = step.commit.seq + 1
            if step.commit.session_values:
                self.stored_values = {**(self.stored_values or {}), **step.commit.session_values}
        if step.state is not None:
            self.state = step.state
        self.answered |= step.answered

    # -- engine events --------------------------------------------------------------------

    def event(self, event: Event) -> Step | None:
        """The step for one engine event; None for a tick that changes nothing. Raises
        IllegalEvent (the core unchanged) when the engine refuses it."""
        state, effects = engine_step(self.study, self.seed, self.state, event)
        if isinstance(event, Tick) and not effects:
            return None
        return self._step(event, state, effects, None)

    def _decide(self, event: Event, answer: AnswerInput | None = None) -> Step:
        """The step for an event that is not a tick: it always makes one (its log row, at
        least). Raises IllegalEvent (the core unchanged) when the engine refuses it."""
        state, effects = engine_step(self.study, self.seed, self.state, event)
        return self._step(event, state, effects, answer)

    def _step(
        self,
        event: Event,
        state: EngineState,
        effects: list[Effect],
        answer: AnswerInput | None,
    ) -> Step:
        opened, closed = [], []
        answered = set()
        for effect in effects:
            if isinstance(effect, Paused) and effect.prompt is not None:
                p = effect.prompt
                opened.append(
                    PromptBase(
                        session_id=self.session_id,
                        prompt_id=p.id,
                        task_index=p.task_index,
                        phase=p.phase,
                        from_behaviour=p.from_behaviour,
                        to_behaviour=p.to_behaviour,
                        switch_at_ns=p.switch_at,
                        t_ns=p.t,
                        active_ns=p.active,
                        due_ns=p.due,
                        opened_at_ns=p.opened_at,
                    )
                )
            elif isinstance(effect, PromptClosed):
                closed.append((effect.prompt_id, effect.due, effect.outcome))
                if effect.outcome == "answered":
                    answered.add(effect.prompt_id)
        rows = []
        if answer is not None:
            for qid, rating in answer.msg.ratings.items():
                rows.append(
                    AnswerBase(
                        session_id=self.session_id,
                        prompt_id=answer.msg.prompt_id,
                        question_id=qid,
                        rating=rating,
                        tapped_at_client_ns=answer.msg.tapped_at,
                        tapped_at_ns=answer.tapped_at_server,
                        received_at_ns=event.at,
                        active_ns=state.active,
                        role=answer.role.value,  # a str: the enum costs a conversion
                    )
                )
        values: dict[str, Any] = {"status": state.phase.value, "task_index": state.task_index}
        if any(isinstance(e, SessionEnded) for e in effects):
            values["ended_reason"] = state.ended_reason
        stored = self.stored_values
        if stored is not None:
            values = {k: v for k, v in values.items() if k not in stored or stored[k] != v}
        payload = EVENT_ADAPTER.dump_python(event, mode="json")
        commit = Commit(
            seq=self.seq,
            kind=event.kind,
            at_ns=event.at,
            payload=payload,
            engine_event=True,
            opened=tuple(opened),
            closed=tuple(closed),
            answers=tuple(rows),
            session_values=values or None,
        )
        reply = None
        if answer is not None:
            reply = AnswerAck(prompt_id=answer.msg.prompt_id, duplicate=False)
        # Not len(self.answered | answered): that copies every answered prompt at every step.
        answered_after = len(self.answered) + len(answered - self.answered)

        def then() -> Then:
            # Made after the commit and the reply (Step.after), from this step's values and the
            # session's fixed ones (study, mode): never from the core as it is by then.
            sends: list[Send] = []
            for effect in effects:
                sends.extend(fan_out(effect, study=self.study, mode=self.mode))
            for role in (Role.PHONE, Role.CONSOLE):
                shown = self._state(state, role, event.at, answered_after)
                sends.append(Send(role, StateMsg(state=shown)))
            closes = ()
            if state.phase is Phase.ENDED:
                closes = tuple(
                    Close(role, CLOSE_SESSION_ENDED, "session ended")
                    for role in (*PARTICIPANT_ROLES, Role.CONSOLE)
                )
            return Then(
                sends=tuple(sends),
                closes=closes,
                records=lambda: self._records(event.at, payload, effects, answer),
            )

        return Step(
            commit=commit,
            reply=reply,
            state=state,
            effects=tuple(effects),
            answered=frozenset(answered),
            then=then,
        )

    def _records(
        self, at: int, payload: dict, effects: list[Effect], answer: AnswerInput | None
    ) -> tuple[Record | LogLine, ...]:
        records: list[Record | LogLine] = [Record("/protocol/events", at, payload)]
        for effect in effects:
            records.append(
                Record(
                    "/protocol/effects", at, effect.model_dump(mode="json"), publish_time=effect.due
                )
            )
            records.append(LogLine(describe(effect), at, stamp=effect.due))
            if isinstance(effect, Paused) and effect.prompt is not None:
                records.append(
                    Record(
                        "/protocol/prompts",
                        at,
                        prompt_message(self.study, effect.prompt).model_dump(mode="json"),
                        publish_time=effect.due,
                    )
                )
        if answer is not None:
            records.append(self._answer_record(answer, at, duplicate=False))
            records.append(
                LogLine(
                    f"answer {answer.msg.prompt_id}: "
                    + ", ".join(f"{q} {r}" for q, r in answer.msg.ratings.items()),
                    at,
                )
            )
        return tuple(records)

    @staticmethod
    def _answer_record(answer: AnswerInput, at: int, *, duplicate: bool) -> Record:
        return Record(
            "/protocol/answers",
            at,
            {
                **answer.msg.model_dump(mode="json"),
                "tapped_at_server": answer.tapped_at_server,
                "received_at": at,
                "role": answer.role.value,
                "duplicate": duplicate,
            },
            publish_time=answer.tapped_at_server,
        )

    def answer(self, answer: AnswerInput, *, at: int) -> Step:
        """An answer from a client: refused for the wrong role, acknowledged again (and recorded
        as a duplicate, not stored) for a prompt already answered, else an engine event. What an
        answer may hold (the open prompt, its questions, the rating scale) is the engine's rule;
        its refusal becomes the wire's error through REFUSALS."""
        if answer.role is not self.answerer:
            raise ClientError(
                ErrorCode.NOT_ALLOWED_FOR_ROLE,
                f"in {self.mode} mode the {self.answerer.value} client answers",
            )
        if answer.msg.prompt_id in self.answered:
            return Step(
                reply=AnswerAck(prompt_id=answer.msg.prompt_id, duplicate=True),
                then=Then(records=(self._answer_record(answer, at, duplicate=True),)),
            )
        event = Answer(at=at, prompt_id=answer.msg.prompt_id, ratings=answer.msg.ratings)
        try:
            return self._decide(event, answer)
        except IllegalEvent as exc:
            raise client_error(exc) from None

    def goal_reached(self, role: Role, task_index: int, *, at: int) -> Step:
        """The robot's pose decides: while a robot is connected, only the robot reports it."""
        if role is Role.WORLD and Role.ROBOT in self.connected:
            raise ClientError(
                ErrorCode.NOT_ALLOWED_FOR_ROLE,
                "a robot client is connected: the robot reports goal_reached",
            )
        try:
            return self._decide(GoalReached(at=at, task_index=task_index))
        except IllegalEvent as exc:
            raise client_error(exc) from None

    # -- notes, connections, streams --------------------------------------------------------

    def note(self, *, kind: str, text: str, at: int, data: dict | None = None) -> Step:
        """A server note in the event log and the recording (not replayed by the engine)."""
        payload = {"text": text, "kind": kind, **(data or {})}
        return Step(
            commit=Commit(seq=self.seq, kind=kind, at_ns=at, payload=payload, engine_event=False),
            then=Then(
                sends=(Send(Role.CONSOLE, LogMsg(at=at, kind=kind, data=payload)),),
                records=(Record("/session/notes", at, payload), LogLine(f"{kind}: {text}", at)),
            ),
        )

    def presence(self, role: Role, *, connected: bool, at: int) -> Step | None:
        """The answering client came or went: the engine's to know (a prompt that runs out while
        it is away is missed). None for any other role, or once the session has ended."""
        if role is not self.answerer or self.ended:
            return None
        return self.event(Presence(at=at, connected=connected))

    def announce(
        self, role: Role, streams: Iterable[StreamInfo]
    ) -> tuple[list[StreamInfo], list[ClientError]]:
        """The streams this role may send from now on, and the refusals: a stream name belongs
        to the role that announced it first in the session."""
        if self.ended:
            raise ClientError(ErrorCode.SESSION_NOT_RUNNING, "the session has ended")
        taken, errors = [], []
        for info in streams:
            owner = self.stream_owner.setdefault(info.name, role)
            if owner is not role:
                errors.append(
                    ClientError(
                        ErrorCode.STREAM_TAKEN,
                        f"stream {info.name!r} belongs to the {owner.value} client",
                    )
                )
            else:
                taken.append(info)
        return taken, errors

    # -- what a client is told ----------------------------------------------------------------

    def state_for(self, role: Role, now: int) -> SessionState:
        return self._state(self.state, role, now, len(self.answered))

    def _state(self, s: EngineState, role: Role, now: int, answered: int) -> SessionState:
        task = self.study.tasks[s.task_index] if s.task_index >= 0 else None
        show_prompt = s.prompt is not None and role in (Role.CONSOLE, self.answerer)
        console = role is Role.CONSOLE  # the schedule is the experimenter's, never a client's
        return SessionState(
            session_id=self.session_id,
            mode=self.mode,
            phase=s.phase.value,
            task_index=s.task_index,
            task_count=len(self.study.tasks),
            task_name=task.name if task else None,
            behaviour=s.behaviour if role is not Role.PHONE and s.task_index >= 0 else None,
            active=s.active_at(now),
            at=now,
            prompt=prompt_message(self.study, s.prompt) if show_prompt else None,
            prompts_answered=answered,
            ended_reason=s.ended_reason,
            next=next_point_message(self.study, s) if console else None,
            controls=controls(s.phase) if console else [],
        )

    def catch_up(self, role: Role, now: int) -> list[BaseModel]:
        """What a world or robot that (re)connects mid-task is told: the task, the current
        behaviour and, if the interaction is paused, the pause (with the prompt only for the
        client that answers)."""
        s = self.state
        if role not in (Role.WORLD, Role.ROBOT) or s.phase not in (
            Phase.RUNNING,
            Phase.PROMPTING,
            Phase.PAUSED,
        ):
            return []
        task = self.study.tasks[s.task_index]
        messages: list[BaseModel] = [
            TaskStartedMsg(
                task_index=s.task_index,
                name=task.name,
                start=Pose(**task.start.model_dump()),
                goal=Pose(**task.goal.model_dump()),
                t=s.task_time_at(now),
            ),
            BehaviourMsg(
                task_index=s.task_index,
                behaviour=s.behaviour,
                previous=s.sequence[s.segment - 1] if s.segment else None,
                t=s.segment_start,
            ),
        ]
        if s.phase is Phase.PROMPTING:
            shown = prompt_message(self.study, s.prompt) if role is self.answerer else None
            messages.append(PauseMsg(reason="prompt", due=s.prompt.due, prompt=shown))
        elif s.phase is Phase.PAUSED:
            messages.append(PauseMsg(reason="experimenter", due=s.last_at or now))
        return messages
