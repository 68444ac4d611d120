"""
rosmotor: I&I and sliding-mode adaptive observers in a ROS 2 closed loop.

The paper's mathematics lives in :mod:`rosmotor.core` (plain numpy, no ROS);
the ROS 2 nodes in :mod:`rosmotor.nodes` are thin shells around it.
"""

__version__ = '0.1.0'
