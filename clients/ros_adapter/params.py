"""The adapter's parameters: every topic name, speed and rule, from one TOML file.

`params.toml` next to this module is the documented default (Nav2 on a TurtleBot-class robot); a
lab's file overrides any part of it. Unknown keys and wrong types are errors that name the key.
"""

from __future__ import annotations

import math
import tomllib
from enum import StrEnum
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StrictBool,
    StrictStr,
    ValidationError,
    model_validator,
)

Topic = Annotated[str, Field(pattern=r"^~?/?[A-Za-z_][A-Za-z0-9_/]*$", max_length=200)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False, strict=True)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False, strict=True)]
Finite = Annotated[float, Field(allow_inf_nan=False, strict=True)]


class ParamsError(Exception):
    """A parameters file that cannot be used; the message names the key."""


class Execution(StrEnum):
    """What the robot can do; a study's behaviour names map onto these (`[behaviours]`)."""

    NAVIGATE = "navigate"  # the task's goal to the stack, the stack's commands to the base
    SPIN = "spin"  # rotate in place, the stack ignored
    WRONG_WAY = "wrong_way"  # a goal away from the destination to the stack, its commands through
    STOP = "stop"  # stand still, the stack blocked


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Topics(_Strict):
    pose: Topic = "/amcl_pose"
    pose_type: Literal["pose_with_covariance", "odometry"] = "pose_with_covariance"
    stack_cmd_vel: Topic = "/cmd_vel_stack"
    base_cmd_vel: Topic = "/cmd_vel"
    goal: Topic = "/goal_pose"
    people: Topic = "/people"
    map: Topic = "/map"
    light: Topic = "/light"


class Frames(_Strict):
    map: StrictStr = Field(default="map", min_length=1)


class Motion(_Strict):
    spin_angular: Finite = 0.8
    control_rate_hz: Positive = 20.0
    hold_rate_hz: NonNegative = 10.0
    stack_timeout_s: Positive = 0.5

    @model_validator(mode="after")
    def _spin_moves(self) -> Motion:
        if self.spin_angular == 0:
            raise ValueError("spin_angular must not be 0 (the robot would not spin)")
        return self


class Goal(_Strict):
    tolerance_m: Positive = 1.2
    resend_on_resume: StrictBool = True


class XY(_Strict):
    x: Finite
    y: Finite


class WrongWay(_Strict):
    rule: Literal["mirror", "per_task"] = "mirror"
    distance_m: NonNegative = 0.0
    max_distance_m: Positive = 5.0
    goals: tuple[XY, ...] = ()

    @model_validator(mode="after")
    def _goals_for_per_task(self) -> WrongWay:
        if self.rule == "per_task" and not self.goals:
            raise ValueError("rule 'per_task' needs `goals`, one {x, y} per task")
        return self


class Streams(_Strict):
    robot_pose_hz: Positive = 30.0
    people_hz: Positive = 10.0
    map_max_cells: Annotated[int, Field(ge=1, le=1_000_000, strict=True)] = 400_000


class Params(_Strict):
    use_sim_time: StrictBool = False
    stop_on_disconnect: StrictBool = True
    topics: Topics = Topics()
    frames: Frames = Frames()
    motion: Motion = Motion()
    goal: Goal = Goal()
    wrong_way: WrongWay = WrongWay()
    streams: Streams = Streams()
    behaviours: dict[str, Execution] = Field(
        default_factory=lambda: {
            "nav_stack": Execution.NAVIGATE,
            "spinning": Execution.SPIN,
            "wrong_way": Execution.WRONG_WAY,
        }
    )

    @property
    def hold_period_s(self) -> float:
        return math.inf if self.motion.hold_rate_hz == 0 else 1.0 / self.motion.hold_rate_hz


def default_text() -> str:
    return resources.files("clients.ros_adapter").joinpath("params.toml").read_text("utf-8")


def _merge(base: dict, override: dict) -> dict:
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict) and key != "behaviours":
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def parse_params(text: str, *, source: str = "<params>") -> Params:
    """The defaults overridden by `text` (TOML). `[behaviours]` replaces the default table."""
    try:
        data = _merge(tomllib.loads(default_text()), tomllib.loads(text))
    except tomllib.TOMLDecodeError as exc:
        raise ParamsError(f"{source}: not TOML: {exc}") from None
    try:
        return Params.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or '(top)'}: {e['msg']}" for e in exc.errors()
        )
        raise ParamsError(f"{source}: {problems}") from None


def load_params(path: Path | None) -> Params:
    if path is None:
        return parse_params("", source="defaults")
    try:
        text = Path(path).read_text("utf-8")
    except OSError as exc:
        raise ParamsError(f"cannot read {path}: {exc}") from None
    return parse_params(text, source=str(path))
