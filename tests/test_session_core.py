"""The sans-I/O session core: who hears what, what a step commits, and that nothing changes
until the shell accepts a step. No server, no socket, no database, no clock."""

from __future__ import annotations

import asyncio
import threading

import pytest

from protocol.engine import (
    BehaviourSet,
    EngineState,
    Paused,
    Phase,
    Prompt,
    PromptClosed,
    Resumed,
    SessionEnded,
    StartSession,
    TaskEnded,
    TaskStarted,
    Tick,
    next_point,
)
from protocol.errors import IllegalEvent
from protocol.messages import AnswerMsg, ErrorCode, Role, StreamInfo
from protocol.study import Pose2D, default_study_text, parse_study
from server.clock import ManualClock, ServerClock
from server.session_core import (
    REFUSALS,
    AnswerInput,
    ClientError,
    SessionCore,
    Step,
    controls,
    fan_out,
    refusal,
)

STUDY = parse_study(default_study_text())
BEHAVIOURS = tuple(STUDY.behaviours)
RATINGS = {"competence": 4, "surprise": 2, "intention": 5}
T0 = 1_800_000_000_000_000_000

PROMPT = Prompt(
    id="p0001",
    task_index=0,
    phase="before",
    from_behaviour="nav_stack",
    to_behaviour="spinning",
    switch_at=40,
    t=36,
    active=36,
    due=5,
    opened_at=6,
    questions=("competence", "surprise", "intention"),
)
EFFECTS = {
    "task_started": TaskStarted(
        due=1,
        active=0,
        task_index=0,
        name="task-1",
        start=Pose2D(x=0, y=0, yaw=0),
        goal=Pose2D(x=1, y=1, yaw=0),
    ),
    "behaviour": BehaviourSet(
        due=1, active=0, t=0, task_index=0, segment=0, behaviour="nav_stack", previous=None
    ),
    "pause_prompt": Paused(due=5, active=36, prompt=PROMPT),
    "pause_experimenter": Paused(due=5, active=36, prompt=None),
    "prompt_closed": PromptClosed(
        due=7, active=36, prompt_id="p0001", outcome="answered", ratings=RATINGS
    ),
    "resume": Resumed(due=7, active=36),
    "task_ended": TaskEnded(due=9, active=50, task_index=0, reason="goal_reached", t=50),
    "session_ended": SessionEnded(due=9, active=50, reason="completed"),
}
W, R, P, C = Role.WORLD, Role.ROBOT, Role.PHONE, Role.CONSOLE
# (effect, mode) -> {(role, message type)}; every effect also goes to the consoles as a `log`.
FAN_OUT = {
    ("task_started", "vr"): {(W, "task_started"), (R, "task_started")},
    ("behaviour", "vr"): {(W, "behaviour"), (R, "behaviour")},
    ("pause_prompt", "vr"): {(W, "pause"), (R, "pause")},
    ("pause_prompt", "real"): {(W, "pause"), (R, "pause"), (P, "prompt")},
    ("pause_experimenter", "real"): {(W, "pause"), (R, "pause")},
    ("prompt_closed", "real"): {(W, "prompt_closed"), (R, "prompt_closed"), (P, "prompt_closed")},
    ("resume", "real"): {(W, "resume"), (R, "resume")},
    ("task_ended", "vr"): {(W, "task_ended"), (R, "task_ended"), (P, "task_ended")},
    ("session_ended", "real"): {
        (W, "session_ended"),
        (R, "session_ended"),
        (P, "session_ended"),
        (C, "session_ended"),
    },
}


@pytest.mark.parametrize(("effect", "mode"), sorted(FAN_OUT))
def test_who_hears_what(effect, mode):
    sends = fan_out(EFFECTS[effect], study=STUDY, mode=mode)
    got = {(s.to, s.message.type) for s in sends}
    assert got == FAN_OUT[effect, mode] | {(C, "log")}


@pytest.mark.parametrize("mode", ["vr", "real"])
def test_a_pause_for_a_prompt_shows_the_questions_only_to_the_client_that_answers(mode):
    sends = fan_out(EFFECTS["pause_prompt"], study=STUDY, mode=mode)
    pause = {s.to: s.message for s in sends if s.message.type == "pause"}
    assert (pause[W].prompt is not None) == (mode == "vr")
    assert pause[R].prompt is None and pause[R].reason == "prompt"
    shown = [s.message.prompt for s in sends if s.message.type == "prompt"] + [pause[W].prompt] * (
        mode == "vr"
    )
    assert len(shown) == 1 and [q.id for q in shown[0].questions] == list(PROMPT.questions)


def new_core(mode: str, **kwargs) -> SessionCore:
    return SessionCore(
        session_id="se_test", study=STUDY, seed=3, mode=mode, state=EngineState(), **kwargs
    )


def run_session(mode: str) -> tuple[SessionCore, list[Step]]:
    """A whole session of the default study, every prompt answered at once, in pure steps."""
    core, steps = new_core(mode), []

    def take(step: Step | None) -> None:
        if step is not None:
            core.accept(step)
            steps.append(step)

    take(core.event(StartSession(at=T0)))
    at = T0
    while not core.ended:
        if core.state.phase is Phase.PROMPTING:
            prompt = core.state.prompt
            msg = AnswerMsg(prompt_id=prompt.id, ratings=RATINGS, tapped_at=at)
            take(core.answer(AnswerInput(role=core.answerer, msg=msg, tapped_at_server=at), at=at))
        else:
            at = core.next_deadline()
            take(core.event(Tick(at=at)))
    return core, steps


@pytest.mark.parametrize("mode", ["vr", "real"])
def test_a_whole_session_never_tells_a_participant_a_behaviour_nor_the_robot_a_question(mode):
    core, steps = run_session(mode)
    assert core.state.ended_reason == "completed" and core.seq == len(steps)
    sends = [s for step in steps for s in step.sends]
    to = {role: [s.message for s in sends if s.to is role] for role in Role}
    for message in to[P]:
        text = message.model_dump_json()
        assert not any(name in text for name in BEHAVIOURS), text
    pauses = [m for m in to[W] if m.type == "pause"]
    assert pauses and all((m.prompt is not None) == (mode == "vr") for m in pauses)
    for m in pauses:  # the prompt a VR participant sees names no behaviour either
        assert not any(name in m.model_dump_json() for name in BEHAVIOURS)
    assert not {m.type for m in to[R]} & {"prompt", "answer_ack", "state"}
    assert all(m.prompt is None for m in to[R] if m.type == "pause")
    assert [m.type for m in to[R]].count("pause") == len(pauses)
    prompts_to_phone = [m for m in to[P] if m.type == "prompt"]
    assert len(prompts_to_phone) == (len(pauses) if mode == "real" else 0)
    assert all(m.state.behaviour is None for m in to[P] if m.type == "state")
    # The answers are committed with their prompts, one row per question.
    answers = [row for step in steps if step.commit for row in step.commit.answers]
    assert len(answers) == 3 * len(core.answered) and {a.role for a in answers} == {core.answerer}
    # And every connection is closed at the end.
    assert {c.to for c in steps[-1].closes} == {W, R, P, C}


def test_nothing_changes_until_the_step_is_accepted():
    core = new_core("vr")
    before = core.state
    step = core.event(StartSession(at=T0))
    assert core.state is before and core.seq == 0
    assert step.commit.seq == 0 and step.commit.kind == "start"
    assert step.commit.session_values == {"status": "running", "task_index": 0}
    # Not accepted (the commit failed): the same event again makes the same step.
    again = core.event(StartSession(at=T0))
    assert again == step and again.after == step.after and again.records == step.records
    core.accept(step)
    assert core.state is step.state and core.seq == 1
    with pytest.raises(IllegalEvent):
        core.event(StartSession(at=T0 + 1))
    assert core.event(Tick(at=T0 + 1)) is None  # nothing due: no step, nothing to commit


@pytest.mark.parametrize("mode", ["vr", "real"])
def test_a_step_writes_only_the_session_columns_that_changed(mode):
    """Replaying a whole session's commits onto a row gives the engine's last state; a step
    that changes neither the phase nor the task writes no session column at all."""
    core, steps = run_session(mode)
    row: dict = {}
    for step in steps:
        values = step.commit.session_values
        assert values is None or values, values  # never an empty update
        changed = {
            "status": step.state.phase.value,
            "task_index": step.state.task_index,
        }.items() - row.items()
        assert set((values or {}).keys()) - {"ended_reason"} == {k for k, _ in changed}
        row.update(values or {})
    assert row == {
        "status": core.state.phase.value,
        "task_index": core.state.task_index,
        "ended_reason": core.state.ended_reason,
    }
    assert any(s.commit.session_values is None for s in steps)  # the behaviour switches


def test_an_answer_already_stored_is_acknowledged_again_and_not_committed():
    core, _ = run_session("vr")
    first = sorted(core.answered)[0]
    msg = AnswerMsg(prompt_id=first, ratings=RATINGS, tapped_at=T0)
    step = core.answer(AnswerInput(role=W, msg=msg, tapped_at_server=T0), at=T0 + 1)
    assert step.commit is None and step.reply.duplicate is True
    assert [r.message["duplicate"] for r in step.records] == [True]
    with pytest.raises(ClientError) as info:
        core.answer(AnswerInput(role=P, msg=msg, tapped_at_server=T0), at=T0 + 1)
    assert info.value.code is ErrorCode.NOT_ALLOWED_FOR_ROLE


@pytest.mark.parametrize("rating", [0, 6, -(2**63)])
def test_the_rating_scale_is_the_engines_rule_and_its_refusal_the_wires_code(rating):
    """The core does not check ratings itself: an answer that got past the wire's type check
    (here built without it) is refused by the engine, mapped to `rating_out_of_range`, and the
    core is exactly as it was."""
    core = new_core("vr")
    core.accept(core.event(StartSession(at=T0)))
    at = T0
    while core.state.phase is not Phase.PROMPTING:
        at = core.next_deadline()
        core.accept(core.event(Tick(at=at)))
    before = (core.state, core.seq, set(core.answered))
    ratings = {**RATINGS, "surprise": rating}
    msg = AnswerMsg.model_construct(prompt_id=core.state.prompt.id, ratings=ratings, tapped_at=at)
    with pytest.raises(ClientError) as info:
        core.answer(AnswerInput(role=W, msg=msg, tapped_at_server=at), at=at)
    assert info.value.code is ErrorCode.RATING_OUT_OF_RANGE
    assert "surprise" in str(info.value)
    assert (core.state, core.seq, set(core.answered)) == before


def test_engine_refusals_map_to_wire_codes_and_http_details_from_one_table():
    for code, (wire, detail) in REFUSALS.items():
        r = refusal(IllegalEvent(code, "running", "answer", "why"))
        assert (r.code, r.detail, r.message) == (wire, detail, "why")
    assert (
        refusal(IllegalEvent("not_allowed", "idle", "pause", "x")).code
        is ErrorCode.SESSION_NOT_RUNNING
    )
    r = refusal(IllegalEvent("not_allowed", "paused", "pause", "x"))
    assert (r.code, r.detail) == (ErrorCode.NOT_ALLOWED_NOW, "not_allowed_while_paused")


def test_while_a_robot_is_connected_the_worlds_goal_is_refused():
    core = new_core("vr")
    core.accept(core.event(StartSession(at=T0)))
    core.connected |= {W, R}
    with pytest.raises(ClientError) as info:
        core.goal_reached(W, 0, at=T0 + 1)
    assert info.value.code is ErrorCode.NOT_ALLOWED_FOR_ROLE
    step = core.goal_reached(R, 0, at=T0 + 1)
    assert [e.kind for e in step.effects][:2] == ["task_ended", "task_started"]
    core.connected.discard(R)
    assert core.goal_reached(W, 0, at=T0 + 1).effects  # the world's again without a robot
    core.accept(step)
    with pytest.raises(ClientError) as info:
        core.goal_reached(R, 0, at=T0 + 2)
    assert info.value.code is ErrorCode.STALE_TASK


def test_a_stream_belongs_to_the_role_that_announced_it_first():
    core = new_core("vr")
    pose = StreamInfo(name="robot_pose", kind="robot_pose")
    people = StreamInfo(name="pedestrians", kind="pedestrians")
    assert core.announce(W, [pose]) == ([pose], [])
    taken, errors = core.announce(R, [pose, people])
    assert taken == [people] and [e.code for e in errors] == [ErrorCode.STREAM_TAKEN]
    assert core.announce(W, [pose]) == ([pose], [])  # a world that reconnects keeps its own


def test_catch_up_gives_the_robot_the_pause_without_its_prompt():
    core = new_core("vr")
    core.accept(core.event(StartSession(at=T0)))
    core.accept(core.event(Tick(at=core.next_deadline())))
    assert core.state.phase is Phase.PROMPTING
    now = core.state.last_at + 10
    robot = core.catch_up(R, now)
    world = core.catch_up(W, now)
    assert (
        [m.type for m in robot] == [m.type for m in world] == ["task_started", "behaviour", "pause"]
    )
    assert robot[-1].prompt is None and world[-1].prompt.id == core.state.prompt.id
    assert core.catch_up(P, now) == []
    assert core.state_for(R, now).prompt is None and core.state_for(W, now).prompt is not None
    assert core.state_for(P, now).behaviour is None and core.state_for(R, now).behaviour


async def test_the_manual_clock_wakes_sleepers_only_when_told_and_never_goes_back():
    clock = ManualClock(start=T0)
    woke = []

    async def sleeper(deadline):
        await clock.sleep_until(deadline)
        woke.append(deadline)

    tasks = [asyncio.create_task(sleeper(T0 + d)) for d in (30, 10, 20)]
    await asyncio.sleep(0)
    assert clock.next_wakeup == T0 + 10
    clock.advance(15)
    for _ in range(5):  # the wake-up is a callback, then the sleeper's task runs
        await asyncio.sleep(0)
    assert woke == [T0 + 10]
    # Another thread may drive it (FastAPI's TestClient runs the app in its own thread).
    thread = threading.Thread(target=clock.jump_to, args=(T0 + 30,))
    thread.start()
    thread.join()
    await asyncio.wait_for(asyncio.gather(*tasks), 1)
    assert sorted(woke) == [T0 + 10, T0 + 20, T0 + 30] and clock.next_wakeup is None
    await clock.sleep_until(T0)  # already past: returns at once
    with pytest.raises(ValueError):
        clock.jump_to(T0)
    with pytest.raises(ValueError):
        clock.advance(-1)
    cancelled = asyncio.create_task(clock.sleep_until(T0 + 100))
    await asyncio.sleep(0)
    cancelled.cancel()
    with pytest.raises(asyncio.CancelledError):
        await cancelled
    assert clock.next_wakeup is None


async def test_call_at_on_the_manual_clock_calls_back_on_the_loop_once_and_can_be_cancelled():
    clock = ManualClock(start=T0)
    called = []
    clock.call_at(T0 + 20, lambda: called.append("b"))
    clock.call_at(T0 + 10, lambda: called.append("a"))
    cancelled = clock.call_at(T0 + 15, lambda: called.append("never"))
    cancelled.cancel()
    assert clock.next_wakeup == T0 + 10
    thread = threading.Thread(target=clock.jump_to, args=(T0 + 25,))  # as TestClient's thread
    thread.start()
    thread.join()
    assert called == []  # on the loop, not in the thread that moved the clock
    await asyncio.sleep(0)
    assert called == ["a", "b"] and clock.next_wakeup is None
    due = clock.call_at(T0, lambda: called.append("due"))  # already due: the loop's next turn
    await asyncio.sleep(0)
    due.cancel()  # after it fired: a no-op
    assert called == ["a", "b", "due"]


async def test_call_at_on_the_server_clock_never_fires_before_the_deadline():
    clock = ServerClock(time_scale=10.0)
    fired = asyncio.Event()
    at = []
    deadline = clock.now() + 100_000_000  # 0.1 s of clock time: 10 ms real
    clock.call_at(deadline, lambda: (at.append(clock.now()), fired.set()))
    skipped = clock.call_at(deadline, lambda: at.append(None))
    skipped.cancel()
    await asyncio.wait_for(fired.wait(), 2)
    await asyncio.sleep(0.02)
    assert len(at) == 1 and at[0] >= deadline


@pytest.mark.parametrize("mode", ["vr", "real"])
def test_the_next_point_is_what_the_timer_waits_for_at_every_step(mode):
    core, steps = run_session(mode)
    study_core = new_core(mode)
    kinds = set()
    for step in steps:
        study_core.accept(step)
        point = next_point(STUDY, study_core.state)
        assert (point.due if point else None) == study_core.next_deadline()
        if point is not None:
            kinds.add(point.kind)
            assert point.task_index == study_core.state.task_index
            if point.kind != "prompt_timeout":  # active time runs until the point
                assert point.at_active >= study_core.state.active
    assert kinds == {"pause", "switch", "task_limit"}


def test_controls_are_the_transition_tables():
    assert controls(Phase.IDLE) == ["start", "end", "abort"]
    assert controls(Phase.RUNNING) == ["pause", "next-task", "end", "abort"]
    assert controls(Phase.PROMPTING) == ["skip", "next-task", "end", "abort"]
    assert controls(Phase.PAUSED) == ["resume", "next-task", "end", "abort"]
    assert controls(Phase.BETWEEN_TASKS) == ["next-task", "end", "abort"]
    assert controls(Phase.ENDED) == []
