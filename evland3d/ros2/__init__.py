"""evland3d as a ROS 2 node (``evland3d ros2``; extra ``[ros2]``: rclpy and the message wheels from PyPI).

``frames`` turns ROS 2 messages into Frames (no rclpy needed: testable alone);
``node`` is the rclpy node that subscribes, runs the shipped onboard loop on
them and publishes its decisions.
"""
