"""The REST API: studies, sessions and their controls, join links and QR codes, health.

Thin route functions; every experimenter endpoint depends on `ExperimenterDep`. HTTP errors use
short, stable `detail` strings (docs/server.md).
"""

from __future__ import annotations

import asyncio
import io
import json
from datetime import datetime
from pathlib import Path
from typing import Annotated, Any, Literal

import qrcode
import qrcode.image.svg
from fastapi import APIRouter, Body, Depends, Header, HTTPException, Query, Request, Response
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict, Field, model_validator

from protocol.engine import (
    AbortSession,
    EndSession,
    NextTask,
    PauseSession,
    ResumeSession,
    SkipPrompt,
    StartSession,
)
from protocol.errors import IllegalEvent, StudyError
from protocol.messages import ClientInfo, Role, SessionState, StreamHealth
from protocol.study import parse_study
from server.hub import Hub, ParticipantNotFound, StudyNotFound
from server.prediction import ModelError, load_for_session
from server.runner import CommitFailed, SessionRunner
from server.session_core import refusal
from storage.db import SessionModelRow, SessionRow
from storage.model import LiveModel

# ------------------------------------------------------------------------------------- deps
# Routes are `async def` on purpose: the session runners live on the event loop and are not
# thread-safe, and FastAPI would run plain `def` routes in a thread pool.


async def get_hub(request: Request) -> Hub:
    return request.app.state.hub


HubDep = Annotated[Hub, Depends(get_hub)]


async def require_experimenter(hub: HubDep, authorization: Annotated[str | None, Header()] = None):
    token = None
    if authorization and authorization.startswith("Bearer "):
        token = authorization[len("Bearer ") :]
    if not hub.auth.check(token):
        raise HTTPException(401, "invalid_token", headers={"WWW-Authenticate": "Bearer"})


ExperimenterDep = Annotated[None, Depends(require_experimenter)]

# ----------------------------------------------------------------------------------- models


class StudyPublic(BaseModel):
    id: str
    name: str
    sha256: str
    created_at: datetime


class StudyDetail(StudyPublic):
    toml: str


class _Body(BaseModel):
    """A request body: checked strictly, as every value from outside is (no "5" or true for a
    number, no unknown field); a refusal is a 422 that names the field."""

    model_config = ConfigDict(strict=True, extra="forbid")


class SessionCreate(_Body):
    study_id: str = "default"
    mode: Literal["vr", "real"]
    participant_code: str | None = Field(
        default=None, min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$"
    )
    participant_id: str | None = Field(
        default=None,
        min_length=1,
        max_length=64,
        description="An existing participant (a second session "
        "of the same person); instead of participant_code.",
    )
    seed: int | None = Field(default=None, ge=0, le=2**63 - 1)
    model: str | None = Field(
        default=None,
        min_length=1,
        max_length=4096,
        description="A model file on the server machine (sean-together "
        "train) to predict the answers live; default: serve --model.",
    )

    @model_validator(mode="after")
    def _one_participant(self) -> SessionCreate:
        if self.participant_code is not None and self.participant_id is not None:
            raise ValueError("give participant_code or participant_id, not both")
        return self


class ParticipantPublic(BaseModel):
    id: str
    code: str


class ParticipantDetail(ParticipantPublic):
    created_at: datetime
    sessions: list[str]


class SessionModelPublic(BaseModel):
    """The live model a session was created with (docs/prediction.md)."""

    path: str
    sha256: str
    status: Literal["predicting", "unavailable", "not_running"] = Field(
        description="predicting: its worker runs; unavailable: the session was rebuilt after a "
        "restart and the model could not be loaded again (see reason), and it ran on without; "
        "not_running: the session ended (or this server does not run it)."
    )
    reason: str | None = Field(default=None, description="Why the model is unavailable.")
    ready: bool = Field(
        default=False,
        description="predicting, and the server's prediction process has read the model and "
        "makes the session's windows (a process that is starting takes seconds; the windows "
        "due meanwhile are made when it is ready, prompts' all, periodic ones thinned)",
    )


class SessionPublic(BaseModel):
    id: str
    study_id: str
    mode: str
    seed: int
    time_scale: float
    status: str
    participant: ParticipantPublic
    created_at: datetime
    started_at: datetime | None
    ended_at: datetime | None
    ended_reason: str | None
    recording: str | None
    recording_bytes: int | None = Field(
        default=None, description="The size of the recording, all its parts, on the server's disk."
    )
    study_toml: str = Field(description="The study as this session runs it (a snapshot).")
    state: SessionState | None = Field(description="Live state, while the server runs it.")
    model: SessionModelPublic | None = Field(
        default=None, description="The live model, in a session created with one."
    )


class Credentials(BaseModel):
    world_token: str
    robot_token: str = Field(description="The robot adapter's device token (docs/robot.md).")
    phone_token: str
    join_url: str


class AnswerPublic(BaseModel):
    question_id: str
    rating: int
    tapped_at_ns: int
    received_at_ns: int
    active_ns: int
    role: str


class PredictionPublic(BaseModel):
    rating: int
    p_low: float
    probabilities: dict[str, float]
    window_end_ns: int
    window_active_ns: int


class PromptPublic(BaseModel):
    prompt_id: str
    task_index: int
    phase: str
    from_behaviour: str
    to_behaviour: str
    switch_at_ns: int = Field(
        description="Task active time (ns) of the switch this prompt "
        "brackets: t_ns minus switch_at_ns is the pause's distance to it."
    )
    t_ns: int
    active_ns: int
    due_ns: int
    opened_at_ns: int
    closed_at_ns: int | None
    outcome: str | None
    answers: list[AnswerPublic]
    prediction: dict[str, PredictionPublic] | None = Field(
        default=None,
        description="The live model's prediction at the prompt's opening, per "
        "question (sessions created with a model).",
    )


class EventPublic(BaseModel):
    seq: int
    kind: str
    at_ns: int
    engine: bool
    payload: dict[str, Any]


class NoteCreate(_Body):
    text: str = Field(min_length=1, max_length=2000)


class SkipRequest(_Body):
    prompt_id: str | None = None


# ----------------------------------------------------------------------------------- routes

router = APIRouter(prefix="/api")


@router.get("/health")
async def health(request: Request, hub: HubDep) -> dict[str, Any]:
    loop = request.app.state.loop_watch.stats()
    return {
        "status": "ok",
        "time_scale": hub.clock.time_scale,
        "server_time": hub.clock.now(),
        "sessions_live": sum(not r.ended for r in hub.runners.values()),
        # server/loopwatch.py: times the event loop was blocked for 100 ms or more
        "loop": {"stalls": loop.stalls, "longest_ms": loop.longest_ms},
    }


class StudyProblem(BaseModel):
    field: str
    message: str


class InvalidStudy(BaseModel):
    error: Literal["invalid_study"]
    issues: list[StudyProblem]


class StudyRejected(BaseModel):
    """422 from POST /studies: a study file with problems, or FastAPI's own body errors."""

    detail: InvalidStudy | list[dict[str, Any]]


class UnusableModel(BaseModel):
    error: Literal["model_unusable"]
    message: str


class SessionRejected(BaseModel):
    """422 from POST /sessions: a model that cannot predict this session, or FastAPI's own body
    errors."""

    detail: UnusableModel | list[dict[str, Any]]


@router.post(
    "/studies",
    status_code=201,
    response_model=StudyPublic,
    responses={422: {"model": StudyRejected, "description": "Not a valid study"}},
)
async def upload_study(
    hub: HubDep, _: ExperimenterDep, toml: Annotated[str, Body(media_type="text/plain")]
) -> Any:
    try:
        study_id, _study = hub.add_study(toml)
    except StudyError as exc:
        raise HTTPException(
            422,
            {
                "error": "invalid_study",
                "issues": [{"field": i.field, "message": i.message} for i in exc.issues],
            },
        ) from None
    return hub.db.get_study(study_id=study_id)


@router.get("/studies", response_model=list[StudyPublic])
async def list_studies(hub: HubDep, _: ExperimenterDep) -> Any:
    return hub.db.list_studies()


@router.get("/studies/{study_id}", response_model=StudyDetail)
async def show_study(study_id: str, hub: HubDep, _: ExperimenterDep) -> Any:
    row = hub.db.get_study(study_id=study_id)
    if row is None:
        raise HTTPException(404, "study_not_found")
    return row


def _public(hub: Hub, row: SessionRow) -> SessionPublic:
    participant = hub.db.get_participant(participant_id=row.participant_id)
    runner = hub.runner(row.id)
    return SessionPublic(
        **row.model_dump(exclude={"participant_id", "task_index"}),
        recording_bytes=_recording_bytes(hub, row),
        participant=ParticipantPublic(id=participant.id, code=participant.code),
        state=runner.state_message(Role.CONSOLE) if runner else None,
        model=_model_public(hub.db.session_model(session_id=row.id), runner),
    )


def _model_public(
    stored: SessionModelRow | None, runner: SessionRunner | None
) -> SessionModelPublic | None:
    if stored is None:
        return None
    public = SessionModelPublic(path=stored.path, sha256=stored.sha256, status="not_running")
    if runner is not None and runner.prediction_off is not None:
        public.status, public.reason = "unavailable", runner.prediction_off.unavailable
    elif runner is not None and runner.prediction is not None and not runner.ended:
        public.status, public.ready = "predicting", runner.prediction.ready
    return public


def _recording_bytes(hub: Hub, row: SessionRow) -> int | None:
    """`<id>.mcap` and its parts after restarts, `<id>.<n>.mcap`."""
    if row.recording is None:
        return None
    return sum(p.stat().st_size for p in hub.settings.layout.recording_parts(row.id) if p.is_file())


def _row(hub: Hub, session_id: str) -> SessionRow:
    row = hub.db.get_session(session_id=session_id)
    if row is None:
        raise HTTPException(404, "session_not_found")
    return row


def _runner(hub: Hub, session_id: str) -> SessionRunner:
    _row(hub, session_id)
    runner = hub.runner(session_id)
    if runner is None:
        raise HTTPException(409, "session_ended")
    return runner


@router.post(
    "/sessions",
    status_code=201,
    response_model=SessionPublic,
    responses={
        422: {
            "model": SessionRejected,
            "description": "Not a session to start: a body error, or a model that does not fit",
        }
    },
)
async def create_session(body: SessionCreate, hub: HubDep, _: ExperimenterDep) -> Any:
    model_path = body.model or (str(hub.settings.model) if hub.settings.model else None)
    model = None
    if model_path is not None:
        model = await _session_model(hub, body, Path(model_path))
    try:
        runner = hub.create_session(
            study_id=body.study_id,
            mode=body.mode,
            participant_code=body.participant_code,
            seed=body.seed,
            participant_id=body.participant_id,
            model=model,
            model_path=Path(model_path) if model_path is not None else None,
        )
    except StudyNotFound:
        raise HTTPException(404, "study_not_found") from None
    except ParticipantNotFound:
        raise HTTPException(404, "participant_not_found") from None
    return _public(hub, _row(hub, runner.id))


async def _session_model(hub: Hub, body: SessionCreate, path: Path) -> LiveModel:
    """The model a new session predicts with, checked against its study and mode (422)."""
    study_row = hub.db.get_study(study_id=body.study_id)
    if study_row is None:
        raise HTTPException(404, "study_not_found")
    study = parse_study(study_row.toml, source=body.study_id)
    questions = [{"id": q.id, "low_ratings": list(q.low_ratings)} for q in study.questions]
    try:  # off the loop: reading a forest takes a moment
        return await asyncio.to_thread(
            load_for_session, path, study_questions=questions, mode=body.mode
        )
    except ModelError as exc:
        raise HTTPException(422, {"error": "model_unusable", "message": str(exc)}) from None


@router.get("/sessions", response_model=list[SessionPublic])
async def list_sessions(hub: HubDep, _: ExperimenterDep) -> Any:
    rows = hub.db.list_sessions()
    rows.sort(key=lambda r: (r.status == "ended", -r.created_at.timestamp()))
    return [_public(hub, r) for r in rows]


@router.get("/sessions/{session_id}", response_model=SessionPublic)
async def show_session(session_id: str, hub: HubDep, _: ExperimenterDep) -> Any:
    return _public(hub, _row(hub, session_id))


def _control(hub: Hub, session_id: str, make_event) -> SessionPublic:
    runner = _runner(hub, session_id)
    try:
        runner.apply(make_event(hub.clock.now(), runner))
    except IllegalEvent as exc:
        raise HTTPException(409, refusal(exc).detail) from None
    except CommitFailed:  # logged by the runner; the session is as it was before the control
        raise HTTPException(503, "storage_unavailable") from None
    return _public(hub, _row(hub, session_id))


@router.post("/sessions/{session_id}/start", response_model=SessionPublic)
async def start_session(session_id: str, hub: HubDep, _: ExperimenterDep) -> Any:
    _control(hub, session_id, lambda at, r: StartSession(at=at))
    hub.db.update_session(session_id=session_id, started_at=datetime.now().astimezone())
    return _public(hub, _row(hub, session_id))


@router.post("/sessions/{session_id}/pause", response_model=SessionPublic)
async def pause_session(session_id: str, hub: HubDep, _: ExperimenterDep) -> Any:
    return _control(hub, session_id, lambda at, r: PauseSession(at=at))


@router.post("/sessions/{session_id}/resume", response_model=SessionPublic)
async def resume_session(session_id: str, hub: HubDep, _: ExperimenterDep) -> Any:
    return _control(hub, session_id, lambda at, r: ResumeSession(at=at))


@router.post("/sessions/{session_id}/skip", response_model=SessionPublic)
async def skip_prompt(
    session_id: str, hub: HubDep, _: ExperimenterDep, body: SkipRequest | None = None
) -> Any:
    def make(at, runner: SessionRunner):
        prompt = runner.state.prompt
        prompt_id = body.prompt_id if body and body.prompt_id else prompt.id if prompt else ""
        return SkipPrompt(at=at, prompt_id=prompt_id)

    return _control(hub, session_id, make)


@router.post("/sessions/{session_id}/next-task", response_model=SessionPublic)
async def next_task(session_id: str, hub: HubDep, _: ExperimenterDep) -> Any:
    return _control(hub, session_id, lambda at, r: NextTask(at=at))


@router.post("/sessions/{session_id}/end", response_model=SessionPublic)
async def end_session(session_id: str, hub: HubDep, _: ExperimenterDep) -> Any:
    return _control(hub, session_id, lambda at, r: EndSession(at=at))


@router.post("/sessions/{session_id}/abort", response_model=SessionPublic)
async def abort_session(session_id: str, hub: HubDep, _: ExperimenterDep) -> Any:
    return _control(hub, session_id, lambda at, r: AbortSession(at=at, reason="experimenter"))


@router.post("/sessions/{session_id}/notes", status_code=201)
async def add_note(session_id: str, body: NoteCreate, hub: HubDep, _: ExperimenterDep) -> dict:
    runner = _runner(hub, session_id)
    try:
        at = runner.note(kind="note", text=body.text)
    except CommitFailed:
        raise HTTPException(503, "storage_unavailable") from None
    return {"at_ns": at, "text": body.text}


class RecorderHealth(BaseModel):
    messages: int
    flushes: int
    disk_wait_ms_p99: float | None = Field(
        description="Receive-to-disk wait of the oldest "
        "message of each flush (real ms), p99 over flushes."
    )
    disk_wait_ms_max: float | None


class StreamsPublic(BaseModel):
    streams: list[StreamHealth]
    clients: list[ClientInfo]
    recorder: RecorderHealth


@router.get("/sessions/{session_id}/streams", response_model=StreamsPublic)
async def stream_health(session_id: str, hub: HubDep, _: ExperimenterDep) -> Any:
    runner = _runner(hub, session_id)
    return StreamsPublic(
        streams=runner.stream_health(), clients=runner.clients(), recorder=runner.recorder_health()
    )


class MapPublic(BaseModel):
    version: int
    occupancy: dict[str, Any] | None = Field(
        description="The latest occupancy frame's data "
        "(OccupancyData), or null before the world sent one."
    )


@router.get("/sessions/{session_id}/map", response_model=MapPublic)
async def session_map(session_id: str, hub: HubDep, _: ExperimenterDep) -> Any:
    runner = _runner(hub, session_id)
    return MapPublic(version=runner.map_version, occupancy=runner.occupancy)


@router.get("/sessions/{session_id}/prompts", response_model=list[PromptPublic])
async def list_prompts(session_id: str, hub: HubDep, _: ExperimenterDep) -> Any:
    _row(hub, session_id)
    answers: dict[str, list] = {}
    for a in hub.db.answers(session_id=session_id):
        answers.setdefault(a.prompt_id, []).append(AnswerPublic(**a.model_dump()))
    predicted: dict[str, dict] = {}
    for r in hub.db.prompt_predictions(session_id=session_id):
        predicted.setdefault(r.prompt_id, {})[r.question_id] = PredictionPublic(
            rating=r.rating,
            p_low=r.p_low,
            probabilities=json.loads(r.probabilities),
            window_end_ns=r.window_end_ns,
            window_active_ns=r.window_active_ns,
        )
    return [
        PromptPublic(
            **p.model_dump(),
            answers=answers.get(p.prompt_id, []),
            prediction=predicted.get(p.prompt_id),
        )
        for p in hub.db.prompts(session_id=session_id)
    ]


@router.get("/sessions/{session_id}/events", response_model=list[EventPublic])
async def list_events(session_id: str, hub: HubDep, _: ExperimenterDep) -> Any:
    _row(hub, session_id)
    return [
        EventPublic(
            seq=e.seq, kind=e.kind, at_ns=e.at_ns, engine=e.engine, payload=json.loads(e.payload)
        )
        for e in hub.db.events(session_id=session_id)
    ]


def _participant(hub: Hub, row) -> ParticipantDetail:
    return ParticipantDetail(
        **row.model_dump(), sessions=[s.id for s in hub.db.sessions_of(participant_id=row.id)]
    )


@router.get("/participants", response_model=list[ParticipantDetail])
async def list_participants(
    hub: HubDep, _: ExperimenterDep, code: Annotated[str | None, Query(max_length=64)] = None
) -> Any:
    """All participants, or those with this code (a code is free text: two may share one)."""
    return [
        _participant(hub, p) for p in hub.db.list_participants() if code is None or p.code == code
    ]


@router.get("/participants/{participant_id}", response_model=ParticipantDetail)
async def show_participant(participant_id: str, hub: HubDep, _: ExperimenterDep) -> Any:
    row = hub.db.get_participant(participant_id=participant_id)
    if row is None:
        raise HTTPException(404, "participant_not_found")
    return _participant(hub, row)


class ExportCreate(_Body):
    sessions: list[str] | None = Field(default=None, description="Session ids; all when absent.")


class ExportPublic(BaseModel):
    id: str
    status: Literal["running", "done", "failed"]
    done: int
    total: int
    samples: int
    warnings: list[str]
    error: str | None
    sessions: list[str] | None


@router.post("/exports", status_code=202, response_model=ExportPublic)
async def start_export(
    body: ExportCreate, request: Request, hub: HubDep, _: ExperimenterDep
) -> Any:
    for sid in body.sessions or []:
        _row(hub, sid)
    return request.app.state.exports.start(body.sessions).public()


def _job(request: Request, export_id: str):
    job = request.app.state.exports.jobs.get(export_id)
    if job is None:
        raise HTTPException(404, "export_not_found")
    return job


@router.get("/exports/{export_id}", response_model=ExportPublic)
async def show_export(export_id: str, request: Request, _: ExperimenterDep) -> Any:
    return _job(request, export_id).public()


@router.get(
    "/exports/{export_id}/download",
    response_class=FileResponse,
    responses={200: {"content": {"application/zip": {}}}},
)
async def download_export(export_id: str, request: Request, _: ExperimenterDep) -> Any:
    job = _job(request, export_id)
    if job.status != "done" or job.archive is None:
        raise HTTPException(409, "export_not_ready")
    return FileResponse(
        job.archive, media_type="application/zip", filename=f"sean-together-{job.id}.zip"
    )


def join_url(hub: Hub, request: Request, phone_token: str) -> str:
    base = (hub.settings.public_url or str(request.base_url)).rstrip("/")
    return f"{base}/m/#t={phone_token}"


@router.get("/sessions/{session_id}/credentials", response_model=Credentials)
async def credentials(session_id: str, request: Request, hub: HubDep, _: ExperimenterDep) -> Any:
    runner = _runner(hub, session_id)
    creds = hub.credentials(runner)
    return Credentials(**creds, join_url=join_url(hub, request, creds["phone_token"]))


@router.get(
    "/sessions/{session_id}/join.png",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}}},
)
async def join_png(
    session_id: str, request: Request, hub: HubDep, _: ExperimenterDep, box: int = 10
) -> Response:
    url = join_url(hub, request, hub.credentials(_runner(hub, session_id))["phone_token"])
    qr = qrcode.QRCode(
        error_correction=qrcode.constants.ERROR_CORRECT_M, box_size=max(2, min(box, 40)), border=4
    )
    qr.add_data(url)
    buffer = io.BytesIO()
    qr.make_image().save(buffer, format="PNG")
    return Response(buffer.getvalue(), media_type="image/png")


@router.get(
    "/sessions/{session_id}/join.svg",
    response_class=Response,
    responses={200: {"content": {"image/svg+xml": {}}}},
)
async def join_svg(session_id: str, request: Request, hub: HubDep, _: ExperimenterDep) -> Response:
    url = join_url(hub, request, hub.credentials(_runner(hub, session_id))["phone_token"])
    image = qrcode.make(
        url,
        image_factory=qrcode.image.svg.SvgPathImage,
        error_correction=qrcode.constants.ERROR_CORRECT_M,
    )
    buffer = io.BytesIO()
    image.save(buffer)
    return Response(buffer.getvalue(), media_type="image/svg+xml")
