"""Properties of the protocol engine over generated studies, seeds and event sequences.

None of these tests sleeps: time is whatever the test says it is.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol.engine import (
    AbortSession,
    Answer,
    BehaviourSet,
    Engine,
    GoalReached,
    IllegalEvent,
    NextTask,
    Paused,
    PauseSession,
    Phase,
    Presence,
    Resumed,
    ResumeSession,
    SessionEnded,
    SkipPrompt,
    StartSession,
    TaskEnded,
    TaskStarted,
    Tick,
)
from protocol.study import Study, default_study, seconds_to_ns
from tests.strategies import S, studies

T0 = 1_000 * S


@dataclass
class Run:
    engine: Engine
    events: list = field(default_factory=list)  # accepted events, in order
    effects: list = field(default_factory=list)
    rejected: int = 0

    def send(self, event) -> bool:
        before = self.engine.state
        try:
            effects = self.engine.handle(event)
        except IllegalEvent:
            assert self.engine.state is before, "an illegal event changed the state"
            self.rejected += 1
            return False
        self.events.append(event)
        self.effects.extend(effects)
        return True


def drive(study: Study, seed: int, data, *, chaos: bool = True, max_steps: int = 400) -> Run:
    """Run one session: tick to every deadline, answer after drawn delays, and (with chaos)
    inject experimenter actions, goal arrivals and illegal events."""
    run = Run(Engine(study, seed))
    now = T0
    run.send(StartSession(at=now))
    for _ in range(max_steps):
        state = run.engine.state
        if state.phase is Phase.ENDED:
            break
        action = data.draw(
            st.sampled_from(
                ["wait"] * 6
                + (["goal", "pause", "skip", "next", "junk", "early", "presence"] if chaos else [])
            ),
            label="action",
        )
        if state.phase is Phase.PROMPTING and action in ("wait", "early"):
            now += data.draw(st.integers(0, 30 * S), label="answer delay")
            prompt = state.prompt
            run.send(Tick(at=now))
            if run.engine.state.prompt == prompt:
                ratings = {q: data.draw(st.integers(1, 5)) for q in prompt.questions}
                run.send(Answer(at=now, prompt_id=prompt.id, ratings=ratings))
        elif state.phase is Phase.PAUSED:
            now += data.draw(st.integers(0, 20 * S), label="pause length")
            run.send(ResumeSession(at=now))
        elif state.phase is Phase.BETWEEN_TASKS:
            now += data.draw(st.integers(0, 5 * S))
            run.send(NextTask(at=now))
        elif action == "wait":
            deadline = run.engine.next_deadline()
            assert deadline is not None and deadline >= state.last_at
            now = max(now, deadline)  # `now` may be past it if the last event was refused
            run.send(Tick(at=now))
        elif action == "early":
            now += data.draw(st.integers(0, 3 * S))
            run.send(Tick(at=now))
        elif action == "goal":
            now += data.draw(st.integers(0, 10 * S))
            run.send(GoalReached(at=now, task_index=state.task_index))
        elif action == "pause":
            now += data.draw(st.integers(0, 2 * S))
            run.send(PauseSession(at=now))
        elif action == "skip" and state.prompt is not None:
            run.send(SkipPrompt(at=now, prompt_id=state.prompt.id))
        elif action == "presence":
            run.send(Presence(at=now, connected=data.draw(st.booleans())))
        elif action == "next":
            if data.draw(st.integers(0, 9)) == 0:
                run.send(NextTask(at=now))
        elif action == "junk":
            junk = data.draw(
                st.sampled_from(
                    [
                        Answer(at=now, prompt_id="p9999", ratings={}),
                        ResumeSession(at=now),
                        StartSession(at=now),
                        Tick(at=now - 1),
                        GoalReached(at=now, task_index=state.task_index + 1),
                        SkipPrompt(at=now, prompt_id="nope"),
                    ]
                )
            )
            run.send(junk)
    else:
        run.send(AbortSession(at=now))
    return run


SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def tasks_of(effects):
    """Group effects per task index."""
    per: dict[int, list] = {}
    current = None
    for e in effects:
        if isinstance(e, TaskStarted):
            current = e.task_index
        if current is not None:
            per.setdefault(current, []).append(e)
    return per


@SETTINGS
@given(study=studies(), seed=st.integers(0, 2**32), data=st.data())
def test_every_pause_is_exactly_its_offset_from_a_switch(study, seed, data):
    run = drive(study, seed, data)
    before, after = seconds_to_ns(study.pauses.before_s), seconds_to_ns(study.pauses.after_s)
    for effects in tasks_of(run.effects).values():
        switches = {e.t for e in effects if isinstance(e, BehaviourSet) and e.segment > 0}
        for e in effects:
            if isinstance(e, Paused) and e.prompt is not None:
                p = e.prompt
                if p.phase == "before":
                    assert p.switch_at - p.t == before
                else:
                    assert p.t - p.switch_at == after
                    assert p.switch_at in switches, "an after-pause follows a real switch"


@SETTINGS
@given(study=studies(), seed=st.integers(0, 2**32), data=st.data())
def test_behaviour_sequence_follows_the_table_and_durations(study, seed, data):
    run = drive(study, seed, data)
    for effects in tasks_of(run.effects).values():
        sets = [e for e in effects if isinstance(e, BehaviourSet)]
        assert sets[0].behaviour == study.first_behaviour and sets[0].t == 0
        for prev, cur in zip(sets, sets[1:]):
            allowed = {o.to for o in study.transitions.get(prev.behaviour, ())}
            assert cur.behaviour in allowed
            assert cur.previous == prev.behaviour
            assert cur.t - prev.t == seconds_to_ns(study.behaviours[prev.behaviour].duration_s)
        ends = [e for e in effects if isinstance(e, TaskEnded)]
        assert len([e for e in effects if isinstance(e, TaskStarted)]) == 1
        assert len(ends) == (1 if run.engine.state.phase is Phase.ENDED else len(ends))
        assert len(ends) <= 1, "a task ends once"
        for end in ends:
            assert end.t <= seconds_to_ns(study.tasks[end.task_index].max_duration_s)


@SETTINGS
@given(study=studies(), seed=st.integers(0, 2**32), data=st.data())
def test_active_time_never_advances_while_paused(study, seed, data):
    run = drive(study, seed, data)
    frozen_at = None
    for e in run.effects:
        if isinstance(e, Paused):
            frozen_at = e.active
        elif frozen_at is not None:
            assert e.active == frozen_at, f"{e.kind} moved active time during a pause"
            if isinstance(e, (Resumed, TaskEnded, SessionEnded)):
                frozen_at = None
    # And from the outside: a frozen state reports the same active time whatever the clock says.
    state = run.engine.state
    if state.phase is not Phase.RUNNING:
        assert state.active_at(T0) == state.active_at(T0 + 10**6 * S)


@SETTINGS
@given(study=studies(), seed=st.integers(0, 2**32), data=st.data())
def test_replaying_the_event_log_gives_the_live_state(study, seed, data):
    run = drive(study, seed, data)
    replayed = Engine.replay(study, seed, run.events)
    assert replayed.state == run.engine.state


@SETTINGS
@given(study=studies(), seed=st.integers(0, 2**32), data=st.data())
def test_illegal_events_leave_the_state_unchanged(study, seed, data):
    # `Run.send` asserts identity of the state on every rejection; make sure rejections happen.
    run = drive(study, seed, data)
    state = run.engine.state
    for bad in (
        StartSession(at=state.last_at),
        Tick(at=state.last_at - 1),
        Answer(at=state.last_at, prompt_id="p9999", ratings={"q1": 1, "q2": 1}),
    ):
        with pytest.raises(IllegalEvent):
            run.engine.handle(bad)
        assert run.engine.state is state


def schedule(run: Run):
    return [
        (e.task_index, e.t, e.behaviour) for e in run.effects if isinstance(e, BehaviourSet)
    ] + [
        (e.prompt.task_index, e.prompt.t, e.prompt.phase)
        for e in run.effects
        if isinstance(e, Paused) and e.prompt is not None
    ]


@settings(max_examples=60, deadline=None)
@given(study=studies(), seed=st.integers(0, 2**32), data=st.data())
def test_same_seed_same_schedule_whatever_the_answer_times(study, seed, data):
    """Without goal arrivals or experimenter actions, the schedule depends on the seed alone."""
    a = drive(study, seed, data, chaos=False, max_steps=20_000)
    b = drive(study, seed, data, chaos=False, max_steps=20_000)
    # Answer delays were drawn independently for the two runs; both ran every task to its limit.
    assert a.engine.state.ended_reason == b.engine.state.ended_reason == "completed"
    assert schedule(a) == schedule(b)


def test_identical_inputs_give_identical_effects():
    study = default_study()

    def once():
        engine = Engine(study, 7)
        out = engine.handle(StartSession(at=T0))
        now = T0
        while engine.state.phase is not Phase.ENDED:
            if engine.state.prompt:
                now += 3 * S
                p = engine.state.prompt
                out += engine.handle(
                    Answer(at=now, prompt_id=p.id, ratings={q: 2 for q in p.questions})
                )
            else:
                now = engine.next_deadline()
                out += engine.handle(Tick(at=now))
        return out

    assert once() == once()


def test_different_seeds_give_different_behaviour_choices():
    study = default_study()
    picks = set()
    for seed in range(20):
        engine = Engine(study, seed)
        engine.handle(StartSession(at=T0))
        picks.add(engine.state.sequence[1])
    assert picks == {"spinning", "wrong_way"}
