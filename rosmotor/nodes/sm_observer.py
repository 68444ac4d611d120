"""
sm_observer: the sliding-mode observer node.

Publishes /sm_observer/estimate (xh1, xh2) and /sm_observer/parameters (th1, th2)
each tick, from /plant/measurement and /controller/torque (and /plant/state
for the velocity sign, with velocity_sign_source: true_state).
"""
import sys

from rosmotor.nodes.base import run_node
from rosmotor.nodes.observer import ObserverNode


def make(**kwargs):
    """
    The sm_observer node.
    """
    return ObserverNode('sm_observer', **kwargs)


def main(args=None):
    """
    Run the sm_observer node.
    """
    return run_node(make, 'sm_observer', __doc__, args)


if __name__ == '__main__':
    sys.exit(main())
