"""
The observer node shell shared by ii_observer and sm_observer.

On /plant/measurement y_k (and, for k > 0, /controller/torque u_{k-1}, plus
/plant/state x2(t_{k-1}) where the SM sign source needs it) it integrates its
state over [t_{k-1}, t_k] and publishes /<name>/estimate and /<name>/parameters.
Inputs are matched by header stamp, never by arrival order.
"""
from rosmotor import msgs
from rosmotor.core.loop import DivergenceError, make_observer
from rosmotor.nodes.base import RosmotorNode


class ObserverNode(RosmotorNode):
    """
    Thin shell around an observer component of :mod:`rosmotor.core.loop`.
    """

    def __init__(self, name, **kwargs):
        super().__init__(name, **kwargs)
        self.core = make_observer(name, self.cfg)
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
            try:
                if k:
                    j = k - 1
                    if j not in self.u or (needs_x2 and j not in self.x2):
                        return
                    self.core.advance(self.y.pop(j), self.u.pop(j), self.x2.pop(j, 0.0))
                xh1, xh2, th1, th2 = self.core.estimate(y)
            except DivergenceError as e:
                self.diverged(e)
                return
            stamp = self.clock_ticks.stamp(k)
            self.pub_est.publish(msgs.estimate(stamp, xh1, xh2))
            self.pub_par.publish(msgs.parameters(stamp, th1, th2))
            self.next = k + 1
