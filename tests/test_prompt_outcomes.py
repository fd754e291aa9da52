"""Prompt outcomes decided by the server: timed out, and missed while the participant was away.

In-process (tests/inproc.py): the prompt's time limit runs out when the test moves the clock."""

from __future__ import annotations

import pytest

from tests.inproc import running_app
from tests.studies import study_toml


@pytest.fixture
def app(tmp_path):
    with running_app(tmp_path / "data") as app:
        yield app


def study_with_timeout(app, seconds: float) -> str:
    return app.api("POST", "/api/studies", text=study_toml(prompt={"timeout_s": seconds}))["id"]


def closed(app, sid) -> list[dict]:
    return [p for p in app.api("GET", f"/api/sessions/{sid}/prompts") if p["outcome"]]


def test_an_unanswered_prompt_times_out_while_the_phone_is_connected(app):
    sid, creds = app.session("real", study_id=study_with_timeout(app, 20.0))
    phone = app.connect("phone", creds["phone_token"])
    app.api("POST", f"/api/sessions/{sid}/start")
    app.tick(sid)
    prompt = phone.expect("prompt")["prompt"]
    opened = app.clock.now()
    assert app.tick(sid) == opened + 20 * 10**9  # the time limit, to the nanosecond
    outcome = phone.expect("prompt_closed", prompt_id=prompt["id"])["outcome"]
    assert outcome == "timed_out"
    (p,) = closed(app, sid)
    assert (p["outcome"], p["answers"], p["closed_at_ns"]) == ("timed_out", [], opened + 20 * 10**9)


def test_a_prompt_whose_time_runs_out_while_the_phone_is_away_is_missed(app):
    sid, _ = app.session("real", study_id=study_with_timeout(app, 20.0))
    app.api("POST", f"/api/sessions/{sid}/start")  # no phone ever connects
    while len(closed(app, sid)) < 2:
        app.tick(sid)
    prompts = closed(app, sid)
    assert [p["outcome"] for p in prompts] == ["missed", "missed"]
    # A missed prompt is never a rating, and the schedule went on.
    assert all(p["answers"] == [] for p in prompts)
    assert app.state(sid)["phase"] != "ended"


def test_a_phone_that_leaves_mid_prompt_makes_it_missed_and_one_that_returns_sees_it(app):
    sid, creds = app.session("real", study_id=study_with_timeout(app, 20.0))
    phone = app.connect("phone", creds["phone_token"])
    app.api("POST", f"/api/sessions/{sid}/start")
    app.tick(sid)
    prompt = phone.expect("prompt")["prompt"]
    phone.close()
    app.wait_for(lambda: not app.hub.runner(sid).state.answerer_connected, what="phone away")
    again = app.connect("phone", creds["phone_token"])
    assert again.welcome["state"]["prompt"]["id"] == prompt["id"]  # shown again
    again.close()
    app.wait_for(lambda: not app.hub.runner(sid).state.answerer_connected, what="phone away")
    app.tick(sid)
    assert [p["outcome"] for p in closed(app, sid)] == ["missed"]
