"""Foxglove's well-known message shapes (JSON encoding), so a recording opens in Foxglove usefully.

Our own pydantic models with Foxglove's field names; the MCAP schema *name* (`foxglove.Grid`, ...)
is what makes Foxglove's panels recognise a channel. Converters turn our frames into them. Every
message they make validates against the published JSON Schemas of the `@foxglove/schemas` npm
package, all required fields included (tests/test_foxglove_schemas.py checks it under Node).
"""

from __future__ import annotations

import base64
import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class _M(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Time(_M):
    sec: int = Field(ge=0)
    nsec: int = Field(ge=0, le=999_999_999)


class Vector3(_M):
    x: float
    y: float
    z: float


class Vector2(_M):
    x: float
    y: float


class Quaternion(_M):
    x: float
    y: float
    z: float
    w: float


class Pose(_M):
    position: Vector3
    orientation: Quaternion


class FrameTransform(_M):
    timestamp: Time
    parent_frame_id: str
    child_frame_id: str
    translation: Vector3
    rotation: Quaternion


class PosesInFrame(_M):
    timestamp: Time
    frame_id: str
    poses: list[Pose]


class PackedElementField(_M):
    name: str
    offset: int = Field(ge=0)
    type: Literal[0, 1, 2, 3, 4, 5, 6, 7, 8] = Field(
        description="foxglove.NumericType: 1 UINT8, 2 INT8, ... 7 FLOAT32, 8 FLOAT64"
    )


class Grid(_M):
    timestamp: Time
    frame_id: str
    pose: Pose
    column_count: int = Field(ge=0)
    cell_size: Vector2
    row_stride: int = Field(ge=0)
    cell_stride: int = Field(ge=0)
    fields: list[PackedElementField]
    data: str = Field(description="base64 of the packed cells, row-major")


class Log(_M):
    timestamp: Time
    level: Literal[0, 1, 2, 3, 4, 5] = Field(
        description="foxglove.LogLevel: 1 DEBUG, 2 INFO, 3 WARNING, 4 ERROR, 5 FATAL"
    )
    message: str
    name: str
    file: str = Field(description="Source file; empty: the line is a session event, not code.")
    line: int = Field(ge=0, description="Line in `file`; 0 with an empty `file`.")


SCHEMAS: dict[str, type[BaseModel]] = {
    "foxglove.FrameTransform": FrameTransform,
    "foxglove.PosesInFrame": PosesInFrame,
    "foxglove.Grid": Grid,
    "foxglove.Log": Log,
}
INFO, WARNING = 2, 3
MAP_FRAME = "map"


def time_of(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _yaw_quaternion(yaw: float) -> dict:
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}


def frame_transform(child: str, data: dict, at: int) -> dict:
    """A 2D pose in the map frame as a map -> child transform."""
    return {
        "timestamp": time_of(at),
        "parent_frame_id": MAP_FRAME,
        "child_frame_id": child,
        "translation": {"x": data["x"], "y": data["y"], "z": 0.0},
        "rotation": _yaw_quaternion(data["yaw"]),
    }


def poses_in_frame(agents: list[dict], at: int) -> dict:
    return {
        "timestamp": time_of(at),
        "frame_id": MAP_FRAME,
        "poses": [
            {
                "position": {"x": a["x"], "y": a["y"], "z": 0.0},
                "orientation": _yaw_quaternion(a["yaw"]),
            }
            for a in agents
        ],
    }


def grid(occupancy: dict, at: int) -> dict:
    """nav_msgs-style occupancy (-1 unknown, 0..100) as a one-byte-per-cell foxglove.Grid:
    0 free, 100 occupied, 255 unknown, so Foxglove's colour map shows free, walls and unknown."""
    cells = bytes(255 if v < 0 else min(v, 100) for v in occupancy["data"])
    origin = occupancy["origin"]
    return {
        "timestamp": time_of(at),
        "frame_id": MAP_FRAME,
        "pose": {
            "position": {"x": origin["x"], "y": origin["y"], "z": 0.0},
            "orientation": _yaw_quaternion(origin.get("yaw", 0.0)),
        },
        "column_count": occupancy["width"],
        "cell_size": {"x": occupancy["resolution"], "y": occupancy["resolution"]},
        "row_stride": occupancy["width"],
        "cell_stride": 1,
        "fields": [{"name": "occupancy", "offset": 0, "type": 1}],
        "data": base64.b64encode(cells).decode(),
    }


def log(message: str, at: int, *, name: str = "sean-together", level: int = INFO) -> dict:
    return {
        "timestamp": time_of(at),
        "level": level,
        "message": message,
        "name": name,
        "file": "",
        "line": 0,
    }
