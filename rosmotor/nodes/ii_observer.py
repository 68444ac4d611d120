"""
ii_observer: the Immersion-and-Invariance adaptive observer node.

Publishes /ii_observer/estimate (xh1, xh2) and /ii_observer/parameters (th1, th2)
each tick, from /plant/measurement and /controller/torque.
"""
import sys

from rosmotor.nodes.base import run_node
from rosmotor.nodes.observer import ObserverNode


def make(**kwargs):
    """
    The ii_observer node.
    """
    return ObserverNode('ii_observer', **kwargs)


def main(args=None):
    """
    Run the ii_observer node.
    """
    return run_node(make, 'ii_observer', __doc__, args)


if __name__ == '__main__':
    sys.exit(main())
