"""Run the engine for one task with simulated answers and list what happens, for people and tools.

Each row is a dict with at least `t` (task active time, seconds) and `kind`; the keys documented in
docs/protocol.md are stable because other tools read them.
"""

from __future__ import annotations

from collections.abc import Iterator

from protocol.engine import (
    Answer,
    BehaviourSet,
    Effect,
    Engine,
    GoalReached,
    Paused,
    PromptClosed,
    Resumed,
    StartSession,
    TaskEnded,
    Tick,
)
from protocol.study import NS_PER_S, Study, seconds_to_ns

# One row of the schedule: `t`, `kind` and the keys of that kind (docs/protocol.md).
PreviewRow = dict[str, object]

_T0 = 1_700_000_000 * NS_PER_S  # an arbitrary wall-clock origin; only differences are shown


def preview_rows(
    study: Study,
    *,
    seed: int,
    task_duration_s: float | None = None,
    answer_delay_s: float = 0.0,
    rating: int = 3,
) -> Iterator[PreviewRow]:
    """Yield the schedule of the first task; the goal is reached at `task_duration_s` active
    seconds (None: the task runs to its time limit). Prompts are answered `answer_delay_s` wall
    seconds after they open."""
    engine = Engine(study, seed)
    goal_at = None if task_duration_s is None else seconds_to_ns(task_duration_s)
    effects = engine.handle(StartSession(at=_T0))
    while True:
        for row in _rows(effects, engine):
            yield row
            if row["kind"] == "task_end":
                return
        state = engine.state
        if state.prompt is not None:
            at = state.prompt.opened_at + seconds_to_ns(answer_delay_s)
            ratings = {qid: rating for qid in state.prompt.questions}
            effects = engine.handle(Answer(at=at, prompt_id=state.prompt.id, ratings=ratings))
            continue
        deadline = engine.next_deadline()
        assert deadline is not None, "a running task always has a next point (its time limit)"
        if goal_at is not None:
            assert state.anchor is not None, "running, so active time grows from an anchor"
            goal_wall = state.anchor + (state.task_start + goal_at - state.active)
            if goal_wall <= deadline:
                effects = engine.handle(GoalReached(at=goal_wall, task_index=state.task_index))
                continue
        effects = engine.handle(Tick(at=deadline))


def _rows(effects: list[Effect], engine: Engine) -> Iterator[PreviewRow]:
    for effect in effects:
        wall = round((effect.due - _T0) / NS_PER_S, 9)
        if isinstance(effect, BehaviourSet):
            yield {
                "t": effect.t / NS_PER_S,
                "kind": "behaviour",
                "behaviour": effect.behaviour,
                "wall": wall,
            }
        elif isinstance(effect, Paused) and effect.prompt is not None:
            p = effect.prompt
            yield {
                "t": p.t / NS_PER_S,
                "kind": "pause",
                "phase": p.phase,
                "switch_at": p.switch_at / NS_PER_S,
                "from": p.from_behaviour,
                "to": p.to_behaviour,
                "prompt": p.id,
                "wall": wall,
            }
        elif isinstance(effect, PromptClosed):
            yield {
                "t": _task_t(effect.active, engine),
                "kind": "prompt_closed",
                "prompt": effect.prompt_id,
                "outcome": effect.outcome,
                "wall": wall,
            }
        elif isinstance(effect, Resumed):
            yield {"t": _task_t(effect.active, engine), "kind": "resume", "wall": wall}
        elif isinstance(effect, TaskEnded):
            yield {
                "t": effect.t / NS_PER_S,
                "kind": "task_end",
                "reason": effect.reason,
                "wall": wall,
            }


def _task_t(active: int, engine: Engine) -> float:
    return (active - engine.state.task_start) / NS_PER_S


def format_row(row: PreviewRow) -> str:
    t = f"{row['t']:8.3f} s"
    kind = row["kind"]
    if kind == "behaviour":
        return f"{t}  behaviour  {row['behaviour']}"
    if kind == "pause":
        return (
            f"{t}  pause      {row['phase']:<6} switch at {row['switch_at']:.3f} s "
            f"({row['from']} -> {row['to']}), prompt {row['prompt']}"
        )
    if kind == "prompt_closed":
        return f"{t}  prompt     {row['prompt']} {row['outcome']} (wall +{row['wall']:.3f} s)"
    if kind == "resume":
        return f"{t}  resume"
    return f"{t}  task end   {row['reason']}"
