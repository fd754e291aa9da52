"""The database: studies, sessions, participants, prompts, answers and each session's event log.

SQLModel on SQLite (WAL) by default, PostgreSQL when a URL says so. Functions take keyword-only
arguments and commit before they return: a caller may acknowledge what they stored.
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from datetime import UTC, datetime
from operator import attrgetter
from typing import Any

from sqlalchemy import BigInteger, Table, UniqueConstraint, bindparam, event, insert, update
from sqlalchemy.engine import Dialect, Engine
from sqlalchemy.exc import IntegrityError
from sqlalchemy.sql.compiler import SQLCompiler
from sqlalchemy.sql.expression import ClauseElement
from sqlmodel import Field, Session, SQLModel, col, create_engine, select

log = logging.getLogger("sean_together.db")

CHECKPOINT_EVERY_S = 1.0  # SQLite WAL checkpoints by a thread of the writing Database

# ------------------------------------------------------------------------------------- tables


def _now() -> datetime:
    return datetime.now(UTC)


def _table(model: type[SQLModel]) -> Table:
    """A table model's Core table, which SQLAlchemy sets on the class and SQLModel's types omit."""
    return model.__table__  # type: ignore[attr-defined]


class ServerSecret(SQLModel, table=True):
    key: str = Field(primary_key=True)
    value: str


class StudyRow(SQLModel, table=True):
    __tablename__ = "study"
    id: str = Field(primary_key=True)
    name: str
    toml: str
    sha256: str = Field(index=True)
    created_at: datetime = Field(default_factory=_now)


class ParticipantRow(SQLModel, table=True):
    __tablename__ = "participant"
    id: str = Field(primary_key=True)
    code: str = Field(index=True)
    created_at: datetime = Field(default_factory=_now)


class SessionRow(SQLModel, table=True):
    __tablename__ = "session"
    id: str = Field(primary_key=True)
    study_id: str = Field(foreign_key="study.id")
    study_toml: str  # the snapshot the session runs on, whatever happens to the study later
    seed: int = Field(sa_type=BigInteger)
    mode: str  # "vr" | "real"
    time_scale: float = 1.0
    participant_id: str = Field(foreign_key="participant.id")
    status: str = "created"  # the engine phase, or "created" / "interrupted"
    task_index: int = -1
    recording: str | None = None
    created_at: datetime = Field(default_factory=_now)
    started_at: datetime | None = None
    ended_at: datetime | None = None
    ended_reason: str | None = None


class PromptBase(SQLModel):
    """A prompt's columns: what a step opens (`commit_step`), without SQLAlchemy's per-instance
    state, which costs a table row ten times as much to build on the event loop."""

    session_id: str = Field(foreign_key="session.id")  # indexed first in the unique one
    prompt_id: str
    task_index: int
    phase: str
    from_behaviour: str
    to_behaviour: str
    switch_at_ns: int = Field(sa_type=BigInteger)
    t_ns: int = Field(sa_type=BigInteger)  # task active time
    active_ns: int = Field(sa_type=BigInteger)  # session active time
    due_ns: int = Field(sa_type=BigInteger)
    opened_at_ns: int = Field(sa_type=BigInteger)
    closed_at_ns: int | None = Field(default=None, sa_type=BigInteger)
    outcome: str | None = None  # answered | skipped | timed_out | missed


class PromptRow(PromptBase, table=True):
    __tablename__ = "prompt"
    __table_args__ = (UniqueConstraint("session_id", "prompt_id"),)
    id: int | None = Field(default=None, primary_key=True)


class AnswerBase(SQLModel):
    """An answer's columns, as a step carries them (see PromptBase)."""

    session_id: str = Field(foreign_key="session.id")  # indexed first in the unique one
    prompt_id: str
    question_id: str
    rating: int
    tapped_at_client_ns: int = Field(sa_type=BigInteger)
    tapped_at_ns: int = Field(sa_type=BigInteger)  # the tap mapped to the server clock
    received_at_ns: int = Field(sa_type=BigInteger)
    active_ns: int = Field(sa_type=BigInteger)
    role: str  # which client answered: world (VR) or phone (real)


class AnswerRow(AnswerBase, table=True):
    __tablename__ = "answer"
    __table_args__ = (UniqueConstraint("session_id", "prompt_id", "question_id"),)
    id: int | None = Field(default=None, primary_key=True)


class EventRow(SQLModel, table=True):
    """The append-only event log: every event the engine accepted, and server notes."""

    __tablename__ = "event"
    __table_args__ = (UniqueConstraint("session_id", "seq"),)
    id: int | None = Field(default=None, primary_key=True)
    # Indexed first in the unique one: a second index on it alone cost every step's commit ~7 %.
    session_id: str = Field(foreign_key="session.id")
    seq: int
    kind: str
    at_ns: int = Field(sa_type=BigInteger)
    payload: str  # JSON; for engine events, the event itself (protocol.engine.EVENT_ADAPTER)
    engine: bool = True  # False for server notes that the engine does not replay


class PredictionRow(SQLModel, table=True):
    """The live model's prediction made at a prompt's opening (docs/prediction.md): a table of
    its own, so that a database made before it gains it by create_all, on SQLite and PostgreSQL."""

    __tablename__ = "prompt_prediction"
    __table_args__ = (UniqueConstraint("session_id", "prompt_id", "question_id"),)
    id: int | None = Field(default=None, primary_key=True)
    session_id: str = Field(foreign_key="session.id", index=True)
    prompt_id: str
    question_id: str
    rating: int
    p_low: float
    probabilities: str  # JSON: {"1": p, ..., "5": p}
    window_end_ns: int = Field(sa_type=BigInteger)  # the window's end, server clock
    window_active_ns: int = Field(sa_type=BigInteger)  # and in session active time
    predicted_at_ns: int = Field(sa_type=BigInteger)
    model_sha256: str


class SessionModelRow(SQLModel, table=True):
    """The live model a session was created with (docs/prediction.md): its file and the SHA-256
    of the bytes read, so that a session rebuilt after a restart predicts with the same model or
    says why it cannot. A table of its own, gained by create_all as `prompt_prediction` is."""

    __tablename__ = "session_model"
    session_id: str = Field(foreign_key="session.id", primary_key=True)
    path: str  # absolute, on the server machine
    sha256: str
    created_at: datetime = Field(default_factory=_now)


# ---------------------------------------------------------------------------------- the database


def _tuple_of(names: Sequence[str]) -> Callable[[object], tuple]:
    """A function from an object to the tuple of its attributes `names` (attrgetter's own tuple
    for two or more)."""
    if len(names) > 1:
        return attrgetter(*names)
    if names:
        one = attrgetter(names[0])
        return lambda row: (one(row),)
    return lambda row: ()


class _Compiled:
    """A statement compiled once for a dialect: its SQL text, and how its parameters are bound
    (in order for positional paramstyles such as SQLite's, by name for PostgreSQL's)."""

    def __init__(self, statement: ClauseElement, dialect: Dialect):
        compiled = statement.compile(dialect=dialect)
        assert isinstance(compiled, SQLCompiler), "DML compiles with the dialect's SQL compiler"
        self.sql = compiled.string
        self.order = tuple(compiled.positiontup or ()) if compiled.positional else None
        self.names = tuple(sorted(compiled.binds))  # every parameter's name, any paramstyle
        # A row's parameters straight from its attributes, in the order bound: a model_dump
        # per row cost more than the row's INSERT.
        self._of_row = _tuple_of(self.order or self.names)

    def bind(self, **values: object) -> Any:  # a tuple or a dict: the driver's paramstyle
        if self.order is None:
            return values
        return tuple(values[name] for name in self.order)

    def execute(self, cursor: Any, **values: object) -> None:
        """Run the statement on a driver cursor with these parameters."""
        cursor.execute(self.sql, self.bind(**values))

    def execute_rows(self, cursor: Any, rows: Sequence[SQLModel]) -> None:
        """Run it once per row (`executemany`), each with the row's values for its parameters
        (attributes of the same names)."""
        of_row = self._of_row
        if self.order is not None:
            cursor.executemany(self.sql, [of_row(row) for row in rows])
        else:
            names = self.names
            cursor.executemany(self.sql, [dict(zip(names, of_row(row))) for row in rows])


class _StepStatements:
    """What `Database.commit_step` executes, compiled for one dialect."""

    prompt_columns = set(_table(PromptRow).c.keys()) - {"id"}
    answer_columns = set(_table(AnswerRow).c.keys()) - {"id"}
    session_columns = frozenset({"status", "task_index", "ended_reason"})

    def __init__(self, dialect: Dialect):
        self.dialect = dialect
        self.event = self._insert(
            EventRow, ("session_id", "seq", "kind", "at_ns", "payload", "engine")
        )
        self.prompt = self._insert(PromptRow, sorted(self.prompt_columns))
        self.answer = self._insert(AnswerRow, sorted(self.answer_columns))
        prompts = _table(PromptRow)
        self.close_prompt = _Compiled(
            update(prompts)
            .where(
                prompts.c.session_id == bindparam("w_session"),
                prompts.c.prompt_id == bindparam("w_prompt"),
            )
            .values(closed_at_ns=bindparam("closed"), outcome=bindparam("outcome")),
            dialect,
        )
        self._session_updates: dict[frozenset[str], _Compiled] = {}

    def _insert(self, model: type[SQLModel], columns: Iterable[str]) -> _Compiled:
        table = _table(model)
        return _Compiled(insert(table).values({c: bindparam(c) for c in columns}), self.dialect)

    def session_update(self, columns: frozenset[str]) -> _Compiled:
        """UPDATE session SET <columns> for one set of columns (a step sets a few, always the
        same few: status and task index, and the reason at the end)."""
        statement = self._session_updates.get(columns)
        if statement is None:
            unknown = columns - self.session_columns
            if unknown:  # a programming error, not input: these come from the session core
                raise ValueError(f"commit_step cannot set session column(s) {sorted(unknown)}")
            sessions = _table(SessionRow)
            statement = self._session_updates[columns] = _Compiled(
                update(sessions)
                .where(sessions.c.id == bindparam("w_id"))
                .values({c: bindparam(c) for c in sorted(columns)}),
                self.dialect,
            )
        return statement


def make_engine(url: str, *, create: bool = True) -> Engine:
    """An engine for `url`; `create` makes the tables that are missing (readers pass False)."""
    if url.startswith("sqlite"):
        engine = create_engine(url, connect_args={"check_same_thread": False})

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_connection, _record):  # noqa: ANN001
            cursor = dbapi_connection.cursor()
            # WAL keeps readers off the writer's back; NORMAL sync loses nothing on a process
            # crash (kill -9), only possibly the last commits on a power cut.
            cursor.execute("PRAGMA journal_mode=WAL")
            cursor.execute("PRAGMA synchronous=NORMAL")
            cursor.execute("PRAGMA foreign_keys=ON")
            # No checkpoint inside a commit: with NORMAL sync a checkpoint is the one fsync, 4-6
            # ms that a commit on the event loop would wait for every ~1000 pages. A writer
            # checkpoints from a thread instead (`Database._checkpoints`).
            cursor.execute("PRAGMA wal_autocheckpoint=0")
            cursor.close()
    else:
        engine = create_engine(url, pool_pre_ping=True)
    if create:
        SQLModel.metadata.create_all(engine)
    return engine


class Database:
    def __init__(self, url: str, *, create: bool = True):
        self.url = url
        self.engine = make_engine(url, create=create)
        self._steps: _StepStatements | None = None  # compiled on the first commit_step
        # SQLite: commit_step keeps its connection (a pool checkout and return cost 40-70 us
        # a step on a busy loop). A server's connection to PostgreSQL can break (a restart):
        # there every step checks one out, pinged, as any other query does.
        self._keep_step_connection = self.engine.dialect.name == "sqlite"
        self._step_raw: Any = None
        self._step_lock = threading.Lock()  # one step at a time on the kept connection
        self._checkpointer: threading.Thread | None = None
        self._closing = threading.Event()

    def close(self) -> None:
        self._closing.set()
        with self._step_lock:
            if self._step_raw is not None:
                self._step_raw.close()  # back to the pool, which dispose() closes
                self._step_raw = None
        if self._checkpointer is not None:
            self._checkpointer.join()
            self._checkpoint()  # the last steps reach the database file
        self.engine.dispose()

    def _checkpoint(self) -> None:
        with self.engine.connect() as conn:
            conn.exec_driver_sql("PRAGMA wal_checkpoint(PASSIVE)")

    def _checkpoints(self) -> None:
        """SQLite's WAL checkpoints, off the event loop (sqlite3 releases the GIL while it
        works). PASSIVE never waits for readers or writers: what it cannot copy now, it copies
        next time. Any connection's write would otherwise checkpoint on its own every ~1000
        pages; the server's writes come through commit_step, which starts this."""
        while not self._closing.wait(CHECKPOINT_EVERY_S):
            try:
                self._checkpoint()
            except Exception:  # noqa: BLE001 - a busy or failing disk: try again next time
                log.warning(
                    "WAL checkpoint failed; retrying in %.0f s", CHECKPOINT_EVERY_S, exc_info=True
                )

    def has_tables(self) -> bool:
        """Whether the database holds our tables (a reader that did not create them asks)."""
        from sqlalchemy import inspect

        names = set(inspect(self.engine).get_table_names())
        return {"session", "prompt", "answer", "event"} <= names

    @contextmanager
    def session(self) -> Iterator[Session]:
        with Session(self.engine, expire_on_commit=False) as session:
            yield session

    # -- secrets ----------------------------------------------------------------------------

    def get_secret(self, *, key: str) -> str | None:
        with self.session() as s:
            row = s.get(ServerSecret, key)
            return row.value if row else None

    def set_secret_once(self, *, key: str, value: str) -> str:
        """Store `value` under `key` unless one is there already; return the stored value."""
        with self.session() as s:
            row = s.get(ServerSecret, key)
            if row is not None:
                return row.value
            s.add(ServerSecret(key=key, value=value))
            try:
                s.commit()
            except IntegrityError:  # another process won the race, or the row itself was refused
                s.rollback()
                stored = s.get(ServerSecret, key)
                if stored is None:  # no race to lose: the database's own refusal stands
                    raise
                return stored.value
            return value

    # -- studies ----------------------------------------------------------------------------

    def add_study(self, *, study_id: str, name: str, toml: str, sha256: str) -> StudyRow:
        with self.session() as s:
            existing = s.get(StudyRow, study_id)
            if existing is not None:
                return existing
            row = StudyRow(id=study_id, name=name, toml=toml, sha256=sha256)
            s.add(row)
            s.commit()
            return row

    def get_study(self, *, study_id: str) -> StudyRow | None:
        with self.session() as s:
            return s.get(StudyRow, study_id)

    def list_studies(self) -> list[StudyRow]:
        with self.session() as s:
            return list(s.exec(select(StudyRow).order_by(col(StudyRow.created_at))))

    # -- sessions ---------------------------------------------------------------------------

    def create_session(
        self,
        *,
        session: SessionRow,
        participant: ParticipantRow,
        model: SessionModelRow | None = None,
    ) -> SessionRow:
        """The session, its participant and the model it predicts with, in one transaction."""
        with self.session() as s:
            s.add(participant)
            s.add(session)
            if model is not None:
                s.flush()  # the session's row first: the model's refers to it
                s.add(model)
            s.commit()
            return session

    def get_session(self, *, session_id: str) -> SessionRow | None:
        with self.session() as s:
            return s.get(SessionRow, session_id)

    def list_sessions(self) -> list[SessionRow]:
        with self.session() as s:
            return list(s.exec(select(SessionRow).order_by(col(SessionRow.created_at).desc())))

    def get_participant(self, *, participant_id: str) -> ParticipantRow | None:
        with self.session() as s:
            return s.get(ParticipantRow, participant_id)

    def list_participants(self) -> list[ParticipantRow]:
        with self.session() as s:
            return list(s.exec(select(ParticipantRow).order_by(col(ParticipantRow.created_at))))

    def sessions_of(self, *, participant_id: str) -> list[SessionRow]:
        with self.session() as s:
            return list(
                s.exec(
                    select(SessionRow)
                    .where(SessionRow.participant_id == participant_id)
                    .order_by(col(SessionRow.created_at))
                )
            )

    def update_session(self, *, session_id: str, **values) -> None:
        with self.session() as s:
            row = s.get(SessionRow, session_id)
            for key, value in values.items():
                setattr(row, key, value)
            s.add(row)
            s.commit()

    # -- the event log, prompts, answers -----------------------------------------------------

    def next_seq(self, *, session_id: str) -> int:
        with self.session() as s:
            last = s.exec(
                select(EventRow.seq)
                .where(EventRow.session_id == session_id)
                .order_by(col(EventRow.seq).desc())
                .limit(1)
            ).first()
            return 0 if last is None else last + 1

    def commit_step(
        self,
        *,
        session_id: str,
        seq: int,
        kind: str,
        at_ns: int,
        payload: dict,
        engine_event: bool,
        opened: Sequence[PromptBase] = (),
        closed: Sequence[tuple[str, int, str]] = (),
        answers: Sequence[AnswerBase] = (),
        session_values: dict | None = None,
    ) -> None:
        """One transaction: the event, the prompts it opened or closed, the answers it carried,
        and the session's new status. Nothing is acknowledged before this returns.

        This runs on the event loop at every pause, answer and resume, so it goes straight to
        the driver: statements compiled once for the dialect (`_StepStatements`), the driver's
        cursor, one commit (about 0.1 ms on SQLite where SQLAlchemy's execution took 0.6-0.7 ms;
        `bench/commit_step.py`). The values are plain ints, strings and bools, which every
        driver binds as SQLAlchemy would. On SQLite the connection is kept from one step to
        the next (`_keep_step_connection`). Any fault rolls back and discards the connection."""
        sql = self._steps
        if sql is None:
            sql = self._steps = _StepStatements(self.engine.dialect)
            if self.engine.dialect.name == "sqlite" and not self._closing.is_set():
                self._checkpointer = threading.Thread(
                    target=self._checkpoints, name="sqlite-checkpoint", daemon=True
                )
                self._checkpointer.start()
        with self._step_connection() as raw:
            cursor = raw.cursor()
            try:
                sql.event.execute(
                    cursor,
                    session_id=session_id,
                    seq=seq,
                    kind=kind,
                    at_ns=at_ns,
                    payload=json.dumps(payload, separators=(",", ":")),
                    engine=engine_event,
                )
                if opened:
                    sql.prompt.execute_rows(cursor, opened)
                for prompt_id, closed_at, outcome in closed:
                    sql.close_prompt.execute(
                        cursor,
                        w_session=session_id,
                        w_prompt=prompt_id,
                        closed=closed_at,
                        outcome=outcome,
                    )
                if answers:
                    sql.answer.execute_rows(cursor, answers)
                if session_values:
                    sql.session_update(frozenset(session_values)).execute(
                        cursor, w_id=session_id, **session_values
                    )
            finally:
                cursor.close()
            raw.commit()

    @contextmanager
    def _step_connection(self) -> Iterator[Any]:
        """The connection for one step: kept from step to step on SQLite, checked out of the
        pool (pinged) elsewhere. A step that raises rolls back and discards it."""
        with self._step_lock:
            raw = self._step_raw or self.engine.raw_connection()
            self._step_raw = None  # kept again only once this step is committed
            try:
                yield raw
            except BaseException:
                try:
                    raw.rollback()
                except Exception:  # noqa: BLE001 - the connection is discarded below either way
                    pass
                raw.invalidate()  # a connection that failed once is not given to the next step
                raw.close()
                raise
            if self._keep_step_connection and not self._closing.is_set():
                self._step_raw = raw
            else:
                raw.close()  # back to the pool

    def last_event_at(self) -> int:
        """The latest event time of any session (0 when there is none)."""
        from sqlalchemy import func

        with self.session() as s:
            return s.exec(select(func.max(EventRow.at_ns))).one() or 0

    def events(self, *, session_id: str, engine_only: bool = False) -> list[EventRow]:
        with self.session() as s:
            query = select(EventRow).where(EventRow.session_id == session_id)
            if engine_only:
                query = query.where(EventRow.engine == True)  # noqa: E712
            return list(s.exec(query.order_by(col(EventRow.seq))))

    def prompts(self, *, session_id: str) -> list[PromptRow]:
        with self.session() as s:
            return list(
                s.exec(
                    select(PromptRow)
                    .where(PromptRow.session_id == session_id)
                    .order_by(col(PromptRow.opened_at_ns))
                )
            )

    def add_prompt_predictions(self, *, rows: list[PredictionRow]) -> None:
        """Store a prompt's predictions; one already stored for a question is kept (the first
        window is the prompt's)."""
        with self.session() as s:
            for row in rows:
                s.add(row)
                try:
                    s.commit()
                except IntegrityError:
                    s.rollback()

    def prompt_predictions(self, *, session_id: str) -> list[PredictionRow]:
        with self.session() as s:
            return list(
                s.exec(
                    select(PredictionRow)
                    .where(PredictionRow.session_id == session_id)
                    .order_by(col(PredictionRow.id))
                )
            )

    # -- live prediction: a session's model --------------------------------------------------

    def session_model(self, *, session_id: str) -> SessionModelRow | None:
        with self.session() as s:
            return s.get(SessionModelRow, session_id)

    def answers(self, *, session_id: str, prompt_id: str | None = None) -> list[AnswerRow]:
        with self.session() as s:
            query = select(AnswerRow).where(AnswerRow.session_id == session_id)
            if prompt_id is not None:
                query = query.where(AnswerRow.prompt_id == prompt_id)
            return list(s.exec(query.order_by(col(AnswerRow.id))))
