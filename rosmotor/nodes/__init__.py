"""
The ROS 2 nodes: thin rclpy shells around :mod:`rosmotor.core`.

Each module is an executable of the same name (``ros2 run rosmotor <name>``).
"""
