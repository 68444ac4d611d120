"""
plant: the mechanical system; publishes noisy position and ground truth each tick.

On /clock t_k (and, for k > 0, /controller/torque u_{k-1}) it integrates over
[t_{k-1}, t_k] with u held and publishes /plant/measurement and /plant/state.
"""
import sys

from rosmotor.core.loop import DivergenceError, Plant
from rosmotor.nodes.base import RosmotorNode, run_node
from rosmotor.wire import msgs


class PlantNode(RosmotorNode):
    """
    Thin shell around :class:`rosmotor.core.loop.Plant`.
    """

    def __init__(self, **kwargs):
        super().__init__('plant', **kwargs)
        self.core = Plant(self.cfg)
        self.next = 0            # next tick to compute
        self.clock_seen = -1     # latest tick announced on /clock
        self.torque = {}         # tick -> u
        self.foreign_clock = False   # said that another graph's clock was heard
        self.pub_y = self.raw_pub('/plant/measurement', msgs.JOINT_STATE)
        self.pub_x = self.raw_pub('/plant/state', msgs.JOINT_STATE)
        self.raw_sub('/clock', msgs.CLOCK, self._on_clock)
        self.raw_sub('/controller/torque', msgs.JOINT_STATE, self._on_torque)

    def _on_clock(self, data):
        k = self.clock_ticks.tick(msgs.decode_clock(data))
        if k > self.clock_seen + 1:
            # This graph's clock starts at tick 0 and moves one tick at a time, each
            # after this plant's output of the one before: a tick beyond the next is
            # another graph's clock (its history is transient-local). Stepping on it
            # would run this plant ahead of its own clock and feed that graph states
            # and measurements of this one.
            if not self.foreign_clock:
                self.foreign_clock = True
                self.get_logger().warning(
                    '/clock jumped from tick %d to %d: another graph\'s clock; not '
                    'stepping on it' % (self.clock_seen, k))
            return
        if k > self.clock_seen:
            self.clock_seen = k
        self._step()

    def _on_torque(self, data):
        stamp, _, _, effort = msgs.joint_values(data)
        self.torque[self.clock_ticks.tick(stamp)] = effort[0]
        self._step()

    def _step(self):
        while self.next <= self.clock_seen and not self.done:
            k = self.next
            u = 0.0
            if k:
                u = self.torque.pop(k - 1, None)
                if u is None:
                    return
            try:
                y = self.core.step(k, u)     # the plant's compiled step, the reference loop's
            except DivergenceError as e:
                self.diverged(e)
                return
            stamp = self.clock_ticks.stamp(k)
            self.pub_y.publish(msgs.measurement(stamp, y))
            self.pub_x.publish(msgs.state(stamp, self.core.x[0], self.core.x[1]))
            self.next = k + 1


def main(args=None):
    """
    Run the plant node.
    """
    return run_node(PlantNode, 'plant', __doc__, args)


if __name__ == '__main__':
    sys.exit(main())
