"""
controller: the certainty-equivalent tracking controller.

On /plant/measurement y_k and the active observer's tick-k estimate and
parameters it publishes /controller/torque u_k (header.frame_id names the
observer used) and /controller/reference. ``active_observer`` may be changed
while the graph runs (``rosmotor param set /controller active_observer
NAME``): the change takes effect at the next tick and is published on
/controller/active_observer, so it is recorded. Before tick 0 it is refused:
the run starts with the configured observer, so the bag says how it began.
"""
import sys

from rcl_interfaces.msg import SetParametersResult

from rosmotor.core.loop import Controller, DivergenceError
from rosmotor.nodes.base import LATCHED_QOS, RosmotorNode, run_node
from rosmotor.wire import msgs


class ControllerNode(RosmotorNode):
    """
    Thin shell around :class:`rosmotor.core.loop.Controller`.
    """

    def __init__(self, **kwargs):
        super().__init__('controller', **kwargs)
        self.core = Controller(self.cfg)
        self.next = 0
        self.y = {}
        self.est = {name: {} for name in self.core.observers}
        self.par = {name: {} for name in self.core.observers}
        self.pub_u = self.raw_pub('/controller/torque', msgs.JOINT_STATE)
        self.pub_r = self.raw_pub('/controller/reference', msgs.JOINT_STATE)
        self.pub_active = self.raw_pub('/controller/active_observer', msgs.STRING, LATCHED_QOS)
        self.raw_sub('/plant/measurement', msgs.JOINT_STATE, self._on_y)
        for name in self.core.observers:
            est_topic, par_topic = msgs.observer_topics(name)
            self.raw_sub(est_topic, msgs.JOINT_STATE, self._store(self.est[name], 'velocity'))
            self.raw_sub(par_topic, msgs.JOINT_STATE, self._store(self.par[name], 'position'))
        self.gone = set()
        self.on_node_exit(self._on_node_exit)

    def _on_node_exit(self, name):
        if name not in self.core.observers or name in self.gone:
            return
        self.gone.add(name)
        if name != self.core.peek(self.next):
            self.get_logger().warning('standby observer %s ended' % name)
            return
        alive = [o for o in self.core.observers if o not in self.gone]
        if not alive:
            self.get_logger().error('active observer %s ended and no standby observer is '
                                    'running: ending the run at tick %d' % (name, self.next))
            self.exit_code = 4
            self.done = True
            RosmotorNode.failed = True
            return
        self.get_logger().warning('active observer %s ended: failing over to %s at tick %d'
                                  % (name, alive[0], self.next))
        self.core.request(alive[0])
        self._step()

    def _on_y(self, data):
        stamp, position, _, _ = msgs.joint_values(data)
        self.y[self.clock_ticks.tick(stamp)] = position[0]
        self._step()

    def _store(self, buf, field):
        index = {'position': 1, 'velocity': 2}[field]

        def callback(data):
            v = msgs.joint_values(data)
            buf[self.clock_ticks.tick(v[0])] = v[index]
            self._step()
        return callback

    def _validate(self, params):
        result = super()._validate(params)
        if result.successful and self.next == 0 and any(p.name == 'active_observer'
                                                        for p in params):
            # A swap before tick 0 would leave no trace in the bag: it would look as if the
            # run had been configured so.
            return SetParametersResult(successful=False, reason=(
                'the run has not reached tick 0 yet: active_observer can change once the '
                'graph runs (to start with another observer, set controller.active_observer '
                'or controller.swap_schedule in the configuration)'))
        return result

    def on_parameter(self, name, value):
        if name == 'active_observer' and value != self.core.active:
            self.get_logger().info('active observer -> %s from the next tick' % value)
            self.core.request(value)

    def _step(self):
        while not self.done:
            k = self.next
            want = self.core.peek(k)
            if want in self.gone:
                alive = [o for o in self.core.observers if o not in self.gone]
                if not alive:
                    return
                self.core.request(alive[0])
                want = alive[0]
            if k not in self.y or k not in self.est[want] or k not in self.par[want]:
                return
            active, changed = self.core.select(k)
            y = self.y.pop(k)
            xh2 = self.est[active].pop(k)[0]
            th1, th2 = self.par[active].pop(k)
            ref = self.core.reference(k)
            try:
                u = self.core.torque(k, y, (y, xh2, th1, th2), ref)
            except DivergenceError as e:
                self.diverged(e)
                return
            stamp = self.clock_ticks.stamp(k)
            if changed or k == 0:
                self.pub_active.publish(msgs.encode_string(active))
            self.pub_u.publish(msgs.torque(stamp, u, active))
            self.pub_r.publish(msgs.reference(stamp, ref[0], ref[1]))
            self.next = k + 1
            if k % 256 == 0:
                # Standby estimates are never consumed: drop the ticks already past.
                for buf in list(self.est.values()) + list(self.par.values()):
                    for old in [j for j in buf if j <= k]:
                        del buf[old]


def main(args=None):
    """
    Run the controller node.
    """
    return run_node(ControllerNode, 'controller', __doc__, args)


if __name__ == '__main__':
    sys.exit(main())
