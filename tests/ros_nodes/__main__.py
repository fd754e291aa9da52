"""ROS 2 test nodes for the adapter's end-to-end test and benchmark, run as their own process:

    python -m tests.ros_nodes --log FILE base|planner|scene|listener ... [--start X Y YAW]

* `base`: a kinematic unicycle: integrates /cmd_vel at 50 Hz into nav_msgs/Odometry on /odom
  (frame `map`: here odometry is ground truth), logs every command and light it receives and every
  pose it publishes.
* `planner`: a minimal navigation stack: turns toward the latest /goal_pose and drives to it,
  publishing on /cmd_vel_stack at 20 Hz; it never publishes an exact zero (so a zero at the base
  is the adapter's), marks each command so that it is unique, logs it, and falls silent within
  0.05 m of the goal.
* `scene`: two people walking (geometry_msgs/PoseArray on /people, 10 Hz) and a 10 x 8 m map
  (nav_msgs/OccupancyGrid on /map, latched).
* `listener`: logs /cmd_vel arrivals only (for bench/robot_pause.py).

Each log line is JSON with `wall_ns` (the system clock). The process runs until SIGTERM/SIGINT.
Start it with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a ROS_DOMAIN_ID of its own.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import threading
import time

import rclpy
from geometry_msgs.msg import Pose, PoseArray, PoseStamped, Twist
from nav_msgs.msg import OccupancyGrid, Odometry
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import ColorRGBA

LATCHED = QoSProfile(
    depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE
)
RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


class Log:
    def __init__(self, path: str):
        self._file = open(path, "a", buffering=1)
        self._lock = threading.Lock()

    def write(self, event: str, **fields) -> None:
        with self._lock:
            self._file.write(
                json.dumps({"wall_ns": time.time_ns(), "event": event, **fields}) + "\n"
            )


def yaw_of(q) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


class Base(Node):
    RATE_HZ = 50.0

    def __init__(self, log: Log, start: tuple[float, float, float]):
        super().__init__("test_base")
        self.log = log
        self.x, self.y, self.yaw = start
        self.cmd = (0.0, 0.0)
        self.odom = self.create_publisher(Odometry, "/odom", RELIABLE)
        self.create_subscription(Twist, "/cmd_vel", self.on_cmd, RELIABLE)
        self.create_subscription(ColorRGBA, "/light", self.on_light, LATCHED)
        self.last = time.monotonic()
        self.create_timer(1.0 / self.RATE_HZ, self.step)

    def on_cmd(self, msg: Twist) -> None:
        self.cmd = (msg.linear.x, msg.angular.z)
        self.log.write("cmd", linear=msg.linear.x, angular=msg.angular.z)

    def on_light(self, msg: ColorRGBA) -> None:
        self.log.write("light", r=msg.r, g=msg.g)

    def step(self) -> None:
        now = time.monotonic()
        dt, self.last = now - self.last, now
        v, w = self.cmd
        self.x += v * math.cos(self.yaw) * dt
        self.y += v * math.sin(self.yaw) * dt
        self.yaw = math.atan2(math.sin(self.yaw + w * dt), math.cos(self.yaw + w * dt))
        msg = Odometry()
        msg.header.frame_id, msg.child_frame_id = "map", "base_link"
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.pose.pose.position.x, msg.pose.pose.position.y = self.x, self.y
        msg.pose.pose.orientation.z = math.sin(self.yaw / 2)
        msg.pose.pose.orientation.w = math.cos(self.yaw / 2)
        msg.twist.twist.linear.x, msg.twist.twist.angular.z = v, w
        self.odom.publish(msg)
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        self.log.write("odom", stamp=stamp, x=self.x, y=self.y, yaw=self.yaw)


class Planner(Node):
    SPEED, TURN, TOLERANCE = 0.6, 2.5, 0.05

    def __init__(self, log: Log):
        super().__init__("test_planner")
        self.log = log
        self.goal: tuple[float, float] | None = None
        self.pose: tuple[float, float, float] | None = None
        self.seq = 0
        self.out = self.create_publisher(Twist, "/cmd_vel_stack", RELIABLE)
        self.create_subscription(PoseStamped, "/goal_pose", self.on_goal, RELIABLE)
        self.create_subscription(Odometry, "/odom", self.on_odom, RELIABLE)
        self.create_timer(0.05, self.step)

    def on_goal(self, msg: PoseStamped) -> None:
        self.goal = (msg.pose.position.x, msg.pose.position.y)
        self.log.write("goal", x=self.goal[0], y=self.goal[1], frame=msg.header.frame_id)

    def on_odom(self, msg: Odometry) -> None:
        p = msg.pose.pose
        self.pose = (p.position.x, p.position.y, yaw_of(p.orientation))

    def step(self) -> None:
        if self.goal is None or self.pose is None:
            return
        x, y, yaw = self.pose
        dx, dy = self.goal[0] - x, self.goal[1] - y
        distance = math.hypot(dx, dy)
        if distance < self.TOLERANCE:
            return
        error = math.atan2(math.sin(math.atan2(dy, dx) - yaw), math.cos(math.atan2(dy, dx) - yaw))
        msg = Twist()
        msg.angular.z = max(-self.TURN, min(self.TURN, 4.0 * error)) or 1e-3
        msg.linear.x = self.SPEED * max(0.0, math.cos(error)) ** 4 if abs(error) < 1.2 else 0.0
        msg.linear.x = min(msg.linear.x, distance * 2.0) or 1e-3  # never an exact zero
        # A mark in the last digits (at most 1e-7 m/s) makes every command unique, so that the
        # base's log says which of the planner's commands reached it.
        self.seq += 1
        msg.linear.x += (self.seq % 100_000) * 1e-12
        self.out.publish(msg)
        self.log.write("out", linear=msg.linear.x, angular=msg.angular.z)


class Scene(Node):
    def __init__(self, log: Log):
        super().__init__("test_scene")
        self.log = log
        self.people = self.create_publisher(PoseArray, "/people", RELIABLE)
        self.map = self.create_publisher(OccupancyGrid, "/map", LATCHED)
        self.t0 = time.monotonic()
        self.publish_map()
        self.create_timer(0.1, self.publish_people)

    def publish_map(self) -> None:
        grid = OccupancyGrid()
        grid.header.frame_id = "map"
        grid.header.stamp = self.get_clock().now().to_msg()
        grid.info.resolution, grid.info.width, grid.info.height = 0.1, 100, 80
        grid.info.origin.position.x, grid.info.origin.position.y = -2.0, -4.0
        grid.info.origin.orientation.w = 1.0
        cells = [0] * (100 * 80)
        for col in range(100):  # walls along the long sides
            cells[col] = cells[79 * 100 + col] = 100
        for row in range(30, 50):  # a pillar
            for col in range(70, 74):
                cells[row * 100 + col] = 100
        cells[-5:] = [-1] * 5
        grid.data = cells
        self.map.publish(grid)
        self.log.write("map", width=100, height=80, resolution=0.1, occupied=cells.count(100))

    def publish_people(self) -> None:
        t = time.monotonic() - self.t0
        msg = PoseArray()
        msg.header.frame_id = "map"
        msg.header.stamp = self.get_clock().now().to_msg()
        for i, (cx, cy, r) in enumerate(((3.0, 2.0, 1.0), (1.0, -2.0, 1.5))):
            pose = Pose()
            angle = 0.5 * t + i
            pose.position.x, pose.position.y = cx + r * math.cos(angle), cy + r * math.sin(angle)
            heading = angle + math.pi / 2
            pose.orientation.z, pose.orientation.w = math.sin(heading / 2), math.cos(heading / 2)
            msg.poses.append(pose)
        self.people.publish(msg)
        self.log.write("people", n=len(msg.poses))


class Listener(Node):
    def __init__(self, log: Log):
        super().__init__("test_listener")
        self.log = log
        self.create_subscription(Twist, "/cmd_vel", self.on_cmd, RELIABLE)

    def on_cmd(self, msg: Twist) -> None:
        self.log.write("cmd", linear=msg.linear.x, angular=msg.angular.z)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("nodes", nargs="+", choices=("base", "planner", "scene", "listener"))
    parser.add_argument("--log", required=True)
    parser.add_argument("--start", nargs=3, type=float, default=(0.0, 0.0, 0.0))
    args = parser.parse_args()
    log = Log(args.log)
    rclpy.init()
    makers = {
        "base": lambda: Base(log, tuple(args.start)),
        "planner": lambda: Planner(log),
        "scene": lambda: Scene(log),
        "listener": lambda: Listener(log),
    }
    nodes = [makers[name]() for name in args.nodes]
    executor = SingleThreadedExecutor()
    for node in nodes:
        executor.add_node(node)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    log.write("ready", nodes=args.nodes)
    try:
        while not stop.is_set():
            executor.spin_once(timeout_sec=0.05)
    except ExternalShutdownException:
        pass
    finally:
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
