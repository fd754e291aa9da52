"""The experimenter console (server/console/) in a real browser against a real server.

Debian's Chromium, driven by Playwright; the server is a real `sean-together serve` on a loopback
port with its clock sped up (tests/conftest.py); the world is the real simulator over websockets,
in a background thread with its own event loop. Screenshots of the main screens go to
test-artifacts/console/ (desktop 1280x800 and a tablet, 820x1180).
"""

from __future__ import annotations

import asyncio
import json
import re
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from playwright.sync_api import Browser, Page, expect  # noqa: E402
from websockets.sync.client import connect

from clients.simulator.client import run_simulation
from tests.browser import chromium  # noqa: E402
from tests.studies import DELETE, study_toml  # noqa: E402
from tests.test_phone_browser import Relay  # noqa: E402
from tests.timeouts import TIMEOUT_SCALE

ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts" / "console"
DESKTOP = {"viewport": {"width": 1280, "height": 800}}
WIDE = {"viewport": {"width": 1440, "height": 900}}
PHONE = {
    "viewport": {"width": 390, "height": 844},
    "device_scale_factor": 2,
    "is_mobile": True,
    "has_touch": True,
}
TABLET = {"viewport": {"width": 820, "height": 1180}, "device_scale_factor": 2, "has_touch": True}

# Every wait is a multiple of one unit; slow machines scale it with the environment.
SCALE = TIMEOUT_SCALE
WAIT = 15_000 * SCALE  # ms
LONG_WAIT = 40_000 * SCALE


# ------------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def browser():
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    with chromium(WAIT) as b:
        yield b


@pytest.fixture
def open_page(browser: Browser):
    """A fresh console tab in its own context; page errors fail the test at the end."""
    contexts, errors = [], []

    def make(device=DESKTOP) -> Page:
        context = browser.new_context(**device)
        context.set_default_timeout(WAIT)
        contexts.append(context)
        page = context.new_page()
        page.on("pageerror", lambda exc: errors.append(f"pageerror: {exc}"))
        # Chromium logs every 4xx as a console error; the expected ones (a refused token, a
        # rejected study) are checked by the tests themselves, server faults are failures. So
        # are reconnects to a server a test has stopped (ERR_CONNECTION_REFUSED).
        expected = ("Failed to load resource", "ERR_CONNECTION_REFUSED")
        page.on(
            "console",
            lambda msg: (
                errors.append(f"console: {msg.text}")
                if msg.type == "error" and not any(e in msg.text for e in expected)
                else None
            ),
        )
        page.on(
            "response",
            lambda r: errors.append(f"HTTP {r.status} {r.url}") if r.status >= 500 else None,
        )
        return page

    yield make
    for context in contexts:
        context.close()
    assert not errors, errors


class Simulator:
    """The simulator (world, and in VR the participant answering) in a thread with its own loop."""

    def __init__(self, server, session_id: str, *, mode: str = "vr", seed: int = 7):
        creds = server.api("GET", f"/api/sessions/{session_id}/credentials")
        self.result = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(
            target=self._run, daemon=True, args=(server.ws_url, creds, mode, seed)
        )

    def _run(self, url, creds, mode, seed) -> None:
        try:
            self.result = asyncio.run(
                run_simulation(
                    url,
                    world_token=creds["world_token"],
                    phone_token=creds["phone_token"],
                    mode=mode,
                    seed=seed,
                )
            )
        except BaseException as exc:  # noqa: BLE001 - reported by join()
            self.error = exc

    def start(self) -> Simulator:
        self.thread.start()
        return self

    def join(self, timeout: float):
        self.thread.join(timeout)
        assert not self.thread.is_alive(), "the simulator did not stop after the session ended"
        if self.error:
            raise self.error
        return self.result


def log_in(page: Page, server, hash_: str = "") -> None:
    page.goto(f"{server.base_url}/console/{hash_}")
    expect(page.get_by_role("heading", name="Experimenter log-in")).to_be_visible()
    page.get_by_label("Experimenter token").fill(server.token)
    page.get_by_role("button", name="Log in").click()


def create_session(page: Page, *, mode: str, code: str) -> str:
    page.get_by_role("link", name="Sessions", exact=True).click()
    expect(page.get_by_role("heading", name="New session")).to_be_visible()
    page.get_by_label("Mode").select_option(mode)
    page.get_by_label("Participant code").fill(code)
    page.get_by_role("button", name="Create session").click()
    expect(page).to_have_url(re.compile(r"#session/se_[0-9a-f]+$"))
    session_id = page.url.rsplit("/", 1)[1]
    expect(page.locator("#s-id")).to_have_text(session_id)
    expect(page.locator("#s-link")).to_have_text("live")
    return session_id


def shot(page: Page, name: str, *, full_page: bool = True) -> None:
    page.screenshot(path=str(ARTIFACTS / f"{name}.png"), full_page=full_page)


def canvas_colours(page: Page) -> dict:
    """How many pixels of the top-down view have the colours of the map and the agents."""
    return page.evaluate("""() => {
      const c = document.getElementById('topdown');
      const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
      const near = (i, r, g, b) =>
        Math.abs(d[i]-r) < 12 && Math.abs(d[i+1]-g) < 12 && Math.abs(d[i+2]-b) < 12;
      const n = {robot: 0, participant: 0, gaze: 0, goal: 0, pedestrian: 0, black: 0, white: 0};
      for (let i = 0; i < d.length; i += 4) {
        if (near(i, 0x0a, 0x3d, 0x91)) n.robot++;
        else if (near(i, 0x0b, 0x6b, 0x2f)) n.participant++;
        else if (near(i, 0xe0, 0x70, 0x00)) n.gaze++;
        else if (near(i, 0xd0, 0x02, 0x1b)) n.goal++;
        else if (near(i, 0x6b, 0x3f, 0xa0)) n.pedestrian++;
        else if (near(i, 0, 0, 0)) n.black++;
        else if (near(i, 255, 255, 255)) n.white++;
      }
      return n;
    }""")


def mcap_notes(path: Path) -> list[dict]:
    with open(path, "rb") as handle:
        return [
            json.loads(message.data)
            for _, _, message in make_reader(handle).iter_messages(topics=["/session/notes"])
        ]


# ------------------------------------------------------------------------------- tests


def test_a_simulated_vr_session_runs_from_the_console_and_its_note_is_recorded(
    server_factory, open_page
):
    server = server_factory(time_scale=30.0)
    page = open_page()
    page.goto(f"{server.base_url}/console/")
    expect(page.get_by_label("Experimenter token")).to_be_focused()
    shot(page, "01-login-desktop")
    page.get_by_label("Experimenter token").fill("not-the-token")
    page.get_by_role("button", name="Log in").click()
    expect(page.get_by_role("alert").filter(has_text="not accepted")).to_be_visible()
    log_in(page, server)

    sid = create_session(page, mode="vr", code="P01")
    expect(page.locator("#s-phase")).to_have_text("Not started")
    expect(page.locator("#s-meta")).to_contain_text("Participant P01 · VR")
    # Only what the engine accepts now is offered.
    expect(page.get_by_role("button", name="Start")).to_be_enabled()
    expect(page.get_by_role("button", name="Pause")).to_be_disabled()
    expect(page.get_by_role("button", name="Skip prompt")).to_be_disabled()

    simulator = Simulator(server, sid, mode="vr", seed=7).start()
    world = page.locator("#client-list tr[data-role=world]")
    expect(world).to_contain_text("connected", timeout=LONG_WAIT)
    expect(world.locator(".badge")).to_have_text("connected", timeout=LONG_WAIT)  # clock synced
    page.get_by_role("button", name="Start").click()
    expect(page.locator("#s-task")).to_contain_text("1 of 4")
    expect(page.locator("#s-behaviour")).not_to_have_text("–")

    # Prompts open, the simulated participant answers in the headset, the answers appear.
    answered = page.locator("#prompt-list tr[data-outcome=answered]")
    expect(answered.nth(2)).to_be_attached(timeout=LONG_WAIT)
    first = page.locator("#prompt-list tr[data-prompt=p0001]")
    expect(first.locator(".ratings li")).to_have_count(3)
    expect(first).to_contain_text("competence")
    expect(page.locator("#timeline li[data-kind=behaviour]").first).to_contain_text("→")
    expect(page.locator("#timeline li[data-kind=closed-answered]").first).to_contain_text(
        "answered:"
    )
    expect(page.locator("#timeline-strip .seg").nth(1)).to_be_attached()
    expect(page.locator("#s-answered")).to_contain_text("answered")
    expect(page.locator("#s-health")).to_contain_text(re.compile(r"world connected.*7 streams"))

    # Every stream is listed with its rate; the world's clock offset and round trip are shown.
    for stream in (
        "robot_pose",
        "participant_pose",
        "pedestrians",
        "gaze",
        "face",
        "goal",
        "occupancy",
    ):
        expect(page.locator(f"#stream-list tr[data-stream={stream}]")).to_be_attached()
    expect(world.locator("td.num").nth(2)).to_have_text(re.compile(r"\d+\.\d+ ms"))

    # The top-down view has drawn the map (black and white), the robot, the participant, the goal.
    page.wait_for_function(
        "() => document.querySelector('#view-status').textContent.includes('Map')"
    )
    page.wait_for_timeout(300)
    colours = canvas_colours(page)
    expect(page.locator("#topdown")).to_have_attribute(
        "aria-label",
        re.compile(r"Robot at x [-\d.]+, y [-\d.]+ m, heading \d+°\. Participant [\d.]+ m away"),
    )
    for key in ("robot", "participant", "black", "white"):
        assert colours[key] > 20, colours
    assert colours["goal"] + colours["gaze"] > 0, colours

    # A note, typed and sent with the keyboard alone.
    note = page.get_by_label("Note")
    note.focus()
    page.keyboard.type("participant stopped to look at a poster")
    page.keyboard.press("Enter")
    expect(page.locator("#timeline li.note")).to_have_text(
        re.compile(r"\+\d+:\d\d participant stopped to look at a poster")
    )
    expect(note).to_have_value("")
    expect(page.locator("#timeline-strip .note-mark")).to_have_count(1)
    page.evaluate("window.scrollTo(0, 0)")
    shot(page, "03-session-desktop", full_page=False)
    shot(page, "03-session-desktop-full")

    # The same session on a tablet, in a second console (several consoles may watch).
    tablet = open_page(TABLET)
    log_in(tablet, server, f"#session/{sid}")
    expect(tablet.locator("#s-link")).to_have_text("live")
    expect(tablet.locator("#prompt-list tr[data-outcome=answered]").nth(2)).to_be_attached()
    # Opened mid-session, it shows the earlier note and prompts from the server's record.
    expect(tablet.locator("#timeline li.note")).to_contain_text("poster")
    expect(tablet.locator("#client-list tr[data-role=console]")).to_contain_text("2 open")
    # ...and counts down to the same next point as the desktop: the engine's, from the state.
    expect(tablet.locator("#s-next")).to_have_text(re.compile(r"^(\d+(\.\d)? s|now|none)$"))

    def basis(p: Page):
        return p.evaluate("() => ({...document.getElementById('s-next').dataset})")

    for _ in range(20):
        live, other = basis(page), basis(tablet)
        if live == other and live.get("at"):
            break
        page.wait_for_timeout(100)  # a state message may fall between the two readings
    assert live == other and live.get("kind") in ("pause", "switch", "task_limit"), (live, other)
    tablet.wait_for_timeout(500)
    tablet.evaluate("window.scrollTo(0, 0)")
    shot(tablet, "04-session-tablet", full_page=False)
    shot(tablet, "04-session-tablet-full")

    # End, after confirming in the page's dialog: cancel first, and nothing happens.
    page.get_by_role("button", name="End", exact=True).click()
    dialog = page.get_by_role("dialog")
    expect(dialog).to_contain_text("End the session now?")
    dialog.get_by_role("button", name="Cancel").click()
    expect(dialog).to_be_hidden()
    expect(page.locator("#s-phase")).not_to_have_text(re.compile("Ended"))
    page.get_by_role("button", name="End", exact=True).click()
    page.get_by_role("dialog").get_by_role("button", name="End session").click()
    expect(page.locator("#s-phase")).to_have_text("Ended (experimenter)")
    expect(page.locator("#s-link")).to_contain_text("ended")
    expect(tablet.locator("#s-phase")).to_have_text("Ended (experimenter)")
    expect(page.locator("#timeline li[data-kind=end]")).to_contain_text("Session ended")
    for button in ("Start", "Pause", "Resume", "Skip prompt", "Next task", "End", "Abort"):
        expect(page.get_by_role("button", name=button, exact=True)).to_be_disabled()

    result = simulator.join(timeout=20 * SCALE)
    assert result.session_ended == "experimenter" and result.prompts_answered >= 3

    # The recording holds the note, with its text, on /session/notes.
    final = server.api("GET", f"/api/sessions/{sid}")
    recording = server.data_dir / "recordings" / f"{sid}.mcap"
    assert Path(final["recording"]) == recording
    notes = [n for n in mcap_notes(recording) if n["kind"] == "note"]
    assert [n["text"] for n in notes] == ["participant stopped to look at a poster"]
    events = server.api("GET", f"/api/sessions/{sid}/events")
    assert [e["payload"]["text"] for e in events if e["kind"] == "note"] == [notes[0]["text"]]


def test_a_real_world_prompt_is_skipped_and_the_list_shows_every_session(server_factory, open_page):
    # Real mode with no phone connected: a prompt stays open until the experimenter skips it.
    # The join links name an address phones could reach (TEST-NET: nothing goes there).
    server = server_factory(
        time_scale=10.0, extra_env={"SEAN_TOGETHER_PUBLIC_URL": "http://192.0.2.10:8000"}
    )
    page = open_page()
    log_in(page, server)
    idle_sid = create_session(page, mode="vr", code="P02")
    sid = create_session(page, mode="real", code="P03")
    expect(page.locator("#client-list tr[data-role=phone]")).to_contain_text("not connected")
    expect(page.locator("#client-list tr[data-role=world]")).to_contain_text("not connected")

    # The join link and a QR code big enough to scan from a screen.
    qr = page.locator("#qr")
    page.wait_for_function("() => document.getElementById('qr').naturalWidth > 0")
    box = qr.bounding_box()
    assert box["width"] >= 240 and box["height"] >= 240, box
    expect(page.locator("#join-url")).to_have_attribute("href", re.compile(r"/m/#t=.+"))
    page.get_by_role("button", name="Show the QR code full screen").click()
    big = page.get_by_role("dialog").locator("img")
    expect(big).to_be_visible()
    assert big.bounding_box()["width"] >= 600
    page.keyboard.press("Escape")
    expect(page.get_by_role("dialog")).to_be_hidden()

    page.get_by_role("button", name="Start").click()
    page.get_by_role("dialog").get_by_role("button", name="Start anyway").click()
    expect(page.locator("#s-phase")).to_have_text("Running")
    # The countdown: the first pause is 36 s of active time in (nav_stack 40 s, 4 s before).
    readings = page.evaluate("""() => [document.getElementById('s-active').textContent,
                                       document.getElementById('s-next').textContent]""")
    m, s = readings[0].split(":")
    active = int(m) * 60 + int(s)
    left = float(readings[1].removesuffix(" s"))
    assert 34.5 <= active + left <= 37.5, readings
    expect(page.locator("#s-next-detail")).to_contain_text("A pause for a prompt (now nav_stack)")
    expect(page.locator("#s-next")).to_have_attribute("data-kind", "pause")

    expect(page.locator("#s-phase")).to_have_text("Prompt open: paused", timeout=LONG_WAIT)
    expect(page.locator("#s-prompt")).to_have_attribute("data-open", "true")
    expect(page.locator("#s-prompt-questions li")).to_have_count(3)
    expect(page.locator("#s-prompt-questions")).to_contain_text("competence waiting")
    expect(page.locator("#prompt-list tr[data-prompt=p0001]")).to_contain_text("open")
    expect(page.locator("#s-next")).to_have_text("now")
    shot(page, "05-prompt-open-desktop", full_page=False)

    # Skip asks first; Escape cancels, with the keyboard.
    skip = page.get_by_role("button", name="Skip prompt")
    skip.focus()
    page.keyboard.press("Enter")
    expect(page.get_by_role("dialog")).to_contain_text("Skip the open prompt?")
    page.keyboard.press("Escape")
    expect(page.get_by_role("dialog")).to_be_hidden()
    expect(page.locator("#s-phase")).to_have_text("Prompt open: paused")
    skip.click()
    page.get_by_role("dialog").get_by_role("button", name="Skip prompt").click()
    row = page.locator("#prompt-list tr[data-prompt=p0001]")
    expect(row).to_have_attribute("data-outcome", "skipped")
    expect(page.locator("#timeline li[data-kind=closed-skipped]")).to_contain_text("p0001 skipped")
    assert server.api("GET", f"/api/sessions/{sid}/prompts")[0]["outcome"] == "skipped"
    # Next comes the switch at 40 s (its after-pause 8 s later), as the engine schedules it.
    expect(page.locator("#s-next")).to_have_attribute("data-kind", "switch", timeout=WAIT)
    expect(page.locator("#s-next-detail")).to_contain_text(
        "The behaviour switches (out of nav_stack)"
    )

    # The printable join sheet: only the sheet, with the QR code, is printed.
    page.emulate_media(media="print")
    expect(page.locator("#print-sheet")).to_be_visible()
    expect(page.locator("#view-session")).to_be_hidden()
    assert page.locator("#print-qr").bounding_box()["width"] >= 400
    expect(page.locator("#print-code")).to_have_text("P03")
    shot(page, "06-join-sheet-print")
    page.emulate_media(media="screen")

    # Abort another session, confirming in the dialog.
    page.goto(f"{server.base_url}/console/#session/{idle_sid}")
    expect(page.locator("#s-phase")).to_have_text("Not started")
    page.get_by_role("button", name="Abort").click()
    page.get_by_role("dialog").get_by_role("button", name="Abort session").click()
    expect(page.locator("#s-phase")).to_have_text("Ended (aborted)")

    # A third, idle; the list shows all three, the running one first.
    create_session(page, mode="vr", code="P04")
    page.get_by_role("link", name="Sessions", exact=True).click()
    rows = page.locator("#session-list tr")
    expect(rows).to_have_count(3)
    expect(rows.nth(0)).to_have_attribute("data-session", sid)
    expect(rows.nth(0)).to_contain_text("P03")
    expect(rows.nth(2)).to_have_attribute("data-session", idle_sid)
    expect(rows.nth(2)).to_contain_text("Ended (aborted)")
    shot(page, "02-sessions-desktop")
    tablet = open_page(TABLET)
    log_in(tablet, server)
    expect(tablet.locator("#session-list tr")).to_have_count(3)
    shot(tablet, "02-sessions-tablet")


def test_a_study_with_mistakes_shows_each_issue_at_its_line(server_factory, open_page):
    server = server_factory(time_scale=1.0)
    page = open_page()
    log_in(page, server, "#studies")
    editor = page.get_by_label("Study TOML")
    expect(editor).to_have_value(re.compile(r"name = \"sean-together-default\""))
    broken = study_toml(
        {
            "pauses.before_s": -1,
            "transitions.nav_stack.0.weight": 0,
            "tasks.0.max_duration_s": DELETE,
        },
        name="corridor-pilot",
        check=False,
    )
    editor.fill(broken)
    page.get_by_role("button", name="Upload study").click()
    issues = page.locator("#study-issues li")
    expect(issues).to_have_count(3)
    lines = broken.split("\n")

    def line_of(fragment: str) -> int:
        return next(i for i, line in enumerate(lines, 1) if fragment in line)

    expect(issues.filter(has_text="pauses.before_s")).to_contain_text(
        f"Line {line_of('before_s = -1')}"
    )
    weight = issues.filter(has_text="transitions.nav_stack[0].weight")
    expect(weight).to_contain_text(f"Line {line_of('weight = 0 }')}")
    expect(weight).to_contain_text("greater than 0")
    # A missing field is shown at the table it is missing from.
    missing = issues.filter(has_text="tasks[0].max_duration_s")
    expect(missing).to_contain_text(f"Line {line_of('[[tasks]]')}")
    expect(missing).to_contain_text("Field required")
    # The messages sit on the editor's lines too, and the gutter marks them.
    expect(page.locator(".editor .mark-line")).to_have_count(3)
    expect(page.locator("#editor-gutter .bad")).to_have_count(3)
    expect(editor).to_have_attribute("aria-invalid", "true")
    # Each issue's button selects its line in the editor.
    issues.filter(has_text="pauses.before_s").get_by_role("button").click()
    expect(editor).to_be_focused()
    selected = page.evaluate("""() => { const t = document.getElementById('editor-text');
      return t.value.slice(t.selectionStart, t.selectionEnd); }""")
    assert selected.strip() == "before_s = -1"
    shot(page, "07-study-errors-desktop", full_page=False)
    page.set_viewport_size(TABLET["viewport"])
    shot(page, "07-study-errors-tablet")
    page.set_viewport_size(DESKTOP["viewport"])

    editor.fill(study_toml(name="corridor-pilot"))
    page.get_by_role("button", name="Upload study").click()
    expect(page.get_by_role("status").filter(has_text="Uploaded as")).to_contain_text(
        "corridor-pilot"
    )
    expect(page.locator("#study-issues-box")).to_be_hidden()
    expect(page.locator("#study-list li")).to_have_count(2)
    # The new study can run a session.
    page.get_by_role("link", name="Sessions", exact=True).click()
    study_id = next(
        s["id"] for s in server.api("GET", "/api/studies") if s["name"] == "corridor-pilot"
    )
    page.get_by_label("Study", exact=True).select_option(study_id)
    page.get_by_label("Participant code").fill("P10")
    page.get_by_role("button", name="Create session").click()
    expect(page.locator("#s-meta")).to_contain_text(f"study {study_id}")


def test_the_console_modules_find_study_lines_and_running_time(server_factory, open_page):
    """The pure helpers, run in the browser as the console runs them."""
    server = server_factory(time_scale=1.0)
    page = open_page()
    page.goto(f"{server.base_url}/console/")
    result = page.evaluate("""async () => {
      const toml = await import('/console/study-lines.js');
      const tl = await import('/console/timeline.js');
      const text = 'name = "x"\\n[pauses]\\nbefore_s = 2 # soon\\n[[tasks]]\\nname = "a"\\n'
        + 'start = { x = 1.0, y = 2 }\\n[[tasks]]\\nname = "b"\\n'
        + 'anchors = [\\n  "one",\\n  "two",\\n]\\n[behaviours.nav_stack]\\nduration_s = 40\\n';
      const { lines, values } = toml.scanToml(text);
      return {
        before: lines.get('pauses.before_s'), beforeValue: values.get('pauses.before_s'),
        task1: lines.get('tasks[1]'), startY: lines.get('tasks[0].start.y'),
        anchor1: lines.get('tasks[1].anchors[1]'),
        duration: values.get('behaviours.nav_stack.duration_s'),
        missing: toml.issueLine('tasks[1].goal', '', lines),
        file: toml.issueLine('(file)', 'not valid TOML: oops (at line 7, column 2)', lines),
        forward: tl.runningForward(100, 50, [[120, 200], [210, 220]]),
        back: tl.runningBack(300, 50, [[120, 200], [260, 280]]),
      };
    }""")
    assert result["before"] == 3 and result["beforeValue"] == 2
    assert result["task1"] == 7 and result["startY"] == 6 and result["anchor1"] == 11
    assert result["duration"] == 40
    assert result["missing"] == {"line": 7, "exact": False}
    assert result["file"] == {"line": 7, "exact": True}
    # 100 + 20 running, frozen 120-200, 10 more by 210, frozen to 220, 20 more: 240.
    assert result["forward"] == 240
    # Back from 300: 20 running to 280, frozen 280-260, 30 more: 230.
    assert result["back"] == 230
    # The console keeps no copy of the engine: the countdown and the controls come from the state.
    for gone in ("schedule.js", "toml.js"):
        assert page.request.get(f"{server.base_url}/console/{gone}").status == 404


def test_after_a_server_restart_the_console_resumes_the_session_and_shows_its_record(
    server_factory, open_page, tmp_path
):
    data = tmp_path / "lab"
    server = server_factory(time_scale=10.0, data_dir=data)
    session = server.api("POST", "/api/sessions", {"mode": "real", "participant_code": "P20"})
    sid = session["id"]
    server.api("POST", f"/api/sessions/{sid}/start")
    server.api("POST", f"/api/sessions/{sid}/notes", {"text": "before the crash"})
    server.kill()  # mid-task, before the first pause (36 s of active time, 3.6 s here)

    server = server_factory(time_scale=10.0, data_dir=data)
    page = open_page()
    log_in(page, server, f"#session/{sid}")
    # Rebuilt from the event log and paused for the experimenter.
    expect(page.locator("#s-phase")).to_have_text("Paused: the server restarted")
    expect(page.locator("#timeline li.server").filter(has_text="server restarted")).to_be_visible()
    expect(page.locator("#timeline li.note")).to_contain_text("before the crash")
    expect(page.locator("#s-next")).to_have_text("–")  # the engine schedules nothing while paused
    expect(page.locator("#s-next-detail")).to_contain_text("nothing is scheduled until Resume")
    page.wait_for_function("() => document.getElementById('qr').naturalWidth > 0")
    shot(page, "08-recovered-desktop", full_page=False)
    page.get_by_role("button", name="Resume").click()
    expect(page.locator("#s-phase")).to_have_text(re.compile("Running|Prompt open"))
    expect(page.locator("#s-phase")).to_have_text("Prompt open: paused", timeout=LONG_WAIT)
    page.get_by_role("button", name="End", exact=True).click()
    page.get_by_role("dialog").get_by_role("button", name="End session").click()
    expect(page.locator("#s-phase")).to_have_text("Ended (experimenter)")
    server.stop()

    # A session that ended before this server started: its record, no live parts.
    server = server_factory(time_scale=10.0, data_dir=data)
    page = open_page()
    log_in(page, server, f"#session/{sid}")
    expect(page.locator("#s-phase")).to_have_text("Ended (experimenter)")
    expect(page.locator("#s-link")).to_have_text("session ended")
    expect(page.locator("#join-status")).to_contain_text("has ended")
    expect(page.locator("#prompt-list tr[data-prompt=p0001]")).to_have_attribute(
        "data-outcome", "skipped"
    )
    expect(page.locator("#timeline li.note")).to_contain_text("before the crash")
    expect(page.locator("#timeline-strip .seg")).not_to_have_count(0)
    for button in ("Start", "Resume", "End", "Abort"):
        expect(page.get_by_role("button", name=button, exact=True)).to_be_disabled()


def test_a_stream_with_gaps_that_falls_silent_is_flagged(server_factory, open_page):
    server = server_factory(time_scale=1.0)
    sid = server.api("POST", "/api/sessions", {"mode": "real", "participant_code": "P30"})["id"]
    creds = server.api("GET", f"/api/sessions/{sid}/credentials")
    page = open_page()
    log_in(page, server, f"#session/{sid}")
    expect(page.locator("#s-link")).to_have_text("live")
    server.api("POST", f"/api/sessions/{sid}/start")
    with connect(server.ws_url, proxy=None) as world:
        world.send(
            json.dumps(
                {
                    "type": "hello",
                    "version": 1,
                    "role": "world",
                    "token": creds["world_token"],
                    "client": "gappy-robot/0",
                }
            )
        )
        world.send(
            json.dumps(
                {
                    "type": "announce",
                    "streams": [{"name": "base", "kind": "robot_pose", "rate_hz": 50}],
                }
            )
        )

        def frames(*seqs):
            world.send(
                json.dumps(
                    {
                        "type": "frames",
                        "frames": [
                            {
                                "stream": "base",
                                "seq": seq,
                                "t": time.time_ns(),
                                "data": {"x": 1.0, "y": 2.0, "yaw": 0.0},
                            }
                            for seq in seqs
                        ],
                    }
                )
            )

        frames(0, 1, 2)
        row = page.locator("#stream-list tr[data-stream=base]")
        expect(row).to_contain_text("base (robot_pose)")  # the console has seen the stream whole
        # Frames 3 and 4 never arrive; then the robot keeps quiet.
        frames(5)
        expect(row).to_contain_text("1 gap, 2 missing (new)")
        expect(row).to_have_attribute("data-level", "bad")
        expect(row).to_contain_text(re.compile(r"silent for \d+\.\d s"))
        world_row = page.locator("#client-list tr[data-role=world]")
        expect(world_row).to_contain_text("gappy-robot/0")
        expect(world_row).to_contain_text("clock not synced yet")
        # The view is centred on the robot's last pose, with no map yet.
        expect(page.locator("#topdown")).to_have_attribute(
            "aria-label", re.compile(r"Robot at x 1\.0, y 2\.0 m.*No occupancy map yet")
        )
        expect(page.locator("#client-list tr[data-role=phone]")).to_contain_text("not connected")
        # The summary at the top of the page says the same at a glance.
        summary = page.locator("#s-health")
        expect(summary).to_contain_text("world connected")
        expect(summary).to_contain_text("phone not connected")
        expect(summary).to_contain_text("1 of 1 streams need attention")
        shot(page, "09-stream-flags-desktop", full_page=False)


def test_the_export_button_shows_progress_and_downloads_the_dataset(server_factory, open_page):
    import io
    import json
    import zipfile
    from concurrent.futures import ThreadPoolExecutor

    from clients.simulator.demo import run_simulated_session

    server = server_factory(time_scale=60.0)
    with ThreadPoolExecutor(1) as pool:  # Playwright's sync API holds this thread's loop
        sid, result = pool.submit(
            asyncio.run, run_simulated_session(server, mode="vr", code="P03", seed=5)
        ).result(timeout=240)
    assert result.session_ended == "completed"
    page = open_page()
    log_in(page, server)
    page.get_by_role("link", name="Sessions", exact=True).click()
    expect(page.get_by_role("button", name="Export all sessions")).to_be_visible()
    page.get_by_role("button", name="Export all sessions").click()
    link = page.get_by_role("link", name="Download the dataset (.zip)")
    expect(link).to_be_visible()
    expect(page.locator("#export-status")).to_have_text(re.compile(r"^\d+ samples exported"))
    shot(page, "export-done")
    with page.expect_download() as download_info:
        link.click()
    archive = zipfile.ZipFile(io.BytesIO(Path(download_info.value.path()).read_bytes()))
    manifest = json.loads(archive.read("manifest.json"))
    answered = [
        p for p in server.api("GET", f"/api/sessions/{sid}/prompts") if p["outcome"] == "answered"
    ]
    assert manifest["counts"]["samples"] == len(answered) > 0
    assert page.locator("#export-progress").evaluate("p => p.value === p.max")


def test_the_device_token_for_the_bridge_is_at_hand_in_the_session_page(server_factory, open_page):
    server = server_factory(time_scale=10.0)
    page = open_page()
    page.context.grant_permissions(["clipboard-read", "clipboard-write"])
    log_in(page, server)
    sid = create_session(page, mode="vr", code="P04")
    page.get_by_text("Device tokens for the Unity bridge and the robot").click()
    page.get_by_role("button", name="Copy the world token").click()
    expect(page.locator("#device-status")).to_have_text("The world token is copied.")
    copied = page.evaluate("navigator.clipboard.readText()")
    assert copied == server.api("GET", f"/api/sessions/{sid}/credentials")["world_token"]


# ------------------------------------------------------------------------ the day of a study


def in_viewport(page: Page, selector: str) -> bool:
    box = page.locator(selector).bounding_box()
    size = page.viewport_size
    return box is not None and 0 <= box["y"] and box["y"] + box["height"] <= size["height"]


def test_a_real_world_session_from_join_to_summary(server_factory, open_page, browser):
    server = server_factory(time_scale=10.0)
    page = open_page(WIDE)
    log_in(page, server)
    sid = create_session(page, mode="real", code="P40")

    # The server runs on loopback, so the join link is no use to a phone: the card says so and
    # shows no QR code to scan.
    warning = page.locator("#join-warning")
    expect(warning).to_contain_text("No phone can open this link")
    expect(warning).to_contain_text("SEAN_TOGETHER_PUBLIC_URL")
    expect(page.locator("#qr")).to_be_hidden()

    # Why the controls that are off are off.
    why = page.locator("#controls-why")
    expect(why).to_contain_text("Pause: the session has not started.")
    expect(why).to_contain_text("Skip prompt: no prompt is open.")
    expect(page.get_by_role("button", name="Skip prompt")).to_have_attribute(
        "title", "Skip prompt: no prompt is open"
    )
    shot(page, "10-join-loopback-wide", full_page=False)

    # Start asks first while the world and the phone are missing; cancelling starts nothing.
    page.get_by_role("button", name="Start").click()
    dialog = page.get_by_role("dialog")
    expect(dialog).to_contain_text("The world and the phone are not connected: start anyway?")
    dialog.get_by_role("button", name="Cancel").click()
    expect(page.locator("#s-phase")).to_have_text("Not started")

    # The phone joins (through a relay that can drop its network): the join card folds up.
    relay = Relay(server.port)
    phone_context = browser.new_context(**PHONE)
    phone = phone_context.new_page()
    phone.goto(relay.url(server.api("GET", f"/api/sessions/{sid}/credentials")["join_url"]))
    expect(page.locator("#client-list tr[data-role=phone]")).to_contain_text("connected")
    expect(page.locator("#join-joined")).to_have_text("The phone has joined.")
    expect(page.locator("#join-body")).to_be_hidden()
    page.get_by_role("button", name="Show the join link").click()
    expect(page.locator("#join-body")).to_be_visible()
    page.get_by_role("button", name="Hide").click()
    expect(page.locator("#join-body")).to_be_hidden()
    heard = page.locator("#client-list tr[data-role=phone] td[data-heard]")
    expect(heard).to_have_text(re.compile(r"^[0-2]\.\d s ago$"))  # it pings every 1.5 s

    page.get_by_role("button", name="Start").click()
    expect(dialog).to_contain_text("The world is not connected: start anyway?")
    dialog.get_by_role("button", name="Start anyway").click()
    expect(page.locator("#s-phase")).to_have_text("Running")
    expect(why).to_contain_text("Resume: only a pause by the experimenter is resumed here.")

    # A prompt opens: the controls stay in view at 1440x900 with the page at its top.
    expect(page.locator("#s-phase")).to_have_text("Prompt open: paused", timeout=LONG_WAIT)
    page.evaluate("window.scrollTo(0, 0)")
    expect(page.locator("#s-prompt-flag")).to_be_hidden()  # the phone is there
    expect(why).to_contain_text("Pause: a prompt is open")
    shot(page, "11-prompt-open-wide", full_page=False)
    assert in_viewport(page, ".controls") and in_viewport(page, "#s-prompt")

    # The phone leaves the Wi-Fi without a word while the prompt waits for it: after 3 s the
    # console flags it as quiet, and once the server gives it up (6 s), as gone.
    relay.lose()
    flag = page.locator("#s-prompt-flag")
    expect(flag).to_contain_text("The phone has not been heard from for", timeout=LONG_WAIT)
    expect(page.locator("#client-list tr[data-role=phone] .badge")).to_contain_text("quiet for")
    expect(page.locator("#s-health")).to_contain_text("phone quiet for")
    shot(page, "12a-prompt-phone-quiet-wide", full_page=False)
    assert in_viewport(page, ".controls")  # the flag does not push them out of view
    expect(flag).to_have_text(
        "The phone is not connected: this prompt waits for it.", timeout=LONG_WAIT
    )
    expect(page.locator("#join-body")).to_be_visible()  # it may need to scan again
    shot(page, "12-prompt-phone-gone-wide", full_page=False)
    phone_context.close()
    relay.close()

    # Exporting a running session says what is left out, and shows the export's warnings.
    page.get_by_role("button", name="Export this session").click()
    warnings = page.locator("#s-export-warnings li")
    expect(warnings.first).to_contain_text("leaves out its open part")
    expect(page.locator("#s-export-status")).to_contain_text("samples exported")
    assert warnings.count() >= 1

    # The end: a summary, nothing live, the join link expired.
    page.get_by_role("button", name="End", exact=True).click()
    page.get_by_role("dialog").get_by_role("button", name="End session").click()
    summary = page.locator("#s-summary")
    expect(summary).to_be_visible()

    def check_summary(p: Page) -> None:
        expect(p.locator("#sum-outcome")).to_have_text("Ended by the experimenter")
        # The prompt open at the end counts as skipped.
        expect(p.locator("#sum-prompts [data-outcome=skipped]")).to_have_text("1 skipped")
        expect(p.locator("#sum-prompts [data-outcome=answered]")).to_have_text("0 answered")
        expect(p.locator("#sum-duration")).to_have_text(re.compile(r"^\d+:\d\d \("))
        expect(p.locator("#sum-recording")).to_have_text(
            re.compile(rf"^{sid}\.mcap · \d+(\.\d)? (B|kB|MB)$")
        )
        expect(p.locator("#s-health")).to_have_text("Session ended: no live clients or streams.")
        expect(p.locator("#join-status")).to_contain_text("Expired")
        expect(p.locator("#qr")).to_be_hidden()
        expect(p.get_by_role("button", name="Export this session").first).to_be_enabled()
        expect(p.locator("#controls-why")).to_have_text(
            "The session has ended: no control applies."
        )

    check_summary(page)
    page.evaluate("window.scrollTo(0, 0)")
    shot(page, "13-ended-summary-wide", full_page=False)
    page.reload()
    expect(page.locator("#s-summary")).to_be_visible()
    check_summary(page)
    expect(page.locator("#s-health")).not_to_contain_text("waiting for the first live update")
    shot(page, "13b-ended-summary-reloaded-wide")


def test_a_console_that_loses_the_server_shows_stale_state(server_factory, open_page):
    server = server_factory(time_scale=1.0)
    sid = server.api("POST", "/api/sessions", {"mode": "vr", "participant_code": "P41"})["id"]
    server.api("POST", f"/api/sessions/{sid}/start")
    page = open_page(WIDE)
    log_in(page, server, f"#session/{sid}")
    expect(page.locator("#s-link")).to_have_text("live")
    expect(page.locator("#s-active")).not_to_have_text("0:00")  # ticking
    # Paused, the engine schedules nothing; the console keeps the point it saw, frozen.
    expect(page.locator("#s-next")).to_have_attribute("data-kind", "pause")
    at = page.locator("#s-next").get_attribute("data-at")
    page.get_by_role("button", name="Pause").click()
    expect(page.locator("#s-phase")).to_have_text("Paused by the experimenter")
    expect(page.locator("#s-next-detail")).to_contain_text("frozen while paused")
    expect(page.locator("#s-next")).to_have_attribute("data-at", at)
    page.get_by_role("button", name="Resume").click()
    expect(page.locator("#s-phase")).to_have_text("Running")
    server.kill()
    expect(page.locator("#s-stale")).to_contain_text("No connection to the server since")
    expect(page.locator("#state-card")).to_have_attribute("data-stale", "true")
    expect(page.locator("#s-link")).to_contain_text("connection lost")
    frozen = page.locator("#s-active").text_content()
    page.wait_for_timeout(1500 * SCALE)
    assert page.locator("#s-active").text_content() == frozen  # the clock does not tick on
    for button in ("Pause", "End", "Abort"):
        expect(page.get_by_role("button", name=button, exact=True)).to_be_disabled()
    expect(page.locator("#controls-why")).to_have_text(
        "Controls are off until the connection to the server is back."
    )
    expect(page.locator("#s-health")).to_contain_text("stale since")
    shot(page, "14-stale-wide", full_page=False)


def test_a_participant_code_that_exists_asks_same_person_or_typo(server_factory, open_page):
    server = server_factory(time_scale=1.0)
    page = open_page(WIDE)
    log_in(page, server)
    first = create_session(page, mode="vr", code="P50")
    participant = server.api("GET", f"/api/sessions/{first}")["participant"]

    page.get_by_role("link", name="Sessions", exact=True).click()
    page.get_by_label("Participant code").fill("P50")
    page.get_by_role("button", name="Create session").click()
    dialog = page.get_by_role("dialog")
    expect(dialog).to_contain_text("P50 already exists. Is this the same person?")
    expect(dialog).to_contain_text(first)
    shot(page, "15-code-exists-wide", full_page=False)
    dialog.get_by_role("button", name="A typo: change the code").click()
    expect(page.locator("#create-error")).to_contain_text("P50 is taken")
    expect(page.get_by_label("Participant code")).to_be_focused()
    assert len(server.api("GET", "/api/sessions")) == 1

    page.get_by_role("button", name="Create session").click()
    dialog.get_by_role("button", name="Same person: new session for P50").click()
    expect(page).to_have_url(re.compile(r"#session/se_[0-9a-f]+$"))
    second = page.url.rsplit("/", 1)[1]
    assert second != first
    assert server.api("GET", f"/api/sessions/{second}")["participant"] == participant
    [listed] = server.api("GET", "/api/participants?code=P50")
    assert listed["sessions"] == [first, second]

    # A wrong session URL: a clear page, not the dashboard's skeleton.
    page.goto(f"{server.base_url}/console/#session/se_doesnotexist")
    expect(page.get_by_role("heading", name="No such session")).to_be_visible()
    expect(page.locator("#missing-id")).to_have_text("se_doesnotexist")
    expect(page.locator("#view-session")).to_be_hidden()
    shot(page, "16-no-such-session-wide", full_page=False)
    page.get_by_role("link", name="← All sessions").click()
    expect(page.get_by_role("heading", name="New session")).to_be_visible()
