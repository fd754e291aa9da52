"""The adapter: one websocket to the server as the `robot` role, the executor, the ROS side.

The server's messages drive the executor (`executor.py`) and its effects go straight out to ROS
(`node.py`); the ROS callbacks feed the executor and the streams. Both threads (asyncio here, the
ROS executor's) go through one lock, so that effects leave in the order they were decided: a
pause's zero velocity cannot be overtaken by a stack command decided before it.

Times: the adapter's clock is Unix-epoch nanoseconds driven by the monotonic clock at the
server's time scale (1 in a study), synchronised with the server by `protocol.clocksync` as every
client is. A ROS header stamp becomes a client time through its age on ROS's own clock:
t = now - (ros_now - stamp), so with `use_sim_time` the stamps follow /clock and still map.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import random
import signal
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TextIO

from pydantic import ValidationError
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI

from clients.ros_adapter import convert
from clients.ros_adapter.executor import (
    Effect,
    Executor,
    Fault,
    Pose2D,
    ReportGoalReached,
    SendGoal,
    SetLight,
    StatusChanged,
    Velocity,
)
from clients.ros_adapter.params import Params
from protocol.client import AnchoredClock, clock_report, ping_burst, websocket_url
from protocol.clocksync import ClockEstimator
from protocol.messages import (
    MAX_FRAMES_PER_MESSAGE,
    PROTOCOL_VERSION,
    SERVER_MESSAGE,
    Announce,
    BehaviourMsg,
    ErrorMsg,
    Frames,
    GoalReachedMsg,
    Hello,
    PauseMsg,
    Pong,
    ResumeMsg,
    RobotStatusMsg,
    Role,
    SessionEndedMsg,
    SessionState,
    StateMsg,
    StreamInfo,
    StreamKind,
    TaskEndedMsg,
    TaskStartedMsg,
    Welcome,
)

log = logging.getLogger("sean_together.ros_adapter")

CLIENT_NAME = "sean-together-ros-adapter/0.1"
NS_PER_S = 1_000_000_000
SEND_PERIOD_S = 0.05
STATUS_PERIOD_S = 1.0
CLOCK_RESYNC_S = 10.0
MAX_STAMP_AGE_S = 5.0  # an older (or future) stamp comes from another clock: use the arrival
BACKOFF_MIN_S, BACKOFF_MAX_S = 0.25, 5.0
MAX_OUTBOX = 20_000
MATCH_CHECK_S = 0.5  # how often the outputs' subscriber counts are looked at
FATAL_CLOSE = {
    4400: "the server does not speak protocol version 1",
    4401: "the server refused the token",
    4403: "the token does not grant the robot role for this session",
}
CLOSE_REPLACED = 4409

STREAMS = {
    "robot_pose": StreamKind.ROBOT_POSE,
    "pedestrians": StreamKind.PEDESTRIANS,
    "map": StreamKind.OCCUPANCY,
    "goal": StreamKind.GOAL,
}


class AdapterError(Exception):
    """The adapter cannot go on: a refused token, an unreachable server, a bad parameter."""


@dataclass
class AdapterResult:
    session_ended: str | None = None
    stop_reason: str = ""
    tasks_started: int = 0
    goals_reached: int = 0
    pauses: int = 0
    faults: list[str] = field(default_factory=list)
    frames_sent: dict[str, int] = field(default_factory=lambda: dict.fromkeys(STREAMS, 0))
    frames_dropped: int = 0
    errors_received: dict[str, int] = field(default_factory=dict)
    reconnects: int = 0

    def as_dict(self) -> dict:
        return asdict(self)


class EventLog:
    """JSON lines of what the adapter heard and did, with the wall clock (for audits, the
    pause benchmark and the tests); writes from both threads."""

    def __init__(self, path: Path | None):
        self._file: TextIO | None = open(path, "a", buffering=1) if path else None
        self._lock = threading.Lock()

    def write(self, event: str, **fields) -> None:
        if self._file is None:
            return
        line = json.dumps({"wall_ns": time.time_ns(), "event": event, **fields})
        with self._lock:
            self._file.write(line + "\n")

    def close(self) -> None:
        if self._file is not None:
            self._file.close()


class Adapter:
    def __init__(
        self,
        server_url: str,
        token: str,
        params: Params,
        *,
        event_log: Path | None = None,
        give_up_after_s: float = 120.0,
        stop_after_session: bool = True,
        seed: int | None = None,
    ):
        try:
            self.url = websocket_url(server_url)
        except ValueError as exc:
            raise AdapterError(str(exc)) from None
        self.token = token
        self.params = params
        self.give_up_after_s = give_up_after_s
        self.stop_after_session = stop_after_session
        self.result = AdapterResult()
        self.clock = AnchoredClock()
        self.events = EventLog(event_log)
        self.executor = Executor(params)
        self._lock = threading.Lock()  # the executor, its effects and the stream state
        self._rng = random.Random(seed)
        self._ros = None  # RosSide, created in run() (it starts a thread)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread: int | None = None
        self._ws: ClientConnection | None = None
        self._welcomed = False
        self._send_lock = asyncio.Lock()
        self._wake = asyncio.Event()
        self._done = asyncio.Event()
        self._fatal: AdapterError | None = None
        self._estimator = ClockEstimator()
        self._ping_id = 0
        self._pongs: dict[int, asyncio.Future] = {}
        self._outbox: deque[dict] = deque()
        self._seq = dict.fromkeys(STREAMS, 0)
        self._last_frame_at: dict[str, float] = {}
        self._map: dict | None = None  # the latest `map` frame data, sent again per task
        self._goal_pending: GoalReachedMsg | None = None
        self._status_due = True
        self._warned: set[str] = set()

    # ------------------------------------------------------------------------------ lifecycle

    async def run(self) -> AdapterResult:
        from clients.ros_adapter.node import Callbacks, RosSide

        self._loop = asyncio.get_running_loop()
        self._loop_thread = threading.get_ident()
        signals = []
        for sig in (signal.SIGINT, signal.SIGTERM):  # a launch file's or systemd's stop
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                self._loop.add_signal_handler(sig, self._finish, "interrupted")
                signals.append(sig)
        self._ros = RosSide(
            self.params,
            Callbacks(
                stack_velocity=self._on_stack_velocity,
                pose=self._on_pose,
                people=self._on_people,
                map=self._on_map,
                frame_warning=self._on_frame_warning,
            ),
        )
        try:
            with self._lock:
                self._apply(self.executor.stop(time.monotonic()))  # hold until told to move
            tasks = [
                asyncio.create_task(self._connection_loop(), name="ros-adapter-link"),
                asyncio.create_task(self._control_loop(), name="ros-adapter-control"),
                asyncio.create_task(self._send_loop(), name="ros-adapter-send"),
            ]
            done_wait = asyncio.create_task(self._done.wait())
            try:
                await asyncio.wait([done_wait, *tasks], return_when=asyncio.FIRST_COMPLETED)
                for task in tasks:
                    if task.done() and not task.cancelled() and task.exception():
                        raise task.exception()
            finally:
                for task in [*tasks, done_wait]:
                    task.cancel()
                await asyncio.gather(*tasks, done_wait, return_exceptions=True)
        finally:
            with self._lock:  # whatever ended the run: the robot stands
                self._apply(self.executor.stop(time.monotonic()))
            self._ros.close()
            self.events.close()
            for sig in signals:
                self._loop.remove_signal_handler(sig)
        if self._fatal is not None:
            raise self._fatal
        return self.result

    def _finish(self, reason: str) -> None:
        if not self.result.stop_reason:
            self.result.stop_reason = reason
        self._done.set()

    async def _connection_loop(self) -> None:
        failing_since: float | None = None
        attempt = 0
        while not self._done.is_set():
            closed_code: int | None = None
            welcomed = False
            try:
                async with connect(self.url, open_timeout=10, max_size=8 * 2**20, proxy=None) as ws:
                    welcomed = await self._serve(ws)
                    closed_code = ws.close_code
            except ConnectionClosed as exc:
                closed_code = exc.rcvd.code if exc.rcvd else None
                log.warning("connection closed (%s)", closed_code)
            except (OSError, TimeoutError, InvalidHandshake) as exc:
                log.warning("cannot connect to %s: %s", self.url, exc)
            except InvalidURI as exc:
                self._fatal = AdapterError(f"bad server URL {self.url!r}: {exc}")
                self._finish("error")
                return
            finally:
                welcomed = welcomed or self._welcomed
                self._ws, self._welcomed = None, False
                for fut in self._pongs.values():
                    fut.cancel()
                self._pongs.clear()
            if self._done.is_set():
                return
            if closed_code in FATAL_CLOSE:
                self._fatal = AdapterError(f"{FATAL_CLOSE[closed_code]} (close code {closed_code})")
                self._finish("error")
                return
            if closed_code == CLOSE_REPLACED:
                log.warning("another robot client took this session's place; stopping")
                self._finish("replaced")
                return
            if self.result.session_ended is not None and self.stop_after_session:
                self._finish("session_ended")
                return
            if self.params.stop_on_disconnect:
                with self._lock:
                    self._apply(self.executor.stop(time.monotonic()))
            if welcomed:
                failing_since, attempt = None, 0
            now = time.monotonic()
            failing_since = failing_since or now
            if now - failing_since > self.give_up_after_s:
                self._fatal = AdapterError(
                    f"no connection to {self.url} for {self.give_up_after_s:.0f} s"
                )
                self._finish("error")
                return
            delay = min(BACKOFF_MAX_S, BACKOFF_MIN_S * 2**attempt) * (0.5 + self._rng.random())
            attempt += 1
            self.result.reconnects += 1
            await asyncio.sleep(delay)

    async def _serve(self, ws: ClientConnection) -> bool:
        await ws.send(
            Hello(
                version=PROTOCOL_VERSION, role=Role.ROBOT, token=self.token, client=CLIENT_NAME
            ).model_dump_json()
        )
        sync: asyncio.Task | None = None
        welcomed = False
        try:
            async for raw in ws:
                arrived = time.time_ns()
                try:
                    message = SERVER_MESSAGE.validate_json(raw)
                except ValidationError as exc:
                    log.warning(
                        "unreadable server message (%s): %.200s", exc.errors()[0]["msg"], raw
                    )
                    continue
                if isinstance(message, Welcome):
                    self._ws = ws
                    welcomed = True
                    await self._on_welcome(message)
                    if sync is None:
                        sync = asyncio.create_task(self._clock_sync())
                else:
                    self._dispatch(message, arrived)
                if self._done.is_set():
                    await ws.close()
                    break
        finally:
            if sync is not None:
                sync.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await sync
        return welcomed

    async def _send(self, message) -> bool:
        ws = self._ws
        if ws is None or not self._welcomed:
            return False
        text = message if isinstance(message, str) else message.model_dump_json()
        try:
            async with self._send_lock:
                await ws.send(text)
            return True
        except ConnectionClosed:
            return False

    # ------------------------------------------------------------------------ server messages

    async def _on_welcome(self, welcome: Welcome) -> None:
        self.clock.anchor(welcome.server_time, welcome.time_scale)
        self._estimator = ClockEstimator()  # a restarted server has another clock
        self._welcomed = True
        state = welcome.state
        log.info(
            "joined session %s as the robot (phase %s, task %s, time scale %g)",
            welcome.session_id,
            state.phase,
            state.task_index,
            welcome.time_scale,
        )
        self.events.write("welcome", phase=state.phase, task_index=state.task_index)
        infos = [
            StreamInfo(name=name, kind=kind, rate_hz=self._rate(name))
            for name, kind in STREAMS.items()
        ]
        await self._send(Announce(streams=infos))
        self._on_state(state)
        with self._lock:
            if self._map is not None:
                self._queue("map", self.clock.now(), self._map)
        self._status_due = True
        self._wake.set()

    def _rate(self, name: str) -> float | None:
        return {
            "robot_pose": self.params.streams.robot_pose_hz,
            "pedestrians": self.params.streams.people_hz,
        }.get(name)

    def _on_state(self, state: SessionState) -> None:
        now = time.monotonic()
        if state.phase == "ended":
            self.result.session_ended = self.result.session_ended or state.ended_reason or "ended"
            with self._lock:
                self._apply(self.executor.stop(now))
            if self.stop_after_session:
                self._finish("session_ended")
            return
        with self._lock:
            self._apply(
                self.executor.catch_up(
                    in_task=state.phase in ("running", "prompting", "paused"),
                    paused=state.phase in ("prompting", "paused"),
                    now=now,
                )
            )

    def _dispatch(self, message, arrived_ns: int) -> None:
        now = time.monotonic()
        if isinstance(message, Pong):
            fut = self._pongs.pop(message.id, None)
            if fut is not None and not fut.done():
                fut.set_result((message, self.clock.now()))
            return
        if isinstance(message, PauseMsg):
            with self._lock:
                self.events.write("pause", arrived_ns=arrived_ns)
                self._apply(self.executor.pause(now))
            self.result.pauses += 1
        elif isinstance(message, ResumeMsg):
            with self._lock:
                self.events.write("resume", arrived_ns=arrived_ns)
                self._apply(self.executor.resume(now))
        elif isinstance(message, BehaviourMsg):
            log.info("task %d: behaviour %s", message.task_index, message.behaviour)
            with self._lock:
                self.events.write(
                    "behaviour", task_index=message.task_index, behaviour=message.behaviour
                )
                self._apply(
                    self.executor.behaviour_changed(message.task_index, message.behaviour, now)
                )
        elif isinstance(message, TaskStartedMsg):
            self._on_task_started(message, now)
        elif isinstance(message, TaskEndedMsg):
            log.info("task %d ended (%s)", message.task_index, message.reason)
            with self._lock:
                self.events.write("task_ended", task_index=message.task_index)
                self._apply(self.executor.task_ended(message.task_index, now))
                if self._goal_pending and self._goal_pending.task_index == message.task_index:
                    self._goal_pending = None
        elif isinstance(message, SessionEndedMsg):
            log.info("session ended (%s)", message.reason)
            self.result.session_ended = message.reason
            with self._lock:
                self.events.write("session_ended", reason=message.reason)
                self._apply(self.executor.stop(now))
            if self.stop_after_session:
                self._finish("session_ended")
        elif isinstance(message, StateMsg):
            self._on_state(message.state)
        elif isinstance(message, ErrorMsg):
            self._on_error(message)
        else:
            log.debug("ignoring %s", message.type)

    def _on_task_started(self, message: TaskStartedMsg, now: float) -> None:
        start = Pose2D(message.start.x, message.start.y, message.start.yaw)
        goal = Pose2D(message.goal.x, message.goal.y, message.goal.yaw)
        with self._lock:
            self.events.write("task_started", task_index=message.task_index)
            self._apply(self.executor.task_started(message.task_index, start, goal, now))
            status = self.executor.status()
            at = self.clock.now()
            self._queue("goal", at, {"x": goal.x, "y": goal.y})
            if self._map is not None:
                self._queue("map", at, self._map)
        self.result.tasks_started += 1
        distance = status.distance_to_start
        log.info(
            "task %d (%s): start (%.2f, %.2f), goal (%.2f, %.2f); the robot is %s from the start",
            message.task_index,
            message.name,
            start.x,
            start.y,
            goal.x,
            goal.y,
            "?" if distance is None else f"{distance:.2f} m",
        )

    def _on_error(self, error: ErrorMsg) -> None:
        code = error.code.value
        self.result.errors_received[code] = self.result.errors_received.get(code, 0) + 1
        log.warning("server error %s (%s): %s", code, error.ref, error.message)
        if error.ref == "goal_reached" and code in ("stale_task", "not_allowed_now"):
            self._goal_pending = None

    # --------------------------------------------------------------------------- effects

    def _apply(self, effects: list[Effect]) -> None:
        """Carry out the executor's effects in order; the caller holds the lock."""
        ros = self._ros
        for effect in effects:
            if isinstance(effect, Velocity):
                ros.publish_velocity(effect)
                self.events.write("cmd_vel", linear=effect.linear, angular=effect.angular)
            elif isinstance(effect, SendGoal):
                ros.publish_goal(effect.pose)
                self.events.write("goal", x=effect.pose.x, y=effect.pose.y)
            elif isinstance(effect, SetLight):
                ros.publish_light(effect.red)
                self.events.write("light", red=effect.red)
            elif isinstance(effect, StatusChanged):
                self._status_due = True
                self._wake_soon()
            elif isinstance(effect, ReportGoalReached):
                log.info("goal of task %d reached", effect.task_index)
                self.result.goals_reached += 1
                t = self.clock.now() if self.clock.anchored else 0
                self._goal_pending = GoalReachedMsg(task_index=effect.task_index, t=t)
                self._wake_soon()
            elif isinstance(effect, Fault):
                log.error("%s", effect.message)
                self.result.faults.append(effect.message)
                self.events.write("fault", message=effect.message)

    def _wake_soon(self) -> None:
        loop = self._loop
        if loop is None:
            return
        if threading.get_ident() == self._loop_thread:
            self._wake.set()
        else:
            loop.call_soon_threadsafe(self._wake.set)

    # ---------------------------------------------------------------------------- ROS inputs

    def _client_time(self, stamp: int, received: int) -> int:
        """The client time of a ROS stamp (see the module's docstring)."""
        now = self.clock.now()
        t = convert.client_time(
            now, received, stamp, self.clock.scale, round(MAX_STAMP_AGE_S * NS_PER_S)
        )
        if t is None:
            if stamp > 0:
                self._warn_once(
                    "stamp",
                    "header stamps are %.1f s off ROS's clock: using "
                    "arrival times (use_sim_time must match the publisher's)",
                    (received - stamp) / NS_PER_S,
                )
            return now
        return t

    def _due(self, stream: str, rate_hz: float) -> bool:
        now = time.monotonic()
        last = self._last_frame_at.get(stream)
        if last is not None and now - last < 0.999 / rate_hz:
            return False
        self._last_frame_at[stream] = now
        return True

    def _on_stack_velocity(self, velocity: Velocity) -> None:
        with self._lock:
            self._apply(self.executor.stack_velocity(velocity, time.monotonic()))

    def _on_pose(self, pose: Pose2D, stamped) -> None:
        if not all(math.isfinite(v) for v in (pose.x, pose.y, pose.yaw)):
            self._warn_once("pose_nan", "a pose with NaN or infinity: dropped")
            return
        with self._lock:
            self._apply(self.executor.pose_update(pose))
            if self.clock.anchored and self._due("robot_pose", self.params.streams.robot_pose_hz):
                self._queue(
                    "robot_pose",
                    self._client_time(stamped.stamp, stamped.received),
                    {"x": pose.x, "y": pose.y, "yaw": pose.yaw},
                )

    def _on_people(self, people: list[Pose2D], stamped) -> None:
        if not self.clock.anchored or not self._due("pedestrians", self.params.streams.people_hz):
            return
        agents = [
            {"id": str(i), "x": p.x, "y": p.y, "yaw": p.yaw}
            for i, p in enumerate(people)
            if all(math.isfinite(v) for v in (p.x, p.y, p.yaw))
        ]
        with self._lock:
            self._queue(
                "pedestrians",
                self._client_time(stamped.stamp, stamped.received),
                {"agents": agents},
            )

    def _on_map(self, grid: dict, stamped) -> None:
        try:
            data = convert.occupancy(
                grid["resolution"],
                grid["width"],
                grid["height"],
                grid["origin"],
                grid["cells"],
                self.params.streams.map_max_cells,
            )
        except ValueError as exc:
            log.error("map on %s dropped: %s", self.params.topics.map, exc)
            return
        if data["width"] != grid["width"]:
            log.info(
                "the map (%d x %d) goes to the server at %.3f m per cell (%d x %d)",
                grid["width"],
                grid["height"],
                data["resolution"],
                data["width"],
                data["height"],
            )
        with self._lock:
            self._map = data
            if self.clock.anchored:
                self._queue("map", self.clock.now(), data)

    def _on_frame_warning(self, topic: str, frame_id: str) -> None:
        self._warn_once(
            f"frame:{topic}",
            "%s is in frame %r, not the map frame %r: positions are taken as map coordinates",
            topic,
            frame_id,
            self.params.frames.map,
        )

    def _warn_once(self, key: str, message: str, *args) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning(message, *args)

    def _queue(self, stream: str, t: int, data: dict) -> None:
        """A frame for the server; the caller holds the lock."""
        if len(self._outbox) >= MAX_OUTBOX:
            self._outbox.popleft()
            self.result.frames_dropped += 1
        self._outbox.append({"stream": stream, "seq": self._seq[stream], "t": t, "data": data})
        self._seq[stream] += 1

    # ------------------------------------------------------------------------------- loops

    async def _control_loop(self) -> None:
        period = 1.0 / self.params.motion.control_rate_hz
        matched = {"base": 0, "goal": 0, "light": 0}
        next_check = 0.0
        while True:
            await asyncio.sleep(period)
            now = time.monotonic()
            with self._lock:
                self._apply(self.executor.tick(now))
            if now < next_check:
                continue
            next_check = now + MATCH_CHECK_S
            counts = self._ros.subscribers()
            if counts != matched:
                self.events.write("subscribers", **counts)
                for output, count in counts.items():
                    if count != matched[output]:
                        log.info("%s: %d subscriber(s)", output, count)
                with self._lock:
                    if counts["goal"] > matched["goal"]:  # a stack that came late
                        self._apply(self.executor.stack_goal())
                    if counts["light"] > matched["light"]:
                        self._ros.publish_light(self.executor.status().light == "red")
                matched = counts

    async def _send_loop(self) -> None:
        loop = asyncio.get_running_loop()
        last_status = -math.inf
        while True:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wake.wait(), SEND_PERIOD_S)
            self._wake.clear()
            if not self._welcomed or self._estimator.estimate() is None:
                continue  # nothing with a client time before the first clock report
            if self._status_due or loop.time() - last_status >= STATUS_PERIOD_S:
                self._status_due = False
                last_status = loop.time()
                with self._lock:
                    status = self.executor.status()
                await self._send(RobotStatusMsg(t=self.clock.now(), **asdict(status)))
            pending = self._goal_pending
            if pending is not None and await self._send(pending):
                if self._goal_pending is pending:
                    self._goal_pending = None
            await self._flush()

    async def _flush(self) -> None:
        with self._lock:
            frames = list(self._outbox)
            self._outbox.clear()
        for start in range(0, len(frames), MAX_FRAMES_PER_MESSAGE // 2):
            chunk = frames[start : start + MAX_FRAMES_PER_MESSAGE // 2]
            text = Frames.model_validate({"frames": chunk}).model_dump_json()
            if await self._send(text):
                for frame in chunk:
                    self.result.frames_sent[frame["stream"]] += 1
            else:
                self.result.frames_dropped += len(chunk)

    def _next_ping_id(self) -> int:
        self._ping_id += 1
        return self._ping_id

    async def _clock_sync(self) -> None:
        while True:
            probes = await ping_burst(self._send, self.clock.now, self._pongs, self._next_ping_id)
            if probes is None:
                return
            estimate = self._estimator.add_burst(probes) if probes else None
            if estimate is not None:
                await self._send(clock_report(estimate))
                self.events.write("clock", offset=estimate.offset, rtt=estimate.rtt)
                self._wake.set()
            await asyncio.sleep(CLOCK_RESYNC_S)
