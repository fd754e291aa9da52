"""The phone survey page (clients/mobile_survey/) in a real browser against a real server.

Debian's Chromium, driven by Playwright, on a phone-sized viewport; the server is the `live_server`
fixture (tests/conftest.py): uvicorn on a loopback port, its clock running faster. Screenshots of
the main screens go to test-artifacts/phone/.

Network drops: Playwright's `set_offline` is not a network drop for WebSockets. In this Chromium
(156, Playwright 1.66) it refuses new sockets, but an open one stays OPEN with no close event
while its traffic stops (older versions kept it working: microsoft/playwright#4910). So these
tests put a loopback TCP relay (`Relay`) between the browser and the server and drop the network
there, as a real Wi-Fi loss does: connections reset, or (`lose`) bytes silently vanish while the
socket looks open. The page is never told; it must notice by itself. `set_offline` is used too,
so that `navigator.onLine` and the online/offline events are the browser's own.
Page visibility is emulated (see SET_VISIBILITY): headless Chromium has no lock screen.
"""

from __future__ import annotations

import itertools
import json
import re
import socket
import struct
import threading
import time
from pathlib import Path
from urllib.parse import urlsplit, urlunsplit

import pytest
from playwright.sync_api import Browser, Page, expect  # noqa: E402

from protocol.study import default_study
from tests.browser import chromium  # noqa: E402
from tests.timeouts import TIMEOUT_SCALE

ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts" / "phone"
PHONE = {
    "viewport": {"width": 390, "height": 844},
    "device_scale_factor": 2,
    "is_mobile": True,
    "has_touch": True,
}
SMALL_PHONE = {**PHONE, "viewport": {"width": 320, "height": 568}}
MIN_TARGET_PX = 44

# Every wait is a multiple of one unit; slow machines scale it with the environment.
UNIT_MS = 1000 * TIMEOUT_SCALE
PROMPT_WAIT = 30 * UNIT_MS  # the first pause is 36 s of active time after the start (sped up)
WAIT = 10 * UNIT_MS

BEHAVIOUR_NAMES = tuple(default_study().behaviours)
QUESTIONS = default_study().questions


# ------------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def browser():
    with chromium(WAIT) as b:
        yield b


@pytest.fixture
def phone(browser: Browser):
    """A fresh phone: its own browser context (storage, cookies), phone-sized."""
    contexts = []

    def make(device=PHONE):
        context = browser.new_context(**device)
        context.set_default_timeout(WAIT)
        contexts.append(context)
        return context

    yield make
    for context in contexts:
        context.close()


class Wire:
    """What the page and the server said to each other, as seen by the browser."""

    def __init__(self, page: Page):
        self.sent: list[dict] = []
        self.received: list[dict] = []
        self.sockets = 0
        page.on("websocket", self._attach)

    def _attach(self, ws) -> None:
        self.sockets += 1
        ws.on("framesent", lambda payload: self.sent.append(_json(payload)))
        ws.on("framereceived", lambda payload: self.received.append(_json(payload)))

    def of_type(self, kind: str, direction: str = "received") -> list[dict]:
        return [m for m in getattr(self, direction) if m.get("type") == kind]


def _json(payload) -> dict:
    try:
        value = json.loads(payload)
    except (TypeError, ValueError):
        return {}
    return value if isinstance(value, dict) else {}


# Records every vibration and wake lock request (the device is the boundary: the call is noted,
# then passed on), and when each ping leaves.
# And records every screen the page shows, in order, however briefly (it only observes the DOM). The
# follow screen is noted with the session phase it shows ("follow:running" = "Follow the robot").
SCREEN_LOG = """
window.__vibrations = [];
const vibrate = navigator.vibrate ? navigator.vibrate.bind(navigator) : () => true;
navigator.vibrate = pattern => { window.__vibrations.push(pattern); return vibrate(pattern); };
window.__pingTimes = [];
const send = WebSocket.prototype.send;
WebSocket.prototype.send = function (data) {
  if (String(data).includes('"type":"ping"')) window.__pingTimes.push(performance.now());
  return send.call(this, data);
};
window.__wakeLocks = [];
if (navigator.wakeLock) {
  const request = navigator.wakeLock.request.bind(navigator.wakeLock);
  navigator.wakeLock.request = type => {
    const note = {type, at: performance.now(), outcome: "pending"};
    window.__wakeLocks.push(note);
    return request(type).then(
      lock => { note.outcome = "granted"; return lock; },
      error => { note.outcome = error.name; throw error; });
  };
}
window.__screens = [];
document.addEventListener("DOMContentLoaded", () => {
  const note = () => {
    let s = document.body.dataset.screen;
    if (s === "follow") s += ":" + document.getElementById("screen-follow").dataset.phase;
    if (s && window.__screens[window.__screens.length - 1] !== s) window.__screens.push(s);
  };
  new MutationObserver(note).observe(document.body, {
    attributes: true, subtree: true, attributeFilter: ["data-screen", "data-phase"]});
  note();
});
"""


def open_phone(context, url: str) -> tuple[Page, Wire]:
    page = context.new_page()
    page.add_init_script(SCREEN_LOG)
    wire = Wire(page)
    page.goto(url)
    return page, wire


def screens(page: Page) -> list[str]:
    return page.evaluate("window.__screens")


SCROLL_SETTLED = """() => new Promise(resolve => {
  let last = -1, still = 0;
  const step = () => {
    still = scrollY === last ? still + 1 : 0;
    last = scrollY;
    still > 5 ? resolve() : requestAnimationFrame(step);
  };
  step();
})"""


def shot(page: Page, name: str, *, full_page: bool = False) -> None:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.evaluate(SCROLL_SETTLED)  # a capture during smooth scrolling misplaces the sticky bar
    page.screenshot(path=str(ARTIFACTS / f"{name}.png"), full_page=full_page)


def new_session(live_server, code: str, *, start: bool = True) -> dict:
    session = live_server.api(
        "POST", "/api/sessions", {"study_id": "default", "mode": "real", "participant_code": code}
    )
    if start:
        live_server.api("POST", f"/api/sessions/{session['id']}/start")
    creds = live_server.api("GET", f"/api/sessions/{session['id']}/credentials")
    return {"id": session["id"], **creds}


def prompts(live_server, session_id: str) -> dict[str, dict]:
    rows = live_server.api("GET", f"/api/sessions/{session_id}/prompts")
    return {row["prompt_id"]: row for row in rows}


def stored_ratings(live_server, session_id: str, prompt_id: str) -> list[tuple[str, int]]:
    row = prompts(live_server, session_id)[prompt_id]
    return sorted((a["question_id"], a["rating"]) for a in row["answers"])


def wait_for_prompt(page: Page) -> str:
    form = page.locator("#screen-prompt")
    expect(form).to_be_visible(timeout=PROMPT_WAIT)
    return page.locator("#prompt-form").get_attribute("data-prompt-id")


def question(page: Page, question_id: str):
    return page.locator(f'fieldset[data-question-id="{question_id}"]')


def choice(page: Page, question_id: str, rating: int):
    """The tap target (the label) of one rating of one question."""
    return question(page, question_id).locator(f'label[data-rating="{rating}"]')


def radio(page: Page, question_id: str, rating: int):
    return question(page, question_id).locator(f'input[data-rating="{rating}"]')


def choose(page: Page, question_id: str, rating: int) -> None:
    choice(page, question_id, rating).tap()
    expect(radio(page, question_id, rating)).to_be_checked()


def kept_notice(page: Page):
    """The screen of an answer kept on the phone: "Saved on this phone, will send when back
    online"."""
    kept = page.locator("#screen-kept")
    expect(kept.locator("h1")).to_have_text("Saved on this phone")
    expect(kept.locator("p")).to_contain_text("Will send when back online")
    return kept


def stored_answers_in_browser(page: Page) -> dict[str, dict]:
    return page.evaluate("""() => Object.fromEntries(Object.keys(localStorage)
        .filter(k => k.startsWith("sean-together/answer/"))
        .map(k => [k, JSON.parse(localStorage.getItem(k))]))""")


def assert_no_behaviour_names(page: Page, wire: Wire | None = None) -> None:
    """Participants are not told which behaviours the robot switches between."""
    text = page.content() + page.evaluate("document.body.innerText")
    for name in BEHAVIOUR_NAMES:
        assert name not in text
    if wire is not None:
        for message in wire.received:
            for name in BEHAVIOUR_NAMES:
                assert name not in json.dumps(message), message


class Relay:
    """A loopback TCP relay in front of the server: the browser's network, which a test can drop.

    `cut()` is a network drop: every open connection is reset (no close frame), new connections
    are refused. `lose()` makes bytes vanish while the connections stay open, as when Wi-Fi dies
    without the phone noticing; `lose(requests=False)` loses only what the server sends (the
    browser's messages still arrive). `restore()` brings the network back."""

    def __init__(self, target_port: int):
        self.target = ("127.0.0.1", target_port)
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.refusing = False
        self.losing = {"requests": False, "replies": False}
        self._lock = threading.Lock()
        self._pairs: set[tuple[socket.socket, socket.socket]] = set()
        threading.Thread(target=self._accept, daemon=True).start()

    def url(self, url: str) -> str:
        parts = urlsplit(url)
        return urlunsplit(parts._replace(netloc=f"127.0.0.1:{self.port}"))

    def cut(self) -> None:
        self.refusing = True
        with self._lock:
            pairs = list(self._pairs)
        for pair in pairs:
            self._close(pair)

    def lose(self, *, requests: bool = True, replies: bool = True) -> None:
        self.losing = {"requests": requests, "replies": replies}

    def restore(self) -> None:
        self.refusing = False
        self.losing = {"requests": False, "replies": False}

    def close(self) -> None:
        self.listener.close()
        self.cut()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self.listener.accept()
            except OSError:
                return
            if self.refusing:
                _reset(client)
                continue
            try:
                upstream = socket.create_connection(self.target)
            except OSError:
                _reset(client)
                continue
            pair = (client, upstream)
            with self._lock:
                self._pairs.add(pair)
            threading.Thread(
                target=self._pump, args=(client, upstream, pair, "requests"), daemon=True
            ).start()
            threading.Thread(
                target=self._pump, args=(upstream, client, pair, "replies"), daemon=True
            ).start()

    def _pump(self, src, dst, pair, direction: str) -> None:
        try:
            while data := src.recv(65536):
                if self.losing[direction]:
                    continue
                dst.sendall(data)
        except OSError:
            pass
        finally:
            self._close(pair)

    def _close(self, pair) -> None:
        with self._lock:
            if pair not in self._pairs:
                return
            self._pairs.discard(pair)
        for sock in pair:
            _reset(sock)


def _reset(sock: socket.socket) -> None:
    """Close with a TCP reset, as a dead link looks once the OS notices, not a polite FIN."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        sock.shutdown(socket.SHUT_RDWR)  # wakes the relay thread blocked in recv
    except OSError:
        pass
    sock.close()


@pytest.fixture
def relay(live_server):
    r = Relay(urlsplit(live_server.base_url).port)
    yield r
    r.close()


# ---------------------------------------------------------------------------------- tests


def in_view(page: Page, locator) -> bool:
    box = locator.bounding_box()
    size = page.viewport_size
    return (
        box is not None
        and box["y"] >= 0
        and box["y"] + box["height"] <= size["height"]
        and box["x"] >= 0
        and box["x"] + box["width"] <= size["width"]
    )


def assert_touch_targets(page: Page) -> None:
    for target in page.locator("#questions label.choice, #submit").all():
        box = target.bounding_box()
        assert box["width"] >= MIN_TARGET_PX and box["height"] >= MIN_TARGET_PX, box


def focused(page: Page) -> dict:
    return page.evaluate("""() => { const e = document.activeElement;
      return {id: e.id, question: e.closest('fieldset')?.dataset.questionId ?? null,
              rating: e.dataset?.rating ?? null}; }""")


def test_answer_is_confirmed_after_the_server_acknowledges_it(server_factory, phone):
    # A slower clock than live_server's: "Follow the robot" stays up 3.6 s, long enough to look at.
    live_server = server_factory(time_scale=10.0)
    session = new_session(live_server, "P01", start=False)
    page, wire = open_phone(phone(), session["join_url"])

    # Before the start: waiting, connected, the participant's code (not the internal id) shown.
    expect(page.locator("#screen-follow")).to_be_visible()
    expect(page.locator("#follow-title")).to_have_text("Please wait")
    expect(page.locator("#conn")).to_have_attribute("data-conn", "ok")
    expect(page.locator("#conn-text")).to_have_text("Connected")
    welcome = wire.of_type("welcome")[0]
    assert welcome["participant_code"] == "P01"
    expect(page.locator("#participant")).to_have_text("P01")
    expect(page.locator("#participant")).to_have_accessible_name("Participant P01")
    assert welcome["participant_id"] not in page.evaluate("document.body.innerText")

    # The first tap: it unlocks the buzz and asks for the screen wake lock (none before it).
    ready = page.get_by_role("button", name="Tap when you are ready")
    expect(ready).to_be_visible()
    assert page.evaluate("window.__wakeLocks") == []
    shot(page, "00-waiting")
    ready.tap()
    expect(ready).to_be_hidden()
    expect(page.locator("#ready-done")).to_contain_text("Ready. This phone will buzz")
    page.wait_for_function(
        "window.__wakeLocks.length > 0 && window.__wakeLocks[0].outcome !== 'pending'"
    )
    assert page.evaluate("window.__wakeLocks[0].type") == "screen"
    assert page.evaluate("window.__vibrations") == [40]
    shot(page, "00b-ready")

    live_server.api("POST", f"/api/sessions/{session['id']}/start")
    expect(page.locator("#follow-title")).to_have_text("Follow the robot")
    shot(page, "01-follow")
    prompt_id = wait_for_prompt(page)
    seen = screens(page)
    assert seen.index("follow:idle") < seen.index("follow:running") < seen.index("prompt")
    assert len(page.evaluate("window.__vibrations")) == 2  # the phone buzzes for a new prompt

    # Three questions, each a 1-5 scale with its end anchors in view; all of it and Submit on
    # one 390x844 screen, every target at least 44 px.
    fieldsets = page.locator("#questions fieldset")
    expect(fieldsets).to_have_count(len(QUESTIONS))
    for q in QUESTIONS:
        box = question(page, q.id)
        expect(box.locator("legend")).to_contain_text(q.text)
        expect(box.locator(".end-low")).to_have_text(q.anchors[0])
        expect(box.locator(".end-high")).to_have_text(q.anchors[-1])
        assert in_view(page, box.locator(".end-low")) and in_view(page, box.locator(".end-high"))
        expect(box.get_by_role("radio")).to_have_count(5)
        # What a screen reader says: the question (the group), each choice's number and anchor.
        expect(page.get_by_role("group", name=re.compile(re.escape(q.text)))).to_have_count(1)
        for rating, anchor in enumerate(q.anchors, 1):
            expect(radio(page, q.id, rating)).to_have_accessible_name(f"{rating}, {anchor}")
            expect(radio(page, q.id, rating)).not_to_be_checked()
    shot(page, "02-prompt")
    assert in_view(page, page.locator("#submit"))
    assert page.evaluate("document.documentElement.scrollHeight") <= 844
    assert_touch_targets(page)

    submit = page.locator("#submit")
    expect(submit).to_be_disabled()
    choose(page, "competence", 4)
    assert focused(page)["question"] == "surprise"  # focus moves on to the next question
    expect(question(page, "competence").locator(".chosen")).to_have_text("Somewhat competent")
    expect(submit).to_be_disabled()
    choose(page, "surprise", 2)
    choose(page, "surprise", 1)  # a change of mind: only the last choice is checked
    expect(question(page, "surprise").locator("input:checked")).to_have_count(1)
    expect(submit).to_be_disabled()
    expect(page.locator("#recap")).to_be_hidden()

    # The keyboard: one tab stop per question, arrow keys inside it.
    radio(page, "competence", 4).focus()
    page.keyboard.press("Tab")
    assert focused(page) == {"id": "q-surprise-1", "question": "surprise", "rating": "1"}
    page.keyboard.press("Tab")
    assert focused(page)["question"] == "intention"  # not the surprise's other four choices
    page.keyboard.press("Shift+Tab")
    assert focused(page)["question"] == "surprise"
    page.keyboard.press("Tab")
    assert focused(page)["id"] == "q-intention-1"  # none checked yet: the first choice
    expect(radio(page, "intention", 1)).not_to_be_checked()
    for _ in range(3):
        page.keyboard.press("ArrowRight")  # selects as it moves, focus stays in the question
    assert focused(page) == {"id": "q-intention-4", "question": "intention", "rating": "4"}
    page.keyboard.press("ArrowRight")
    expect(radio(page, "intention", 5)).to_be_checked()
    assert focused(page)["question"] == "intention"
    expect(submit).to_be_enabled()

    # The recap above Submit: what will be sent, in the study's words.
    recap = page.locator("#recap li")
    expect(recap).to_have_text(["4Somewhat competent", "1Unsurprising", "5Clear"])
    assert in_view(page, page.locator("#recap")) and in_view(page, submit)
    shot(page, "03-answered")

    submit.tap()
    expect(page.get_by_text("Thank you — saved")).to_be_visible()
    shot(page, "04-saved")
    acks = [m for m in wire.of_type("answer_ack") if m["prompt_id"] == prompt_id]
    assert acks and acks[0]["duplicate"] is False
    sent = [m for m in wire.of_type("answer", "sent") if m["prompt_id"] == prompt_id]
    assert len(sent) == 1
    assert sent[0]["ratings"] == {"competence": 4, "surprise": 1, "intention": 5}
    assert isinstance(sent[0]["tapped_at"], int) and sent[0]["tapped_at"] > 1.6e18
    seen = screens(page)
    assert seen.index("prompt") < seen.index("sending") < seen.index("thanks")  # ack, then saved

    row = prompts(live_server, session["id"])[prompt_id]
    assert row["outcome"] == "answered"
    assert stored_ratings(live_server, session["id"], prompt_id) == [
        ("competence", 4),
        ("intention", 5),
        ("surprise", 1),
    ]
    assert stored_answers_in_browser(page) == {}  # acknowledged: nothing left to deliver

    # The robot goes on; the next pause brings fresh, unanswered questions.
    next_id = wait_for_prompt(page)
    assert next_id != prompt_id
    expect(page.locator("#questions input:checked")).to_have_count(0)
    assert len(page.evaluate("window.__vibrations")) == 3  # once per prompt, not per message
    assert_no_behaviour_names(page, wire)
    # Every message the page sent (hello, ping, clock, answer) was valid for the server.
    assert wire.of_type("clock", "sent") and wire.of_type("pong")
    assert wire.of_type("error") == []
    # A ping at least every 2 s all along (the server drops a client it has not heard from in
    # about 6 s); a timer may fire a little late, never a tick late.
    times = page.evaluate("window.__pingTimes")
    gaps = [b - a for a, b in itertools.pairwise(times)]
    assert len(times) >= 5 and max(gaps) <= 2000 + 100, gaps


def test_a_small_phone_answers_with_submit_always_at_hand(live_server, phone):
    session = new_session(live_server, "P12")
    page, _ = open_phone(phone(SMALL_PHONE), session["join_url"])
    expect(page.locator("#participant")).to_have_text("P12")
    wait_for_prompt(page)
    assert_touch_targets(page)
    submit = page.locator("#submit")
    assert in_view(page, submit)  # the Submit bar stays at the bottom of the screen
    shot(page, "09-prompt-320")
    for q in QUESTIONS:
        target = choice(page, q.id, 3)
        target.tap()  # Playwright scrolls it into view if needed, as a thumb would
        expect(radio(page, q.id, 3)).to_be_checked()
        page.evaluate(SCROLL_SETTLED)
        nxt = focused(page)
        if nxt["question"]:
            assert in_view(page, question(page, nxt["question"]).locator(".scale")), nxt
    assert focused(page)["id"] == "submit"
    assert in_view(page, submit) and in_view(page, page.locator("#recap"))
    shot(page, "10-answered-320")
    submit.tap()
    expect(page.get_by_text("Thank you — saved")).to_be_visible()


def test_answer_given_offline_is_kept_and_delivered_once_back_online(live_server, phone, relay):
    session = new_session(live_server, "P02")
    context = phone()
    page, wire = open_phone(context, relay.url(session["join_url"]))
    prompt_id = wait_for_prompt(page)
    choose(page, "competence", 2)

    # The Wi-Fi goes: the page notices without being told.
    context.set_offline(True)
    relay.cut()
    expect(page.locator("#conn")).to_have_attribute("data-conn", "down")
    expect(page.locator("#conn-text")).to_contain_text("reconnecting")
    expect(page.locator("#screen-prompt")).to_be_visible()  # the questions stay answerable

    choose(page, "surprise", 5)
    choose(page, "intention", 3)
    page.locator("#submit").tap()
    expect(kept_notice(page)).to_be_visible()
    expect(page.get_by_text("Thank you — saved")).to_be_hidden()
    shot(page, "05-kept-offline")

    kept = stored_answers_in_browser(page)
    key = f"sean-together/answer/{session['id']}/{prompt_id}"
    assert list(kept) == [key]
    assert kept[key]["ratings"] == {"competence": 2, "surprise": 5, "intention": 3}
    # The page keeps trying (and failing) to reconnect meanwhile; nothing reaches the server.
    page.wait_for_timeout(2 * UNIT_MS)
    assert prompts(live_server, session["id"])[prompt_id]["answers"] == []
    assert prompts(live_server, session["id"])[prompt_id]["outcome"] is None
    expect(kept_notice(page)).to_be_visible()

    relay.restore()
    context.set_offline(False)
    expect(page.get_by_text("Thank you — saved")).to_be_visible()
    expect(page.locator("#conn")).to_have_attribute("data-conn", "ok")
    assert stored_answers_in_browser(page) == {}
    assert stored_ratings(live_server, session["id"], prompt_id) == [
        ("competence", 2),
        ("intention", 3),
        ("surprise", 5),
    ]
    assert prompts(live_server, session["id"])[prompt_id]["outcome"] == "answered"
    assert [m["duplicate"] for m in wire.of_type("answer_ack") if m["prompt_id"] == prompt_id] == [
        False
    ]
    assert "kept" in screens(page)
    assert_no_behaviour_names(page, wire)


def test_answer_whose_ack_was_lost_is_sent_again_and_stored_once(live_server, phone, relay):
    session = new_session(live_server, "P05")
    page, wire = open_phone(phone(), relay.url(session["join_url"]))
    prompt_id = wait_for_prompt(page)
    choose(page, "competence", 5)
    choose(page, "surprise", 3)
    choose(page, "intention", 1)

    # The answer gets through, the acknowledgement does not; the socket still looks open.
    relay.lose(requests=False)
    page.locator("#submit").tap()
    expect(page.get_by_text("Sending…")).to_be_visible()
    deadline = time.monotonic() + WAIT / 1000
    while prompts(live_server, session["id"])[prompt_id]["outcome"] != "answered":
        assert time.monotonic() < deadline, "the answer never reached the server"
        time.sleep(0.1)
    assert len(stored_answers_in_browser(page)) == 1  # not acknowledged: still kept

    # The link stays dead (on a live TCP connection nothing is lost): the page's ping after the
    # submit gets no reply, so it gives the socket up by itself.
    expect(page.locator("#conn")).to_have_attribute("data-conn", "down")
    expect(kept_notice(page)).to_be_visible()
    relay.cut()  # the dead connection is gone for good, as the OS would find out eventually
    relay.restore()

    # Back online: it reconnects and sends the answer again; the server knows it already.
    expect(page.get_by_text("Thank you — saved")).to_be_visible()
    sent = [m for m in wire.of_type("answer", "sent") if m["prompt_id"] == prompt_id]
    assert len(sent) == 2 and sent[0] == sent[1]
    assert [m["duplicate"] for m in wire.of_type("answer_ack") if m["prompt_id"] == prompt_id] == [
        True
    ]
    assert stored_ratings(live_server, session["id"], prompt_id) == [
        ("competence", 5),
        ("intention", 1),
        ("surprise", 3),
    ]
    assert stored_answers_in_browser(page) == {}
    assert wire.sockets >= 2


def test_network_loss_without_any_sign_is_noticed_by_the_ping(live_server, phone, relay):
    session = new_session(live_server, "P09")
    page, wire = open_phone(phone(), relay.url(session["join_url"]))
    prompt_id = wait_for_prompt(page)
    expect(page.locator("#conn")).to_have_attribute("data-conn", "ok")

    # Nothing gets through any more, yet the socket looks open and the browser says it is online.
    # The page pings every 1.5 s and gives up 4 s after an unanswered one, on 0.5 s ticks: at
    # most 6 s (more on a loaded machine). TCP by itself would not notice for minutes.
    relay.lose()
    expect(page.locator("#conn")).to_have_attribute("data-conn", "down", timeout=10 * UNIT_MS)
    relay.cut()
    relay.restore()
    # Its attempts while nothing got through have grown its backoff to the cap (4 s, +25 %
    # jitter): the next one may be 5 s away, and a loaded machine adds to that.
    expect(page.locator("#conn")).to_have_attribute("data-conn", "ok", timeout=20 * UNIT_MS)
    assert wait_for_prompt(page) == prompt_id
    assert wire.sockets >= 2


def test_offline_answer_to_a_prompt_skipped_meanwhile_is_dropped(live_server, phone, relay):
    session = new_session(live_server, "P08")
    context = phone()
    page, wire = open_phone(context, relay.url(session["join_url"]))
    prompt_id = wait_for_prompt(page)
    relay.cut()
    expect(page.locator("#conn")).to_have_attribute("data-conn", "down")
    for q in QUESTIONS:
        choose(page, q.id, 4)
    page.locator("#submit").tap()
    expect(kept_notice(page)).to_be_visible()

    # Meanwhile the experimenter skips the prompt; the robot goes on to the next pause.
    live_server.api("POST", f"/api/sessions/{session['id']}/skip", {"prompt_id": prompt_id})
    relay.restore()

    # Delivered, refused (another prompt is open, or none is yet), dropped: the page moves on to
    # the current prompt.
    expect(page.locator("#conn")).to_have_attribute("data-conn", "ok")
    page.wait_for_function(
        "() => !Object.keys(localStorage).some(k => k.startsWith('sean-together/answer/'))"
    )
    [refused] = [m["code"] for m in wire.of_type("error")]
    assert refused in ("prompt_not_open", "not_allowed_now")
    expect(page.locator("#screen-prompt")).to_be_visible(timeout=PROMPT_WAIT)
    expect(page.locator("#prompt-form")).not_to_have_attribute("data-prompt-id", prompt_id)
    row = prompts(live_server, session["id"])[prompt_id]
    assert row["outcome"] == "skipped" and row["answers"] == []
    expect(page.get_by_text("Thank you — saved")).to_be_hidden()


def test_reopening_the_link_returns_the_same_participant_and_prompt(live_server, phone):
    session = new_session(live_server, "P03")
    context = phone()
    page, wire = open_phone(context, session["join_url"])
    prompt_id = wait_for_prompt(page)
    participant = wire.of_type("welcome")[0]["participant_id"]
    assert participant
    expect(page.locator("#participant")).to_have_text("P03")
    choose(page, "competence", 3)

    # A reload (the phone's browser discarded the tab, or the participant pulled to refresh).
    page.reload()
    assert wait_for_prompt(page) == prompt_id
    expect(page.locator("#participant")).to_have_text("P03")
    expect(radio(page, "competence", 3)).to_be_checked()  # chosen before the reload: still there

    # The link opened again elsewhere (scanned again, another browser): the server knows who.
    other, other_wire = open_phone(phone(), session["join_url"])
    assert wait_for_prompt(other) == prompt_id
    assert other_wire.of_type("welcome")[0]["participant_id"] == participant
    expect(other.locator("#participant")).to_have_text("P03")

    # The first page was replaced; it says so instead of fighting for the connection.
    expect(page.locator("#screen-replaced")).to_be_visible()
    shot(page, "06-replaced")
    sockets = wire.sockets
    page.wait_for_timeout(2 * UNIT_MS)
    assert wire.sockets == sockets

    choose(other, "competence", 1)
    choose(other, "surprise", 1)
    choose(other, "intention", 1)
    other.locator("#submit").tap()
    expect(other.get_by_text("Thank you — saved")).to_be_visible()
    assert stored_ratings(live_server, session["id"], prompt_id) == [
        ("competence", 1),
        ("intention", 1),
        ("surprise", 1),
    ]

    # The participant goes back to the first page and takes the connection back.
    page.locator("#use-here").tap()
    expect(page.locator("#conn")).to_have_attribute("data-conn", "ok")
    expect(other.locator("#screen-replaced")).to_be_visible()
    assert wire.of_type("welcome")[-1]["participant_id"] == participant


@pytest.mark.parametrize("token", ["not-a-token", "world", ""])
def test_an_invalid_link_says_so_and_stops(live_server, phone, token):
    if token == "world":  # a real token, but for the robot's side: refused with 4403
        token = new_session(live_server, "P04", start=False)["world_token"]
    page, wire = open_phone(phone(), f"{live_server.base_url}/m/#t={token}")
    expect(page.get_by_text("This link is not valid")).to_be_visible()
    expect(page.locator("#conn-text")).to_have_text("Not connected")
    sockets = wire.sockets
    assert sockets == (1 if token else 0)
    page.wait_for_timeout(2 * UNIT_MS)
    assert wire.sockets == sockets  # no reconnecting
    if token == "not-a-token":
        shot(page, "07-invalid")


def test_session_end_shows_the_end_screen(live_server, phone):
    session = new_session(live_server, "P06")
    page, wire = open_phone(phone(), session["join_url"])
    wait_for_prompt(page)
    live_server.api("POST", f"/api/sessions/{session['id']}/end")
    expect(page.get_by_text("The session has ended")).to_be_visible()
    expect(page.locator("#conn-text")).to_have_text("Session ended")
    shot(page, "08-ended")
    sockets = wire.sockets
    page.wait_for_timeout(2 * UNIT_MS)
    assert wire.sockets == sockets
    assert wire.of_type("session_ended")

    # Opening the link after the end shows the end screen, not an error.
    late, _ = open_phone(phone(), session["join_url"])
    expect(late.get_by_text("The session has ended")).to_be_visible()
    assert_no_behaviour_names(page, wire)


# Headless Chromium reports every page as visible and never fires visibilitychange
# (microsoft/playwright#2286, #3570), so the lock screen is emulated the way those threads do it:
# the page's document reports the state a phone's browser would, and gets the event it would fire.
SET_VISIBILITY = """state => {
  Object.defineProperty(document, "visibilityState", {configurable: true, get: () => state});
  Object.defineProperty(document, "hidden", {configurable: true, get: () => state === "hidden"});
  document.dispatchEvent(new Event("visibilitychange"));
}"""


def test_coming_back_to_the_page_reconnects_at_once(live_server, phone, relay):
    session = new_session(live_server, "P07")
    page, wire = open_phone(phone(), relay.url(session["join_url"]))
    prompt_id = wait_for_prompt(page)

    # The phone is locked and loses the network; the page's retries back off: 0.25, 0.5, 1, 2 s,
    # then 4 s (each +-25 %). Right after the fourth failed retry the next is >= 3 s away.
    page.evaluate(SET_VISIBILITY, "hidden")
    sockets = wire.sockets
    relay.cut()
    expect(page.locator("#conn")).to_have_attribute("data-conn", "down")
    deadline = time.monotonic() + WAIT / 1000
    while wire.sockets < sockets + 4:
        assert time.monotonic() < deadline, "the page stopped retrying"
        page.wait_for_timeout(20)
    page.wait_for_timeout(100)  # the relay refuses it at once
    relay.restore()

    # Unlocked: the page reconnects now, not at its next retry.
    page.evaluate(SET_VISIBILITY, "visible")
    expect(page.locator("#conn")).to_have_attribute("data-conn", "ok", timeout=1 * UNIT_MS)
    assert wire.sockets == sockets + 5
    assert wait_for_prompt(page) == prompt_id  # re-synced from the new welcome
    assert len(wire.of_type("welcome")) == 2
