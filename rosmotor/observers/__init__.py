"""
Observers as plugins (SPEC section 7): the interface, the registry and rosmotor's own.

An observer is a class registered under the entry-point group
``rosmotor.observers``; the entry name is its node name. rosmotor's I&I, SM and
EKF observers register there like anyone else's. Plain Python and numpy: no ROS.
"""
