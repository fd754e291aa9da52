"""The REST API: studies, sessions and their controls, join links, QR codes, tokens.

In-process (tests/inproc.py), on a manual clock; the generated experimenter token, which is about
the server process and its log, against a real server.
"""

from __future__ import annotations

import io
import re

import pytest
from PIL import Image

from tests.inproc import running_app
from tests.studies import study_toml


@pytest.fixture
def app(tmp_path):
    with running_app(tmp_path / "data") as app:
        yield app


def test_health_and_openapi_are_public(app):
    assert app.api("GET", "/api/health", token=None)["status"] == "ok"
    schema = app.api("GET", "/openapi.json", token=None)
    for path in [
        "/api/studies",
        "/api/sessions",
        "/api/sessions/{session_id}/start",
        "/api/sessions/{session_id}/skip",
        "/api/sessions/{session_id}/join.png",
        "/api/sessions/{session_id}/join.svg",
        "/api/sessions/{session_id}/credentials",
    ]:
        assert path in schema["paths"], path
    assert "robot_token" in schema["components"]["schemas"]["Credentials"]["required"]


def test_the_default_study_is_there_and_a_study_can_be_uploaded(app):
    assert [s["id"] for s in app.api("GET", "/api/studies")] == ["default"]
    text = study_toml(name="pilot")
    uploaded = app.api("POST", "/api/studies", text=text, status=201)
    assert uploaded["name"] == "pilot" and uploaded["id"].startswith("st_")
    assert app.api("GET", f"/api/studies/{uploaded['id']}")["toml"] == text
    # The same file twice is one study.
    assert app.api("POST", "/api/studies", text=text)["id"] == uploaded["id"]


def test_an_invalid_study_upload_names_each_field(app):
    text = study_toml({"behaviours.nav_stack.duration_s": -4}, check=False)
    detail = app.api("POST", "/api/studies", text=text, status=422)["detail"]
    assert detail["error"] == "invalid_study"
    assert {
        "field": "behaviours.nav_stack.duration_s",
        "message": "Input should be greater than 0",
    } in detail["issues"]


def test_a_session_is_created_started_skipped_paused_resumed_and_ended(app):
    session = app.api(
        "POST", "/api/sessions", {"mode": "real", "participant_code": "P07", "seed": 42}, status=201
    )
    sid = session["id"]
    assert session["status"] == "created" and session["seed"] == 42
    assert session["participant"]["code"] == "P07" and session["time_scale"] == 1.0
    assert session["recording"].endswith(f"recordings/{sid}.mcap")
    started = app.api("POST", f"/api/sessions/{sid}/start")
    assert started["state"]["phase"] == "running" and started["started_at"]
    assert (
        app.api("POST", f"/api/sessions/{sid}/start", status=409)["detail"]
        == "not_allowed_while_running"
    )
    assert (
        app.api("POST", f"/api/sessions/{sid}/resume", status=409)["detail"]
        == "not_allowed_while_running"
    )
    app.tick(sid)  # the first prompt, 36 active seconds in
    assert app.state(sid)["phase"] == "prompting"
    assert (
        app.api("POST", f"/api/sessions/{sid}/skip", {"prompt_id": "p0009"}, status=409)["detail"]
        == "prompt_not_open"
    )
    assert (
        app.api("POST", f"/api/sessions/{sid}/pause", status=409)["detail"]
        == "not_allowed_while_prompting"
    )
    skipped = app.api("POST", f"/api/sessions/{sid}/skip")
    assert skipped["state"]["phase"] == "running"
    assert app.api("POST", f"/api/sessions/{sid}/pause")["state"]["phase"] == "paused"
    app.clock.advance(60 * 10**9)  # paused: active time stands still, nothing happens
    assert app.state(sid)["active"] == skipped["state"]["active"]
    assert app.api("POST", f"/api/sessions/{sid}/resume")["state"]["phase"] == "running"
    next_task = app.api("POST", f"/api/sessions/{sid}/next-task")["state"]
    assert next_task["task_index"] == 1  # advance = "auto": the next task starts at once
    note = app.api(
        "POST", f"/api/sessions/{sid}/notes", {"text": "participant sneezed"}, status=201
    )
    ended = app.api("POST", f"/api/sessions/{sid}/end")
    assert ended["status"] == "ended" and ended["ended_reason"] == "experimenter"
    assert (
        app.api("POST", f"/api/sessions/{sid}/pause", status=409)["detail"]
        == "not_allowed_while_ended"
    )
    prompts = app.api("GET", f"/api/sessions/{sid}/prompts")
    assert prompts[0]["outcome"] == "skipped" and prompts[0]["answers"] == []
    events = app.api("GET", f"/api/sessions/{sid}/events")
    assert [e["seq"] for e in events] == list(range(len(events)))
    assert [e["kind"] for e in events if e["engine"]] == [
        "start",
        "tick",
        "skip",
        "pause",
        "resume",
        "next_task",
        "end",
    ]
    assert any(
        e["kind"] == "note"
        and e["payload"]["text"] == "participant sneezed"
        and e["at_ns"] == note["at_ns"]
        for e in events
    )
    app.api("POST", "/api/sessions", {"mode": "vr"}, status=201)
    statuses = [s["status"] for s in app.api("GET", "/api/sessions")]
    assert statuses == ["created", "ended"]  # running sessions first


def test_join_link_and_qr_codes(app):
    sid, creds = app.session("real")
    assert re.fullmatch(r"http://testserver/m/#t=st1\.[\w-]+\.[\w-]+", creds["join_url"])
    png = app.api("GET", f"/api/sessions/{sid}/join.png", raw=True).content
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    image = Image.open(io.BytesIO(png))
    assert image.size[0] == image.size[1] >= 250
    svg = app.api("GET", f"/api/sessions/{sid}/join.svg", raw=True).text
    assert svg.lstrip().startswith("<?xml") and "<svg" in svg and "<path" in svg


def test_device_tokens_open_nothing_on_the_experimenter_api(app):
    sid, creds = app.session("real")
    for token in (creds["world_token"], creds["robot_token"], creds["phone_token"], "nope", None):
        detail = app.api("GET", f"/api/sessions/{sid}", token=token, status=401)["detail"]
        assert detail == "invalid_token"


def test_unknown_things_get_stable_errors(app):
    for method, path, body, status, detail in [
        ("GET", "/api/sessions/se_nope", None, 404, "session_not_found"),
        ("POST", "/api/sessions/se_nope/start", None, 404, "session_not_found"),
        ("GET", "/api/studies/st_nope", None, 404, "study_not_found"),
        ("POST", "/api/sessions", {"mode": "vr", "study_id": "st_nope"}, 404, "study_not_found"),
        ("GET", "/api/participants/pa_nope", None, 404, "participant_not_found"),
    ]:
        assert app.api(method, path, body, status=status)["detail"] == detail
    app.api("POST", "/api/sessions", {"mode": "underwater"}, status=422)


def test_participants_are_listed_with_their_sessions_and_nothing_personal(app):
    session = app.api(
        "POST", "/api/sessions", {"mode": "vr", "participant_code": "P09"}, status=201
    )
    participants = app.api("GET", "/api/participants")
    assert len(participants) == 1
    p = participants[0]
    assert set(p) == {"id", "code", "created_at", "sessions"}
    assert (p["code"], p["sessions"]) == ("P09", [session["id"]])
    assert app.api("GET", f"/api/participants/{p['id']}") == p


def test_without_a_configured_token_one_is_generated_printed_once_and_stored_hashed(
    server_factory, tmp_path
):
    server = server_factory(token=None, data_dir=tmp_path / "gen")
    printed = re.search(r"experimenter token \(shown once, keep it\): (\S+)", server.log())
    assert printed, server.log()
    token = printed.group(1)
    assert server.api("GET", "/api/sessions", auth=token) == []
    server.stop()
    db = (tmp_path / "gen" / "sean-together.db").read_bytes()
    assert token.encode() not in db  # only its hash is stored
    again = server_factory(token=None, data_dir=tmp_path / "gen")  # appends to the same log
    assert again.log().count("experimenter token") == 1, "printed again on the second start"
    assert again.api("GET", "/api/sessions", auth=token) == []


@pytest.mark.parametrize(
    "body, field",
    [
        ({"mode": "vr", "seed": "5"}, "seed"),  # a string is not a number
        ({"mode": "vr", "seed": True}, "seed"),  # nor is a boolean
        ({"mode": "vr", "seed": 5.0}, "seed"),  # an integer is written as one
        ({"mode": "vr", "seed": -1}, "seed"),
        ({"mode": "vr", "seed": 2**63}, "seed"),
        ({"mode": "VR"}, "mode"),
        ({"mode": "vr", "participant_code": 7}, "participant_code"),
        ({"mode": "vr", "participant": "P07"}, "participant"),  # a typo is not silently dropped
    ],
)
def test_a_session_body_is_checked_strictly_and_nothing_is_created(app, body, field):
    before = app.api("GET", "/api/sessions")
    detail = app.api("POST", "/api/sessions", body, status=422)["detail"]
    assert any(field in [str(p) for p in issue["loc"]] for issue in detail), detail
    assert app.api("GET", "/api/sessions") == before


def test_note_skip_and_export_bodies_are_strict(app):
    sid, _ = app.session("vr")
    app.api("POST", f"/api/sessions/{sid}/notes", {"text": 5}, status=422)
    app.api("POST", f"/api/sessions/{sid}/notes", {"text": "ok", "at": 1}, status=422)
    app.api("POST", f"/api/sessions/{sid}/skip", {"prompt_id": 1}, status=422)
    app.api("POST", "/api/exports", {"sessions": "all"}, status=422)
    assert app.api("GET", f"/api/sessions/{sid}/events") is not None
