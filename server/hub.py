"""The hub: every session runner of this server, created, rebuilt after a restart, and stopped."""

from __future__ import annotations

import hashlib
import logging
import secrets
from pathlib import Path

from protocol.engine import Engine
from protocol.study import Study, default_study_text, parse_study
from server.auth import Claims, ExperimenterAuth, Tokens
from server.clock import Clock
from server.errors import ServerError
from server.prediction import (
    ModelError,
    PredictionProcess,
    file_sha256,
    load_for_session,
    unavailable,
)
from server.runner import SessionRunner, events_from_log, recovery_pause
from server.settings import Settings
from storage.db import Database, ParticipantRow, SessionModelRow, SessionRow
from storage.model import LiveModel

log = logging.getLogger("sean_together.hub")

DEFAULT_STUDY_ID = "default"


class StudyNotFound(ServerError):
    """No study with this id (a 404 for the API)."""

    def __init__(self, study_id: str):
        self.study_id = study_id
        super().__init__(f"no study {study_id!r}")


class ParticipantNotFound(ServerError):
    """No participant with this id (a 404 for the API)."""

    def __init__(self, participant_id: str):
        self.participant_id = participant_id
        super().__init__(f"no participant {participant_id!r}")


def new_id(prefix: str) -> str:
    return f"{prefix}_{secrets.token_hex(6)}"


class Hub:
    def __init__(
        self,
        *,
        settings: Settings,
        db: Database,
        clock: Clock,
        auth: ExperimenterAuth,
        tokens: Tokens,
    ):
        self.settings = settings
        self.db = db
        self.clock = clock
        self.auth = auth
        self.tokens = tokens
        self.runners: dict[str, SessionRunner] = {}
        self.unrecoverable: dict[str, str] = {}  # session id -> why it could not be rebuilt
        self.predictions = PredictionProcess(clock)  # live prediction, started when needed

    # -- studies ------------------------------------------------------------------------------

    def ensure_default_study(self) -> None:
        text = default_study_text()
        study = parse_study(text, source="default")
        self.db.add_study(
            study_id=DEFAULT_STUDY_ID,
            name=study.name,
            toml=text,
            sha256=hashlib.sha256(text.encode()).hexdigest(),
        )

    def add_study(self, text: str) -> tuple[str, Study]:
        study = parse_study(text, source="upload")  # raises StudyError
        digest = hashlib.sha256(text.encode()).hexdigest()
        study_id = f"st_{digest[:12]}"  # the same file uploaded twice is one study
        self.db.add_study(study_id=study_id, name=study.name, toml=text, sha256=digest)
        return study_id, study

    # -- sessions -----------------------------------------------------------------------------

    def create_session(
        self,
        *,
        study_id: str,
        mode: str,
        participant_code: str | None,
        seed: int | None,
        participant_id: str | None = None,
        model: LiveModel | None = None,
        model_path: Path | None = None,
    ) -> SessionRunner:
        """A new session, for a new participant (`participant_code`) or for one that exists
        (`participant_id`: a second session of the same person); with `model` (read from
        `model_path`, checked to fit) it predicts live, and the model is stored with it so that
        a restart brings it back."""
        if model is not None and model_path is None:
            raise ModelError("a session's model comes with the path it was read from")
        study_row = self.db.get_study(study_id=study_id)
        if study_row is None:
            raise StudyNotFound(study_id)
        existing = None
        if participant_id is not None:
            existing = self.db.get_participant(participant_id=participant_id)
            if existing is None:
                raise ParticipantNotFound(participant_id)
        participant = existing or ParticipantRow(
            id=new_id("pa"), code=participant_code or f"P-{secrets.token_hex(2).upper()}"
        )
        row = SessionRow(
            id=new_id("se"),
            study_id=study_id,
            study_toml=study_row.toml,
            seed=secrets.randbelow(2**31) if seed is None else seed,
            mode=mode,
            time_scale=self.settings.time_scale,
            participant_id=participant.id,
        )
        stored = None
        if model is not None:  # with its path (checked above)
            model_path = Path(model_path).resolve()
            stored = SessionModelRow(
                session_id=row.id, path=str(model_path), sha256=file_sha256(model)
            )
        self.db.create_session(session=row, participant=participant, model=stored)
        runner = self._runner_for(row, events=[])
        if model is not None:
            runner.start_prediction(model, model_path, process=self.predictions)
        return runner

    def _runner_for(self, row: SessionRow, *, events) -> SessionRunner:
        study = parse_study(row.study_toml, source=f"session {row.id}")
        state = Engine.replay(study, row.seed, events).state
        runner = SessionRunner(
            row=row,
            study=study,
            state=state,
            db=self.db,
            clock=self.clock,
            layout=self.settings.layout,
            console_hz=self.settings.console_hz,
        )
        self.runners[row.id] = runner
        runner.start_tasks()
        return runner

    def recover(self) -> list[str]:
        """Rebuild every unfinished session from its event log (after a crash or restart).

        A session that cannot be rebuilt (its study no longer parses, its log does not replay)
        is left exactly as stored, named in the log and in `unrecoverable`, and the server starts
        with every other session: one bad row must not keep a lab from its other sessions."""
        recovered = []
        for row in self.db.list_sessions():
            if row.status == "ended" or row.id in self.runners:
                continue
            try:
                events = events_from_log(self.db, row.id)
                runner = self._runner_for(row, events=events)
            except Exception as exc:  # noqa: BLE001 - any reason; the data stays as it is
                self.unrecoverable[row.id] = f"{type(exc).__name__}: {exc}"
                log.error(
                    "session %s cannot be rebuilt and is left as stored: %s",
                    row.id,
                    self.unrecoverable[row.id],
                )
                continue
            stored = self.db.session_model(session_id=row.id)
            off = None
            if stored is not None:  # before the recovery pause: the predictor takes it in
                off = self._restore_model(runner, stored, events)
            if events:
                recovery_pause(runner)
                recovered.append(row.id)
            if stored is not None and off is not None:
                runner.note(
                    kind="prediction_unavailable",
                    text=f"live prediction is off in the rebuilt session: {off}",
                    data={"path": stored.path, "sha256": stored.sha256, "reason": off},
                )
        if recovered:
            log.warning(
                "rebuilt %d unfinished session(s) from their event logs: %s",
                len(recovered),
                ", ".join(recovered),
            )
        return recovered

    def _restore_model(
        self, runner: SessionRunner, stored: SessionModelRow, events: list
    ) -> str | None:
        """Load a rebuilt session's model again and start its prediction where the recording
        left off; None, or why it cannot (the file is gone, changed or no longer fits), in
        which case the session runs on without prediction, and says so (`prediction_off`)."""
        questions = [
            {"id": q.id, "low_ratings": list(q.low_ratings)} for q in runner.study.questions
        ]
        try:
            model = load_for_session(
                stored.path, study_questions=questions, mode=runner.mode, sha256=stored.sha256
            )
        except ModelError as exc:
            reason = str(exc)
            runner.prediction_off = unavailable(stored.path, reason)
            log.error("session %s: live prediction is off after the restart: %s", runner.id, reason)
            return reason
        parts = [
            p for p in self.settings.layout.recording_parts(runner.id) if p != runner.recorder.path
        ]
        predicted = {r.prompt_id for r in self.db.prompt_predictions(session_id=runner.id)}
        # The engine is deterministic: the event log gives every effect before the restart,
        # those a part cut short by the crash lost too (the export takes them from it then).
        engine = Engine(runner.study, runner.row.seed)
        effects = [e.model_dump(mode="json") for event in events for e in engine.handle(event)]
        prediction = runner.start_prediction(
            model,
            Path(stored.path),
            history=parts,
            predicted=predicted,
            history_effects=effects,
            process=self.predictions,
        )
        prediction.restore(effects)
        log.warning(
            "session %s: live prediction restarted with %s (sha256 %s)",
            runner.id,
            stored.path,
            stored.sha256[:12],
        )
        return None

    def runner(self, session_id: str) -> SessionRunner | None:
        return self.runners.get(session_id)

    def credentials(self, runner: SessionRunner) -> dict[str, str]:
        world = self.tokens.issue(Claims(role="world", session_id=runner.id))
        robot = self.tokens.issue(Claims(role="robot", session_id=runner.id))
        phone = self.tokens.issue(
            Claims(role="phone", session_id=runner.id, participant_id=runner.row.participant_id)
        )
        return {"world_token": world, "robot_token": robot, "phone_token": phone}

    async def shutdown(self) -> None:
        for runner in self.runners.values():
            await runner.shutdown()
        await self.predictions.stop()
