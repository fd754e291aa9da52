"""Conversions between ROS message fields and the wire's stream data; pure, no ROS imports."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    """The heading about +z (radians, counter-clockwise from +x) of an orientation."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quaternion_from_yaw(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by `yaw` about +z."""
    return 0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)


def stamp_to_ns(sec: int, nanosec: int) -> int:
    return sec * 1_000_000_000 + nanosec


def client_time(
    client_now: int, ros_now: int, stamp: int, scale: float, max_age_ns: int
) -> int | None:
    """The client time of a header `stamp`: its age on ROS's clock (`ros_now`, the system clock
    or /clock) taken off the client clock's `client_now`, at the client clock's rate `scale`.
    None when the stamp is unset or further than `max_age_ns` from ROS's clock either way (it
    comes from another clock): the caller then uses the arrival time."""
    age = ros_now - stamp
    if stamp <= 0 or abs(age) > max_age_ns:
        return None
    return client_now - round(age * scale)


def occupancy(
    resolution: float,
    width: int,
    height: int,
    origin: tuple[float, float, float],
    cells: Sequence[int],
    max_cells: int,
) -> dict:
    """`occupancy` stream data from a nav_msgs/OccupancyGrid, coarser if it has more than
    `max_cells` cells: each block of f x f cells becomes one, its most occupied (an unknown cell,
    -1, counts only when the whole block is unknown), so no obstacle disappears."""
    if len(cells) != width * height:
        raise ValueError(f"the map has {len(cells)} cells, not {width} x {height}")
    factor = 1
    while math.ceil(width / factor) * math.ceil(height / factor) > max_cells:
        factor += 1
    grid = np.asarray(cells, dtype=np.int16).reshape(height, width)
    if factor > 1:
        h, w = math.ceil(height / factor), math.ceil(width / factor)
        padded = np.full((h * factor, w * factor), -1, dtype=np.int16)
        padded[:height, :width] = grid
        grid = padded.reshape(h, factor, w, factor).max(axis=(1, 3))
        width, height, resolution = w, h, resolution * factor
    x, y, yaw = origin
    return {
        "resolution": resolution,
        "width": width,
        "height": height,
        "origin": {"x": x, "y": y, "yaw": yaw},
        "data": grid.ravel().tolist(),
    }
