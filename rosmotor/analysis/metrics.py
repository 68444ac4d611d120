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
from typing import Optional

import numpy as np

from rosmotor.core import profiles
from rosmotor.core.loop import control_over, ESTIMATE
from rosmotor.core.models import ControlParams
from rosmotor.observers import registry
from rosmotor.wire import msgs
from rosmotor.wire.bag import BagError, FAILED, Run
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
    def from_trace(cls, cfg, tr, label, ticks=None):
        """
        The series of a :class:`rosmotor.sim.reference.Trace` of ``cfg``.

        Parameters
        ----------
        cfg : dict
            The configuration the trace ran.
        tr : rosmotor.sim.reference.Trace
            Its ticks (from tick 0).
        label : str
            Name of the run in tables and figures.
        ticks : int, optional
            Keep the first ``ticks`` ticks only (default: all).

        Returns
        -------
        RunData
            The same series a bag of those ticks would give.
        """
        n = tr.ticks if ticks is None else int(ticks)
        observers = list(tr.observers)
        self = cls.__new__(cls)
        self.path, self.label = label, label
        self.info = {'source': 'reference', 'observer': cfg['controller']['active_observer'],
                     'config': cfg}
        self.open_loop, self.estimator = False, None
        self.config = cfg
        dt = float(cfg['sim_clock']['dt'])
        self.t = np.arange(n) * dt
        # A series at a time is what the metrics read: each one contiguous.
        v = np.ascontiguousarray(tr.values[:n].T)
        refs = np.ascontiguousarray(tr.refs[:n].T)
        self.y, self.x1, self.x2, self.u = v[:4]
        self.r, self.dr = refs[0], refs[1]
        self.observers = observers
        self.est = {}
        for i, o in enumerate(observers):
            self.est[o] = {f: v[4 + 4 * i + j] for j, f in enumerate(ESTIMATE)}
        self._codes_cache = (np.asarray(tr.active[:n], dtype=np.int64), observers)
        self._names = None      # the names of the codes, when first asked for (active)
        self._derive(refs[2])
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
        self._names = self._active(cache['/controller/torque'], run, stamps, rising)
        self._derive()

    def _derive(self, ddr=None):
        cfg = self.config
        ctl = cfg['controller']
        if ddr is None:
            profile = profiles.make(ctl['reference'], ctl['reference_value'],
                                    ctl['sines_amplitudes'], ctl['sines_frequencies'])
            ddr = profiles.evaluate(profile, self.t)[2]
        self.ddr = ddr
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

    @property
    def active(self):
        """
        The observer the controller used at each tick (an array of str).
        """
        if self._names is None:
            codes, names = self._codes_cache
            self._names = np.array(names, dtype=object)[codes]
        return self._names

    def _codes(self):
        # The active observer of every tick as an index into `names` (once per run).
        if getattr(self, '_codes_cache', None) is None:
            names = list(self.observers)
            names += sorted(set(self.active) - set(names), key=str)
            code = {n: i for i, n in enumerate(names)}
            self._codes_cache = (np.fromiter((code[a] for a in self.active), dtype=np.int64,
                                             count=len(self.active)), names)
        return self._codes_cache

    def active_estimate(self, field):
        """
        The active observer's ``field`` (xh1, xh2, th1, th2) at every tick.
        """
        if self.open_loop:
            return self.est[self.estimator][field]
        codes, _ = self._codes()
        if len(self.observers) and len(codes) and (codes == codes[0]).all() \
                and codes[0] < len(self.observers):
            # One observer throughout (no swap): its own series.
            return self.est[self.observers[codes[0]]][field]
        out = np.full(len(self.t), np.nan)
        for j, o in enumerate(self.observers):
            m = codes == j
            out[m] = self.est[o][field][m]
        return out

    def segments(self):
        """
        ``[(t_start, observer), ...]``: when the controller's observer changed.
        """
        if getattr(self, '_segments', None) is None:
            codes, names = self._codes()
            cuts = np.flatnonzero(np.r_[True, codes[1:] != codes[:-1]]) if len(codes) else []
            self._segments = [(float(self.t[i]), str(names[codes[i]])) for i in cuts]
        return list(self._segments)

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

    @property
    def failure(self) -> Optional[str]:
        """
        ``FAILED at tick N: why`` for a run that failed part-way (its bag says so), else None.

        N is the first tick the bag lacks: the run held every tick before it.
        """
        why = self.info.get(FAILED)
        return 'FAILED at tick %d: %s' % (len(self.t), why) if why else None


def _rms(v):
    # np.mean's own sum and division (the same floats), over the finite values only.
    s = np.add.reduce(v * v)
    if not np.isfinite(s):
        v = v[np.isfinite(v)]
        s = np.add.reduce(v * v)
    return float(np.sqrt(s / len(v))) if len(v) else None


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
        ``reference``, ``duration``, ``ticks``, ``failed`` (:attr:`RunData.failure`,
        None for a run that did not fail), ``window_start`` and, over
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
    out = error_metrics(run, window_start)
    w, _ = _window(run.t, out['window_start'])
    p = cfg['plant']
    head = {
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
        'failed': run.failure,
    }
    head.update(out)
    head.update({
        'rms_velocity': _rms(run.x2[w]),
        'rms_ideal_torque': _rms(run.u_star[w]),
        'theta_true': list(run.theta),
        'steps': step_metrics(run.t, run.x1, run.r,
                              step_segments(cfg['controller'], run.duration)),
    })
    return head


def error_metrics(run, window_start=WINDOW_START):
    """
    The error metrics of one run: those of :func:`run_metrics`, and a batch's.

    Parameters
    ----------
    run : RunData
        The run.
    window_start : float
        Start [s] of the error window; the whole run if it ends before.

    Returns
    -------
    dict
        ``window_start``, ``rms_tracking_error``, ``rms_velocity_error``,
        ``rms_torque_error``, ``chattering``, ``max_velocity_error``,
        ``theta_error_final`` and ``per_observer`` (see :func:`run_metrics`).
    """
    if run.t[-1] < window_start:
        window_start = 0.0
    w, count = _window(run.t, window_start)
    xh2 = run.active_estimate('xh2')
    ev = run.x2[w] - xh2[w]
    u = run.u[w]
    du = np.abs(u[1:] - u[:-1])
    du = du[np.isfinite(du)]
    span = (count - 1) * run.dt
    th = (run.active_estimate('th1')[-1] - run.theta[0],
          run.active_estimate('th2')[-1] - run.theta[1])
    per_obs = {}
    for o in run.observers:
        e = run.est[o]
        per_obs[o] = {'rms_velocity_error': _rms(run.x2[w] - e['xh2'][w]),
                      'theta_error_final': [_num(e['th1'][-1] - run.theta[0]),
                                            _num(e['th2'][-1] - run.theta[1])]}
    return {
        'window_start': window_start,
        'rms_tracking_error': _rms(run.r[w] - run.x1[w]),
        'rms_velocity_error': _rms(ev),
        'rms_torque_error': _rms(u - run.u_star[w]),
        'chattering': float(du.sum() / span) if span > 0 else None,
        'max_velocity_error': _num(np.nanmax(np.abs(ev))) if count else None,
        'theta_error_final': [_num(th[0]), _num(th[1])],
        'per_observer': per_obs,
    }


def _window(t, start):
    # The ticks at or after `start` and their number: a slice where they are the last
    # ones (times in order, as in every run), else a mask. Both select the same values.
    w = t >= start - 1e-9
    i = int(np.argmax(w)) if len(w) else 0
    if not len(w) or not w[i]:
        return slice(len(w), None), 0
    if w[i:].all():
        return slice(i, None), len(w) - i
    return w, int(np.count_nonzero(w))


def _num(v):
    v = float(v)
    return v if math.isfinite(v) else None


#: Magnitude beyond which a state or an output counts as diverged in a batch run.
LIMIT = 1e10
#: Signals a batch run can keep as series (the active observer's for xh1 .. th2).
SIGNALS = ('y', 'x1', 'x2', 'r', 'dr', 'ddr', 'u', 'u_star', 'xh1', 'xh2', 'th1', 'th2')
#: The per-run metrics of a batch, NaN for a run that diverged (and, per observer,
#: ``rms_velocity_error.<observer>``).
BATCH_METRICS = ('rms_tracking_error', 'rms_velocity_error', 'rms_torque_error', 'chattering',
                 'max_velocity_error', 'theta1_error_final', 'theta2_error_final')


class MetricsError(BagError):
    """
    A request for metrics that cannot be met (an unknown signal); the message says which.
    """


def check_signals(record):
    """
    Refuse a name of ``record`` that is not one of :data:`SIGNALS`.
    """
    for name in record:
        if name not in SIGNALS:
            raise MetricsError('unknown signal %r (known: %s)' % (name, ', '.join(SIGNALS)))


def _beyond(tr, limit):
    # The first tick where x1, x2, u or the active observer's xh2 exceeds the limit.
    v = tr.values
    if not tr.ticks:
        return None
    if (tr.active == tr.active[0]).all():
        act = v[:, 5 + 4 * int(tr.active[0])]     # one observer throughout: its column
    else:
        act = v[np.arange(tr.ticks), 5 + 4 * tr.active]
    if np.abs(v[:, 1:4]).max() <= limit and np.abs(act).max() <= limit:
        return None
    cols = (('x1', v[:, 1]), ('x2', v[:, 2]), ('u', v[:, 3]), ('xh2', act))
    bad = np.zeros(tr.ticks, dtype=bool)
    for _, c in cols:
        bad |= ~(np.abs(c) <= limit)
    if not bad.any():
        return None
    k = int(np.argmax(bad))
    name = next(n for n, c in cols if not abs(c[k]) <= limit)
    if name == 'xh2':
        name = '%s.xh2' % tr.observers[int(tr.active[k])]
    return k, name


def trace_row(cfg, tr, window_start=WINDOW_START, limit=LIMIT, record=(), record_every=1):
    """
    The metrics of one batch run, from its trace: :func:`error_metrics` of those ticks.

    Parameters
    ----------
    cfg : dict
        The run's configuration.
    tr : rosmotor.sim.reference.Trace
        Its trace (:func:`rosmotor.sim.reference.trace`).
    window_start : float
        Start [s] of the error window; the whole run if the run ends before it.
    limit : float
        A run diverges at the first tick where x1, x2, u or the active
        observer's xh2 is non-finite or exceeds ``limit`` in magnitude, or
        where the loop itself stopped on a non-finite value.
    record : sequence of str
        Signals of :data:`SIGNALS` to keep, every ``record_every``-th tick
        (NaN from a divergence on).
    record_every : int
        Keep every ``record_every``-th tick of the recorded signals.

    Returns
    -------
    dict
        ``metrics`` (``{name: float}``, :data:`BATCH_METRICS` and
        ``rms_velocity_error.<observer>``, NaN for a diverged run),
        ``diverged``, ``diverge_time`` [s] (NaN if none), ``diverge_variable``
        ('' if none), ``window_start`` and ``series`` (``{signal: array}``).
    """
    from rosmotor.config import ticks
    check_signals(record)
    n = ticks(cfg)
    dt = float(cfg['sim_clock']['dt'])
    if (n - 1) * dt < window_start:
        window_start = 0.0
    done, where = tr.ticks, None
    hit = _beyond(tr, limit)
    if hit is not None:
        done, where = hit
        tick = done
    elif tr.error is not None:
        where = '%s.%s' % (tr.error.node, tr.error.variable)
        tick = tr.error.tick
    run = RunData.from_trace(cfg, tr, 'batch', ticks=done)
    observers = tuple(tr.observers)
    metrics = dict.fromkeys(BATCH_METRICS + tuple('rms_velocity_error.%s' % o
                                                  for o in observers), math.nan)
    if where is None:
        m = error_metrics(run, window_start)
        nan = lambda v: math.nan if v is None else v  # noqa: E731
        metrics.update((k, nan(m[k])) for k in BATCH_METRICS[:5])
        metrics['theta1_error_final'], metrics['theta2_error_final'] = map(
            nan, m['theta_error_final'])
        for o in observers:
            metrics['rms_velocity_error.%s' % o] = nan(
                m['per_observer'][o]['rms_velocity_error'])
    series = {}
    if record:
        rec = np.arange(0, n, max(1, int(record_every)))
        keep = rec[rec < done]
        for name in record:
            col = np.full(len(rec), np.nan)
            src = (run.active_estimate(name) if name in ('xh1', 'xh2', 'th1', 'th2')
                   else getattr(run, name))
            col[:len(keep)] = src[keep]
            series[name] = col
    return {'metrics': metrics, 'diverged': where is not None,
            'diverge_time': math.nan if where is None else tick * dt,
            'diverge_variable': where or '', 'window_start': window_start, 'series': series}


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
