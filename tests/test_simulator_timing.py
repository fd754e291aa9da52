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
    Role,
    SessionState,
    TaskEndedMsg,
    TaskStartedMsg,
    Welcome,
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

    def anchor(self, server_time: int, scale: float) -> None:
        pass  # set by hand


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


def switch(behaviour: str, t: int, previous: str | None = None) -> BehaviourMsg:
    """Task 0's switch to `behaviour` at task active time `t`."""
    return BehaviourMsg(task_index=0, behaviour=behaviour, previous=previous, t=t)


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
    clock = ManualClock(T0 + late)
    sim, ws = connected_simulation(clock)

    async def session() -> None:
        await sim._dispatch_world(task_started(0, due=T0))
        await sim._dispatch_world(switch("nav_stack", 0))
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
        await sim._dispatch_world(switch("spinning", 40 * S, "nav_stack"))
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
    the world runs, or just after the first pause's resume was handled (in real mode, with the
    welcome's offset too low, while the robot still waits for its moment to go on). Either way
    the world has 36 s of active time at the first pause and 48 s at the second, as the
    server's schedule says, and was stepped through as much time as went by: no interval is
    simulated twice."""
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
    # VR: frozen through the pause; real: the people walked on through its 14 s.
    stepped = 48.0 if mode == "vr" else 62.0
    assert sim.world.total_time == pytest.approx(stepped, abs=2.5 / STEP_HZ)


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
    """A catch-up that names the task's start (`due`, which the message's schema allows
    beside `t`; today's server sends `t` alone) to a world that connects 20 s into the task:
    its steps begin now, not with 20 s of frames for an interval it was not in."""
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
    0.4 s late: it stepped task 0 on past its end. Task 1's steps begin after those, one
    capture time each (they used to be clamped onto task 0's last), and its world has the
    server's active time all the same."""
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
        await sim._dispatch_world(switch("nav_stack", 0))
        await sim._dispatch_world(switch("spinning", 40 * S, "nav_stack"))
        run_until(sim, clock, T0 + 45 * S)
        world = sim.world
        before = (world.rx, world.ry, world.ryaw, world.time, world.recent_behaviours(8.0))
        await sim._dispatch_world(task_started(0, due=None, t=45 * S))
        await sim._dispatch_world(switch("spinning", 40 * S, "nav_stack"))
        assert (world.rx, world.ry, world.ryaw, world.time, world.recent_behaviours(8.0)) == before
        assert sim._active_before_task == 0

    asyncio.run(session())


def test_a_world_that_joins_a_task_midway_shows_its_behaviour_at_once():
    """A world that first connects 45 s into a task (spinning since 40 s), after 30 s of
    earlier tasks, starts the task with the task's active time, so the catch-up's switch
    applies now, not 40 s later; the welcome's session active time gives it the earlier tasks'
    sum, so later reconnects can realign it."""
    clock = ManualClock(T0 + 45 * S)
    sim, _ = connected_simulation(clock)
    sim._tracking_active, sim._welcome_active = False, 75 * S  # a first welcome mid-session

    async def session() -> None:
        await sim._dispatch_world(task_started(0, due=None, t=45 * S))
        await sim._dispatch_world(switch("spinning", 40 * S, "nav_stack"))
        run_until(sim, clock, T0 + 47 * S)

    asyncio.run(session())
    assert sim.world.behaviour == "spinning"
    assert sim.world.time == pytest.approx(47.0 - HORIZON_S, abs=1.5 / STEP_HZ)
    assert sim._tracking_active is True
    assert sim._active_before_task == 30 * S


def welcome(server_time: int, active: int) -> Welcome:
    """A real-mode world's welcome, the session running task 0."""
    state = SessionState(
        session_id="s",
        mode="real",
        phase="running",
        task_index=0,
        task_count=1,
        behaviour="nav_stack",
        active=active,
        at=server_time,
    )
    return Welcome(
        role=Role.WORLD, session_id="s", time_scale=1.0, server_time=server_time, state=state
    )


@pytest.mark.parametrize("restarted", [False, True])
def test_a_real_mode_reconnect_keeps_the_worlds_steps_and_takes_the_next_estimate_as_its_clock(
    restarted,
):
    """Real mode, the offset known from ping bursts; at 20 s the world link reconnects and the
    welcome is handled 0.3 s late (its offset is 0.3 s low), to the same server or to one
    restarted with another clock (1,000 s ahead). The world stepped on through it; the next
    burst's estimate is that server's clock, not a correction of the world's steps: the world
    has 36 s of active time at a pause due at 36 s."""
    offset, late = 7 * S, 3 * S // 10
    jump = 1_000 * S if restarted else 0
    clock = ManualClock(T0 - offset)
    sim, _ = connected_simulation(clock, "real")
    sim._offset = sim._grid_offset = offset

    def client(server_time: int) -> int:
        return server_time - offset

    async def session() -> None:
        await sim._dispatch_world(task_started(0, due=T0))
        await sim._dispatch_world(switch("nav_stack", 0))
        run_until(sim, clock, client(T0 + 20 * S) + late)
        await sim._on_welcome(sim.world_link, welcome(T0 + 20 * S + jump, active=20 * S))
        run_until(sim, clock, client(T0 + 21 * S))
        sim._set_offset(offset + jump)  # the first burst on the new link
        run_until(sim, clock, client(T0 + 36 * S))
        await sim._dispatch_world(PauseMsg(reason="experimenter", due=T0 + 36 * S + jump))

    asyncio.run(session())
    assert sim.world.time == pytest.approx(36.0, abs=1.5 / STEP_HZ)


@pytest.mark.parametrize("mode", ["vr", "real"])
@pytest.mark.parametrize("paused", [True, False])
def test_a_world_that_joins_around_a_pause_goes_on_with_the_servers_active_time(mode, paused):
    """A pause is due at 36 s of active time, and a world first connects
    * 14 s into it (`paused`): the catch-up is the task at 36 s, the behaviour, and the pause
      with its due, long past. That pause ran past nothing of this world's, so the world goes
      on at the resume;
    * 0.2 s after its due, before the server's timer for it fired (late): the catch-up says
      running, at 36.2 s, and the pause that follows ran 0.2 s past its due on the world's
      steps, which the world waits out at the resume, as after any late pause.
    Either way the world has 48 s of active time 12 s after the resume."""
    joined = T0 + (50 * S if paused else 36 * S + S // 5)
    t = 36 * S if paused else 36 * S + S // 5
    resumed = T0 + 60 * S
    clock = ManualClock(joined)
    sim, _ = connected_simulation(clock, mode)
    sim._welcome_active, sim._welcome_paused = t, paused

    async def session() -> None:
        await sim._dispatch_world(task_started(0, due=None, t=t))
        await sim._dispatch_world(switch("nav_stack", 0))
        if not paused:
            run_until(sim, clock, joined + S // 20)  # the world steps on past the due
        await sim._dispatch_world(PauseMsg(reason="experimenter", due=T0 + 36 * S))
        run_until(sim, clock, resumed)
        await sim._dispatch_world(ResumeMsg(due=resumed))
        run_until(sim, clock, resumed + 12 * S)
        await sim._dispatch_world(PauseMsg(reason="experimenter", due=resumed + 12 * S))

    asyncio.run(session())
    assert sim.world.time == pytest.approx(48.0, abs=1.5 / STEP_HZ)


def test_a_switch_to_the_behaviour_shown_is_a_new_segment_even_when_handled_late():
    """A study may schedule a behaviour twice in a row. Its switch, handled after the world
    reached its time, starts a new segment (a new plan): only a catch-up's behaviour that the
    world already shows is left as it is."""
    clock = ManualClock(T0)
    sim, _ = connected_simulation(clock)

    async def session() -> None:
        await sim._dispatch_world(task_started(0, due=T0))
        await sim._dispatch_world(switch("spinning", 0))
        run_until(sim, clock, T0 + 40 * S + S // 5)  # the world is past 40 s
        await sim._dispatch_world(switch("spinning", 40 * S, "spinning"))
        run_until(sim, clock, T0 + 44 * S)

    asyncio.run(session())
    assert [name for name, _ in sim.world.recent_behaviours(8.0)] == ["spinning", "spinning"]
