"""The REST API against a real server: studies, sessions and their controls, join links, QR."""

from __future__ import annotations

import re

import pytest

from protocol.study import default_study_text
from tests.conftest import HTTPError


def test_health_and_openapi_are_public(live_server):
    assert live_server.api("GET", "/api/health", auth=False)["status"] == "ok"
    schema = live_server.api("GET", "/openapi.json", auth=False)
    for path in ["/api/studies", "/api/sessions", "/api/sessions/{session_id}/start",
                 "/api/sessions/{session_id}/skip", "/api/sessions/{session_id}/join.png",
                 "/api/sessions/{session_id}/join.svg", "/api/sessions/{session_id}/credentials"]:
        assert path in schema["paths"], path


def test_the_default_study_is_there_and_a_study_can_be_uploaded(live_server):
    studies = live_server.api("GET", "/api/studies")
    assert [s["id"] for s in studies] == ["default"]
    text = default_study_text().replace('name = "sean-together-default"', 'name = "pilot"')
    uploaded = live_server.api("POST", "/api/studies", text_body=text)
    assert uploaded["name"] == "pilot" and uploaded["id"].startswith("st_")
    assert live_server.api("GET", f"/api/studies/{uploaded['id']}")["toml"] == text
    # The same file twice is one study.
    assert live_server.api("POST", "/api/studies", text_body=text)["id"] == uploaded["id"]


def test_an_invalid_study_upload_names_each_field(live_server):
    bad = default_study_text().replace("duration_s = 40.0", "duration_s = -4")
    with pytest.raises(HTTPError) as info:
        live_server.api("POST", "/api/studies", text_body=bad)
    assert info.value.status == 422
    detail = info.value.body["detail"]
    assert detail["error"] == "invalid_study"
    assert {"field": "behaviours.nav_stack.duration_s",
            "message": "Input should be greater than 0"} in detail["issues"]


def test_a_session_is_created_started_paused_resumed_and_ended(live_server):
    session = live_server.api("POST", "/api/sessions",
                              {"mode": "real", "participant_code": "P07", "seed": 42})
    sid = session["id"]
    assert session["status"] == "created" and session["seed"] == 42
    assert session["participant"]["code"] == "P07" and session["time_scale"] == 40.0
    assert session["recording"].endswith(f"recordings/{sid}.mcap")
    started = live_server.api("POST", f"/api/sessions/{sid}/start")
    assert started["state"]["phase"] in ("running", "prompting") and started["started_at"]
    with pytest.raises(HTTPError) as info:
        live_server.api("POST", f"/api/sessions/{sid}/start")
    assert info.value.status == 409 and info.value.body["detail"].startswith("not_allowed_while_")
    # Wait for the first prompt (36 active s = 0.9 s at 40x), skip it, then pause and resume.
    import time

    deadline = time.monotonic() + 10
    while live_server.api("GET", f"/api/sessions/{sid}")["state"]["phase"] != "prompting":
        assert time.monotonic() < deadline
        time.sleep(0.05)
    skipped = live_server.api("POST", f"/api/sessions/{sid}/skip")
    assert skipped["state"]["phase"] == "running"
    paused = live_server.api("POST", f"/api/sessions/{sid}/pause")
    assert paused["state"]["phase"] in ("paused", "prompting")
    if paused["state"]["phase"] == "paused":
        assert live_server.api("POST", f"/api/sessions/{sid}/resume")["state"]["phase"] != "paused"
    note = live_server.api("POST", f"/api/sessions/{sid}/notes", {"text": "participant sneezed"})
    ended = live_server.api("POST", f"/api/sessions/{sid}/end")
    assert ended["status"] == "ended" and ended["ended_reason"] == "experimenter"
    prompts = live_server.api("GET", f"/api/sessions/{sid}/prompts")
    assert prompts[0]["outcome"] == "skipped" and prompts[0]["answers"] == []
    events = live_server.api("GET", f"/api/sessions/{sid}/events")
    assert [e["seq"] for e in events] == list(range(len(events)))
    assert any(e["kind"] == "note" and e["payload"]["text"] == "participant sneezed"
               and e["at_ns"] == note["at_ns"] for e in events)
    assert sessions_listed_running_first(live_server)


def sessions_listed_running_first(server) -> bool:
    server.api("POST", "/api/sessions", {"mode": "vr"})
    statuses = [s["status"] for s in server.api("GET", "/api/sessions")]
    return statuses.index("ended") > statuses.index("created")


def test_join_link_and_qr_codes(live_server):
    sid = live_server.api("POST", "/api/sessions", {"mode": "real"})["id"]
    creds = live_server.api("GET", f"/api/sessions/{sid}/credentials")
    assert re.fullmatch(rf"{live_server.base_url}/m/#t=st1\.[\w-]+\.[\w-]+", creds["join_url"])
    png = live_server.api("GET", f"/api/sessions/{sid}/join.png", raw=True)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    from PIL import Image
    import io

    image = Image.open(io.BytesIO(png))
    assert image.size[0] == image.size[1] >= 250
    svg = live_server.api("GET", f"/api/sessions/{sid}/join.svg", raw=True).decode()
    assert svg.lstrip().startswith("<?xml") and "<svg" in svg and "<path" in svg


def test_unknown_things_get_stable_errors(live_server):
    for method, path, body, status, detail in [
        ("GET", "/api/sessions/se_nope", None, 404, "session_not_found"),
        ("POST", "/api/sessions/se_nope/start", None, 404, "session_not_found"),
        ("GET", "/api/studies/st_nope", None, 404, "study_not_found"),
        ("POST", "/api/sessions", {"mode": "vr", "study_id": "st_nope"}, 404, "study_not_found"),
    ]:
        with pytest.raises(HTTPError) as info:
            live_server.api(method, path, body)
        assert (info.value.status, info.value.body["detail"]) == (status, detail)
    with pytest.raises(HTTPError) as info:
        live_server.api("POST", "/api/sessions", {"mode": "underwater"})
    assert info.value.status == 422


def test_without_a_configured_token_one_is_generated_printed_once_and_stored_hashed(server_factory, tmp_path):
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


def test_participants_are_listed_with_their_sessions_and_nothing_personal(live_server):
    session = live_server.api("POST", "/api/sessions", {"mode": "vr", "participant_code": "P09"})
    participants = live_server.api("GET", "/api/participants")
    assert len(participants) == 1
    p = participants[0]
    assert set(p) == {"id", "code", "created_at", "sessions"}
    assert (p["code"], p["sessions"]) == ("P09", [session["id"]])
    assert live_server.api("GET", f"/api/participants/{p['id']}") == p
