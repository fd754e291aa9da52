"""The simulator's world keeps the server's active time when it handles messages late (a busy
machine): what the simulated participant rates is then what the server's schedule showed, and
the dataset's labels do not depend on the machine's load. The client's state machine is driven
message by message on a manual clock; its frames go to a connection that keeps them."""

from __future__ import annotations

import asyncio
import json

import pytest

from clients.simulator.client import HORIZON_S, STEP_HZ, Simulation
from protocol.messages import (
    BehaviourMsg,
    PauseMsg,
    Pose,
    ResumeMsg,
    TaskEndedMsg,
    TaskStartedMsg,
)
from protocol.study import default_study

S = 1_000_000_000
T0 = 1_000 * S  # server time of the task's start
STEP = S // STEP_HZ


class ManualClock:
    """AnchoredClock's interface, moved by hand."""

    anchored = True
    scale = 1.0

    def __init__(self, now: int):
        self._now = now

    def now(self) -> int:
        return self._now

    def set(self, now: int) -> None:
        self._now = now


class KeepingConnection:
    """Stands for the websocket: keeps every text the simulator sends."""

    def __init__(self) -> None:
        self.sent: list[str] = []

    async def send(self, text: str) -> None:
        self.sent.append(text)

    def frames(self, stream: str) -> list[int]:
        """The capture times of `stream`'s frames, in the order they were sent."""
        out = []
        for text in self.sent:
            message = json.loads(text)
            if message["type"] == "frames":
                out += [f["t"] for f in message["frames"] if f["stream"] == stream]
        return out


def connected_simulation(
    clock: ManualClock, mode: str = "vr"
) -> tuple[Simulation, KeepingConnection]:
    sim = Simulation(  # never connects: the test hands it the server's messages itself
        "http://127.0.0.1:1",
        world_token="w",
        phone_token="p" if mode == "real" else None,
        mode=mode,
        seed=3,
        stop_after_session=True,
    )
    sim.clock = clock
    ws = KeepingConnection()
    sim.world_link.ws, sim.world_link.welcomed, sim.world_link.announced = ws, True, True
    sim._tracking_active = True
    return sim, ws


def task_started(index: int, due: int, t: int | None = None) -> TaskStartedMsg:
    task = default_study().tasks[index]

    def pose(p) -> Pose:
        return Pose(x=p.x, y=p.y, yaw=p.yaw)

    return TaskStartedMsg(
        task_index=index, name=task.name, start=pose(task.start), goal=pose(task.goal), due=due, t=t
    )


def run_until(sim: Simulation, clock: ManualClock, until: int) -> None:
    """The stepper's work, every 10 ms of client time up to `until`."""
    while clock.now() < until:
        clock.set(min(until, clock.now() + S // 100))
        if sim._stepping():
            sim._advance(sim._horizon())


@pytest.mark.parametrize("late_s", [0.0, 0.4])
def test_late_handled_starts_and_resumes_keep_the_worlds_active_time_the_servers(late_s):
    """The paper's timing: nav_stack, the switch to spinning at 40 s of active time, pauses 4 s
    before and 8 s after it. Every task start and resume reaches the world `late_s` after the
    server's moment; the participant still saw 8 s of nav_stack at the first pause, 8 s of
    spinning at the second, and the frames carry the server's active time."""
    late = int(late_s * S)
    task = default_study().tasks[0]
    clock = ManualClock(T0 + late)
    sim, ws = connected_simulation(clock)

    async def session() -> None:
        def pose(p) -> Pose:
            return Pose(x=p.x, y=p.y, yaw=p.yaw)

        started = TaskStartedMsg(
            task_index=0, name=task.name, start=pose(task.start), goal=pose(task.goal), due=T0
        )
        await sim._dispatch_world(started)
        await sim._dispatch_world(
            BehaviourMsg(task_index=0, behaviour="nav_stack", previous=None, t=0)
        )
        # The first pause: due at 36 s of active time, handled on time.
        run_until(sim, clock, T0 + 36 * S)
        await sim._dispatch_world(PauseMsg(reason="experimenter", due=T0 + 36 * S))
        assert dict(sim.world.recent_behaviours(8.0)) == {
            "nav_stack": pytest.approx(8.0, abs=1.5 / STEP_HZ)
        }
        # 14 s later the server resumes; the switch comes at 40 s of active time.
        resumed = T0 + 50 * S
        clock.set(resumed + late)
        await sim._dispatch_world(ResumeMsg(due=resumed))
        await sim._dispatch_world(
            BehaviourMsg(task_index=0, behaviour="spinning", previous="nav_stack", t=40 * S)
        )
        # The second pause: 48 s of active time, 12 s after the resume.
        run_until(sim, clock, resumed + 12 * S)
        await sim._dispatch_world(PauseMsg(reason="experimenter", due=resumed + 12 * S))

    asyncio.run(session())
    shown = dict(sim.world.recent_behaviours(8.0))  # seconds per behaviour
    assert shown["spinning"] == pytest.approx(8.0, abs=1.5 / STEP_HZ), shown
    gaze = ws.frames("gaze")  # one frame per step: where the world's steps lie in time
    before = [t for t in gaze if t <= T0 + 36 * S]
    after = [t for t in gaze if t > T0 + 36 * S]
    assert before[0] == T0 + STEP  # the first step after the server's start, not ours
    assert after[0] == T0 + 50 * S + STEP  # likewise after the server's resume
    assert len(before) + len(after) == pytest.approx(48 * STEP_HZ, abs=2)


@pytest.mark.parametrize("mode", ["vr", "real"])
@pytest.mark.parametrize("error_s", [0.4, -0.4])
@pytest.mark.parametrize("corrected", ["running", "paused"])
def test_a_corrected_clock_offset_moves_the_worlds_steps_onto_the_servers_time(
    mode, error_s, corrected
):
    """The client's clock runs 7 s behind the server's. Until the first ping burst is back the
    offset is the welcome's, wrong by `error_s` (the welcome was handled late, or early: the
    sign is the test's), and the task starts on that estimate. The burst's estimate comes while
    the world runs, or during the first pause (in real mode after the resume was handled, while
    the robot still waits for its moment to go on). Either way the world has 36 s of active
    time at the first pause and 48 s at the second, as the server's schedule says."""
    offset, error = 7 * S, int(error_s * S)
    clock = ManualClock(T0 - offset)
    sim, _ = connected_simulation(clock, mode)
    sim._offset = sim._grid_offset = offset - error  # the welcome's estimate

    def client(server_time: int) -> int:
        return server_time - offset

    async def session() -> None:
        await sim._dispatch_world(task_started(0, due=T0))
        run_until(sim, clock, client(T0 + 10 * S))
        if corrected == "running":
            sim._set_offset(offset)
        run_until(sim, clock, client(T0 + 36 * S))
        await sim._dispatch_world(PauseMsg(reason="experimenter", due=T0 + 36 * S))
        if corrected == "running":  # else the world ran past the pause by the error, made up
            assert sim.world.time == pytest.approx(36.0, abs=1.5 / STEP_HZ)  # at the resume
        resumed = T0 + 50 * S
        run_until(sim, clock, client(resumed))
        await sim._dispatch_world(ResumeMsg(due=resumed))
        if corrected == "paused":
            run_until(sim, clock, client(resumed) + abs(error) // 2)
            sim._set_offset(offset)
        run_until(sim, clock, client(resumed + 12 * S))
        await sim._dispatch_world(PauseMsg(reason="experimenter", due=resumed + 12 * S))

    asyncio.run(session())
    assert sim.world.time == pytest.approx(48.0, abs=1.5 / STEP_HZ)


def test_a_resume_without_its_moment_steps_from_when_the_server_most_likely_sent_it():
    """An older server's resume carries no `due`: the world goes on from the moment the
    message left the server by the link's estimate (half the best round trip ago)."""
    clock = ManualClock(T0)
    sim, ws = connected_simulation(clock)
    sim._one_way = S // 50

    async def session() -> None:
        await sim._dispatch_world(task_started(0, due=T0))
        run_until(sim, clock, T0 + 10 * S)
        await sim._dispatch_world(PauseMsg(reason="experimenter", due=T0 + 10 * S))
        clock.set(T0 + 20 * S)
        await sim._dispatch_world(ResumeMsg())
        run_until(sim, clock, T0 + 22 * S)
        await sim._flush()

    asyncio.run(session())
    after = [t for t in ws.frames("gaze") if t > T0 + 10 * S]
    assert after[0] == T0 + 20 * S - S // 50 + STEP


def test_a_mid_task_catch_up_starts_the_world_when_it_joined_not_at_the_tasks_start():
    """A world that connects 20 s into a task gets the task's start (`due`) with its active
    time (`t`): its steps begin now, not with 20 s of frames for an interval it was not in."""
    clock = ManualClock(T0 + 20 * S)
    sim, ws = connected_simulation(clock)

    async def session() -> None:
        await sim._dispatch_world(task_started(0, due=T0, t=20 * S))
        run_until(sim, clock, T0 + 22 * S)
        await sim._flush()

    asyncio.run(session())
    gaze = ws.frames("gaze")
    assert gaze[0] == T0 + 20 * S + STEP
    assert len(gaze) == pytest.approx((2 - HORIZON_S) * STEP_HZ, abs=1)  # the steps lag by it


def test_a_late_handled_task_end_does_not_set_the_next_task_behind():
    """Task 0 ends and task 1 starts at the same server moment, but the end reaches the world
    0.4 s late: it stepped task 0 on past its end. Task 1's frames begin after those (capture
    times never go back), and its world has the server's active time all the same."""
    late = 4 * S // 10
    clock = ManualClock(T0)
    sim, ws = connected_simulation(clock)
    ended = T0 + 30 * S

    async def session() -> None:
        await sim._dispatch_world(task_started(0, due=T0))
        run_until(sim, clock, ended + late)
        await sim._dispatch_world(TaskEndedMsg(task_index=0, reason="goal"))
        await sim._dispatch_world(task_started(1, due=ended))
        run_until(sim, clock, ended + 10 * S)
        await sim._flush()

    asyncio.run(session())
    gaze = ws.frames("gaze")
    assert all(a < b for a, b in zip(gaze, gaze[1:]))  # one capture time per step
    task_1 = [t for t in gaze if t > ended + late]
    assert task_1[0] == ended + late + STEP
    assert sim.world.time == pytest.approx(10.0 - HORIZON_S, abs=1.5 / STEP_HZ)


def test_a_reconnected_worlds_catch_up_for_its_own_task_lets_it_go_on_where_it_was():
    """The world link drops 45 s into a task (spinning since 40 s) and comes back; the server's
    catch-up names the task and its behaviour. The robot stays where it is, with the spin it
    had, and the task's time is not counted twice."""
    clock = ManualClock(T0)
    sim, _ = connected_simulation(clock)

    async def session() -> None:
        await sim._dispatch_world(task_started(0, due=T0))
        await sim._dispatch_world(
            BehaviourMsg(task_index=0, behaviour="nav_stack", previous=None, t=0)
        )
        await sim._dispatch_world(
            BehaviourMsg(task_index=0, behaviour="spinning", previous="nav_stack", t=40 * S)
        )
        run_until(sim, clock, T0 + 45 * S)
        world = sim.world
        before = (world.rx, world.ry, world.ryaw, world.time, world.recent_behaviours(8.0))
        await sim._dispatch_world(task_started(0, due=None, t=45 * S))
        await sim._dispatch_world(
            BehaviourMsg(task_index=0, behaviour="spinning", previous="nav_stack", t=40 * S)
        )
        assert (world.rx, world.ry, world.ryaw, world.time, world.recent_behaviours(8.0)) == before
        assert sim._active_before_task == 0

    asyncio.run(session())


def test_a_world_that_joins_a_task_midway_shows_its_behaviour_at_once():
    """A world that first connects 45 s into a task (spinning since 40 s) starts the task with
    the task's active time, so the catch-up's switch applies now, not 40 s later."""
    clock = ManualClock(T0 + 45 * S)
    sim, _ = connected_simulation(clock)

    async def session() -> None:
        await sim._dispatch_world(task_started(0, due=None, t=45 * S))
        await sim._dispatch_world(
            BehaviourMsg(task_index=0, behaviour="spinning", previous="nav_stack", t=40 * S)
        )
        run_until(sim, clock, T0 + 47 * S)

    asyncio.run(session())
    assert sim.world.behaviour == "spinning"
    assert sim.world.time == pytest.approx(47.0 - HORIZON_S, abs=1.5 / STEP_HZ)
    assert sim._tracking_active is False  # the earlier active time is not the world's to add up
