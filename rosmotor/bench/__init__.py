"""
``rosmotor bench``: the benchmarks of the transport, the graph and the core.

Every measurement that calls ``rclpy.init()`` runs in a child process of its
own, on a ROS_DOMAIN_ID leased for it, localhost-only, under a timeout.
"""
