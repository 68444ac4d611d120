"""
The lockstep skeleton: the product's graph with the math taken out.

The same nodes (clock -> plant -> both observers -> controller -> clock, and
optionally a recorder that only acknowledges ticks), the same topics, raw CDR
bytes, QoS, ``use_sim_time`` and spin loop (:func:`rosmotor.nodes.base.spin`)
as the product; each node matches its inputs by header stamp and publishes
pre-encoded messages with the tick's stamp. Its tick rate is the floor of a
tick of the product graph in the same layout. Run a set of its nodes in one
process with ``python -m rosmotor.bench.skeleton``.
"""
import argparse
import json
import os
import sys
import tempfile
import time

from rosmotor import config as config_mod
from rosmotor.bench import procs
from rosmotor.observers import registry
from rosmotor.wire import msgs

# The observers of the paper scenario (config/paper.yaml), as the product graph runs them.
_PAPER = config_mod.load()
OBSERVERS = tuple(_PAPER['controller']['observers'])
NODES = ('sim_clock', 'plant') + OBSERVERS + ('controller',)
RECORDER_WINDOW = 64
# A bound, not a wait: wait_for_all_acked returns once every subscriber has the data.
ACK_TIMEOUT_S = 120.0


def build(names, ticks, warm, recorder, sim_time):
    """
    Create the skeleton nodes ``names`` for a run of ``ticks`` ticks.
    """
    from rclpy.parameter import Parameter

    from rosmotor.nodes.base import LATCHED_QOS, PROGRESS_TOPIC, RosmotorNode

    overrides = [Parameter('use_sim_time', Parameter.Type.BOOL, bool(sim_time))]

    class Skeleton(RosmotorNode):
        """
        A skeleton node: parameters and spin loop of the product, no math.
        """

        def __init__(self, name):
            super().__init__(name, parameter_overrides=overrides)
            self.n = ticks
            self.next = 0
            self.tick = self.clock_ticks.tick
            self.stamp = self.clock_ticks.stamp
            self.pubs = []
            self.on_done = None

        def pub(self, topic, template, msgtype=msgs.JOINT_STATE):
            p = self.raw_pub(topic, msgtype)
            stamped, publish = msgs.restamper(template), p.publish
            self.pubs.append(p)

            def send(k):
                publish(stamped(self.stamp(k)))
            return send

        def sub(self, topic, store, msgtype=msgs.JOINT_STATE):
            tick, step = self.tick, self._step

            def callback(data):
                store.add(tick(msgs.stamp_of(data)))
                step()
            self.raw_sub(topic, msgtype, callback)

        def finish(self, k):
            self.next = k + 1
            if self.next == self.n:
                self.set_done()

        def set_done(self):
            self.done = True
            if self.on_done is not None:
                self.on_done()

    class Clock(Skeleton):
        """
        Publishes /clock t_k once every tick-k output it waits for is in.
        """

        def __init__(self):
            super().__init__('sim_clock')
            self.k = -1
            self.got = {}
            self.recorded = -1
            self.times = {}
            self.send = self.pub('/clock', msgs.encode_clock(0), msgs.CLOCK)
            waits = ['/controller/torque']
            for name in OBSERVERS:
                waits += list(msgs.observer_topics(name))
            self.full = (1 << len(waits)) - 1
            for bit, topic in enumerate(waits):
                self.raw_sub(topic, msgs.JOINT_STATE, self._marker(1 << bit))
            if recorder:
                self.raw_sub(PROGRESS_TOPIC, msgs.CLOCK, self._on_progress)

        def _marker(self, bit):
            tick = self.tick

            def callback(data):
                k = tick(msgs.stamp_of(data))
                self.got[k] = self.got.get(k, 0) | bit
                if k == self.k:
                    self._step()
            return callback

        def _on_progress(self, data):
            self.recorded = max(self.recorded, self.tick(msgs.stamp_of(data)))
            self._step()

        def _publish(self, k):
            self.k = k
            if k == 0 or k == warm:
                self.times[k] = time.perf_counter()
            self.send(k)

        def _step(self):
            while self.k >= 0 and not self.done and self.got.get(self.k, 0) == self.full:
                if self.k == self.n - 1:
                    self.times['end'] = time.perf_counter()
                    self.set_done()
                    return
                if recorder and self.recorded < self.k + 1 - RECORDER_WINDOW:
                    return
                del self.got[self.k]
                self._publish(self.k + 1)

        def poll(self):
            if self.k < 0:
                self._publish(0)
            self._step()

        def result(self):
            t = self.times
            return {'ticks': self.n, 'warm': warm, 'wall': t['end'] - t[0],
                    'steady_ticks_per_s': (self.n - warm) / (t['end'] - t[warm])}

    class Plant(Skeleton):
        """
        /plant/measurement and /plant/state at t_k once /clock t_k and u_{k-1} are in.
        """

        def __init__(self):
            super().__init__('plant')
            self.clock, self.torque = set(), set()
            self.send_y = self.pub('/plant/measurement', msgs.measurement(0, 0.0))
            self.send_x = self.pub('/plant/state', msgs.state(0, 0.0, 0.0))
            self.sub('/clock', self.clock, msgs.CLOCK)
            self.sub('/controller/torque', self.torque)

        def _step(self):
            while not self.done and self.next in self.clock:
                k = self.next
                if k:
                    if k - 1 not in self.torque:
                        return
                    self.torque.discard(k - 1)
                self.clock.discard(k)
                self.send_y(k)
                self.send_x(k)
                self.finish(k)

    class Observer(Skeleton):
        """
        Estimate and parameters at t_k from y_k, u_{k-1} (and x2(t_{k-1}) where needed).
        """

        def __init__(self, name):
            super().__init__(name)
            self.needs_x2 = registry.get(name).uses_true_state(_PAPER[name])
            self.y, self.u, self.x2 = set(), set(), set()
            est, par = msgs.observer_topics(name)
            self.send_est = self.pub(est, msgs.estimate(0, 0.0, 0.0))
            self.send_par = self.pub(par, msgs.parameters(0, 0.0, 0.0))
            self.sub('/plant/measurement', self.y)
            self.sub('/controller/torque', self.u)
            if self.needs_x2:
                self.sub('/plant/state', self.x2)

        def _step(self):
            while not self.done and self.next in self.y:
                k = self.next
                if k:
                    j = k - 1
                    if j not in self.u or (self.needs_x2 and j not in self.x2):
                        return
                    self.u.discard(j)
                    self.x2.discard(j)
                self.y.discard(k)
                self.send_est(k)
                self.send_par(k)
                self.finish(k)

    class Controller(Skeleton):
        """
        Torque and reference at t_k from y_k and the active observer's tick-k outputs.
        """

        def __init__(self):
            super().__init__('controller')
            self.y = set()
            self.est = {name: set() for name in OBSERVERS}
            self.par = {name: set() for name in OBSERVERS}
            self.active = OBSERVERS[0]
            self.send_u = self.pub('/controller/torque', msgs.torque(0, 0.0, self.active))
            self.send_r = self.pub('/controller/reference', msgs.reference(0, 0.0, 0.0))
            self.pub_active = self.raw_pub('/controller/active_observer', msgs.STRING,
                                           LATCHED_QOS)
            self.pubs.append(self.pub_active)
            self.sub('/plant/measurement', self.y)
            for name in OBSERVERS:
                est, par = msgs.observer_topics(name)
                self.sub(est, self.est[name])
                self.sub(par, self.par[name])

        def _step(self):
            est, par = self.est[self.active], self.par[self.active]
            while not self.done:
                k = self.next
                if k not in self.y or k not in est or k not in par:
                    return
                self.y.discard(k)
                est.discard(k)
                par.discard(k)
                if k == 0:
                    self.pub_active.publish(msgs.encode_string(self.active))
                self.send_u(k)
                self.send_r(k)
                self.finish(k)
                if k % 256 == 0:
                    for buf in list(self.est.values()) + list(self.par.values()):
                        buf.difference_update([j for j in buf if j <= k])

    class Recorder(Skeleton):
        """
        Holds every lockstep message of a tick, then reports progress (writes nothing).
        """

        def __init__(self):
            super().__init__('recorder')
            lockstep = [t for t in msgs.topics(OBSERVERS) if t.lockstep]
            self.rows = {}
            self.full = (1 << len(lockstep)) - 1
            self.send = self.pub(PROGRESS_TOPIC, msgs.encode_clock(0), msgs.CLOCK)
            for bit, t in enumerate(lockstep):
                self.raw_sub(t.name, t.msgtype, self._storer(1 << bit))
            self.raw_sub('/controller/active_observer', msgs.STRING, lambda data: None,
                         LATCHED_QOS)

        def _storer(self, bit):
            tick = self.tick

            def callback(data):
                k = tick(msgs.stamp_of(data))
                if k >= self.next:
                    self.rows[k] = self.rows.get(k, 0) | bit
                    self._step()
            return callback

        def _step(self):
            while not self.done and self.rows.get(self.next) == self.full:
                k = self.next
                del self.rows[k]
                self.send(k)
                self.finish(k)

    make = {'sim_clock': Clock, 'plant': Plant, 'controller': Controller,
            'recorder': Recorder}
    return [make[n]() if n in make else Observer(n) for n in names]


def spin_future(nodes):
    """
    Spin until every node is done, the event loop staying in C++.

    Uses ``EventsExecutor.spin_until_future_complete`` on a future the nodes
    complete when the last one is done; nodes are not polled (the clock
    publishes its first tick before the spin).
    """
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.task import Future
    ex = EventsExecutor()
    done = Future()

    def on_done():
        if all(n.done for n in nodes) and not done.done():
            done.set_result(True)
    for n in nodes:
        n.on_done = on_done
        ex.add_node(n)
    try:
        for n in nodes:
            if n.get_name() == 'sim_clock':
                n.poll()
        while not done.done() and rclpy.ok():
            ex.spin_until_future_complete(done, timeout_sec=0.5)
    finally:
        for n in nodes:
            ex.remove_node(n)


def child(names, ticks, warm, recorder, sim_time, result, spin_mode='loop',
          shared_clock=False):
    """
    Run the skeleton nodes ``names`` in this process until each has done its ticks.

    ``spin_mode`` ``loop`` is the product's :func:`rosmotor.nodes.base.spin`,
    ``future`` is :func:`spin_future`; ``shared_clock`` uses
    :func:`rosmotor.nodes.composed.share_time_source`.
    """
    import rclpy
    from rclpy.duration import Duration

    from rosmotor.nodes.base import spin
    rclpy.init()
    nodes = []
    try:
        nodes = build(names, ticks, warm, recorder, sim_time)
        if shared_clock and sim_time:
            from rosmotor.nodes.composed import share_time_source
            share_time_source(nodes)
        if spin_mode == 'future':
            spin_future(nodes)
        else:
            spin(nodes)
        # A node done with its ticks stays until its last messages are acknowledged: a
        # subscriber that lags on a loaded machine (the recorder sink, up to its window
        # behind) would never get them from a writer that is gone.
        for n in nodes:
            for p in n.pubs:
                if not p.wait_for_all_acked(Duration(seconds=ACK_TIMEOUT_S)):
                    print('skeleton: %s: %s not acknowledged by every subscriber within '
                          '%.0f s' % (n.get_name(), p.topic_name, ACK_TIMEOUT_S),
                          file=sys.stderr, flush=True)
        for n in nodes:
            if n.get_name() == 'sim_clock':
                with open(result, 'w') as f:
                    json.dump(n.result(), f)
    finally:
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown()
    return 0


def measure(composed, ticks, recorder=False, sim_time=True, spin_mode='loop',
            shared_clock=False, timeout=300.0):
    """
    Tick rate of the skeleton, in one process per node or all in one process.

    The rate is taken after the first tenth of the ticks (start-up and
    discovery excluded).

    Returns
    -------
    dict
        ``ticks``, ``warm``, ``wall`` (tick 0 to the end), ``steady_ticks_per_s``,
        ``processes`` and ``peak_rss_mb`` (largest process).
    """
    names = list(NODES) + (['recorder'] if recorder else [])
    groups = [names] if composed else [[n] for n in names]
    warm = max(1, ticks // 10)
    with tempfile.TemporaryDirectory(prefix='rosmotor-bench-') as tmp, \
            procs.leased_env() as (env, _):
        result = os.path.join(tmp, 'clock.json')
        ps, logs = {}, {}
        with procs.MemorySampler(lambda: {k: p.pid for k, p in ps.items()}) as mem:
            for group in groups:
                label = '+'.join(group) if not composed else 'composed'
                logs[label] = os.path.join(tmp, label + '.log')
                cmd = [sys.executable, '-m', 'rosmotor.bench.skeleton', ','.join(group),
                       '--ticks', str(ticks), '--warm', str(warm), '--result', result]
                cmd += ['--recorder'] if recorder else []
                cmd += [] if sim_time else ['--no-sim-time']
                cmd += ['--spin', spin_mode] + (['--shared-clock'] if shared_clock else [])
                ps[label] = procs.start(cmd, env, logs[label])
            try:
                procs.wait_all(ps, timeout, 'skeleton')
            except procs.BenchError as e:
                raise procs.BenchError('%s\n%s' % (e, '\n'.join(
                    '  %s:\n%s' % (k, procs.tail(v)) for k, v in logs.items())))
        with open(result) as f:
            out = json.load(f)
    out['processes'] = len(groups)
    out['peak_rss_mb'] = max(mem.peak_kb.values(), default=0) / 1024.0
    return out


def main(argv=None):
    """
    Entry point of one skeleton process.
    """
    p = argparse.ArgumentParser(prog='python -m rosmotor.bench.skeleton')
    p.add_argument('nodes', help='comma-separated node names (%s, recorder)'
                   % ', '.join(NODES))
    p.add_argument('--ticks', type=int, required=True)
    p.add_argument('--warm', type=int, default=1)
    p.add_argument('--recorder', action='store_true',
                   help='the clock waits for the recorder (window %d)' % RECORDER_WINDOW)
    p.add_argument('--no-sim-time', dest='sim_time', action='store_false')
    p.add_argument('--spin', choices=('loop', 'future'), default='loop',
                   help='loop: rosmotor.nodes.base.spin; future: spin_until_future_complete')
    p.add_argument('--shared-clock', action='store_true',
                   help='one TimeSource for every node of the process')
    p.add_argument('--result', default=os.devnull)
    a = p.parse_args(argv)
    return child(a.nodes.split(','), a.ticks, a.warm, a.recorder, a.sim_time, a.result,
                 a.spin, a.shared_clock)


if __name__ == '__main__':
    sys.exit(main())
