"""
Replay of recorded bags over DDS.

:func:`publish` plays a bag's topics tick by tick on /clock. :func:`reestimate`
starts a fresh observer node and drives it in lockstep with the recorded
/plant/measurement, /controller/torque (and /plant/state where the SM sign
source needs it), recording what it publishes: with the recorded parameters it
reproduces the recorded estimates exactly; with others it answers "what would
this observer have estimated on this very data?".
"""
import copy
import math
import os
import signal
import tempfile
import time

from rosmotor import config as config_mod, signals
from rosmotor.core.loop import Clock
from rosmotor.graph import domains, processes
from rosmotor.wire import msgs
from rosmotor.wire.bag import BagError, BagWriter, check_bag_path, read_raw, run_info


def _load(path):
    run = run_info(path)
    raw = read_raw(path)
    cfg = run['config']
    observers = [run['observer']] if 'replay_of' in run else cfg['controller']['observers']
    lockstep = [t.name for t in msgs.topics(observers) if t.lockstep]
    n = min(len(raw.get(t, [])) for t in lockstep)
    if n == 0:
        raise BagError('bag %s: holds no complete tick' % path)
    return run, raw, cfg, n


class _Session:
    """
    rclpy in a private context, localhost-only, on a domain of its own.
    """

    def __enter__(self):
        import rclpy
        from rclpy.context import Context
        domains.ensure_localhost()
        try:
            self.lease = domains.GraphDomain()
        except domains.DomainInUse as e:
            raise BagError('replay: %s' % e)
        self.domain = self.lease.domain_id
        self.context = Context()
        rclpy.init(context=self.context, domain_id=self.domain)
        return self

    def __exit__(self, *exc):
        import rclpy
        rclpy.try_shutdown(context=self.context)
        self.lease.release()


def _spin(context, node, timeout=None):
    from rclpy.experimental import EventsExecutor
    ex = EventsExecutor(context=context)
    ex.add_node(node)
    t_end = None if timeout is None else time.monotonic() + timeout
    wake = 0.0
    try:
        while context.ok() and not node.done:
            ex.spin_once(timeout_sec=0.05 if wake is None else min(wake, 0.05))
            # Between callbacks: every tick written so far is whole.
            signals.check()
            wake = node.poll()
            if t_end is not None and time.monotonic() > t_end:
                raise BagError('replay: no progress within %.0f s' % timeout)
    finally:
        ex.remove_node(node)


class _Live:
    """
    ``with _Live(address, cfg, observers) as show``: ``show(topic, data)`` puts a
    message in the live view (:mod:`rosmotor.nodes.live`), or does nothing
    without an address; the view's summary is printed at the end.
    """

    def __init__(self, address, cfg, observers):
        self.view = None
        if address is not None:
            from rosmotor.nodes import live
            run = copy.deepcopy(cfg)
            run['controller']['observers'] = list(observers)
            self.view = live.for_run(run, *address)
            self.sinks = {t: self.view.sink(t) for t in self.view.topics}
            print('replay: live view on %s' % self.view.url, flush=True)

    def __enter__(self):
        if self.view is None:
            return lambda topic, data: None
        sinks = self.sinks

        def show(topic, data):
            sink = sinks.get(topic)
            if sink is not None:
                sink(data)
        return show

    def __exit__(self, *exc):
        if self.view is not None:
            from rosmotor.nodes.live import summary_lines
            info = self.view.summary()
            self.view.close()
            for line in summary_lines(info):
                print(line)


def publish(path, topics=None, rate=0.0, show_progress=True, wait=2.0, live=None):
    """
    Publish a bag's topics on the sim clock (``rate`` RTF, 0 = as fast as possible).

    Starts once every replayed topic has a subscriber, or after ``wait`` seconds.
    ``live`` (``(host, port)``) also shows them in a live view.
    """
    from rclpy.duration import Duration
    from rclpy.node import Node
    from rosmotor.nodes.base import LATCHED_QOS, LOCKSTEP_QOS, MSG_TYPES
    if not (rate >= 0.0 and math.isfinite(rate)):
        raise BagError('replay: --rate %r: must be a finite number >= 0 (simulated seconds per '
                       'wall second; 0 = as fast as possible)' % rate)
    if not (wait >= 0.0 and math.isfinite(wait)):
        raise BagError('replay: --wait %r: must be a finite number >= 0 (seconds to wait for '
                       'subscribers)' % wait)
    run, raw, cfg, n = _load(path)
    known = {t.name: t for t in msgs.topics(cfg['controller']['observers'])}
    wanted = [t for t in raw if t in known and (topics is None or t in topics or t == '/clock')]
    missing = [t for t in (topics or []) if t not in raw]
    if missing:
        raise BagError('bag %s: has no topic %s' % (path, ', '.join(missing)))
    clock = Clock(cfg['sim_clock']['dt'], cfg['sim_clock']['duration'])
    by_tick = {}
    for t in wanted:
        for log_time, data in raw[t]:
            by_tick.setdefault(clock.tick(log_time), []).append((t, data))

    class Player(Node):
        show = None

        def __init__(self, context):
            super().__init__('rosmotor_replay', context=context)
            self.pubs = {t: self.create_publisher(
                MSG_TYPES[known[t].msgtype], t,
                LATCHED_QOS if known[t].latched else LOCKSTEP_QOS) for t in wanted}
            self.k, self.done, self.t0 = 0, False, time.monotonic()
            self.wait_until = self.t0 + wait

        def _matched(self):
            if time.monotonic() > self.wait_until:
                return True
            return all(p.get_subscription_count() > 0 for t, p in self.pubs.items()
                       if t != '/clock')

        def poll(self):
            if self.k >= n:
                # Stay until subscribers hold the tail: reliable delivery ends with us.
                for pub in self.pubs.values():
                    pub.wait_for_all_acked(Duration(seconds=10))
                self.done = True
                return None
            if self.k == 0:
                if not self._matched():
                    return 0.05
                self.t0 = time.monotonic()
            for _ in range(100):
                if self.k >= n:
                    return 0.0
                if rate > 0.0:
                    due = self.t0 + clock.time(self.k) / rate
                    if time.monotonic() < due:
                        return due - time.monotonic()
                for topic, data in by_tick.get(self.k, ()):
                    self.pubs[topic].publish(data)
                    self.show(topic, data)
                self.k += 1
            return 0.0

    observers = [run['observer']] if 'replay_of' in run else cfg['controller']['observers']
    with _Session() as s, _Live(live, cfg, observers) as show:
        node = Player(s.context)
        node.show = show
        try:
            _spin(s.context, node)
        finally:
            node.destroy_node()
    if show_progress:
        print('replay: %d ticks of %s published (%s)' % (n, path, ', '.join(wanted)))
    return 0


def _runnable(cfg, observer):
    """
    The recorded configuration, loadable where only ``observer`` is installed.

    The recorded loop may have run an observer (a plugin) that is no longer
    installed; re-estimating needs only the observer being re-run. Its loop is
    then described as running ``observer`` alone, which no replay reads.
    """
    base = copy.deepcopy(cfg)
    ctl = base['controller']
    try:
        names = [n for _, n in config_mod.parse_schedule(ctl.get('swap_schedule') or '')]
    except ValueError:
        names = [None]
    names += list(ctl.get('observers', [])) + [ctl.get('active_observer')]
    if any(n not in config_mod.OBSERVERS for n in names):
        ctl.update(active_observer=observer, swap_schedule='')
        for section in base.values():
            if isinstance(section, dict) and 'observers' in section:
                section['observers'] = [observer]
    return base


def reestimate(path, observer, params, out, show_progress=True, timeout=120.0, live=None):
    """
    Drive a fresh ``observer`` node with the recorded inputs; record its outputs.

    ``live`` (``(host, port)``) shows what is recorded, tick by tick, in a live view.

    Returns the exit code (0 when every tick was re-estimated).
    """
    from rclpy.node import Node
    from rosmotor.graph.launch import executable
    from rosmotor.nodes.base import LOCKSTEP_QOS, MSG_TYPES
    run, raw, cfg, n = _load(path)
    check_bag_path(out)
    overrides = [config_mod.parse_override(p) for p in params]
    for key, _ in overrides:
        if not key.startswith(observer + '.'):
            raise config_mod.ConfigError('--param %s: replay sets parameters of %s only'
                                         % (key, observer))
    new_cfg = config_mod.load(None, overrides, base=_runnable(cfg, observer))
    clock = Clock(cfg['sim_clock']['dt'], cfg['sim_clock']['duration'])
    est_topic, par_topic = msgs.observer_topics(observer)
    meas = raw['/plant/measurement']
    state = raw['/plant/state']
    torque = raw['/controller/torque']
    strings = {t: d for t, d in raw.get('/controller/active_observer', [])}
    stored = copy.deepcopy(new_cfg)
    for node, section in cfg.items():
        # The loop as recorded, whatever _runnable made of it.
        for key in ('observers', 'active_observer', 'swap_schedule'):
            if key in section and node in stored:
                stored[node][key] = copy.deepcopy(section[key])
    info = {'source': 'replay', 'observer': observer, 'ticks': n,
            'replay_of': os.path.abspath(path), 'params': list(params), 'config': stored}

    class Driver(Node):
        def __init__(self, context, writer, show):
            super().__init__('rosmotor_reestimate', context=context)
            self.w = writer
            self.show = show
            self.pub = {t: self.create_publisher(MSG_TYPES[msgs.JOINT_STATE], t, LOCKSTEP_QOS)
                        for t in ('/plant/measurement', '/plant/state', '/controller/torque')}
            self.pub_clock = self.create_publisher(MSG_TYPES[msgs.CLOCK], '/clock',
                                                   LOCKSTEP_QOS)
            self.got = {}
            for topic in (est_topic, par_topic):
                self.create_subscription(MSG_TYPES[msgs.JOINT_STATE], topic,
                                         self._store(topic), LOCKSTEP_QOS, raw=True)
            self.k, self.done, self.last = -1, False, time.monotonic()

        def _store(self, topic):
            def callback(data):
                k = clock.tick(msgs.stamp_of(data))
                self.got.setdefault(k, {})[topic] = data
                self._advance()
            return callback

        def _send(self, k):
            self.k = k
            self.pub_clock.publish(msgs.encode_clock(clock.stamp(k)))
            if k:
                self.pub['/controller/torque'].publish(torque[k - 1][1])
            self.pub['/plant/state'].publish(state[k][1])
            self.pub['/plant/measurement'].publish(meas[k][1])

        def _advance(self):
            while self.k >= 0 and len(self.got.get(self.k, {})) == 2:
                k = self.k
                got = self.got.pop(k)
                s = clock.stamp(k)
                write, show = self.w.write, self.show

                def w(topic, stamp, data):
                    write(topic, stamp, data)
                    show(topic, data)
                w('/clock', s, raw['/clock'][k][1])
                w('/plant/measurement', s, meas[k][1])
                w('/plant/state', s, state[k][1])
                w(est_topic, s, got[est_topic])
                w(par_topic, s, got[par_topic])
                w('/controller/torque', s, torque[k][1])
                w('/controller/reference', s, raw['/controller/reference'][k][1])
                if s in strings:
                    w('/controller/active_observer', s, strings[s])
                self.last = time.monotonic()
                if k + 1 == n:
                    self.done = True
                    return
                self._send(k + 1)

        def poll(self):
            if self.k < 0:
                self._send(0)
            if time.monotonic() - self.last > timeout:
                raise BagError('replay: %s gave no estimate for tick %d within %.0f s'
                               % (observer, self.k, timeout))
            return None

    # Whatever ends the replay (a refusal, a failure, SIGTERM), its directory goes.
    with _Session() as s, tempfile.TemporaryDirectory(prefix='rosmotor-replay-') as workdir, \
            _Live(live, new_cfg, [observer]) as show:
        params_file = os.path.join(workdir, 'params.yaml')
        with open(params_file, 'w', encoding='utf-8') as f:
            f.write(config_mod.to_params_yaml(new_cfg))
        try:
            cmd = executable(observer)
            if '--ros-args' not in cmd:
                cmd.append('--ros-args')
            cmd += ['--params-file', params_file]
            proc = processes.start(observer, cmd, domains.child_env(s.domain),
                                   log=os.path.join(workdir, observer + '.log'))
        except OSError as e:
            raise BagError('replay: %s failed to start: %s' % (observer, e))
        t0 = time.monotonic()
        try:
            with BagWriter(out, [observer], info) as writer:
                node = Driver(s.context, writer, show)
                try:
                    _spin(s.context, node)
                finally:
                    done = node.k + 1 if node.done else max(node.k, 0)
                    node.destroy_node()
        finally:
            processes.stop([proc], signal.SIGINT, 10.0)
    wall = time.monotonic() - t0
    if show_progress:
        print('replay: %s re-estimated %d ticks of %s in %.1f s -> %s'
              % (observer, done, path, wall, out))
    return 0 if done == n else 1
