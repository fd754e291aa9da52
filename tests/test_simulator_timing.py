"""The simulator's world keeps the server's active time when it handles messages late (a busy
machine): what the simulated participant rates is then what the server's schedule showed, and
the dataset's labels do not depend on the machine's load. The client's state machine is driven
message by message on a manual clock; its frames go to a connection that keeps them."""

from __future__ import annotations

import asyncio
import json

import pytest

from clients.simulator.client import STEP_HZ, Simulation
from protocol.messages import BehaviourMsg, PauseMsg, Pose, ResumeMsg, TaskStartedMsg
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


def connected_simulation(clock: ManualClock) -> tuple[Simulation, KeepingConnection]:
    sim = Simulation(  # never connects: the test hands it the server's messages itself
        "http://127.0.0.1:1",
        world_token="w",
        phone_token=None,
        mode="vr",
        seed=3,
        stop_after_session=True,
    )
    sim.clock = clock
    ws = KeepingConnection()
    sim.world_link.ws, sim.world_link.welcomed, sim.world_link.announced = ws, True, True
    sim._tracking_active = True
    return sim, ws


def run_until(sim: Simulation, clock: ManualClock, until: int) -> None:
    """The stepper's work, every 10 ms of client time up to `until`."""
    while clock.now() < until:
        clock.set(min(until, clock.now() + S // 100))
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
