"""The behaviour executor: what the robot does, as a pure state machine.

No ROS, no sockets, no clock reads: the shell (`node.py`) passes each event in with the current
time (seconds, any monotonic origin) and carries out the effects that come back, in order:
velocities for the base, goals for the navigation stack, the light, `goal_reached`, and a status
whenever the light or the behaviour changes (docs/robot.md).

The robot moves only while a task runs, unpaused, with a known behaviour. Everything else (before
the first task, between tasks, in a pause, after the session, after an unknown behaviour) is
"hold": a zero velocity at once, repeated at the hold rate, the stack's commands blocked, the
light red.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from clients.ros_adapter.params import Execution, Params


@dataclass(frozen=True)
class Pose2D:
    x: float
    y: float
    yaw: float = 0.0

    def distance_to(self, other: Pose2D) -> float:
        return math.hypot(other.x - self.x, other.y - self.y)


@dataclass(frozen=True)
class Velocity:
    """For the base: metres/s forward, radians/s counter-clockwise."""

    linear: float
    angular: float

    @property
    def is_zero(self) -> bool:
        return self.linear == 0 and self.angular == 0


ZERO = Velocity(0.0, 0.0)


@dataclass(frozen=True)
class SendGoal:
    """For the navigation stack."""

    pose: Pose2D


@dataclass(frozen=True)
class SetLight:
    red: bool


@dataclass(frozen=True)
class ReportGoalReached:
    task_index: int


@dataclass(frozen=True)
class Status:
    light: str  # "red" or "green"
    behaviour: str | None
    paused: bool
    task_index: int  # -1 before the first task
    distance_to_start: float | None
    distance_to_goal: float | None


@dataclass(frozen=True)
class StatusChanged:
    status: Status


@dataclass(frozen=True)
class Fault:
    """Something the operator must see (logged as an error by the shell)."""

    message: str


Effect = Velocity | SendGoal | SetLight | ReportGoalReached | StatusChanged | Fault


class UnknownBehaviours(Exception):
    def __init__(self, names: list[str], known: list[str]):
        self.names, self.known = names, known
        super().__init__(
            f"the study's behaviour(s) {', '.join(map(repr, names))} have no "
            f"execution in the adapter's [behaviours] (it knows "
            f"{', '.join(known)}); add them to the parameters file"
        )


def check_behaviours(params: Params, names: list[str]) -> None:
    """Raise UnknownBehaviours unless every name (a study's behaviours) has an execution."""
    unknown = [name for name in names if name not in params.behaviours]
    if unknown:
        raise UnknownBehaviours(unknown, sorted(params.behaviours))


def wrong_way_goal(params: Params, task_index: int, robot: Pose2D, goal: Pose2D) -> Pose2D:
    """Where `wrong_way` sends the stack (params.toml, [wrong_way])."""
    rule = params.wrong_way
    if rule.rule == "per_task":
        target = rule.goals[task_index % len(rule.goals)]
        return Pose2D(target.x, target.y)
    dx, dy = robot.x - goal.x, robot.y - goal.y
    norm = math.hypot(dx, dy)
    if norm < 1e-6:  # at the goal already: away means straight behind the robot
        dx, dy, norm = -math.cos(robot.yaw), -math.sin(robot.yaw), 1.0
    distance = min(rule.distance_m or norm, rule.max_distance_m)
    x, y = robot.x + dx / norm * distance, robot.y + dy / norm * distance
    return Pose2D(x, y, math.atan2(dy, dx))


class Executor:
    def __init__(self, params: Params):
        self.params = params
        self.task_index = -1
        self.start: Pose2D | None = None
        self.goal: Pose2D | None = None
        self.behaviour: str | None = None
        self.execution: Execution | None = None
        self.paused = False
        self.in_task = False
        self.pose: Pose2D | None = None
        self._goal_reported: set[int] = set()
        self._last_stack_at: float | None = None
        self._stack_live = False  # the last velocity the base got came from the stack
        self._last_command_at = -math.inf
        self._stack_goal: Pose2D | None = None  # the goal the stack was last sent
        self._light_red: bool | None = None
        self._status: Status | None = None

    # ------------------------------------------------------------------------------- queries

    @property
    def moving_allowed(self) -> bool:
        return self.in_task and not self.paused and self.execution not in (None, Execution.STOP)

    @property
    def passes_stack(self) -> bool:
        return self.moving_allowed and self.execution in (Execution.NAVIGATE, Execution.WRONG_WAY)

    def stack_goal(self) -> list[Effect]:
        """The stack's current goal again (for a stack that subscribed late), if it has one."""
        if (
            self.in_task
            and self._stack_goal is not None
            and self.execution in (Execution.NAVIGATE, Execution.WRONG_WAY)
        ):
            return [SendGoal(self._stack_goal)]
        return []

    def status(self) -> Status:
        known = self.task_index >= 0 and self.pose is not None
        return Status(
            light="green" if self.moving_allowed else "red",
            behaviour=self.behaviour,
            paused=self.paused,
            task_index=self.task_index,
            distance_to_start=self.pose.distance_to(self.start) if known and self.start else None,
            distance_to_goal=self.pose.distance_to(self.goal) if known and self.goal else None,
        )

    # ------------------------------------------------------------------------ server messages

    def task_started(
        self, task_index: int, start: Pose2D, goal: Pose2D, now: float
    ) -> list[Effect]:
        """A task begins (or is repeated to a robot that reconnected mid-task)."""
        same = task_index == self.task_index and self.in_task
        self.task_index, self.start, self.goal, self.in_task = task_index, start, goal, True
        if not same:
            self.behaviour, self.execution = None, None  # the first `behaviour` follows
        return self._settle(now)

    def behaviour_changed(self, task_index: int, name: str, now: float) -> list[Effect]:
        if task_index != self.task_index or not self.in_task:
            return [
                Fault(
                    f"behaviour {name!r} for task {task_index}, but the robot has task "
                    f"{self.task_index}: ignored"
                )
            ]
        effects: list[Effect] = []
        execution = self.params.behaviours.get(name)
        if execution is None:
            effects.append(
                Fault(
                    f"unknown behaviour {name!r}: the robot stops (the parameters' "
                    f"[behaviours] has {', '.join(sorted(self.params.behaviours))})"
                )
            )
        repeated = name == self.behaviour and execution == self.execution
        self.behaviour, self.execution = name, execution
        if not repeated:
            effects += self._enter(now)
        return effects + self._settle(now)

    def pause(self, now: float) -> list[Effect]:
        self.paused = True
        return self._settle(now)

    def resume(self, now: float) -> list[Effect]:
        was_paused, self.paused = self.paused, False
        effects = self._settle(now)
        if was_paused and self.params.goal.resend_on_resume:
            effects += self.stack_goal()  # the stack may have given up on it during the pause
        return effects + self._check_goal()

    def task_ended(self, task_index: int, now: float) -> list[Effect]:
        if task_index == self.task_index:
            self.in_task, self.behaviour, self.execution = False, None, None
        return self._settle(now)

    def stop(self, now: float) -> list[Effect]:
        """The session ended, or the server is out of reach: hold until told otherwise."""
        self.in_task, self.behaviour, self.execution = False, None, None
        return self._settle(now)

    def catch_up(self, *, in_task: bool, paused: bool, now: float) -> list[Effect]:
        """After a (re)connect, from the welcome's state; the task and behaviour come next."""
        self.paused = paused
        if not in_task:
            self.in_task, self.behaviour, self.execution = False, None, None
        return self._settle(now)

    # ------------------------------------------------------------------------------ ROS inputs

    def stack_velocity(self, velocity: Velocity, now: float) -> list[Effect]:
        """A command from the navigation stack: through to the base, or blocked."""
        if not self.passes_stack:
            return []
        self._last_stack_at = now
        self._stack_live = not velocity.is_zero
        return [self._command(velocity, now)]

    def pose_update(self, pose: Pose2D) -> list[Effect]:
        self.pose = pose
        return self._check_goal()

    def tick(self, now: float) -> list[Effect]:
        """Called at the control rate: spin, hold, and expire a silent stack's last command."""
        if self.moving_allowed and self.execution is Execution.SPIN:
            if now - self._last_command_at >= 1.0 / self.params.motion.control_rate_hz * 0.999:
                return [self._command(Velocity(0.0, self.params.motion.spin_angular), now)]
            return []
        if self.passes_stack:
            stale = (
                self._last_stack_at is None
                or now - self._last_stack_at >= self.params.motion.stack_timeout_s
            )
            if stale and self._stack_live:
                self._stack_live = False
                return [self._command(ZERO, now)]
            return []
        if now - self._last_command_at >= self.params.hold_period_s:
            return [self._command(ZERO, now)]
        return []

    # -------------------------------------------------------------------------------- internals

    def _command(self, velocity: Velocity, now: float) -> Velocity:
        self._last_command_at = now
        return velocity

    def _enter(self, now: float) -> list[Effect]:
        """Effects of starting the current execution (the task's goal or the wrong one)."""
        if not self.in_task or self.goal is None:
            return []
        if self.execution is Execution.NAVIGATE:
            self._stack_goal = self.goal
        elif self.execution is Execution.WRONG_WAY:
            robot = self.pose or self.start or self.goal
            self._stack_goal = wrong_way_goal(self.params, self.task_index, robot, self.goal)
        else:
            return []
        return [SendGoal(self._stack_goal)]

    def _settle(self, now: float) -> list[Effect]:
        """After any change of state: stop at once if the robot must not move; light; status."""
        effects: list[Effect] = []
        if not self.moving_allowed or self.execution is Execution.SPIN:
            self._stack_live, self._last_stack_at = False, None
        if not self.moving_allowed:
            effects.append(self._command(ZERO, now))  # first: nothing may delay the stop
        elif self.execution is Execution.SPIN:
            effects.append(self._command(Velocity(0.0, self.params.motion.spin_angular), now))
        red = not self.moving_allowed
        if red != self._light_red:
            self._light_red = red
            effects.append(SetLight(red))
        status = self.status()
        if self._status is None or (
            status.light,
            status.behaviour,
            status.paused,
            status.task_index,
        ) != (
            self._status.light,
            self._status.behaviour,
            self._status.paused,
            self._status.task_index,
        ):
            effects.append(StatusChanged(status))
        self._status = status
        return effects

    def _check_goal(self) -> list[Effect]:
        if (
            not self.in_task
            or self.paused
            or self.goal is None
            or self.pose is None
            or self.task_index in self._goal_reported
        ):
            return []
        if self.pose.distance_to(self.goal) <= self.params.goal.tolerance_m:
            self._goal_reported.add(self.task_index)
            return [ReportGoalReached(self.task_index)]
        return []
