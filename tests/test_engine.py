"""The engine's documented semantics on the paper's protocol (docs/protocol.md), case by case."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from protocol.engine import (
    Answer,
    BehaviourSet,
    EndSession,
    Engine,
    GoalReached,
    IllegalEvent,
    NextTask,
    Paused,
    PauseSession,
    Phase,
    Presence,
    PromptClosed,
    Resumed,
    ResumeSession,
    SkipPrompt,
    StartSession,
    TaskStarted,
    Tick,
)
from protocol.study import default_study
from tests.studies import make_study

S = 1_000_000_000
T0 = 5_000 * S
ALL3 = {"competence": 3, "surprise": 3, "intention": 3}


def started(seed=0, study=None) -> Engine:
    engine = Engine(study or default_study(), seed)
    engine.handle(StartSession(at=T0))
    return engine


def test_a_task_starts_with_nav_stack_and_pauses_four_seconds_before_the_first_switch():
    engine = started()
    assert engine.state.behaviour == "nav_stack"
    assert engine.next_deadline() == T0 + 36 * S
    (pause,) = engine.handle(Tick(at=T0 + 36 * S))
    assert isinstance(pause, Paused) and pause.prompt.phase == "before"
    assert pause.prompt.t == 36 * S and pause.prompt.switch_at == 40 * S
    assert pause.prompt.from_behaviour == "nav_stack"
    assert pause.prompt.to_behaviour in ("spinning", "wrong_way")
    assert pause.prompt.questions == ("competence", "surprise", "intention")


def test_a_late_tick_pauses_at_the_scheduled_active_time_and_reports_when_it_opened():
    engine = started()
    (pause,) = engine.handle(Tick(at=T0 + 36 * S + 3_000_000))
    assert pause.prompt.t == 36 * S
    assert pause.due == T0 + 36 * S
    assert pause.prompt.opened_at == T0 + 36 * S + 3_000_000
    assert engine.state.active_at(T0 + 99 * S) == 36 * S


def test_active_time_waits_for_the_answer():
    engine = started()
    engine.handle(Tick(at=T0 + 36 * S))
    assert engine.next_deadline() is None  # waiting for the participant; no timeout by default
    effects = engine.handle(Answer(at=T0 + 100 * S, prompt_id="p0001", ratings=ALL3))
    assert [type(e) for e in effects] == [PromptClosed, Resumed]
    assert effects[0].outcome == "answered" and effects[0].ratings == ALL3
    # 4 active seconds remain until the switch, counted from the answer.
    assert engine.next_deadline() == T0 + 104 * S
    (switch,) = engine.handle(Tick(at=T0 + 104 * S))
    assert isinstance(switch, BehaviourSet) and switch.t == 40 * S
    assert engine.next_deadline() == T0 + 112 * S  # the after-pause, 8 s later


def test_goal_reached_mid_segment_ends_the_task_and_drops_its_pending_pauses():
    engine = started()
    effects = engine.handle(GoalReached(at=T0 + 20 * S, task_index=0))
    kinds = [e.kind for e in effects]
    assert kinds == ["task_ended", "task_started", "behaviour"]
    assert effects[0].reason == "goal_reached" and effects[0].t == 20 * S
    assert engine.state.task_index == 1
    # The next task has its own schedule from its own start.
    assert engine.next_deadline() == T0 + 20 * S + 36 * S


def test_goal_reached_while_a_prompt_is_open_keeps_the_prompt_and_ends_the_task_after_it():
    engine = started()
    engine.handle(Tick(at=T0 + 36 * S))
    assert engine.handle(GoalReached(at=T0 + 37 * S, task_index=0)) == []
    effects = engine.handle(Answer(at=T0 + 40 * S, prompt_id="p0001", ratings=ALL3))
    assert [e.kind for e in effects] == ["prompt_closed", "task_ended", "task_started", "behaviour"]
    assert effects[1].reason == "goal_reached" and effects[1].t == 36 * S


def test_a_task_ends_at_its_time_limit_and_the_last_task_ends_the_session():
    study = make_study({"tasks.*.max_duration_s": 30.0})
    engine = started(study=study)
    now = T0
    for _ in range(4):
        now += 30 * S
        effects = engine.handle(Tick(at=now))
        assert effects[0].kind == "task_ended" and effects[0].reason == "time_limit"
    assert [e.kind for e in effects] == ["task_ended", "session_ended"]
    assert effects[-1].reason == "completed"
    assert engine.state.phase is Phase.ENDED


def test_manual_advance_waits_between_tasks_for_the_experimenter():
    engine = started(study=make_study(advance="manual"))
    engine.handle(GoalReached(at=T0 + 10 * S, task_index=0))
    assert engine.state.phase is Phase.BETWEEN_TASKS and engine.next_deadline() is None
    effects = engine.handle(NextTask(at=T0 + 70 * S))
    assert isinstance(effects[0], TaskStarted) and effects[0].task_index == 1
    assert engine.next_deadline() == T0 + 70 * S + 36 * S


def test_an_experimenter_pause_freezes_active_time_until_resume():
    engine = started()
    engine.handle(PauseSession(at=T0 + 10 * S))
    assert engine.state.active_at(T0 + 500 * S) == 10 * S
    assert engine.next_deadline() is None
    engine.handle(ResumeSession(at=T0 + 60 * S))
    assert engine.next_deadline() == T0 + 60 * S + 26 * S


def test_a_skipped_prompt_is_recorded_as_skipped_never_as_a_rating():
    engine = started()
    engine.handle(Tick(at=T0 + 36 * S))
    closed, _ = engine.handle(SkipPrompt(at=T0 + 50 * S, prompt_id="p0001"))
    assert closed.outcome == "skipped" and closed.ratings is None


def test_a_prompt_timeout_closes_it_as_timed_out():
    study = make_study(prompt={"timeout_s": 20.0})
    engine = started(study=study)
    engine.handle(Presence(at=T0 + S, connected=True))
    engine.handle(Tick(at=T0 + 36 * S))
    assert engine.next_deadline() == T0 + 56 * S
    closed, resumed = engine.handle(Tick(at=T0 + 56 * S))
    assert closed.outcome == "timed_out" and isinstance(resumed, Resumed)


def test_a_prompt_that_times_out_while_the_answering_client_is_away_is_missed():
    study = make_study(prompt={"timeout_s": 20.0})
    engine = started(study=study)
    engine.handle(Presence(at=T0 + S, connected=True))
    engine.handle(Tick(at=T0 + 36 * S))
    engine.handle(Presence(at=T0 + 40 * S, connected=False))
    closed, _ = engine.handle(Tick(at=T0 + 56 * S))
    assert closed.outcome == "missed" and closed.ratings is None


def test_ending_the_session_during_a_prompt_skips_it_and_ends_the_task():
    engine = started()
    engine.handle(Tick(at=T0 + 36 * S))
    effects = engine.handle(EndSession(at=T0 + 40 * S))
    assert [e.kind for e in effects] == ["prompt_closed", "task_ended", "session_ended"]
    assert effects[0].outcome == "skipped" and effects[1].reason == "session_ended"
    assert effects[2].reason == "experimenter"


@pytest.mark.parametrize(
    "prepare, event, code",
    [
        (lambda e: None, Answer(at=T0, prompt_id="p0001", ratings=ALL3), "not_allowed"),
        (lambda e: None, ResumeSession(at=T0 + S), "not_allowed"),
        (lambda e: None, StartSession(at=T0 + S), "not_allowed"),
        (lambda e: None, Tick(at=T0 - 1), "time_went_backwards"),
        (lambda e: None, GoalReached(at=T0 + S, task_index=3), "stale_task"),
        (
            lambda e: e.handle(Tick(at=T0 + 36 * S)),
            Answer(at=T0 + 37 * S, prompt_id="p0002", ratings=ALL3),
            "prompt_not_open",
        ),
        (
            lambda e: e.handle(Tick(at=T0 + 36 * S)),
            Answer(at=T0 + 37 * S, prompt_id="p0001", ratings={**ALL3, "surprise": 6}),
            "rating_out_of_range",
        ),
        (
            lambda e: e.handle(Tick(at=T0 + 36 * S)),
            Answer(at=T0 + 37 * S, prompt_id="p0001", ratings={"competence": 2}),
            "bad_ratings",
        ),
        (lambda e: e.handle(Tick(at=T0 + 36 * S)), PauseSession(at=T0 + 37 * S), "not_allowed"),
        (lambda e: e.handle(EndSession(at=T0 + S)), Tick(at=T0 + 2 * S), None),
        (lambda e: e.handle(EndSession(at=T0 + S)), NextTask(at=T0 + 2 * S), "not_allowed"),
    ],
)
def test_illegal_events_raise_one_error_with_a_stable_code_and_change_nothing(prepare, event, code):
    engine = started()
    prepare(engine)
    state = engine.state
    if code is None:  # ticks are always legal, even after the end
        assert engine.handle(event) == []
        return
    with pytest.raises(IllegalEvent) as info:
        engine.handle(event)
    assert info.value.code == code
    assert engine.state is state


@pytest.mark.parametrize("rating", [True, 3.0, "3"])
def test_an_answer_event_holds_integer_ratings_only_never_a_bool_taken_for_1(rating):
    with pytest.raises(ValidationError):
        Answer(at=T0, prompt_id="p0001", ratings={"competence": rating})
