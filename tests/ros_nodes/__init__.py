"""ROS 2 test nodes (run with `python -m tests.ros_nodes`; see __main__.py)."""
