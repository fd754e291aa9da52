"""The cost of committing one step (an opened prompt, an answer) on SQLite, on the event loop.

`Database.commit_step` against the same transaction through SQLAlchemy Core's execution (the way
it was committed before: statements built and executed per call), on one file each, same rows,
same run. Printed: the median and p99 per step in ms, and ours / baseline.

Run: .venv/bin/python bench/commit_step.py [--steps 1000]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

from sqlalchemy import insert, update

from storage.db import AnswerRow, Database, EventRow, ParticipantRow, PromptRow, SessionRow


def database(path: Path) -> Database:
    db = Database(f"sqlite:///{path}")
    db.add_study(study_id="s", name="s", toml="", sha256="-")
    db.create_session(
        session=SessionRow(
            id="a", study_id="s", study_toml="", seed=1, mode="real", participant_id="p"
        ),
        participant=ParticipantRow(id="p", code="P1"),
    )
    return db


def prompt(i: int) -> PromptRow:
    return PromptRow(
        session_id="a",
        prompt_id=f"p{i}",
        task_index=0,
        phase="before",
        from_behaviour="nav_stack",
        to_behaviour="spinning",
        switch_at_ns=i,
        t_ns=i,
        active_ns=i,
        due_ns=i,
        opened_at_ns=i,
    )


def answers(i: int) -> list[AnswerRow]:
    return [
        AnswerRow(
            session_id="a",
            prompt_id=f"p{i}",
            question_id=q,
            rating=3,
            tapped_at_client_ns=i,
            tapped_at_ns=i,
            received_at_ns=i,
            active_ns=i,
            role="phone",
        )
        for q in ("competence", "surprise", "intention")
    ]


def core_commit(db: Database, *, session_id, seq, kind, at_ns, payload, engine_event, **step):
    """The baseline: the same transaction through SQLAlchemy Core's execution."""
    table = EventRow.__table__  # type: ignore[attr-defined]
    prompts = PromptRow.__table__  # type: ignore[attr-defined]
    with db.engine.begin() as conn:
        conn.execute(
            insert(table),
            [
                {
                    "session_id": session_id,
                    "seq": seq,
                    "kind": kind,
                    "at_ns": at_ns,
                    "payload": json.dumps(payload, separators=(",", ":")),
                    "engine": engine_event,
                }
            ],
        )
        if step.get("opened"):
            conn.execute(insert(prompts), [r.model_dump(exclude={"id"}) for r in step["opened"]])
        for prompt_id, closed_at, outcome in step.get("closed", ()):
            conn.execute(
                update(prompts)
                .where(prompts.c.session_id == session_id, prompts.c.prompt_id == prompt_id)
                .values(closed_at_ns=closed_at, outcome=outcome)
            )
        if step.get("answers"):
            conn.execute(
                insert(AnswerRow.__table__),  # type: ignore[attr-defined]
                [r.model_dump(exclude={"id"}) for r in step["answers"]],
            )
        conn.execute(
            update(SessionRow.__table__)  # type: ignore[attr-defined]
            .where(SessionRow.__table__.c.id == session_id)  # type: ignore[attr-defined]
            .values(**step["session_values"])
        )


def run(commit, steps: int) -> list[float]:
    """Alternating pause (opens a prompt) and answer (closes it, three ratings) steps; ms each."""
    took = []
    for i in range(steps // 2):
        for step in (
            dict(kind="tick", opened=[prompt(i)], session_values={"status": "paused"}),
            dict(
                kind="answer",
                closed=[(f"p{i}", i, "answered")],
                answers=answers(i),
                session_values={"status": "running", "task_index": 0},
            ),
        ):
            seq = len(took)
            t = time.perf_counter_ns()
            commit(
                session_id="a", seq=seq, at_ns=seq, payload={"seq": seq}, engine_event=True, **step
            )
            took.append((time.perf_counter_ns() - t) / 1e6)
    return took[20:]  # warm


def p99(values: list[float]) -> float:
    return sorted(values)[int(0.99 * (len(values) - 1))]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        base_db = database(Path(tmp) / "core.db")
        ours_db = database(Path(tmp) / "ours.db")
        base = run(lambda **kw: core_commit(base_db, **kw), args.steps)
        ours = run(ours_db.commit_step, args.steps)
        base_db.close()
        ours_db.close()
    print(f"{args.steps} steps on SQLite (WAL), ms      median      p99")
    for name, values in (("SQLAlchemy Core", base), ("commit_step", ours)):
        print(f"{name:>30} {statistics.median(values):>9.3f} {p99(values):>8.3f}")
    print(
        f"commit_step / Core: median {statistics.median(ours) / statistics.median(base):.2f}, "
        f"p99 {p99(ours) / p99(base):.2f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
