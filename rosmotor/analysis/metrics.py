"""
A recorded run as aligned numpy series, and the comparison metrics of one run.

Every lockstep topic is aligned on the ticks of ``/plant/state`` by header
stamp; a tick missing from a topic is NaN there. The ideal torque u* is
computed offline with :func:`rosmotor.core.models.control` from the ground
truth, the recorded reference and the r'' of the configured profile.

A replay bag (``rosmotor replay --observer``) holds an open-loop
re-estimation: the observer it names was driven with the measurement and
torque of a recorded closed loop, which may have used another observer. Its
estimates are then compared with the recorded ground truth, while tracking and
torque belong to the recorded loop (:attr:`RunData.open_loop`).
"""
import math
import os

import numpy as np

from rosmotor.core import reference as reference_mod
from rosmotor.core.loop import control_over
from rosmotor.core.models import ControlParams
from rosmotor.observers import registry
from rosmotor.wire import msgs
from rosmotor.wire.bag import BagError, Run
from rosmotor.wire.msgs import DecodeError

#: Start [s] of the window of the error metrics (the paper's transient is over by then).
WINDOW_START = 10.0
#: Settling band of the step metrics, relative to the size of the step.
SETTLING_BAND = 0.02


def _series(run, topic):
    if topic not in run.raw:
        raise BagError('bag %s: has no topic %s' % (run.path, topic))
    m = run.raw[topic]
    s = msgs.decode_joint_state_payloads(m.data, m.bounds)
    return s if s is not None else run.series(topic)


def _ticks(stamps, other, rising):
    """
    ``np.searchsorted(stamps, other)``; at once when ``other`` is ``stamps`` itself.

    ``rising``: ``stamps`` strictly increase, so every stamp is found at its own index.
    """
    if rising and np.array_equal(stamps, other):
        return np.arange(len(stamps))
    return np.searchsorted(stamps, other)


def step_segments(ctl, duration):
    """
    The reference's steps: ``[(t_step, t_end), ...]`` within the run.

    Parameters
    ----------
    ctl : dict
        The controller's configuration.
    duration : float
        Length of the run [s].

    Returns
    -------
    list of tuple
        The paper's profile steps at 0 and 50 s (segments end at the next
        change of r, 50 and 90 s); a constant reference steps at 0 only.
    """
    if ctl['reference'] == 'paper':
        segs = [(0.0, 50.0), (50.0, 90.0)]
    elif ctl['reference'] == 'constant':
        segs = [(0.0, math.inf)]
    else:
        segs = []
    return [(a, min(b, duration)) for a, b in segs if a < duration]


class RunData:
    """
    One rosmotor bag, aligned tick by tick.

    Attributes
    ----------
    path, label : str
        The bag and a short name for tables and figures.
    config : dict
        The run's configuration (from the bag).
    t : numpy.ndarray
        Tick times [s].
    y, x1, x2, r, dr, ddr, u, u_star : numpy.ndarray
        Measurement, ground truth, reference and its derivatives, torque and
        the ideal torque.
    active : numpy.ndarray of str
        The observer the controller used at each tick.
    est : dict
        ``{observer: {'xh1', 'xh2', 'th1', 'th2': array}}`` for each recorded observer.
    theta : tuple of float
        The plant's true (theta1, theta2).
    open_loop : bool
        A replay bag: ``estimator`` was re-run open loop on the recorded data
        of a closed loop that ``active`` describes.
    estimator : str
        The observer whose estimates the metrics judge: the re-estimated one
        of a replay bag, else the active one (None then; see ``active``).
    """

    def __init__(self, path):
        self.path = path
        self.label = os.path.basename(os.path.normpath(path)) or path
        try:
            self._load(Run(path))
        except (DecodeError, KeyError, IndexError, TypeError, ValueError) as e:
            raise BagError('bag %s: not a readable rosmotor run (%s: %s)'
                           % (path, type(e).__name__, e))

    @classmethod
    def from_simulation(cls, cfg, label):
        """
        Run the reference loop on ``cfg`` (no bag) and keep its series.

        Parameters
        ----------
        cfg : dict
            A validated configuration.
        label : str
            Name of the run in tables and figures.

        Returns
        -------
        RunData
            The same series a bag of the run would give.
        """
        from rosmotor.sim.reference import trace
        tr = trace(cfg)
        if tr.error is not None:
            raise tr.error
        observers = list(tr.observers)
        self = cls.__new__(cls)
        self.path, self.label = label, label
        self.info = {'source': 'reference', 'observer': cfg['controller']['active_observer'],
                     'config': cfg}
        self.open_loop, self.estimator = False, None
        self.config = cfg
        dt = float(cfg['sim_clock']['dt'])
        self.t = np.arange(tr.ticks) * dt
        self.y, self.x1, self.x2, self.u = (tr.values[:, j].copy() for j in range(4))
        self.r, self.dr = tr.refs[:, 0].copy(), tr.refs[:, 1].copy()
        self.observers = observers
        self.est = {o: {f: tr.estimate(o)[:, j].copy()
                        for j, f in enumerate(('xh1', 'xh2', 'th1', 'th2'))}
                    for o in observers}
        self.active = np.array(observers, dtype=object)[tr.active]
        self._derive()
        return self

    def _load(self, run):
        self.info = run.info
        self.config = run.config
        self.open_loop = 'replay_of' in self.info
        self.estimator = self.info['observer'] if self.open_loop else None
        state = _series(run, '/plant/state')
        if not len(state['t']):
            raise BagError('bag %s: has no messages on /plant/state (empty run)' % self.path)
        stamps = state['stamp_ns']
        self.t = state['t']
        self.x1 = state['position'][:, 0]
        self.x2 = state['velocity'][:, 0]

        cache = {}
        rising = bool((np.diff(stamps) > 0).all())

        def aligned(topic, field, col):
            if topic not in cache:
                cache[topic] = _series(run, topic)
            s = cache[topic]
            out = np.full(len(stamps), np.nan)
            if len(s['t']) and s[field].shape[1] > col:
                i = _ticks(stamps, s['stamp_ns'], rising)
                ok = (i < len(stamps))
                ok[ok] = stamps[i[ok]] == s['stamp_ns'][ok]
                out[i[ok]] = s[field][ok, col]
            return out

        self.y = aligned('/plant/measurement', 'position', 0)
        self.r = aligned('/controller/reference', 'position', 0)
        self.dr = aligned('/controller/reference', 'velocity', 0)
        self.u = aligned('/controller/torque', 'effort', 0)
        # Every observer the bag records, installed here or not (registry order first).
        order = {n: i for i, n in enumerate(registry.names())}
        self.observers = sorted({t.split('/')[1] for t in run.raw if t.endswith('/estimate')
                                 and t.count('/') == 2},
                                key=lambda o: (order.get(o, len(order)), o))
        self.est = {}
        for o in self.observers:
            self.est[o] = {'xh1': aligned('/%s/estimate' % o, 'position', 0),
                           'xh2': aligned('/%s/estimate' % o, 'velocity', 0),
                           'th1': aligned('/%s/parameters' % o, 'position', 0),
                           'th2': aligned('/%s/parameters' % o, 'position', 1)}
        self.active = self._active(cache['/controller/torque'], run, stamps, rising)
        self._derive()

    def _derive(self):
        cfg = self.config
        ctl = cfg['controller']
        profile = reference_mod.make(ctl['reference'], ctl['reference_value'],
                                     ctl['sines_amplitudes'], ctl['sines_frequencies'])
        self.ddr = reference_mod.evaluate(profile, self.t)[2]
        p = cfg['plant']
        self.theta = (float(p['theta1']), float(p['theta2']))
        cp = ControlParams(float(ctl['alpha1']), float(ctl['alpha2']), float(ctl['vartheta']))
        self.u_star = control_over(self.x1, self.x2, self.theta[0], self.theta[1], self.r,
                                   self.dr, self.ddr, cp)
        self.noise = float(p['noise'])
        self.dt = float(cfg['sim_clock']['dt'])

    def _active(self, tq, run, stamps, rising=False):
        names = np.array([''] * len(stamps), dtype=object)
        if len(tq['t']):
            i = _ticks(stamps, tq['stamp_ns'], rising)
            ok = i < len(stamps)
            ok[ok] = stamps[i[ok]] == tq['stamp_ns'][ok]
            frames = np.array(tq['frame_id'], dtype=object)
            names[i[ok]] = frames[ok]
        if not all(names):
            # No frame_id: the latched /controller/active_observer timeline, then the run info.
            swaps = sorted(run.strings('/controller/active_observer'))
            fallback = self.info.get('observer') or self.config['controller']['active_observer']
            timeline = np.array([fallback] * len(stamps), dtype=object)
            for t_ns, name in swaps:
                timeline[stamps >= t_ns] = name
            names = np.where(names == '', timeline, names)
        unknown = set(names) - set(self.observers)
        if self.open_loop:
            # The recorded loop's observer need not be in a re-estimation bag; the
            # re-estimated one must.
            if self.estimator not in self.observers:
                raise BagError('bag %s: a re-estimation of %s without its estimates'
                               % (self.path, self.estimator))
        elif unknown:
            raise BagError('bag %s: the torque names observer(s) %s that the bag does not '
                           'record' % (self.path, ', '.join(sorted(unknown))))
        return names

    def active_estimate(self, field):
        """
        The active observer's ``field`` (xh1, xh2, th1, th2) at every tick.
        """
        if self.open_loop:
            return self.est[self.estimator][field]
        out = np.full(len(self.t), np.nan)
        for o in self.observers:
            m = self.active == o
            out[m] = self.est[o][field][m]
        return out

    def segments(self):
        """
        ``[(t_start, observer), ...]``: when the controller's observer changed.
        """
        out = []
        for i in np.flatnonzero(np.r_[True, self.active[1:] != self.active[:-1]]):
            out.append((float(self.t[i]), str(self.active[i])))
        return out

    @property
    def observer(self):
        """
        The observer judged: the re-estimated one of a replay bag, else :attr:`loop_observer`.
        """
        return self.estimator if self.open_loop else self.loop_observer

    @property
    def loop_observer(self):
        """
        The closed loop's observer, or ``a->b`` names joined when it changed during the run.
        """
        return '->'.join(name for _, name in self.segments())

    @property
    def duration(self):
        """
        Length of the run [s] (last tick time + dt).
        """
        return float(self.t[-1] + self.dt) if len(self.t) else 0.0


def _rms(v):
    v = v[np.isfinite(v)]
    return float(np.sqrt(np.mean(v * v))) if len(v) else None


def step_metrics(t, x1, r, segments, band=SETTLING_BAND):
    """
    Overshoot [%] and settling time of x1 after each reference step.

    Parameters
    ----------
    t, x1, r : numpy.ndarray
        Time, position and reference.
    segments : list of tuple
        ``(t_step, t_end)`` from :func:`step_segments`.
    band : float
        Settling band relative to the step size |r(t_step) - x1(t_step)|.

    Returns
    -------
    list of dict
        Per step: ``t_step``, ``from`` (x1 at the step), ``to`` (r after it),
        ``overshoot_pct`` (largest excursion beyond r, % of the step),
        ``settling_time`` [s] (after which |x1 - r| stays within the band until
        the segment ends; None if it does not) and ``segment_end``.
    """
    out = []
    for ts, te in segments:
        m = (t >= ts - 1e-9) & (t < te - 1e-9)
        if not m.any():
            continue
        tt, xx, rr = t[m], x1[m], r[m]
        target = float(rr[0])
        start = float(xx[0])
        size = target - start
        step = {'t_step': ts, 'segment_end': float(te), 'from': start, 'to': target,
                'overshoot_pct': None, 'settling_time': None}
        if abs(size) > 1e-12:
            over = np.sign(size) * (xx - target)
            step['overshoot_pct'] = float(max(0.0, np.nanmax(over)) / abs(size) * 100.0)
            outside = np.flatnonzero(~(np.abs(xx - target) <= band * abs(size)))
            if not len(outside):
                step['settling_time'] = 0.0
            elif outside[-1] < len(tt) - 1:
                step['settling_time'] = float(tt[outside[-1] + 1] - ts)
        out.append(step)
    return out


def run_metrics(run, window_start=WINDOW_START):
    """
    The comparison metrics of one run.

    Parameters
    ----------
    run : RunData
        The run.
    window_start : float
        Start [s] of the error window; if the run ends before it, the window is
        the whole run (``window_start`` in the result says which).

    Returns
    -------
    dict
        JSON-ready: ``bag``, ``label``, ``source``, ``observer``,
        ``observer_segments``, ``noise``, ``noise_model``, ``seed``,
        ``reference``, ``duration``, ``ticks``, ``window_start`` and, over
        the window, ``rms_tracking_error`` (r - x1), ``rms_velocity_error``
        (x2 - xh2 of the active observer), ``rms_torque_error`` (u - u*),
        ``rms_velocity`` and ``rms_ideal_torque`` (rms of x2 and u*, the scales),
        ``chattering`` (total variation of u per second), ``max_velocity_error``;
        ``theta_error_final`` ([th1 - theta1, th2 - theta2] at the last tick),
        ``theta_true``, ``open_loop``, ``loop_observer`` and ``replay_of``
        (for a replay bag, the velocity and parameter errors are the
        re-estimated observer's, the rest is the recorded closed loop's),
        ``steps`` (:func:`step_metrics`) and ``per_observer`` (velocity and
        parameter errors of every recorded observer, active or not).
    """
    cfg = run.config
    if run.t[-1] < window_start:
        window_start = 0.0
    w = run.t >= window_start - 1e-9
    xh2 = run.active_estimate('xh2')
    ev = run.x2 - xh2
    u = run.u[w]
    du = np.abs(np.diff(u))
    du = du[np.isfinite(du)]
    span = (np.count_nonzero(w) - 1) * run.dt
    th = (run.active_estimate('th1')[-1] - run.theta[0],
          run.active_estimate('th2')[-1] - run.theta[1])
    per_obs = {}
    for o in run.observers:
        e = run.est[o]
        per_obs[o] = {'rms_velocity_error': _rms((run.x2 - e['xh2'])[w]),
                      'theta_error_final': [_num(e['th1'][-1] - run.theta[0]),
                                            _num(e['th2'][-1] - run.theta[1])]}
    p = cfg['plant']
    return {
        'bag': run.path,
        'label': run.label,
        'source': run.info.get('source'),
        'observer': run.observer,
        'open_loop': run.open_loop,
        'loop_observer': run.loop_observer,
        'replay_of': run.info.get('replay_of'),
        'observer_segments': [[t, n] for t, n in run.segments()],
        'noise': run.noise,
        'noise_model': p['noise_model'],
        'seed': p['seed'],
        'reference': cfg['controller']['reference'],
        'duration': run.duration,
        'ticks': int(len(run.t)),
        'window_start': window_start,
        'rms_tracking_error': _rms((run.r - run.x1)[w]),
        'rms_velocity_error': _rms(ev[w]),
        'rms_torque_error': _rms((run.u - run.u_star)[w]),
        'rms_velocity': _rms(run.x2[w]),
        'rms_ideal_torque': _rms(run.u_star[w]),
        'theta_true': list(run.theta),
        'chattering': float(du.sum() / span) if span > 0 else None,
        'max_velocity_error': _num(np.nanmax(np.abs(ev[w]))) if w.any() else None,
        'theta_error_final': [_num(th[0]), _num(th[1])],
        'steps': step_metrics(run.t, run.x1, run.r,
                              step_segments(cfg['controller'], run.duration)),
        'per_observer': per_obs,
    }


def _num(v):
    v = float(v)
    return v if math.isfinite(v) else None


def load_runs(paths, jobs=1):
    """
    Read every bag of ``paths`` (``jobs`` processes); the first unreadable one raises.

    Raises
    ------
    rosmotor.wire.bag.BagError
        Naming the first bag, in the order given, that is not a readable rosmotor run.
    """
    paths = list(paths)
    jobs = max(1, min(int(jobs), len(paths)))
    if jobs == 1:
        return [RunData(p) for p in paths]
    import concurrent.futures
    import multiprocessing
    ctx = multiprocessing.get_context('fork')
    with concurrent.futures.ProcessPoolExecutor(jobs, mp_context=ctx) as ex:
        return list(ex.map(RunData, paths))
