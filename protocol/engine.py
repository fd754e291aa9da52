"""The protocol engine: decides when the robot switches behaviour and when the interaction pauses.

Pure: events come in with the wall time at which they happened (`at`, integer nanoseconds), effects
come out with the wall time at which they were due. Nothing here reads a clock or does I/O. The
semantics are written down for researchers in docs/protocol.md; this module follows that page.

Time is *active time*: it advances only while the phase is RUNNING. Schedule points (switches,
pauses, the task's time limit) are fixed in task-relative active time; a pause freezes active time
exactly at its scheduled point, and the engine resumes when the prompt is answered or skipped.
"""

from __future__ import annotations

import random
from collections.abc import Callable
from dataclasses import dataclass, replace
from enum import StrEnum
from typing import Annotated, Any, Literal, NoReturn

from pydantic import BaseModel, ConfigDict, Field, StrictInt, TypeAdapter

from protocol.errors import IllegalEvent
from protocol.study import RATING_MAX, RATING_MIN, Pose2D, Study, seconds_to_ns


class Phase(StrEnum):
    IDLE = "idle"  # created, not started
    RUNNING = "running"  # active time advances
    PROMPTING = "prompting"  # paused by the protocol, a prompt is open
    PAUSED = "paused"  # paused by the experimenter
    BETWEEN_TASKS = "between_tasks"  # a task ended, the next waits for the experimenter
    ENDED = "ended"


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


# ---------------------------------------------------------------------------------------- events


class StartSession(_Frozen):
    kind: Literal["start"] = "start"
    at: int


class Tick(_Frozen):
    kind: Literal["tick"] = "tick"
    at: int


class Answer(_Frozen):
    kind: Literal["answer"] = "answer"
    at: int
    prompt_id: str
    ratings: dict[str, StrictInt]  # never a bool made 1; the scale is checked in `_on_answer`


class SkipPrompt(_Frozen):
    """The experimenter closes the open prompt without a rating."""

    kind: Literal["skip"] = "skip"
    at: int
    prompt_id: str


class Presence(_Frozen):
    """The participant's answering client (the VR world or the phone) connected or went away.

    A prompt whose time limit runs out while it is away is 'missed', not 'timed_out'."""

    kind: Literal["presence"] = "presence"
    at: int
    connected: bool


class PauseSession(_Frozen):
    kind: Literal["pause"] = "pause"
    at: int


class ResumeSession(_Frozen):
    kind: Literal["resume"] = "resume"
    at: int


class GoalReached(_Frozen):
    kind: Literal["goal_reached"] = "goal_reached"
    at: int
    task_index: int


class NextTask(_Frozen):
    kind: Literal["next_task"] = "next_task"
    at: int


class EndSession(_Frozen):
    kind: Literal["end"] = "end"
    at: int


class AbortSession(_Frozen):
    kind: Literal["abort"] = "abort"
    at: int
    reason: str = ""


Event = Annotated[
    (
        StartSession
        | Tick
        | Answer
        | SkipPrompt
        | Presence
        | PauseSession
        | ResumeSession
        | GoalReached
        | NextTask
        | EndSession
        | AbortSession
    ),
    Field(discriminator="kind"),
]
EVENT_ADAPTER: TypeAdapter[Event] = TypeAdapter(Event)

# --------------------------------------------------------------------------------------- effects


PromptPhase = Literal["before", "after"]


class Prompt(_Frozen):
    id: str
    task_index: int
    phase: PromptPhase
    from_behaviour: str
    to_behaviour: str
    switch_at: int = Field(description="Task active time of the switch this prompt brackets (ns).")
    t: int = Field(description="Task active time at which the prompt opened (ns).")
    active: int = Field(description="Session active time at which the prompt opened (ns).")
    due: int = Field(description="Wall time at which the pause was due (ns).")
    opened_at: int = Field(description="Wall time at which the engine opened it (ns).")
    questions: tuple[str, ...]


PromptOutcome = Literal["answered", "skipped", "timed_out", "missed"]
TaskEndReason = Literal["goal_reached", "time_limit", "experimenter", "session_ended"]
SessionEndReason = Literal["completed", "experimenter", "aborted"]


class TaskStarted(_Frozen):
    kind: Literal["task_started"] = "task_started"
    due: int
    active: int
    task_index: int
    name: str
    start: Pose2D
    goal: Pose2D


class BehaviourSet(_Frozen):
    kind: Literal["behaviour"] = "behaviour"
    due: int
    active: int
    t: int
    task_index: int
    segment: int
    behaviour: str
    previous: str | None


class Paused(_Frozen):
    """The interaction pauses: for a prompt, or (prompt None) by the experimenter."""

    kind: Literal["pause"] = "pause"
    due: int
    active: int
    prompt: Prompt | None


class PromptClosed(_Frozen):
    kind: Literal["prompt_closed"] = "prompt_closed"
    due: int
    active: int
    prompt_id: str
    outcome: PromptOutcome
    ratings: dict[str, int] | None


class Resumed(_Frozen):
    kind: Literal["resume"] = "resume"
    due: int
    active: int


class TaskEnded(_Frozen):
    kind: Literal["task_ended"] = "task_ended"
    due: int
    active: int
    task_index: int
    reason: TaskEndReason
    t: int = Field(description="Task active time at which it ended (ns).")


class SessionEnded(_Frozen):
    kind: Literal["session_ended"] = "session_ended"
    due: int
    active: int
    reason: SessionEndReason


Effect = Annotated[
    TaskStarted | BehaviourSet | Paused | PromptClosed | Resumed | TaskEnded | SessionEnded,
    Field(discriminator="kind"),
]
EFFECT_ADAPTER: TypeAdapter[Effect] = TypeAdapter(Effect)

# ----------------------------------------------------------------------------------------- state


@dataclass(frozen=True)
class EngineState:
    phase: Phase = Phase.IDLE
    last_at: int | None = None
    active: int = 0  # session active time (ns) at `anchor`, or frozen value when not running
    anchor: int | None = None  # wall time from which active time grows; None when frozen
    task_index: int = -1
    task_start: int = 0  # session active time at which the current task started
    sequence: tuple[str, ...] = ()  # behaviours of the current task drawn so far
    segment: int = 0  # index into `sequence` of the current behaviour
    segment_start: int = 0  # task active time at which the current segment began
    after_pending: bool = False  # the after-pause of the switch into this segment is still due
    before_pending: bool = False  # the before-pause of the switch out of this segment is due
    prompt: Prompt | None = None
    prompt_count: int = 0
    end_pending: TaskEndReason | None = None  # the task ends once the pause or prompt closes
    answerer_connected: bool = False
    ended_reason: SessionEndReason | None = None

    @property
    def behaviour(self) -> str | None:
        return self.sequence[self.segment] if self.sequence else None

    def active_at(self, now: int) -> int:
        """Session active time at wall time `now` (ns)."""
        if self.anchor is None:
            return self.active
        return self.active + max(0, now - self.anchor)

    def task_time_at(self, now: int) -> int:
        return self.active_at(now) - self.task_start


def draw_next(study: Study, seed: int, task_index: int, segment: int, current: str) -> str | None:
    """The behaviour that follows segment `segment` (whose behaviour is `current`) of a task.

    Each draw has its own generator seeded from (seed, task, segment), so the schedule depends on
    the seed alone, never on when answers arrive.
    """
    options = study.transitions.get(current, ())
    if not options:
        return None
    rng = random.Random(f"sean-together/{seed}/{task_index}/{segment}")
    x = rng.random() * sum(o.weight for o in options)
    for option in options:
        x -= option.weight
        if x < 0:
            return option.to
    return options[-1].to


# ------------------------------------------------------------------------------------ transitions

# What can come next in a segment: the task's time limit, a pause around a switch, the switch.
_PointKind = Literal["limit", "before", "after", "switch"]


class _Step:
    """One event being applied: the evolving state and the effects produced so far."""

    def __init__(self, study: Study, seed: int, state: EngineState, event_kind: str):
        self.study = study
        self.seed = seed
        self.s = state
        self.kind = event_kind
        self.effects: list[Effect] = []

    def fail(self, code: str, reason: str) -> NoReturn:
        raise IllegalEvent(code, self.s.phase.value, self.kind, reason)

    def behaviour(self) -> str:
        """The current segment's behaviour: asked only inside a task, where one is always set."""
        behaviour = self.s.behaviour
        assert behaviour is not None, "no behaviour outside a task"
        return behaviour

    # -- schedule -------------------------------------------------------------------------

    def _points(self) -> list[tuple[int, int, _PointKind]]:
        """(task time, priority, kind) of what can happen next in the current segment."""
        s, study = self.s, self.study
        task = study.tasks[s.task_index]
        points: list[tuple[int, int, _PointKind]] = [
            (seconds_to_ns(task.max_duration_s), 0, "limit")
        ]
        end = s.segment_start + seconds_to_ns(study.behaviours[self.behaviour()].duration_s)
        has_next = s.segment + 1 < len(s.sequence)
        if s.after_pending:
            points.append((s.segment_start + seconds_to_ns(study.pauses.after_s), 1, "after"))
        if has_next and s.before_pending:
            points.append((end - seconds_to_ns(study.pauses.before_s), 1, "before"))
        if has_next:
            points.append((end, 2, "switch"))
        return points

    def next_point(self) -> tuple[int, _PointKind]:
        point, _, kind = min(self._points())
        return point, kind

    def wall_of(self, task_time: int) -> int:
        s = self.s
        assert s.anchor is not None
        return s.anchor + (s.task_start + task_time - s.active)

    def advance(self, now: int) -> None:
        """Run the schedule forward to wall time `now`, stopping at the first pause."""
        while True:
            s = self.s
            if s.phase is Phase.PROMPTING and self.study.prompt.timeout_s > 0 and s.prompt:
                deadline = s.prompt.opened_at + seconds_to_ns(self.study.prompt.timeout_s)
                if now >= deadline:
                    self.close_prompt(now, "timed_out" if s.answerer_connected else "missed", None)
                    continue
                return
            if s.phase is not Phase.RUNNING:
                return
            point, kind = self.next_point()
            if point > s.task_time_at(now):
                return
            due = self.wall_of(point)
            if kind == "limit":
                self.freeze_at(point)
                self.end_task(due, "time_limit")
            elif kind == "switch":
                self.switch(due, point)
            else:
                self.open_prompt(due, now, point, kind)

    def freeze_at(self, task_time: int) -> None:
        self.s = replace(self.s, active=self.s.task_start + task_time, anchor=None)

    def freeze_now(self, now: int) -> None:
        self.s = replace(self.s, active=self.s.active_at(now), anchor=None)

    def switch(self, due: int, point: int) -> None:
        s = self.s
        segment = s.segment + 1
        sequence = s.sequence
        upcoming = draw_next(self.study, self.seed, s.task_index, segment, sequence[segment])
        if upcoming is not None:
            sequence = sequence + (upcoming,)
        self.s = replace(
            s,
            segment=segment,
            sequence=sequence,
            segment_start=point,
            after_pending=True,
            before_pending=True,
        )
        self.effects.append(
            BehaviourSet(
                due=due,
                active=s.task_start + point,
                t=point,
                task_index=s.task_index,
                segment=segment,
                behaviour=sequence[segment],
                previous=sequence[segment - 1],
            )
        )

    def open_prompt(self, due: int, now: int, point: int, phase: PromptPhase) -> None:
        s = self.s
        if phase == "after":
            frm, to = s.sequence[s.segment - 1], s.sequence[s.segment]
            switch_at = s.segment_start
        else:
            frm, to = s.sequence[s.segment], s.sequence[s.segment + 1]
            switch_at = s.segment_start + seconds_to_ns(
                self.study.behaviours[self.behaviour()].duration_s
            )
        count = s.prompt_count + 1
        prompt = Prompt(
            id=f"p{count:04d}",
            task_index=s.task_index,
            phase=phase,
            from_behaviour=frm,
            to_behaviour=to,
            switch_at=switch_at,
            t=point,
            active=s.task_start + point,
            due=due,
            opened_at=now,
            questions=self.study.question_ids(),
        )
        self.freeze_at(point)
        self.s = replace(
            self.s,
            phase=Phase.PROMPTING,
            prompt=prompt,
            prompt_count=count,
            after_pending=s.after_pending and phase != "after",
            before_pending=s.before_pending and phase != "before",
        )
        self.effects.append(Paused(due=due, active=prompt.active, prompt=prompt))

    def close_prompt(self, at: int, outcome: PromptOutcome, ratings: dict[str, int] | None) -> None:
        s = self.s
        assert s.prompt is not None
        self.effects.append(
            PromptClosed(
                due=at, active=s.active, prompt_id=s.prompt.id, outcome=outcome, ratings=ratings
            )
        )
        self.s = replace(s, prompt=None)
        self.resume(at)

    def resume(self, at: int) -> None:
        """Leave a pause: run on, or end the task that ended while paused."""
        s = self.s
        if s.end_pending is not None:
            self.end_task(at, s.end_pending)
            return
        self.s = replace(s, phase=Phase.RUNNING, anchor=at)
        self.effects.append(Resumed(due=at, active=s.active))

    def start_task(self, at: int, index: int) -> None:
        s, study = self.s, self.study
        task = study.tasks[index]
        first = study.first_behaviour
        sequence: tuple[str, ...] = (first,)
        upcoming = draw_next(study, self.seed, index, 0, first)
        if upcoming is not None:
            sequence += (upcoming,)
        self.s = replace(
            s,
            phase=Phase.RUNNING,
            anchor=at,
            task_index=index,
            task_start=s.active,
            sequence=sequence,
            segment=0,
            segment_start=0,
            after_pending=False,
            before_pending=True,
            prompt=None,
            end_pending=None,
        )
        self.effects.append(
            TaskStarted(
                due=at,
                active=s.active,
                task_index=index,
                name=task.name,
                start=task.start,
                goal=task.goal,
            )
        )
        self.effects.append(
            BehaviourSet(
                due=at,
                active=s.active,
                t=0,
                task_index=index,
                segment=0,
                behaviour=first,
                previous=None,
            )
        )

    def end_task(self, at: int, reason: TaskEndReason) -> None:
        """End the current task at wall time `at`; active time must already be frozen."""
        s = self.s
        assert s.anchor is None
        if s.prompt is not None:  # only when the experimenter moves on or the session ends
            self.effects.append(
                PromptClosed(
                    due=at, active=s.active, prompt_id=s.prompt.id, outcome="skipped", ratings=None
                )
            )
        self.effects.append(
            TaskEnded(
                due=at,
                active=s.active,
                task_index=s.task_index,
                reason=reason,
                t=s.active - s.task_start,
            )
        )
        if reason == "session_ended":
            self.s = replace(s, prompt=None, end_pending=None)
            return
        # The task is over: nothing runs until the next one starts (or the session ends).
        self.s = replace(s, prompt=None, end_pending=None, phase=Phase.BETWEEN_TASKS)
        if s.task_index + 1 >= len(self.study.tasks):
            self.end_session(at, "completed")
        elif self.study.advance == "auto":
            self.start_task(at, s.task_index + 1)
        else:
            self.s = replace(self.s, phase=Phase.BETWEEN_TASKS)

    def end_session(self, at: int, reason: SessionEndReason) -> None:
        s = self.s
        if s.phase in (Phase.RUNNING, Phase.PROMPTING, Phase.PAUSED):
            self.freeze_now(at)
            self.end_task(at, "session_ended")
        self.s = replace(self.s, phase=Phase.ENDED, ended_reason=reason, anchor=None)
        self.effects.append(SessionEnded(due=at, active=self.s.active, reason=reason))


# One handler per allowed (phase, event kind) pair. Anything not listed is illegal.


def _on_tick(step: _Step, event: Tick) -> None:
    pass  # advancing to `at` is done for every event


def _on_start(step: _Step, event: StartSession) -> None:
    step.start_task(event.at, 0)


def _on_answer(step: _Step, event: Answer) -> None:
    prompt = step.s.prompt
    assert prompt is not None
    if event.prompt_id != prompt.id:
        step.fail("prompt_not_open", f"prompt {event.prompt_id!r} is not open (open: {prompt.id})")
    expected = set(prompt.questions)
    if set(event.ratings) != expected:
        missing, extra = expected - set(event.ratings), set(event.ratings) - expected
        step.fail(
            "bad_ratings",
            f"ratings must cover exactly the questions; missing "
            f"{sorted(missing)}, unknown {sorted(extra)}",
        )
    for qid, rating in event.ratings.items():
        if not RATING_MIN <= rating <= RATING_MAX:
            step.fail(
                "rating_out_of_range",
                f"{qid}: rating {rating!r} is outside {RATING_MIN}-{RATING_MAX}",
            )
    step.close_prompt(event.at, "answered", dict(event.ratings))


def _on_skip(step: _Step, event: SkipPrompt) -> None:
    prompt = step.s.prompt
    assert prompt is not None
    if event.prompt_id != prompt.id:
        step.fail("prompt_not_open", f"prompt {event.prompt_id!r} is not open (open: {prompt.id})")
    step.close_prompt(event.at, "skipped", None)


def _on_presence(step: _Step, event: Presence) -> None:
    step.s = replace(step.s, answerer_connected=event.connected)


def _on_pause(step: _Step, event: PauseSession) -> None:
    step.freeze_now(event.at)
    step.s = replace(step.s, phase=Phase.PAUSED)
    step.effects.append(Paused(due=event.at, active=step.s.active, prompt=None))


def _on_resume(step: _Step, event: ResumeSession) -> None:
    step.resume(event.at)


def _on_goal(step: _Step, event: GoalReached) -> None:
    s = step.s
    if event.task_index != s.task_index:
        step.fail(
            "stale_task", f"goal of task {event.task_index} reached, current task is {s.task_index}"
        )
    if s.end_pending is not None:
        step.fail("task_already_ending", f"task {s.task_index} already ends ({s.end_pending})")
    if s.phase is Phase.RUNNING:
        step.freeze_now(event.at)
        step.end_task(event.at, "goal_reached")
    else:  # the prompt or pause stays open; the task ends when it closes
        step.s = replace(s, end_pending="goal_reached")


def _on_next_task(step: _Step, event: NextTask) -> None:
    if step.s.phase is Phase.BETWEEN_TASKS:
        step.start_task(event.at, step.s.task_index + 1)
        return
    step.freeze_now(event.at)
    step.end_task(event.at, "experimenter")


def _on_end(step: _Step, event: EndSession) -> None:
    step.end_session(event.at, "experimenter")


def _on_abort(step: _Step, event: AbortSession) -> None:
    step.end_session(event.at, "aborted")


_LIVE = (Phase.IDLE, Phase.RUNNING, Phase.PROMPTING, Phase.PAUSED, Phase.BETWEEN_TASKS)
_IN_TASK = (Phase.RUNNING, Phase.PROMPTING, Phase.PAUSED)

# A handler takes the event class its key's kind names: the table holds that pairing, which a
# Callable type cannot state, so the event parameter is typed Any here.
TRANSITIONS: dict[tuple[Phase, str], Callable[[_Step, Any], None]] = {
    **{(phase, "tick"): _on_tick for phase in Phase},
    **{(phase, "presence"): _on_presence for phase in Phase},
    (Phase.IDLE, "start"): _on_start,
    (Phase.PROMPTING, "answer"): _on_answer,
    (Phase.PROMPTING, "skip"): _on_skip,
    (Phase.RUNNING, "pause"): _on_pause,
    (Phase.PAUSED, "resume"): _on_resume,
    **{(phase, "goal_reached"): _on_goal for phase in _IN_TASK},
    **{(phase, "next_task"): _on_next_task for phase in (*_IN_TASK, Phase.BETWEEN_TASKS)},
    **{(phase, "end"): _on_end for phase in _LIVE},
    **{(phase, "abort"): _on_abort for phase in _LIVE},
}


def step(
    study: Study, seed: int, state: EngineState, event: Event
) -> tuple[EngineState, list[Effect]]:
    """Apply one event; return the new state and the effects, or raise IllegalEvent."""
    run = _Step(study, seed, state, event.kind)
    if state.last_at is not None and event.at < state.last_at:
        run.fail(
            "time_went_backwards",
            f"event at {event.at} ns is before the last one at {state.last_at} ns",
        )
    run.advance(event.at)
    handler = TRANSITIONS.get((run.s.phase, event.kind))
    if handler is None:
        run.fail("not_allowed", f"{event.kind!r} cannot happen while {run.s.phase.value}")
    handler(run, event)
    run.advance(event.at)
    run.s = replace(run.s, last_at=event.at)
    return run.s, run.effects


def next_deadline(study: Study, state: EngineState) -> int | None:
    """Wall time (ns) of the next effect that will happen without any input, or None."""
    if state.phase is Phase.RUNNING:
        run = _Step(study, 0, state, "tick")
        point, _ = run.next_point()
        return run.wall_of(point)
    if state.phase is Phase.PROMPTING and study.prompt.timeout_s > 0 and state.prompt:
        return state.prompt.opened_at + seconds_to_ns(study.prompt.timeout_s)
    return None


class Engine:
    """A session's engine: holds the state between events. Not thread-safe; one owner drives it."""

    def __init__(self, study: Study, seed: int):
        self.study = study
        self.seed = seed
        self.state = EngineState()

    def handle(self, event: Event) -> list[Effect]:
        self.state, effects = step(self.study, self.seed, self.state, event)
        return effects

    def next_deadline(self) -> int | None:
        return next_deadline(self.study, self.state)

    def next_point(self) -> SchedulePoint | None:
        return next_point(self.study, self.state)

    @classmethod
    def replay(cls, study: Study, seed: int, events: list[Event]) -> Engine:
        """Rebuild an engine from a session's event log (the events it accepted, in order)."""
        engine = cls(study, seed)
        for event in events:
            engine.handle(event)
        return engine


# ---------------------------------------------------------------------------- schedule queries

SchedulePointKind = Literal["pause", "resume", "switch", "task_limit", "prompt_timeout"]
_POINT_KINDS: dict[_PointKind, SchedulePointKind] = {
    "before": "pause",
    "after": "pause",
    "switch": "switch",
    "limit": "task_limit",
}


@dataclass(frozen=True)
class SchedulePoint:
    """The next thing that will happen without any input (what `next_deadline` times).

    `at_active` is session active time (ns); `due` the wall time at which it falls if nothing
    else happens first. A prompt's timeout falls in wall time while active time stands still, so
    its `at_active` is the frozen active time. "resume" is never scheduled by this engine (a
    prompt closes by an answer, a skip or its timeout); the name is reserved for clients."""

    kind: SchedulePointKind
    at_active: int
    due: int
    task_index: int


def next_point(study: Study, state: EngineState) -> SchedulePoint | None:
    """The next scheduled point and its kind, or None when nothing is scheduled (idle, paused by
    the experimenter, between tasks with manual advance, waiting for an answer, ended)."""
    if state.phase is Phase.RUNNING:
        run = _Step(study, 0, state, "tick")
        point, kind = run.next_point()
        return SchedulePoint(
            kind=_POINT_KINDS[kind],
            at_active=state.task_start + point,
            due=run.wall_of(point),
            task_index=state.task_index,
        )
    if state.phase is Phase.PROMPTING and study.prompt.timeout_s > 0 and state.prompt:
        return SchedulePoint(
            kind="prompt_timeout",
            at_active=state.active,
            due=state.prompt.opened_at + seconds_to_ns(study.prompt.timeout_s),
            task_index=state.task_index,
        )
    return None


def allowed_events(phase: Phase) -> frozenset[str]:
    """The event kinds the transition table takes in `phase`."""
    return frozenset(kind for (p, kind) in TRANSITIONS if p is phase)
