"""The robot in the console (docs/robot.md, docs/console.md): a real server, Debian's Chromium, and
a real websocket client in the robot role that follows the schedule it hears as the ROS adapter
does (the light goes red on `pause`, green on `resume`) and reports `robot_status`."""

from __future__ import annotations

import json
import queue
import re
import threading
import time
from contextlib import ExitStack

from playwright.sync_api import Page, expect
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from tests import test_console_browser as console_tests
from tests.test_console_browser import ARTIFACTS, WAIT, WIDE, log_in, shot

browser, open_page = console_tests.browser, console_tests.open_page  # their fixtures

# The robot stands this far from the task's start and its goal (the default study's first task
# runs from (2, 0) to (26, 0)).
POSE = {"x": 2.4, "y": 0.0, "yaw": 0.0}
TO_START, TO_GOAL = 0.4, 23.6


class Robot:
    """A robot client on a thread of its own: hello with the robot token, a clock report, the
    `robot_pose` stream at 10 Hz, and `robot_status` at once on every change and every second
    (while `reporting`); a ping every second keeps it connected when it reports nothing."""

    def __init__(self, ws_url: str, session_id: str, token: str):
        self._stack = ExitStack()
        self.ws = self._stack.enter_context(connect(f"{ws_url}?session={session_id}", proxy=None))
        self.ws.send(
            json.dumps(
                {
                    "type": "hello",
                    "version": 1,
                    "role": "robot",
                    "token": token,
                    "client": "test-robot/1",
                }
            )
        )
        welcome = json.loads(self.ws.recv(timeout=10))
        assert welcome["type"] == "welcome" and welcome["role"] == "robot", welcome
        self.ws.send(
            json.dumps(
                {
                    "type": "announce",
                    "streams": [{"name": "robot_pose", "kind": "robot_pose", "rate_hz": 10.0}],
                }
            )
        )
        self.ws.send(json.dumps({"type": "clock", "offset": 0, "rtt": 1_000_000}))
        self.task_index, self.behaviour, self.paused = -1, None, False
        self.reporting = True
        self.obeys = True  # False: a faulty robot that keeps its light green in a pause
        self.heard: queue.Queue[dict] = queue.Queue()
        self.changed = threading.Event()
        self.changed.set()
        self.stopped = threading.Event()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def status(self) -> dict:
        in_task = self.task_index >= 0
        return {
            "type": "robot_status",
            "light": "green" if in_task and self.behaviour and not self.paused else "red",
            "behaviour": self.behaviour,
            "paused": self.paused,
            "task_index": self.task_index,
            "distance_to_start": TO_START if in_task else None,
            "distance_to_goal": TO_GOAL if in_task else None,
            "t": time.time_ns(),
        }

    def _follow(self, message: dict) -> None:
        kind = message["type"]
        if kind == "task_started":
            self.task_index, self.behaviour = message["task_index"], None
        elif kind == "behaviour":
            self.behaviour = message["behaviour"]
        elif kind in ("pause", "resume"):
            self.paused = kind == "pause" and self.obeys
        else:
            return
        self.heard.put(message)
        self.changed.set()

    def _run(self) -> None:
        seq, last_status, last_ping = 0, 0.0, 0.0
        try:
            while not self.stopped.is_set():
                try:
                    self._follow(json.loads(self.ws.recv(timeout=0.1)))
                except TimeoutError:
                    pass
                now = time.monotonic()
                self.ws.send(
                    json.dumps(
                        {
                            "type": "frames",
                            "frames": [
                                {
                                    "stream": "robot_pose",
                                    "seq": seq,
                                    "t": time.time_ns(),
                                    "data": POSE,
                                }
                            ],
                        }
                    )
                )
                seq += 1
                if self.reporting and (self.changed.is_set() or now - last_status >= 1.0):
                    self.changed.clear()
                    self.ws.send(json.dumps(self.status()))
                    last_status = now
                if now - last_ping >= 1.0:
                    self.ws.send(json.dumps({"type": "ping", "id": seq, "t0": time.time_ns()}))
                    last_ping = now
        except ConnectionClosed:
            pass
        except BaseException as exc:  # noqa: BLE001 - reported by close()
            self.error = exc

    def expect(self, kind: str) -> dict:
        deadline = time.monotonic() + WAIT / 1000
        while time.monotonic() < deadline:
            try:
                message = self.heard.get(timeout=0.2)
            except queue.Empty:
                continue
            if message["type"] == kind:
                return message
        raise AssertionError(f"the robot heard no {kind}")

    def close(self) -> None:
        self.stopped.set()
        self.thread.join(5)
        self._stack.close()
        if self.error:
            raise self.error


def lamp_colour(page: Page) -> tuple[int, int, int]:
    """The lamp's main colour: the second stop of its computed gradient."""
    rgb = page.locator("#robot-lamp").evaluate("el => getComputedStyle(el).backgroundImage")
    stops = [tuple(int(v) for v in m) for m in re.findall(r"rgb\((\d+), (\d+), (\d+)\)", rgb)]
    assert len(stops) == 2, rgb
    return stops[1]  # the lamp's main colour (the first stop is its highlight)


def test_the_robot_card_shows_the_light_the_behaviour_and_the_distances(server_factory, open_page):
    server = server_factory(time_scale=1.0)  # the first prompt is 36 s away: pauses are ours
    console = open_page(WIDE)
    console.context.grant_permissions(["clipboard-read", "clipboard-write"])
    sid = server.api("POST", "/api/sessions", {"mode": "real", "participant_code": "P60"})["id"]
    log_in(console, server, f"#session/{sid}")
    expect(console.locator("#s-link")).to_have_text("live")
    card = console.locator("#robot-card")
    expect(card).to_have_attribute("data-state", "none")
    expect(console.locator("#robot-none")).to_have_text("No robot connected.")
    expect(console.locator("#client-list tr[data-role=robot]")).to_contain_text(
        "not connected (optional)"
    )

    # The robot token is next to the world token, and it is what opens a robot connection.
    creds = server.api("GET", f"/api/sessions/{sid}/credentials")
    console.get_by_text("Device tokens for the Unity bridge and the robot").click()
    console.get_by_role("button", name="Copy the robot token").click()
    expect(console.locator("#device-status")).to_have_text("The robot token is copied.")
    token = console.evaluate("navigator.clipboard.readText()")
    assert token == creds["robot_token"] != creds["world_token"]

    robot = Robot(server.ws_url, sid, token)
    try:
        row = console.locator("#client-list tr[data-role=robot]")
        expect(row.locator(".badge")).to_have_text("connected")
        expect(row).to_contain_text("test-robot/1")
        expect(console.locator("#stream-list tr[data-stream=robot_pose]")).to_contain_text(
            "(robot)"
        )
        expect(console.locator("#s-health")).to_contain_text("robot connected")
        # In real mode the robot is the world side: the world is not asked for.
        expect(console.locator("#client-list tr[data-role=world]")).to_have_count(0)
        expect(card).to_have_attribute("data-state", "ok")
        expect(console.locator("#robot-task")).to_have_text("none yet")
        expect(console.locator("#robot-distance")).to_contain_text("once a task starts")

        console.get_by_role("button", name="Start").click()
        dialog = console.get_by_role("dialog")
        expect(dialog).to_contain_text("The phone is not connected: start anyway?")
        dialog.get_by_role("button", name="Start anyway").click()
        assert robot.expect("task_started")["task_index"] == 0
        light = console.locator("#robot-light")
        expect(light).to_have_text("Green: the robot may move")
        expect(console.locator("#robot-lamp")).to_have_attribute("data-light", "green")
        expect(console.locator("#robot-behaviour")).to_have_text("nav_stack")
        expect(console.locator("#robot-task")).to_have_text("1")
        expect(console.locator("#robot-distance")).to_have_text(
            "Robot 0.4 m from the start, 23.6 m from the goal"
        )
        expect(console.locator("#robot-goal")).to_have_text("23.6 m")
        green = lamp_colour(console)
        assert green[1] > 120 and green[0] < 60, green

        # A pause by the experimenter reaches the robot; its light, reported back, turns red.
        console.get_by_role("button", name="Pause").click()
        robot.expect("pause")
        expect(light).to_have_text("Red: the robot is stopped")
        expect(console.locator("#robot-paused")).to_have_text("yes")
        red = lamp_colour(console)
        assert red[0] > 180 and red[1] < 60, red
        expect(console.locator("#robot-flag")).to_be_hidden()
        console.evaluate("window.scrollTo(0, 0)")
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        shot(console, "20-robot-paused-wide", full_page=False)

        console.get_by_role("button", name="Resume").click()
        robot.expect("resume")
        expect(light).to_have_text("Green: the robot may move")
        expect(console.locator("#robot-paused")).to_have_text("no")
        shot(console, "21-robot-resumed-wide", full_page=False)

        # A robot that stops reporting (it still pings) is stale after 3 s.
        robot.reporting = False
        expect(card).to_have_attribute("data-state", "stale", timeout=6000)
        expect(console.locator("#robot-flag")).to_contain_text("No status from the robot for")
        expect(console.locator("#robot-age")).to_have_text(re.compile(r"^status [3-9]\.\d s old$"))
        shot(console, "22-robot-stale-wide")
        robot.reporting = True
        robot.changed.set()
        expect(card).to_have_attribute("data-state", "ok")

        # A robot whose light stays green while the session is paused is flagged.
        robot.obeys = False
        console.get_by_role("button", name="Pause").click()
        robot.expect("pause")
        expect(console.locator("#robot-flag")).to_have_text(
            "The session is paused but the robot's light is green."
        )
        console.get_by_role("button", name="Resume").click()
        expect(console.locator("#robot-flag")).to_be_hidden()
    finally:
        robot.close()
    # Gone: its status goes with it.
    expect(console.locator("#robot-none")).to_have_text("No robot connected.")
    expect(card).to_have_attribute("data-state", "none")
    server.api("POST", f"/api/sessions/{sid}/abort")
