"""The rclpy half of the adapter: subscriptions in, publishers out.

It owns a ROS context, one node and a single-threaded executor spinning in a thread of its own;
the subscription callbacks run there. Publishing is done from any thread (the adapter publishes a
pause's zero velocity from the websocket's thread, so that nothing queues in front of it).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

import rclpy
from geometry_msgs.msg import PoseArray, PoseStamped, PoseWithCovarianceStamped, Twist
from nav_msgs.msg import OccupancyGrid, Odometry
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import ColorRGBA

from clients.ros_adapter.convert import quaternion_from_yaw, stamp_to_ns, yaw_from_quaternion
from clients.ros_adapter.executor import Pose2D, Velocity
from clients.ros_adapter.params import Params

NODE_NAME = "sean_together_adapter"
CLOSE_ACK_S = 1.0  # at most this long, per output, for the subscribers to take the last message

# Latched, as Nav2's map_server publishes the map: a late subscriber still gets the last one.
LATCHED = QoSProfile(
    depth=1,
    history=HistoryPolicy.KEEP_LAST,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
    reliability=ReliabilityPolicy.RELIABLE,
)
COMMANDS = QoSProfile(
    depth=10, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE
)
RED, GREEN = (1.0, 0.0, 0.0, 1.0), (0.0, 1.0, 0.0, 1.0)


@dataclass(frozen=True)
class Stamped:
    """A message's header stamp and ROS's clock when it arrived (both ns, ROS time)."""

    stamp: int
    received: int


@dataclass
class Callbacks:
    stack_velocity: Callable[[Velocity], None]
    pose: Callable[[Pose2D, Stamped], None]
    people: Callable[[list[Pose2D], Stamped], None]
    map: Callable[[dict, Stamped], None]  # {resolution, width, height, origin, cells}
    frame_warning: Callable[[str, str], None]  # (topic, frame_id) not in the map frame


class RosSide:
    def __init__(self, params: Params, callbacks: Callbacks):
        self.params = params
        self._cb = callbacks
        self.context = rclpy.Context()
        # No ROS signal handlers: on Ctrl-C the adapter itself publishes the last zero velocity,
        # which rclpy's handler would prevent by shutting the context down first.
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        try:
            self.node = Node(
                NODE_NAME,
                context=self.context,
                parameter_overrides=[
                    Parameter("use_sim_time", Parameter.Type.BOOL, params.use_sim_time)
                ],
            )
        except Exception:
            rclpy.shutdown(context=self.context)
            raise
        topics, node = params.topics, self.node
        self._base = node.create_publisher(Twist, topics.base_cmd_vel, COMMANDS)
        self._goal = node.create_publisher(PoseStamped, topics.goal, COMMANDS)
        self._light = node.create_publisher(ColorRGBA, topics.light, LATCHED)
        node.create_subscription(Twist, topics.stack_cmd_vel, self._on_stack, COMMANDS)
        pose_type = Odometry if topics.pose_type == "odometry" else PoseWithCovarianceStamped
        node.create_subscription(pose_type, topics.pose, self._on_pose, qos_profile_sensor_data)
        node.create_subscription(PoseArray, topics.people, self._on_people, qos_profile_sensor_data)
        node.create_subscription(OccupancyGrid, topics.map, self._on_map, LATCHED)
        self._executor = SingleThreadedExecutor(context=self.context)
        self._executor.add_node(node)
        self._thread = threading.Thread(target=self._spin, name="ros-spin", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            self._executor.spin()
        except ExternalShutdownException:
            pass

    def close(self) -> None:
        # The last commands (the stop's zero velocity, the red light) reach the base before the
        # node goes: a reliable writer destroyed at once drops what its readers have not yet
        # acknowledged, and a loaded machine's base process may not have read them yet.
        for publisher in (self._base, self._light, self._goal):
            try:
                publisher.wait_for_all_acked(Duration(seconds=CLOSE_ACK_S))
            except Exception:  # noqa: BLE001 - closing goes on; the base's own timeout holds it
                pass
        self._executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        if self.context.ok():
            rclpy.shutdown(context=self.context)
        self._thread.join(timeout=2.0)

    # ------------------------------------------------------------------------------- time

    def now_ns(self) -> int:
        """ROS time: /clock with use_sim_time, the system clock otherwise."""
        return self.node.get_clock().now().nanoseconds

    def subscribers(self) -> dict[str, int]:
        """How many subscriptions each output has matched (DDS discovery can take seconds)."""
        return {
            "base": self._base.get_subscription_count(),
            "goal": self._goal.get_subscription_count(),
            "light": self._light.get_subscription_count(),
        }

    # -------------------------------------------------------------------------------- out

    def publish_velocity(self, velocity: Velocity) -> None:
        msg = Twist()
        msg.linear.x, msg.angular.z = float(velocity.linear), float(velocity.angular)
        self._base.publish(msg)

    def publish_goal(self, pose: Pose2D) -> None:
        msg = PoseStamped()
        msg.header.frame_id = self.params.frames.map
        msg.header.stamp = self.node.get_clock().now().to_msg()
        msg.pose.position.x, msg.pose.position.y = float(pose.x), float(pose.y)
        q = quaternion_from_yaw(pose.yaw)
        (
            msg.pose.orientation.x,
            msg.pose.orientation.y,
            msg.pose.orientation.z,
            msg.pose.orientation.w,
        ) = q
        self._goal.publish(msg)

    def publish_light(self, red: bool) -> None:
        msg = ColorRGBA()
        msg.r, msg.g, msg.b, msg.a = RED if red else GREEN
        self._light.publish(msg)

    # --------------------------------------------------------------------------------- in

    def _stamped(self, header) -> Stamped:
        return Stamped(stamp_to_ns(header.stamp.sec, header.stamp.nanosec), self.now_ns())

    def _check_frame(self, topic: str, frame_id: str) -> None:
        if frame_id and frame_id.lstrip("/") != self.params.frames.map:
            self._cb.frame_warning(topic, frame_id)

    def _on_stack(self, msg: Twist) -> None:
        self._cb.stack_velocity(Velocity(msg.linear.x, msg.angular.z))

    def _on_pose(self, msg: Odometry | PoseWithCovarianceStamped) -> None:
        self._check_frame(self.params.topics.pose, msg.header.frame_id)
        pose = msg.pose.pose
        q = pose.orientation
        self._cb.pose(
            Pose2D(pose.position.x, pose.position.y, yaw_from_quaternion(q.x, q.y, q.z, q.w)),
            self._stamped(msg.header),
        )

    def _on_people(self, msg: PoseArray) -> None:
        self._check_frame(self.params.topics.people, msg.header.frame_id)
        people = [
            Pose2D(
                p.position.x,
                p.position.y,
                yaw_from_quaternion(
                    p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w
                ),
            )
            for p in msg.poses
        ]
        self._cb.people(people, self._stamped(msg.header))

    def _on_map(self, msg: OccupancyGrid) -> None:
        self._check_frame(self.params.topics.map, msg.header.frame_id)
        info, origin = msg.info, msg.info.origin
        q = origin.orientation
        self._cb.map(
            {
                "resolution": info.resolution,
                "width": info.width,
                "height": info.height,
                "origin": (
                    origin.position.x,
                    origin.position.y,
                    yaw_from_quaternion(q.x, q.y, q.z, q.w),
                ),
                "cells": msg.data,
            },
            self._stamped(msg.header),
        )
