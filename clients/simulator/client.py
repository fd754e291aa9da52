"""The simulator's websocket client: streams a simulated world to a sean-together server and answers
its prompts as a simulated participant (docs/wire-protocol.md).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import os
import random
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import asdict, dataclass, field

from pydantic import BaseModel, ValidationError
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI

from clients.simulator.rater import Rater
from clients.simulator.world import World
from protocol.client import AnchoredClock, clock_report, ping_burst, websocket_url
from protocol.clocksync import ClockEstimator
from protocol.messages import (
    CLOSE_FORBIDDEN,
    CLOSE_REPLACED,
    CLOSE_UNAUTHENTICATED,
    CLOSE_UNSUPPORTED,
    MAX_FRAMES_PER_MESSAGE,
    MAX_MESSAGE_BYTES,
    PROTOCOL_VERSION,
    SERVER_MESSAGE,
    Announce,
    AnswerAck,
    AnswerMsg,
    BehaviourMsg,
    ErrorMsg,
    Frames,
    GoalReachedMsg,
    Hello,
    LogMsg,
    PauseMsg,
    Ping,
    Pong,
    PromptClosedMsg,
    PromptMsg,
    PromptOpen,
    ResumeMsg,
    Role,
    SessionEndedMsg,
    SessionState,
    StateMsg,
    StreamInfo,
    StreamKind,
    TaskEndedMsg,
    TaskStartedMsg,
    Welcome,
    WorldSnapshot,
)

log = logging.getLogger("sean_together.simulator")

CLIENT_NAME = "sean-together-simulator/0.1"
NS_PER_S = 1_000_000_000
STEP_HZ = 120  # the world steps at the gaze rate; the 60 Hz streams take every other step
STEP_PERIOD_S = 0.01  # real seconds between stepping the world
# The world runs this many real seconds behind the clock, so that a pause reaches us before the
# world gets to it: then it freezes exactly at the pause's `due`, and its active time stays the
# server's (a capture-to-send delay of 50 ms, like any sensor pipeline).
HORIZON_S = 0.05
MAX_CATCH_UP_S = 30.0  # simulated seconds a pause may make the world catch up in one go
SEND_PERIOD_S = 0.05  # real seconds between `frames` batches
MAX_STEPS_PER_TICK = 2 * STEP_HZ  # more than this in one go: let the event loop breathe
LAG_WARN_S = 3.0  # real seconds the world may stay behind before we say so
RATING_WINDOW_S = 8.0  # the participant judges the last 8 s of active time (the sample window)
CLOCK_RESYNC_S = 10.0
# The server closes a connection it hears nothing from for 6 s (docs/wire-protocol.md): a link
# that has sent nothing for this long sends a ping (a phone between prompts, a frozen world).
KEEPALIVE_S = 1.0
BACKOFF_MIN_S, BACKOFF_MAX_S = 0.25, 5.0
FRAMES_PER_BATCH = 1000  # well under MAX_FRAMES_PER_MESSAGE, and well under 2 MiB of faces

# Stream name -> (kind, nominal rate); names equal kinds, as the lead's recorder expects.
STREAMS: tuple[StreamInfo, ...] = (
    StreamInfo(name="robot_pose", kind=StreamKind.ROBOT_POSE, rate_hz=60.0),
    StreamInfo(name="participant_pose", kind=StreamKind.PARTICIPANT_POSE, rate_hz=60.0),
    StreamInfo(name="pedestrians", kind=StreamKind.PEDESTRIANS, rate_hz=60.0),
    StreamInfo(name="gaze", kind=StreamKind.GAZE, rate_hz=120.0),
    StreamInfo(name="face", kind=StreamKind.FACE, rate_hz=60.0),
    StreamInfo(name="occupancy", kind=StreamKind.OCCUPANCY),
    StreamInfo(name="goal", kind=StreamKind.GOAL),
)
_EVERY_STEP = (("gaze", World.gaze),)
_EVERY_OTHER_STEP = (
    ("robot_pose", World.robot_pose),
    ("participant_pose", World.participant_pose),
    ("pedestrians", World.pedestrians),
    ("face", World.face),
)

# Close codes after which reconnecting cannot help.
FATAL_CLOSE = {
    CLOSE_UNSUPPORTED: "the server does not speak protocol version 1",
    CLOSE_UNAUTHENTICATED: "the server refused the token",
    CLOSE_FORBIDDEN: "the token does not grant this role for this session",
}


class SimulatorError(Exception):
    """The simulation cannot go on (refused token, server unreachable for too long)."""


@dataclass
class SimulationResult:
    frames_sent: dict[str, int] = field(default_factory=lambda: {s.name: 0 for s in STREAMS})
    frames_dropped: int = 0  # produced while disconnected (their seq numbers leave gaps)
    prompts_answered: int = 0  # distinct prompts an answer was sent for
    acks_received: int = 0
    duplicate_acks: int = 0
    errors_received: int = 0
    error_codes: dict[str, int] = field(default_factory=dict)
    tasks_finished: int = 0
    goals_reached: int = 0
    reconnects: int = 0
    simulated_s: float = 0.0  # seconds the world was stepped (VR: active time)
    session_ended: str | None = None  # the server's reason, if the session ended
    stop_reason: str = ""

    def as_dict(self) -> dict:
        return asdict(self)


def http_base(server: str) -> str:
    if "://" not in server:
        server = "http://" + server
    parts = urllib.parse.urlsplit(server)
    scheme = {"ws": "http", "wss": "https"}.get(parts.scheme, parts.scheme)
    path = parts.path.rstrip("/").removesuffix("/ws")
    return urllib.parse.urlunsplit((scheme, parts.netloc, path, "", ""))


class _Link:
    """One websocket role (world or phone) and its current connection, if any."""

    def __init__(self, role: Role, token: str):
        self.role = role
        self.token = token
        self.ws: ClientConnection | None = None
        self.welcomed = False
        self.announced = False
        self.had_welcome = False  # this connection got as far as the welcome: reset the backoff
        self._lock = asyncio.Lock()
        self._ping_id = 0
        self.pongs: dict[int, asyncio.Future] = {}
        self.estimator = ClockEstimator()
        self.last_sent = time.monotonic()

    async def send(self, message: BaseModel | str) -> bool:
        """Send if connected; False if not (the caller keeps what must be sent again)."""
        ws = self.ws
        if ws is None or not self.welcomed:
            return False
        text = message if isinstance(message, str) else message.model_dump_json()
        try:
            async with self._lock:
                await ws.send(text)
            self.last_sent = time.monotonic()
            return True
        except ConnectionClosed:
            return False

    def next_ping_id(self) -> int:
        self._ping_id += 1
        return self._ping_id


class Simulation:
    """The simulator's state across connections; run() drives it until the session ends."""

    def __init__(
        self,
        server_url: str,
        *,
        world_token: str,
        phone_token: str | None,
        mode: str,
        seed: int,
        stop_after_session: bool,
        give_up_after_s: float = 60.0,
        time_scale: float | None = None,
    ):
        if mode not in ("vr", "real"):
            raise ValueError(f"mode must be 'vr' or 'real', not {mode!r}")
        if mode == "real" and not phone_token:
            raise ValueError("mode 'real' needs the participant's phone token")
        try:
            self.url = websocket_url(server_url)
        except ValueError as exc:
            raise SimulatorError(str(exc)) from None
        self.mode = mode
        self.stop_after_session = stop_after_session
        self.give_up_after_s = give_up_after_s
        self.expected_time_scale = time_scale  # a check: the server's clock sets the pace
        self.world = World(seed)
        self.rater = Rater(seed)
        self.clock = AnchoredClock()
        self.result = SimulationResult()
        self._backoff_rng = random.Random(seed)
        self.world_link = _Link(Role.WORLD, world_token)
        self.phone_link = _Link(Role.PHONE, phone_token) if mode == "real" else None
        self.answer_link = self.phone_link or self.world_link
        self._done = asyncio.Event()
        self._fatal: SimulatorError | None = None

        self._task_active = False
        self._frozen = False  # VR pause: the world does not step
        self._step_base = 0  # client time of step 0 since the last (re)start of stepping
        self._step_k = 0
        self._offset = 0  # server clock = client clock + offset (from the world link's probes)
        # The offset the world's step grid was laid out with; None: the grid went on through a
        # reconnect (real mode), and the next estimate is taken as its own, without a shift.
        self._grid_offset: int | None = 0
        # Joined mid-task during a pause: the catch-up's pause began before the world's steps.
        self._joined_grid = False
        self._welcome_paused = False  # the world link's last welcome: in a pause
        self._catch_up_behaviour = False  # the next behaviour is a catch-up's, not a switch
        self._welcome_active: int | None = None  # the world link's last welcome: session active
        self._one_way = 0  # half the best round trip: how long ago the server acted
        self._pending_behaviours: list[tuple[float, str]] = []  # (task active s, behaviour)
        self._unhold_at: int | None = None  # real mode: the robot goes on at this client time
        self._overshoot = 0  # how far the world ran past the last pause (client ns; < 0: short)
        self._active_before_task = 0  # ns of active time the world spent in earlier tasks
        self._tracking_active: bool | None = None  # whether that sum covers the whole session
        self._lag_warned = False
        self._lag_since: float | None = None
        self._seq = {s.name: 0 for s in STREAMS}
        self._last_t = {s.name: 0 for s in STREAMS}  # a stream's capture times never go back
        self._outbox: list[dict] = []
        self._goal_pending: GoalReachedMsg | None = None
        self._goal_sent_for: set[int] = set()
        self._ended_tasks: set[int] = set()
        self._answer_tasks: dict[str, asyncio.Task] = {}
        self._unacked: dict[str, AnswerMsg] = {}
        self._closed_prompts: set[str] = set()
        self._mode_warned = False
        self._background: set[asyncio.Task] = set()

    # ------------------------------------------------------------------------------- lifecycle

    async def run(self) -> SimulationResult:
        links = [self.world_link] + ([self.phone_link] if self.phone_link else [])
        tasks = [
            asyncio.create_task(self._link_loop(link), name=f"sim-{link.role}") for link in links
        ]
        tasks.append(asyncio.create_task(self._stepper(), name="sim-stepper"))
        done_wait = asyncio.create_task(self._done.wait())
        try:
            await asyncio.wait([done_wait, *tasks], return_when=asyncio.FIRST_COMPLETED)
            for task in tasks:  # a loop that ended by itself may carry the reason
                if task.done() and not task.cancelled() and task.exception():
                    raise task.exception()
        finally:
            for task in [*tasks, done_wait, *self._answer_tasks.values()]:
                task.cancel()
            await asyncio.gather(
                *tasks, done_wait, *self._answer_tasks.values(), return_exceptions=True
            )
        if self._fatal is not None:
            raise self._fatal
        self.result.simulated_s = round(self.world.total_time, 3)
        return self.result

    def _finish(self, reason: str) -> None:
        if not self.result.stop_reason:
            self.result.stop_reason = reason
        self._done.set()

    async def _link_loop(self, link: _Link) -> None:
        failing_since: float | None = None
        attempt = 0
        while not self._done.is_set():
            closed_code: int | None = None
            try:
                async with connect(self.url, open_timeout=10, max_size=8 * 2**20, proxy=None) as ws:
                    await self._serve(link, ws)
                    if ws.close_code is not None:
                        closed_code = ws.close_code
            except ConnectionClosed as exc:
                closed_code = exc.rcvd.code if exc.rcvd else None
                log.warning("%s: connection closed (%s)", link.role, closed_code)
            except (OSError, TimeoutError, InvalidHandshake) as exc:
                log.warning("%s: cannot connect to %s: %s", link.role, self.url, exc)
            except InvalidURI as exc:
                self._fatal = SimulatorError(f"bad server URL {self.url!r}: {exc}")
                self._finish("error")
                return
            finally:
                link.ws, link.welcomed, link.announced = None, False, False
                for fut in link.pongs.values():
                    fut.cancel()
                link.pongs.clear()

            if closed_code in FATAL_CLOSE:
                self._fatal = SimulatorError(
                    f"{link.role}: {FATAL_CLOSE[closed_code]} (close code {closed_code})"
                )
                self._finish("error")
                return
            if closed_code == CLOSE_REPLACED:
                log.warning("%s: another client took this connection's place; stopping", link.role)
                self._finish("replaced")
                return
            if self._done.is_set():
                return
            if self.result.session_ended is not None:
                if self.stop_after_session:
                    self._finish("session_ended")
                else:  # nothing more can happen in an ended session: idle until cancelled
                    await self._done.wait()
                return
            if link.had_welcome:
                failing_since, attempt, link.had_welcome = None, 0, False
            now = time.monotonic()
            failing_since = failing_since or now
            if now - failing_since > self.give_up_after_s:
                self._fatal = SimulatorError(
                    f"{link.role}: no connection to {self.url} for {self.give_up_after_s:.0f} s"
                )
                self._finish("error")
                return
            delay = min(BACKOFF_MAX_S, BACKOFF_MIN_S * 2**attempt) * (
                0.5 + self._backoff_rng.random()
            )
            attempt += 1
            self.result.reconnects += 1
            await asyncio.sleep(delay)

    async def _serve(self, link: _Link, ws: ClientConnection) -> None:
        await ws.send(
            Hello(
                version=PROTOCOL_VERSION, role=link.role, token=link.token, client=CLIENT_NAME
            ).model_dump_json()
        )
        sync_task: asyncio.Task | None = None
        keepalive = asyncio.create_task(self._keepalive(link))
        try:
            async for raw in ws:
                try:
                    message = SERVER_MESSAGE.validate_json(raw)
                except ValidationError as exc:
                    log.warning(
                        "%s: unreadable server message (%s): %.200s",
                        link.role,
                        exc.errors()[0]["msg"],
                        raw,
                    )
                    continue
                if isinstance(message, Welcome):
                    link.ws = ws
                    link.had_welcome = True
                    await self._on_welcome(link, message)
                    if sync_task is None:
                        sync_task = asyncio.create_task(self._clock_sync(link))
                else:
                    await self._dispatch(link, message)
                if self._done.is_set():
                    await ws.close()
                    return
        finally:
            for task in (sync_task, keepalive):
                if task is not None:
                    task.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await task

    async def _keepalive(self, link: _Link) -> None:
        """A ping whenever the link has sent nothing for KEEPALIVE_S (its pong is not awaited)."""
        while True:
            idle = time.monotonic() - link.last_sent
            if idle < KEEPALIVE_S:
                await asyncio.sleep(KEEPALIVE_S - idle)
                continue
            if not await link.send(Ping(id=link.next_ping_id(), t0=self.clock.now())):
                await asyncio.sleep(KEEPALIVE_S)  # not welcomed (yet): nothing to keep alive

    # ---------------------------------------------------------------------------- messages in

    async def _on_welcome(self, link: _Link, welcome: Welcome) -> None:
        if self.expected_time_scale is not None and welcome.time_scale != self.expected_time_scale:
            self._fatal = SimulatorError(
                f"the server runs at time scale {welcome.time_scale:g}, not "
                f"{self.expected_time_scale:g} (start it with serve --time-scale)"
            )
            self._finish("error")
            return
        self.clock.anchor(welcome.server_time, welcome.time_scale)
        link.welcomed = True
        # A restarted server has another clock: start the estimate afresh, from the welcome
        # until the first ping burst is back.
        link.estimator = ClockEstimator()
        if link is self.world_link:
            self._offset = welcome.server_time - self._server_moment()
            # In VR the grid is laid out afresh below (on this offset); in real mode it goes on,
            # and what this server's clock is to it comes with the first ping burst.
            self._grid_offset = None
            self._welcome_active = welcome.state.active
            self._welcome_paused = welcome.state.phase in ("prompting", "paused")
        state = welcome.state
        log.info(
            "%s: joined session %s (phase %s, task %s, time scale %g)",
            link.role,
            welcome.session_id,
            state.phase,
            state.task_index,
            welcome.time_scale,
        )
        if state.mode != self.mode and not self._mode_warned:
            self._mode_warned = True
            log.warning(
                "the session runs in %r mode but the simulator in %r mode", state.mode, self.mode
            )
        if (
            self._tracking_active is None
        ):  # the first welcome: did we see the session from its start?
            self._tracking_active = state.phase == "idle"
        if link is self.world_link:
            if await link.send(Announce(streams=list(STREAMS))):
                link.announced = True
            self._resume_world_from(state)
        await self._on_state(link, state)

    def _resume_world_from(self, state: SessionState) -> None:
        """After (re)connecting: line the world up with what the server says is going on."""
        in_task = state.phase in ("running", "prompting", "paused")
        if not in_task:
            self._task_active = False
            return
        if self.world.task_index != state.task_index or state.task_index in self._ended_tasks:
            # The welcome does not carry the task's start and goal; wait for the next task_started.
            log.warning(
                "joined during task %s without its task_started: waiting for the next task",
                state.task_index,
            )
            self._task_active = False
            return
        self._task_active = True
        self._pending_behaviours.clear()
        if state.behaviour and state.behaviour != self.world.behaviour:
            self.world.set_behaviour(state.behaviour)  # a switch we missed while disconnected
        paused = state.phase in ("prompting", "paused")
        if self.mode == "real":
            self.world.hold(paused)
            self._unhold_at = None
        else:
            # The world stood still while the link was down; it goes on from now if it runs.
            self._frozen = paused
            self._restart_steps(self._server_moment())
            self._realign(state, paused)
        self._queue_task_frames(self.clock.now())  # a restarted server's recording needs the map
        if self._goal_pending is None and state.task_index in self._goal_sent_for:
            # We reported the goal but the task still runs: the report may have been lost.
            self._goal_pending = GoalReachedMsg(task_index=state.task_index, t=self.clock.now())

    def _realign(self, state: SessionState, paused: bool) -> None:
        """VR, after a reconnect: the world stood still while the server ran on (or it ran past
        a pause that we never got). Compare active times and make up the difference."""
        if not self._tracking_active:
            return  # we joined mid-session and cannot add up the earlier tasks
        # The steps restart at the moment the welcome (and its state) left the server.
        ahead = self._active_before_task + round(self.world.time * NS_PER_S) - state.active
        self._overshoot = 0  # any earlier overshoot is part of the world's time already
        if abs(ahead) <= NS_PER_S // STEP_HZ:
            return
        log.info("realigning the world with the server: %+.3f s", ahead / NS_PER_S)
        if ahead < 0:
            self._fast_forward(-ahead)
        elif paused:
            self._overshoot = ahead  # waited out after the resume
        else:
            self._step_base += ahead  # stand still as long

    def _fast_forward(self, ns: int) -> None:
        """Step the world without frames (they belong to an interval the server did not get)."""
        for _ in range(min(ns * STEP_HZ // NS_PER_S, int(MAX_CATCH_UP_S * STEP_HZ))):
            self._apply_due_behaviours()
            self.world.step(1.0 / STEP_HZ)

    async def _on_state(self, link: _Link, state: SessionState) -> None:
        if state.phase == "ended":
            self.result.session_ended = self.result.session_ended or state.ended_reason or "ended"
            if self.stop_after_session:
                self._finish("session_ended")
            return
        if link is self.answer_link and state.prompt is not None:
            self._on_prompt(state.prompt)

    async def _dispatch(self, link: _Link, message: BaseModel) -> None:
        if isinstance(message, Pong):
            fut = link.pongs.pop(message.id, None)
            if fut is not None and not fut.done():
                fut.set_result((message, self.clock.now()))
        elif isinstance(message, StateMsg):
            await self._on_state(link, message.state)
        elif isinstance(message, ErrorMsg):
            self._on_error(link, message)
        elif isinstance(message, AnswerAck):
            self.result.acks_received += 1
            self.result.duplicate_acks += message.duplicate
            self._unacked.pop(message.prompt_id, None)
        elif isinstance(message, PromptClosedMsg):
            self._on_prompt_closed(message)
        elif isinstance(message, PromptOpen):
            if link is self.answer_link:
                self._on_prompt(message.prompt)
        elif isinstance(message, SessionEndedMsg):
            log.info("%s: session ended (%s)", link.role, message.reason)
            self.result.session_ended = message.reason
            if self.stop_after_session:
                self._finish("session_ended")
        elif link is self.world_link:
            await self._dispatch_world(message)
        elif isinstance(message, (LogMsg, WorldSnapshot)):
            pass  # console traffic
        else:
            log.debug("%s: ignoring %s", link.role, message.type)

    async def _dispatch_world(self, message: BaseModel) -> None:
        world = self.world
        if isinstance(message, TaskStartedMsg):
            self._catch_up_behaviour = message.t is not None  # the current behaviour comes next
            if (
                message.t is not None
                and self._task_active
                and message.task_index == world.task_index
            ):
                # The catch-up after a reconnect to the task the world is in: the welcome has
                # lined it up (_resume_world_from); starting it again would put the robot back
                # at the start and count the task's time twice.
                log.debug("task %d goes on after the reconnect", message.task_index)
                return
            log.info("task %d (%s) started", message.task_index, message.name)
            if world.task_index is not None:
                self._active_before_task += round(world.time * NS_PER_S)
            if message.t is not None:
                # Joined this task midway: the welcome's session active time (sent with this
                # catch-up, at the same moment) less the task's is what the earlier tasks had.
                self._tracking_active = self._welcome_active is not None
                if self._welcome_active is not None:
                    self._active_before_task = self._welcome_active - message.t
            world.start_task(
                message.task_index,
                (message.start.x, message.start.y, message.start.yaw),
                (message.goal.x, message.goal.y),
                active_s=0.0 if message.t is None else message.t / NS_PER_S,
            )
            self._task_active = True
            self._goal_pending = None
            self._frozen = False
            self._unhold_at = None
            self._pending_behaviours.clear()
            # A catch-up after a mid-task connect (`t` set) starts the world now, even if it
            # names the task's start (`due`): that lies long before the world was there.
            started = self._client_time(message.due if message.t is None else None)
            # A late-handled task_ended let the old task's steps run past this start: the new
            # task's frames begin after them (capture times never go back), and the world
            # makes up the interval without frames, so its active time stays the server's.
            behind = max(0, self._last_step_frame() - started)
            self._restart_steps(started + behind)
            self._joined_grid = message.t is not None and self._welcome_paused
            self._fast_forward(behind)
            self._queue_task_frames(started + behind)
        elif isinstance(message, BehaviourMsg):
            current = self._task_active and message.task_index == world.task_index
            catch_up, self._catch_up_behaviour = self._catch_up_behaviour, False
            if current and catch_up and message.behaviour == world.behaviour:
                # The catch-up's behaviour, which the world already shows (the welcome set it):
                # setting it again would plan it afresh (another way to spin, another wrong goal).
                log.debug("behaviour %s: already shown", message.behaviour)
            elif current:
                log.debug(
                    "behaviour %s at task time %.2f s (world %.2f s)",
                    message.behaviour,
                    message.t / NS_PER_S,
                    world.time,
                )
                # The world runs a little behind: switch when it reaches the switch's task time.
                self._pending_behaviours.append((message.t / NS_PER_S, message.behaviour))
                self._apply_due_behaviours()
            else:
                log.debug(
                    "behaviour for task %d ignored (current %s)",
                    message.task_index,
                    world.task_index,
                )
        elif isinstance(message, PauseMsg):
            self._pause_at(message.due - self._offset)
            log.debug(
                "paused (%s) at world task time %.3f s",
                message.prompt.id if message.prompt else message.reason,
                self.world.time,
            )
            await self._flush()  # what was captured before the pause goes out now
            if message.prompt is not None and self.answer_link is self.world_link:
                self._on_prompt(message.prompt)
        elif isinstance(message, ResumeMsg):
            self._resume_at(self._client_time(message.due))
        elif isinstance(message, TaskEndedMsg):
            log.info("task %d ended (%s)", message.task_index, message.reason)
            if message.task_index not in self._ended_tasks:
                self._ended_tasks.add(message.task_index)
                self.result.tasks_finished += 1
            if message.task_index == world.task_index:
                self._task_active = False
                self._goal_pending = None
                world.end_task()
            await self._flush()
        elif isinstance(message, (LogMsg, WorldSnapshot)):
            pass
        else:
            log.debug("world: ignoring %s", message.type)

    def _server_moment(self) -> int:
        """Client time at which the server most likely sent the message we are handling."""
        return self.clock.now() - self._one_way

    def _client_time(self, due: int | None) -> int:
        """Client time of a moment the server names (a task's start, a resume), else our best
        guess of when it sent the message. The server's moment keeps the world's active time
        the server's: a message we handle late (a busy machine) must not shift the world behind,
        or each later switch would show up late in what the participant saw."""
        return self._server_moment() if due is None else due - self._offset

    def _pause_at(self, at: int) -> None:
        """Stop the world's active time at client time `at` (the pause's due)."""
        if self._joined_grid:  # the catch-up's pause began before the world joined: it ran
            at = max(at, self._step_base)  # past nothing of the world's
            self._joined_grid = False
        if self._stepping() and not self.world.held:
            self._advance(at, max_steps=int(MAX_CATCH_UP_S * STEP_HZ))
            # The world stops on its step grid, short of `at` by less than a step, or past it
            # when the pause reached us late (a busy server). The resume shifts the grid by as
            # much, so that the world's active time stays the server's.
            self._overshoot = self._last_step_time() - at
            if self._overshoot > NS_PER_S // STEP_HZ:
                log.debug("the world ran %.3f s past the pause", self._overshoot / NS_PER_S)
        if self.mode == "real":
            self.world.hold(True)  # the robot stops; people and sensors go on
            self._unhold_at = None
        else:
            self._frozen = True

    def _resume_at(self, at: int) -> None:
        at += self._overshoot
        self._overshoot = 0
        if self.mode == "real":
            self._unhold_at = at
            self._apply_unhold(self._last_step_time())
        elif self._frozen:
            self._frozen = False
            self._restart_steps(at)  # the frozen interval is not simulated

    def _apply_due_behaviours(self) -> None:
        half_step = 0.5 / STEP_HZ
        while (
            self._pending_behaviours
            and self.world.time + half_step >= self._pending_behaviours[0][0]
        ):
            self.world.set_behaviour(self._pending_behaviours.pop(0)[1])

    def _apply_unhold(self, t: int) -> None:
        if self._unhold_at is not None and t >= self._unhold_at:
            self._unhold_at = None
            self.world.hold(False)

    def _on_error(self, link: _Link, error: ErrorMsg) -> None:
        self.result.errors_received += 1
        code = error.code.value
        self.result.error_codes[code] = self.result.error_codes.get(code, 0) + 1
        log.warning("%s: server error %s (%s): %s", link.role, code, error.ref, error.message)
        if code == "prompt_not_open" and error.ref == "answer":
            self._unacked.clear()  # the prompt closed without us: drop the answer, as the docs say
        elif code == "stale_task":
            self._goal_pending = None

    # ------------------------------------------------------------------------------- answering

    def _on_prompt(self, prompt: PromptMsg) -> None:
        if prompt.id in self._closed_prompts:
            return
        if prompt.id in self._unacked:  # reconnected mid-prompt: send the same answer again
            resend = asyncio.create_task(self.answer_link.send(self._unacked[prompt.id]))
            self._background.add(resend)  # keep a reference until it is done
            resend.add_done_callback(self._background.discard)
            return
        if prompt.id in self._answer_tasks:
            return
        self._answer_tasks[prompt.id] = asyncio.create_task(self._answer(prompt))

    async def _answer(self, prompt: PromptMsg) -> None:
        await asyncio.sleep(self.rater.think_time() / self.clock.scale)
        # The world stands still during the pause, so its last 8 s of active time are exactly
        # what the person saw before the prompt (in real mode the world link may only now
        # have caught up with the pause).
        recent = self.world.recent_behaviours(RATING_WINDOW_S)
        ratings = self.rater.rate([q.id for q in prompt.questions], recent, prompt.phase)
        answer = AnswerMsg(prompt_id=prompt.id, ratings=ratings, tapped_at=self.clock.now())
        self._unacked[prompt.id] = answer
        self.result.prompts_answered += 1
        if not await self.answer_link.send(answer):
            log.info("answer to %s waits for the reconnect", prompt.id)

    def _on_prompt_closed(self, message: PromptClosedMsg) -> None:
        if message.prompt_id in self._closed_prompts:
            return
        self._closed_prompts.add(message.prompt_id)
        if message.outcome != "answered":
            log.info("prompt %s closed without our answer (%s)", message.prompt_id, message.outcome)
            self._unacked.pop(message.prompt_id, None)
        task = self._answer_tasks.pop(message.prompt_id, None)
        if task is not None and not task.done():
            task.cancel()

    # -------------------------------------------------------------------------------- clock sync

    async def _clock_sync(self, link: _Link) -> None:
        """A burst of pings now and every CLOCK_RESYNC_S; report protocol.clocksync's estimate."""
        while True:
            probes = await ping_burst(link.send, self.clock.now, link.pongs, link.next_ping_id)
            if probes is None:
                return
            estimate = link.estimator.add_burst(probes) if probes else None
            if estimate is not None:
                if link is self.world_link:
                    self._one_way = max(0, estimate.rtt) // 2
                    self._set_offset(estimate.offset)
                log.debug(
                    "%s: clock offset %d ns, rtt %d ns, drift %.3f ppm",
                    link.role,
                    estimate.offset,
                    estimate.rtt,
                    estimate.drift_ppm,
                )
                await link.send(clock_report(estimate))
            await asyncio.sleep(CLOCK_RESYNC_S)

    def _set_offset(self, offset: int) -> None:
        """Take a new estimate of the world link's clock offset. A world stepping on a grid laid
        out with an older one moves to the new one, its active time kept the server's: before
        the first ping burst the offset is the welcome's, wrong by as long as the welcome took
        to be handled, and a task started then would otherwise lag (or lead) by as much."""
        self._offset = offset
        if self._grid_offset is None:  # the grid went on through a reconnect: this is its clock
            self._grid_offset = offset
            return
        shift = offset - self._grid_offset  # > 0: the grid started late
        if not self._stepping() or abs(shift) <= NS_PER_S // STEP_HZ:
            return  # a frozen world restarts on the new offset; within a step is the grid's
        log.debug("the world's clock offset moved by %+.3f s", shift / NS_PER_S)
        unhold = self._unhold_at
        if unhold is not None:  # real mode: the robot's moment to go on moves too
            unhold = self._unhold_at = unhold - shift
        if shift > 0:  # step the world on, without frames, from where it stands on the new grid
            held = shift  # the robot still waits through (part of) the interval
            if unhold is not None:
                held = min(shift, max(0, unhold - (self._last_step_time() - shift)))
            self._fast_forward(held)
            if held < shift and unhold is not None:
                self._apply_unhold(unhold)
                self._fast_forward(shift - held)
        else:
            self._step_base -= shift  # stand still as long
        self._grid_offset = offset

    # ------------------------------------------------------------------------ stepping, frames

    def _restart_steps(self, at: int) -> None:
        self._step_base, self._step_k = at, 0
        self._grid_offset = self._offset
        self._joined_grid = False

    def _last_step_frame(self) -> int:
        """The capture time of the latest step's frames (0 before any)."""
        return max(self._last_t[name] for name, _ in _EVERY_STEP)

    def _last_step_time(self) -> int:
        return self._step_base + self._step_k * NS_PER_S // STEP_HZ

    def _horizon(self) -> int:
        return self.clock.now() - int(HORIZON_S * NS_PER_S * self.clock.scale)

    def _stepping(self) -> bool:
        # In VR the world only moves while the server can see (and pause) it.
        connected = self.mode == "real" or self.world_link.announced
        return self._task_active and not self._frozen and self.clock.anchored and connected

    def _advance(self, until: int, max_steps: int = MAX_STEPS_PER_TICK) -> None:
        """Step the world up to client time `until`, queueing each step's frames."""
        world = self.world
        for _ in range(max_steps):
            k = self._step_k + 1
            t = self._step_base + k * NS_PER_S // STEP_HZ
            if t > until:
                break
            self._apply_unhold(t)
            self._apply_due_behaviours()
            world.step(1.0 / STEP_HZ)
            self._step_k = k
            for name, read in _EVERY_STEP:
                self._queue(name, t, read(world))
            if k % 2 == 0:
                for name, read in _EVERY_OTHER_STEP:
                    self._queue(name, t, read(world))
            if world.goal_reached and world.task_index not in self._goal_sent_for:
                self._goal_sent_for.add(world.task_index)
                self._goal_pending = GoalReachedMsg(task_index=world.task_index, t=t)
                self.result.goals_reached += 1
                log.info("goal of task %d reached", world.task_index)
        if max_steps == MAX_STEPS_PER_TICK:
            self._check_lag(until - self._last_step_time())

    def _check_lag(self, behind: int) -> None:
        """Warn once when the world stays behind the clock; a short stall (planning) catches up."""
        loop_time = asyncio.get_running_loop().time()
        if behind < NS_PER_S:
            self._lag_since = None
        elif self._lag_since is None:
            self._lag_since = loop_time
        elif loop_time - self._lag_since > LAG_WARN_S and not self._lag_warned:
            self._lag_warned = True
            log.warning(
                "the world cannot keep up with time scale %g: %.1f s behind",
                self.clock.scale,
                behind / NS_PER_S,
            )

    def _queue(self, stream: str, t: int, data: dict) -> None:
        # The map is queued again at a reconnect (at the clock's now) and then at the task's
        # start as the server tells it (a moment that may lie a little before): the later frame
        # must not be captured before the earlier one.
        t = self._last_t[stream] = max(t, self._last_t[stream])
        self._outbox.append({"stream": stream, "seq": self._seq[stream], "t": t, "data": data})
        self._seq[stream] += 1

    def _queue_task_frames(self, at: int) -> None:
        self._queue("occupancy", at, self.world.occupancy())
        self._queue("goal", at, self.world.goal())

    async def _stepper(self) -> None:
        loop = asyncio.get_running_loop()
        last_flush = loop.time()
        while not self._done.is_set():
            await asyncio.sleep(STEP_PERIOD_S)
            await asyncio.sleep(0)  # let a pause that just arrived be handled before we step
            if self._stepping():
                self._advance(self._horizon())
            if self._goal_pending is not None and self.world_link.announced:
                pending = self._goal_pending
                if await self.world_link.send(pending) and self._goal_pending is pending:
                    self._goal_pending = None
            if loop.time() - last_flush >= SEND_PERIOD_S or len(self._outbox) >= FRAMES_PER_BATCH:
                last_flush = loop.time()
                await self._flush()

    async def _flush(self) -> None:
        if not self._outbox:
            return
        frames, self._outbox = self._outbox, []
        link = self.world_link
        if not link.announced:
            self.result.frames_dropped += len(frames)
            log.debug("dropped %d frames: not connected", len(frames))
            return
        for start in range(0, len(frames), FRAMES_PER_BATCH):
            for text, chunk in _frames_messages(frames[start : start + FRAMES_PER_BATCH]):
                if await link.send(text):
                    for frame in chunk:
                        self.result.frames_sent[frame["stream"]] += 1
                else:
                    self.result.frames_dropped += len(chunk)
                    log.debug("dropped %d frames: the connection closed", len(chunk))


def _frames_messages(frames: list[dict]) -> list[tuple[str, list[dict]]]:
    """`frames` messages (JSON) of at most MAX_FRAMES_PER_MESSAGE frames, well under 2 MiB each."""
    if len(frames) > MAX_FRAMES_PER_MESSAGE:
        return _frames_messages(frames[:MAX_FRAMES_PER_MESSAGE]) + _frames_messages(
            frames[MAX_FRAMES_PER_MESSAGE:]
        )
    text = Frames.model_validate({"frames": frames}).model_dump_json()
    if len(frames) > 1 and len(text) > MAX_MESSAGE_BYTES * 3 // 4:
        half = len(frames) // 2
        return _frames_messages(frames[:half]) + _frames_messages(frames[half:])
    return [(text, frames)]


async def run_simulation(
    server_url: str,
    *,
    world_token: str,
    phone_token: str | None = None,
    mode: str = "vr",
    seed: int = 0,
    stop_after_session: bool = True,
    give_up_after_s: float = 60.0,
    time_scale: float | None = None,
) -> SimulationResult:
    """Stand in for SEAN and its participant until the session ends.

    `mode="real"` also connects as the phone (with `phone_token`) and answers there. With
    `stop_after_session=False` it does not return when the session ends but idles until cancelled.
    Raises SimulatorError when the server refuses a token or stays unreachable for give_up_after_s.
    """
    simulation = Simulation(
        server_url,
        world_token=world_token,
        phone_token=phone_token,
        mode=mode,
        seed=seed,
        stop_after_session=stop_after_session,
        give_up_after_s=give_up_after_s,
        time_scale=time_scale,
    )
    return await simulation.run()


# ------------------------------------------------------------------------------------------ CLI


def fetch_credentials(
    server: str, session_id: str, experimenter_token: str, timeout: float = 10.0
) -> dict:
    """GET /api/sessions/{id}/credentials: {"world_token", "phone_token", "join_url"}."""
    url = f"{http_base(server)}/api/sessions/{urllib.parse.quote(session_id, safe='')}/credentials"
    request = urllib.request.Request(
        url, headers={"Authorization": f"Bearer {experimenter_token}", "Accept": "application/json"}
    )
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # the server is local
    try:
        with opener.open(request, timeout=timeout) as response:
            return json.loads(response.read())
    except urllib.error.HTTPError as exc:
        detail = exc.read().decode("utf-8", "replace")[:200]
        raise SimulatorError(
            f"credentials for session {session_id}: HTTP {exc.code} {detail}"
        ) from None
    except (urllib.error.URLError, OSError) as exc:
        raise SimulatorError(f"cannot reach {url}: {exc}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--server",
        default="http://127.0.0.1:8000",
        help="the server's URL (http://HOST:PORT or ws://HOST:PORT/ws)",
    )
    parser.add_argument(
        "--session", help="the session id; needed to fetch credentials without --token"
    )
    parser.add_argument(
        "--token",
        help="the session's world (device) token; without it the credentials "
        "are fetched with SEAN_TOGETHER_EXPERIMENTER_TOKEN",
    )
    parser.add_argument("--phone-token", help="real mode: the participant's join token")
    parser.add_argument(
        "--mode",
        choices=("vr", "real"),
        default="vr",
        help="vr: the world answers the prompts; real: a second connection as the phone",
    )
    parser.add_argument("--seed", type=int, default=0, help="seeds the world and the participant")
    parser.add_argument(
        "--keep-running",
        action="store_true",
        help="do not exit when the session ends (until interrupted)",
    )
    parser.add_argument(
        "--time-scale",
        type=float,
        default=None,
        metavar="K",
        help="demos and tests: the speed the server was started with (serve "
        "--time-scale K); the simulator follows the server's clock and stops if "
        "it differs",
    )
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


async def cli(args: argparse.Namespace) -> int:
    world_token, phone_token = args.token, args.phone_token
    try:
        if world_token is None or (args.mode == "real" and phone_token is None):
            experimenter = os.environ.get("SEAN_TOGETHER_EXPERIMENTER_TOKEN")
            if not args.session or not experimenter:
                print(
                    "error: without --token, pass --session and set "
                    "SEAN_TOGETHER_EXPERIMENTER_TOKEN",
                    file=sys.stderr,
                )
                return 2
            credentials = await asyncio.to_thread(
                fetch_credentials, args.server, args.session, experimenter
            )
            world_token = world_token or credentials["world_token"]
            phone_token = phone_token or credentials.get("phone_token")
        result = await run_simulation(
            args.server,
            world_token=world_token,
            phone_token=phone_token,
            mode=args.mode,
            seed=args.seed,
            stop_after_session=not args.keep_running,
            time_scale=args.time_scale,
        )
    except SimulatorError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(result.as_dict()))
    else:
        sent = ", ".join(f"{name} {count}" for name, count in result.frames_sent.items())
        print(
            f"session ended: {result.session_ended or '-'}; "
            f"tasks finished {result.tasks_finished}, goals reached {result.goals_reached}; "
            f"prompts answered {result.prompts_answered}, acks {result.acks_received}; "
            f"errors {result.errors_received}; reconnects {result.reconnects}"
        )
        print(
            f"frames sent: {sent}; dropped {result.frames_dropped}; "
            f"simulated {result.simulated_s:.1f} s"
        )
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m clients.simulator.client", description=__doc__)
    add_arguments(parser)
    args = parser.parse_args(argv)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    try:
        return asyncio.run(cli(args))
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
