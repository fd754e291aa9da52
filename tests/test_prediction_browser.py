"""The console's live prediction strip (server/console/prediction.js) in Debian's Chromium, against
a real server started with a default model (`serve --model`, here SEAN_TOGETHER_MODEL) and the
simulator as SEAN and its participant. Screenshot: test-artifacts/console/prediction.png."""

from __future__ import annotations

import asyncio
import threading
from pathlib import Path

from playwright.sync_api import Page, expect

from clients.simulator.client import run_simulation
from server.process import HTTPError
from storage.synthetic import synthetic_live_model
from tests.browser import chromium
from tests.sessions import one_task_study
from tests.timeouts import TIMEOUT_SCALE, timeout

ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts" / "console"
WAIT = 40_000 * TIMEOUT_SCALE  # ms


def open_console(browser, server, sid: str) -> tuple[Page, list[str]]:
    """The console logged in on session `sid`, and the page errors it will have raised."""
    page = browser.new_context(viewport={"width": 1280, "height": 900}).new_page()
    page_errors: list[str] = []
    page.on("pageerror", lambda exc: page_errors.append(str(exc)))
    page.goto(f"{server.base_url}/console/#session/{sid}")
    page.get_by_label("Experimenter token").fill(server.token)
    page.get_by_role("button", name="Log in").click()
    expect(page.locator("#s-id")).to_have_text(sid)
    return page, page_errors


def test_the_console_draws_each_questions_predictions_pauses_and_answers(server_factory, tmp_path):
    model = synthetic_live_model(tmp_path / "model")
    server = server_factory(time_scale=10.0, extra_env={"SEAN_TOGETHER_MODEL": str(model)})
    study = server.api("POST", "/api/studies", text_body=one_task_study())
    session = server.api(
        "POST",
        "/api/sessions",
        {"mode": "vr", "study_id": study["id"], "participant_code": "P01", "seed": 4},
    )
    sid = session["id"]
    creds = server.api("GET", f"/api/sessions/{sid}/credentials")
    errors: list[BaseException] = []

    def simulate() -> None:
        try:
            asyncio.run(
                run_simulation(
                    server.ws_url,
                    world_token=creds["world_token"],
                    phone_token=creds["phone_token"],
                    mode="vr",
                    seed=4,
                )
            )
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    thread = threading.Thread(target=simulate, daemon=True)
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    with chromium(WAIT) as browser:
        page, page_errors = open_console(browser, server, sid)
        thread.start()
        world = page.locator("#client-list tr[data-role=world]")
        expect(world.locator(".badge")).to_have_text("connected")
        page.get_by_role("button", name="Start").click()

        card = page.locator("#prediction")
        expect(card).to_be_visible()
        strips = card.locator("svg.prediction-strip")
        expect(strips).to_have_count(3)
        # Two answered prompts: their answers and the predictions at their openings are drawn.
        competence = card.locator("svg[data-question=competence]")
        for mark in ("circle.answer", "circle.predicted", "line.pause"):
            expect(competence.locator(mark).nth(1)).to_be_attached()
        for question in ("competence", "surprise", "intention"):
            strip = card.locator(f"svg[data-question={question}]")
            expect(strip.locator("polyline.rating")).to_be_attached()
            expect(strip.locator("polyline.p-low")).to_be_attached()
            assert int(strip.get_attribute("data-points")) >= 3
        expect(card.locator(".prediction-head").first).to_contain_text("competence: predicted")
        card.scroll_into_view_if_needed()
        page.screenshot(path=str(ARTIFACTS / "prediction.png"), full_page=True)
        card.screenshot(path=str(ARTIFACTS / "prediction-card.png"))
        assert not page_errors, page_errors
    try:  # its one task may have run to its end while the browser looked (a loaded machine)
        server.api("POST", f"/api/sessions/{sid}/end")
    except HTTPError as exc:
        assert (exc.status, exc.body) == (409, {"detail": "not_allowed_while_ended"}), exc
    thread.join(timeout(30))
    assert not errors, errors


def test_the_console_says_why_a_rebuilt_session_predicts_no_more(server_factory, tmp_path):
    """A session created with a model whose file was replaced while the server was down: after
    the restart its card says that live prediction is off, and why."""
    model = synthetic_live_model(tmp_path / "model")
    server = server_factory(time_scale=10.0, data_dir=tmp_path / "data")
    sid = server.api("POST", "/api/sessions", {"mode": "vr", "model": str(model)})["id"]
    server.api("POST", f"/api/sessions/{sid}/start")
    server.stop()
    model.write_bytes(synthetic_live_model(tmp_path / "other", trees=11).read_bytes())
    server.start()
    assert server.api("GET", f"/api/sessions/{sid}")["model"]["status"] == "unavailable"
    with chromium(WAIT) as browser:
        page, page_errors = open_console(browser, server, sid)
        card = page.locator("#prediction")
        expect(card).to_be_visible()
        expect(card.locator(".prediction-off")).to_contain_text(
            "Live prediction is off for model.skops:"
        )
        expect(card.locator(".prediction-off")).to_contain_text(
            "the file changed since the session was created"
        )
        expect(card.locator("svg.prediction-strip")).to_have_count(0)
        assert not page_errors, page_errors
