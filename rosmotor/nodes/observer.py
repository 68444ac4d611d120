"""
The observer node: one shell for every registered observer plugin.

On /plant/measurement y_k (and, for k > 0, /controller/torque u_{k-1}, plus
/plant/state x2(t_{k-1}) where the observer needs the true state) it advances
the observer over [t_{k-1}, t_k] and publishes /<name>/estimate and
/<name>/parameters. Inputs are matched by header stamp, never by arrival order.

The executable ``observer`` runs any registered observer, named by the node
name: ``ros2 run rosmotor observer --ros-args -r __node:=ekf_observer``. An
executable named after an observer runs that one.
"""
import os
import sys

from rosmotor.core.loop import DivergenceError
from rosmotor.nodes.base import RosmotorNode, run_node
from rosmotor.observers import registry
from rosmotor.wire import msgs


class ObserverNode(RosmotorNode):
    """
    Thin shell around an observer plugin (:mod:`rosmotor.observers`).
    """

    def __init__(self, name, **kwargs):
        super().__init__(name, **kwargs)
        self.core = registry.make(name, self.cfg)
        self.next = 0
        self.y, self.u, self.x2 = {}, {}, {}
        est_topic, par_topic = msgs.observer_topics(name)
        self.pub_est = self.raw_pub(est_topic, msgs.JOINT_STATE)
        self.pub_par = self.raw_pub(par_topic, msgs.JOINT_STATE)
        self.raw_sub('/plant/measurement', msgs.JOINT_STATE, self._on_y)
        self.raw_sub('/controller/torque', msgs.JOINT_STATE, self._on_u)
        if self.core.needs_state:
            self.raw_sub('/plant/state', msgs.JOINT_STATE, self._on_state)

    def _on_y(self, data):
        stamp, position, _, _ = msgs.joint_values(data)
        self.y[self.clock_ticks.tick(stamp)] = position[0]
        self._step()

    def _on_u(self, data):
        stamp, _, _, effort = msgs.joint_values(data)
        self.u[self.clock_ticks.tick(stamp)] = effort[0]
        self._step()

    def _on_state(self, data):
        stamp, _, velocity, _ = msgs.joint_values(data)
        self.x2[self.clock_ticks.tick(stamp)] = velocity[0]
        self._step()

    def _step(self):
        needs_x2 = self.core.needs_state
        while not self.done:
            k = self.next
            y = self.y.get(k)
            if y is None:
                return
            y_prev = u_prev = 0.0
            x2_prev = None
            if k:
                j = k - 1
                if j not in self.u or (needs_x2 and j not in self.x2):
                    return
                y_prev, u_prev, x2_prev = self.y.pop(j), self.u.pop(j), self.x2.pop(j, None)
            try:
                # The observer's compiled step, the reference loop's.
                xh1, xh2, th1, th2 = self.core.tick(k, y_prev, u_prev, x2_prev, y)
            except DivergenceError as e:
                self.diverged(e)
                return
            stamp = self.clock_ticks.stamp(k)
            self.pub_est.publish(msgs.estimate(stamp, xh1, xh2))
            self.pub_par.publish(msgs.parameters(stamp, th1, th2))
            self.next = k + 1


def node_name(argv):
    """
    The observer an ``observer`` process runs: the ``__node`` remap, else the executable name.
    """
    args = argv[argv.index('--ros-args') + 1:] if '--ros-args' in argv else []
    for i, a in enumerate(args):
        rule = args[i + 1] if a in ('-r', '--remap') and i + 1 < len(args) else ''
        if rule.split(':', 1)[-1].startswith('__node:=') or rule.startswith('__node:='):
            return rule.rsplit(':=', 1)[1]
    return os.path.basename(argv[0]) if argv else ''


def main(args=None):
    """
    Run the observer node named by the ``__node`` remap or by the executable.
    """
    argv = sys.argv if args is None else args
    name = node_name(argv)
    if name not in registry.names() and ('-h' in argv or '--help' in argv):
        print('usage: observer [-h] --ros-args -r __node:=NAME [--params-file FILE]\n\n'
              'Runs the registered observer NAME (%s) as a node.'
              % ', '.join(registry.names()))
        return 0
    if name not in registry.names():
        print('observer: %s%s' % (registry.problem(name), '' if name in registry.broken() else
                                  '; name one with --ros-args -r __node:=NAME'),
              file=sys.stderr)
        return 2
    doc = (sys.modules[registry.get(name).__module__].__doc__ or '').strip() or __doc__
    return run_node(lambda **kw: ObserverNode(name, **kw), name, doc, argv)


if __name__ == '__main__':
    sys.exit(main())
