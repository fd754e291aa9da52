"""The ROS 2 adapter: makes a robot perform a sean-together session's schedule (docs/robot.md).

`executor` is the pure core (no ROS), `node` the rclpy shell, `link` the websocket client.
"""
