"""The REST side of the console's day-of-study checks: existing participant codes, a second
session for the same person, and a recording's size."""

from __future__ import annotations

import pytest

from server.process import HTTPError


def test_a_second_session_for_the_same_participant_and_codes_that_already_exist(live_server):
    first = live_server.api("POST", "/api/sessions", {"mode": "real", "participant_code": "P07"})
    assert live_server.api("GET", "/api/participants?code=P07") == [
        {
            **first["participant"],
            "created_at": live_server.api("GET", f"/api/participants/{first['participant']['id']}")[
                "created_at"
            ],
            "sessions": [first["id"]],
        }
    ]
    assert live_server.api("GET", "/api/participants?code=P08") == []

    # The same person again: the new session joins the existing participant.
    second = live_server.api(
        "POST", "/api/sessions", {"mode": "vr", "participant_id": first["participant"]["id"]}
    )
    assert second["participant"] == first["participant"]
    [listed] = live_server.api("GET", "/api/participants?code=P07")
    assert listed["sessions"] == [first["id"], second["id"]]

    # A code typed again by mistake is a new participant unless the console says otherwise.
    other = live_server.api("POST", "/api/sessions", {"mode": "vr", "participant_code": "P07"})
    assert other["participant"]["id"] != first["participant"]["id"]
    assert len(live_server.api("GET", "/api/participants?code=P07")) == 2

    with pytest.raises(HTTPError) as refused:
        live_server.api("POST", "/api/sessions", {"mode": "vr", "participant_id": "pa_nobody"})
    assert (refused.value.status, refused.value.body["detail"]) == (404, "participant_not_found")
    with pytest.raises(HTTPError) as both:
        live_server.api(
            "POST",
            "/api/sessions",
            {"mode": "vr", "participant_code": "P09", "participant_id": first["participant"]["id"]},
        )
    assert both.value.status == 422


def test_a_session_reports_the_size_of_its_recording(live_server):
    session = live_server.api("POST", "/api/sessions", {"mode": "vr", "participant_code": "P10"})
    live_server.api("POST", f"/api/sessions/{session['id']}/end")
    ended = live_server.api("GET", f"/api/sessions/{session['id']}")
    on_disk = sum(
        p.stat().st_size
        for p in (live_server.data_dir / "recordings").glob(f"{session['id']}*.mcap")
    )
    assert ended["recording_bytes"] == on_disk > 0
