"""The adapter's conversions (pure), and use_sim_time against a real /clock publisher."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from clients.ros_adapter.convert import (
    client_time,
    occupancy,
    quaternion_from_yaw,
    yaw_from_quaternion,
)
from tests.ros_helpers import ros_domain

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("yaw", [0.0, 0.5, -1.2, math.pi - 1e-9, -math.pi + 1e-9, 3.0])
def test_yaw_survives_a_quaternion(yaw):
    assert yaw_from_quaternion(*quaternion_from_yaw(yaw)) == pytest.approx(yaw, abs=1e-12)


def test_a_small_map_goes_as_it_is():
    data = occupancy(0.05, 3, 2, (1.0, -2.0, 0.5), [0, 100, -1, 0, 0, 50], max_cells=6)
    assert data == {
        "resolution": 0.05,
        "width": 3,
        "height": 2,
        "origin": {"x": 1.0, "y": -2.0, "yaw": 0.5},
        "data": [0, 100, -1, 0, 0, 50],
    }


def test_a_large_map_is_coarser_and_keeps_every_obstacle():
    width, height = 5, 4
    cells = [0] * (width * height)
    cells[1 * width + 4] = 100  # an obstacle in a block's corner
    cells[3 * width + 0] = -1
    cells[2 * width + 0] = 0
    data = occupancy(0.1, width, height, (0.0, 0.0, 0.0), cells, max_cells=6)
    assert (data["width"], data["height"], data["resolution"]) == (3, 2, pytest.approx(0.2))
    assert data["data"] == [0, 0, 100, 0, 0, 0]  # a block with one known free cell is free
    unknown = occupancy(0.1, 2, 2, (0.0, 0.0, 0.0), [-1, -1, -1, -1], max_cells=1)
    assert unknown["data"] == [-1]


def test_a_map_with_the_wrong_cell_count_is_refused():
    with pytest.raises(ValueError, match="5 cells"):
        occupancy(0.1, 2, 2, (0.0, 0.0, 0.0), [0] * 5, max_cells=10)


def test_a_stamp_maps_through_its_age_on_the_ros_clock():
    second = 1_000_000_000
    # ROS time (here /clock, far from the client's epoch) says the stamp is 40 ms old.
    assert (
        client_time(50 * second, 1000 * second, 1000 * second - 40_000_000, 1.0, 5 * second)
        == 50 * second - 40_000_000
    )
    # A server at time scale 10: 40 ms of robot time are 400 ms of session time.
    assert (
        client_time(50 * second, 1000 * second, 1000 * second - 40_000_000, 10.0, 5 * second)
        == 50 * second - 400_000_000
    )
    assert client_time(50 * second, 1000 * second, 0, 1.0, 5 * second) is None  # unset
    assert client_time(50 * second, 1000 * second, 10 * second, 1.0, 5 * second) is None
    assert client_time(50 * second, 1000 * second, 1006 * second, 1.0, 5 * second) is None


SIM_CLOCK = textwrap.dedent("""
    import sys, time
    import rclpy
    from rosgraph_msgs.msg import Clock
    rclpy.init()
    node = rclpy.create_node("test_clock")
    pub = node.create_publisher(Clock, "/clock", 10)
    start = time.monotonic()
    while time.monotonic() - start < 20:
        sim = 1000.0 + (time.monotonic() - start)  # sim time starts at 1000 s
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = int(sim), int((sim % 1) * 1e9)
        pub.publish(msg)
        time.sleep(0.005)
""")


def test_with_use_sim_time_the_adapters_ros_clock_follows_clock(tmp_path, monkeypatch):
    """The rclpy side with use_sim_time reads /clock from another process (real DDS)."""
    from clients.ros_adapter.node import Callbacks, RosSide
    from clients.ros_adapter.params import parse_params

    domain = str(ros_domain(2))
    for name, value in (
        ("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST"),
        ("ROS_DOMAIN_ID", domain),
        ("ROS_LOG_DIR", str(tmp_path / "roslog")),
    ):
        monkeypatch.setenv(name, value)
    clock = subprocess.Popen([sys.executable, "-c", SIM_CLOCK], cwd=ROOT, env=dict(os.environ))
    ros = None
    try:

        def ignore(*_):
            return None

        ros = RosSide(
            parse_params("use_sim_time = true\n"), Callbacks(ignore, ignore, ignore, ignore, ignore)
        )
        deadline = time.monotonic() + 20
        while ros.now_ns() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        now = ros.now_ns()
        assert 1000 * 10**9 <= now < 1020 * 10**9, now
    finally:
        if ros is not None:
            ros.close()
        clock.terminate()
        clock.wait(timeout=10)
