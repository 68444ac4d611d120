"""
The closed loop of SPEC section 3 for a whole batch of runs at once.

Every run of a batch is one column of numpy arrays; a tick advances all of them
with a few numpy operations, so the Python cost per substep is shared by the
batch. The equations are those of :mod:`rosmotor.core.models`, evaluated with
:data:`rosmotor.core.ops.ARRAY`; a parameter that differs between runs is an
array with one element per run, one that does not stays a float.

The sampled-data semantics are the reference loop's, step for step: the
plant and the observers integrate over each control period by ``substeps``
classic RK4 steps with their inputs held at the previous tick's values, the
noise of a run comes from ``numpy.random.default_rng(seed)`` one draw per
tick, and the controller uses ``y_k`` and the active observer's tick-k
estimate. The plant and all observers are integrated as one stacked system:
RK4 acts component by component, so this computes exactly what separate
integrations compute.

A run diverges when a state or an output is non-finite or exceeds
:data:`LIMIT` in magnitude; it is then dropped from the batch (its metrics
keep the tick and the variable) and the other runs go on undisturbed.

Below :data:`VECTORISE_FROM` runs the numpy operations cost more than they
share, and a batch runs one run at a time on the compiled reference loop
(:func:`rosmotor.sim.reference.trace`, the nodes' floats) instead:
:func:`vectorise_for` decides from the size of the whole batch, before it is
split into chunks, so that a batch gives the same numbers however it is split.
"""
import time

import numpy as np

from rosmotor.config import parse_schedule
from rosmotor.core import reference as reference_mod
from rosmotor.core.loop import Clock, control_over
from rosmotor.core.models import control, ControlParams, plant_f, PlantParams
from rosmotor.errors import RosmotorError
from rosmotor.observers import registry

#: Magnitude beyond which a state or output counts as diverged.
LIMIT = 1e10
#: Batches of this many runs or more are vectorised; smaller ones run one at a time
#: (BENCHMARKS.md: where the two paths cost the same per run).
VECTORISE_FROM = 1024
#: Noise draws taken per generator at a time (any block size gives the same sequence).
_BLOCK = 1024

# Parameters that must be equal for every run of a batch (they shape the loop).
STRUCTURAL = (
    ('sim_clock', 'dt'), ('sim_clock', 'duration'), ('plant', 'substeps'),
    ('plant', 'noise_model'), ('controller', 'observers'), ('controller', 'swap_schedule'),
)

PLANT_STATES = ('x1', 'x2')
#: Signals that can be recorded (active observer's values for xh1..th2).
SIGNALS = ('y', 'x1', 'x2', 'r', 'dr', 'ddr', 'u', 'u_star', 'xh1', 'xh2', 'th1', 'th2')


class BatchError(RosmotorError, ValueError):
    """
    Configurations that cannot share one batch; the message says which parameter.
    """


def _value(cfgs, node, name, index=None):
    vals = [c[node][name] if index is None else c[node][name][index] for c in cfgs]
    if all(v == vals[0] for v in vals):
        return float(vals[0])
    return np.array(vals, dtype=float)


def _structural(cfgs):
    # A text parameter of an observer (SM's velocity sign source) shapes its model.
    out = list(STRUCTURAL)
    for o in cfgs[0]['controller']['observers']:
        out += [(o, k) for k, p in registry.get(o).parameters.items() if p.kind == 'str']
    return out


def _check_structure(cfgs):
    first = cfgs[0]
    for node, name in _structural(cfgs):
        for i, c in enumerate(cfgs):
            if c[node][name] != first[node][name]:
                raise BatchError('%s.%s differs between run 0 (%r) and run %d (%r): runs of '
                                 'one batch must share it' % (node, name, first[node][name],
                                                              i, c[node][name]))


class _Params:
    """
    Per-run parameters (full batch), rebuilt on the live subset after a divergence.
    """

    def __init__(self, cfgs, models):
        v = lambda node, name, index=None: _value(cfgs, node, name, index)  # noqa: E731
        self.full = {
            'plant': (v('plant', 'theta1'), v('plant', 'theta2'), v('plant', 'vartheta')),
            'controller': (v('controller', 'alpha1'), v('controller', 'alpha2'),
                           v('controller', 'vartheta')),
            'noise': v('plant', 'noise'),
        }
        # ODE observers join the stacked RK4; the others step themselves.
        self.models = {o: m for o, m in models.items() if hasattr(m, 'inputs')}
        self.stepping = {o: m for o, m in models.items() if not hasattr(m, 'inputs')}
        self.select(None)

    def select(self, idx):
        """
        Build the model parameter tuples for the runs ``idx`` (None: all).
        """
        def take(values):
            return tuple(x if idx is None or not isinstance(x, np.ndarray) else x[idx]
                         for x in values)
        f = self.full
        self.plant = PlantParams(*take(f['plant']))
        self.observer = {o: m.params(idx) for o, m in self.models.items()}
        for m in self.stepping.values():
            m.select(idx)
        self.control = ControlParams(*take(f['controller']))
        self.theta = take(f['plant'][:2])
        (self.noise,) = take((f['noise'],))


class _Noise:
    """
    One generator per distinct seed; draws in blocks, in tick order.
    """

    def __init__(self, cfgs):
        self.model = cfgs[0]['plant']['noise_model']
        seeds = [int(c['plant']['seed']) for c in cfgs]
        uniq = sorted(set(seeds))
        self.rngs = [np.random.default_rng(s) for s in uniq]
        self.index = np.array([uniq.index(s) for s in seeds])
        self.full_index = self.index
        self.direct = len(uniq) == len(seeds) and np.array_equal(self.index, np.arange(len(seeds)))
        self.block = np.empty((_BLOCK, len(uniq)))
        self.i = _BLOCK

    def select(self, idx):
        """
        Restrict to the runs ``idx`` of the full batch.
        """
        self.index = self.full_index[idx]
        self.direct = False

    def draw(self):
        """
        This tick's draw of every live run.
        """
        if self.i == _BLOCK:
            for j, rng in enumerate(self.rngs):
                if self.model == 'paper':
                    self.block[:, j] = rng.uniform(-1.0, 1.0, size=_BLOCK)
                else:
                    self.block[:, j] = rng.standard_normal(size=_BLOCK)
            self.i = 0
        row = self.block[self.i]
        self.i += 1
        return row if self.direct else row[self.index]


class _References:
    """
    The reference profiles of the batch (usually one, shared by every run).
    """

    def __init__(self, cfgs):
        keys = []
        for c in cfgs:
            k = c['controller']
            keys.append((k['reference'], float(k['reference_value']),
                         tuple(k['sines_amplitudes']), tuple(k['sines_frequencies'])))
        uniq = sorted(set(keys), key=keys.index)
        self.profiles = [reference_mod.make(kind, value, amps, freqs)
                         for kind, value, amps, freqs in uniq]
        self.full_index = np.array([uniq.index(k) for k in keys])
        self.index = self.full_index

    def select(self, idx):
        """
        Restrict to the runs ``idx`` of the full batch.
        """
        self.index = self.full_index[idx]

    def __call__(self, t):
        """
        ``(r, dr, ddr)`` at t: floats for one profile, per-run arrays otherwise.
        """
        if len(self.profiles) == 1:
            return self.profiles[0](t)
        vals = np.array([p(t) for p in self.profiles])[self.index]
        return vals[:, 0], vals[:, 1], vals[:, 2]


class BatchResult:
    """
    What a batch computed, one element (or column) per run.

    Attributes
    ----------
    configs : list of dict
        The runs' configurations.
    observers : tuple of str
        The observers that ran.
    t : numpy.ndarray
        Times [s] of the recorded samples.
    series : dict
        ``{signal: array (len(t), runs)}`` for the recorded signals; NaN after
        a run diverged.
    metrics : dict
        ``{name: array (runs,)}``: ``rms_tracking_error`` (r - x1),
        ``rms_velocity_error`` (x2 - xh2 of the active observer),
        ``rms_torque_error`` (u - u*), ``chattering`` (total variation of u per
        second), ``max_velocity_error``, all over t >= ``window_start``;
        ``theta1_error_final``, ``theta2_error_final`` (th - theta at the last
        tick) and ``rms_velocity_error.<observer>`` for every observer. NaN for
        a diverged run.
    diverged : numpy.ndarray of bool
        Whether each run diverged.
    diverge_time : numpy.ndarray
        Time [s] of the divergence (NaN if none).
    diverge_variable : list of str
        The variable that diverged ('' if none).
    """

    def __init__(self, configs, observers, ticks, dt, window_start):
        b = len(configs)
        self.configs = configs
        self.observers = observers
        self.ticks, self.dt, self.window_start = ticks, dt, window_start
        self.t = np.zeros(0)
        self.series = {}
        self.metrics = {}
        self.diverged = np.zeros(b, dtype=bool)
        self.diverge_time = np.full(b, np.nan)
        self.diverge_variable = [''] * b
        self.wall = 0.0
        self.substeps = int(configs[0]['plant']['substeps'])

    @property
    def runs(self):
        """
        Number of runs.
        """
        return len(self.configs)

    def throughput(self):
        """
        Runs x simulated seconds per wall second.
        """
        return self.runs * self.ticks * self.dt / max(self.wall, 1e-9)


class _Accumulators:
    """
    Running sums for the window metrics, on the live runs.
    """

    NAMES = ('n', 'track', 'vel', 'torque', 'tv', 'vmax')

    def __init__(self, b, observers):
        self.a = {n: np.zeros(b) for n in self.NAMES}
        self.obs = {o: np.zeros(b) for o in observers}
        self.u_prev = None

    def select(self, keep):
        """
        Keep the runs of the boolean mask ``keep``.
        """
        self.a = {n: v[keep] for n, v in self.a.items()}
        self.obs = {n: v[keep] for n, v in self.obs.items()}
        if self.u_prev is not None:
            self.u_prev = self.u_prev[keep]


def _state_names(observers):
    names = list(PLANT_STATES)
    for o in observers:
        names += ['%s.%s' % (o, s) for s in registry.get(o).states]
    return names


def array_models(cfgs):
    """
    ``{observer: ArrayModel}`` of a batch, or None if an observer has no array model.
    """
    models = {}
    for o in cfgs[0]['controller']['observers']:
        # The models are plain functions over floats now: every batch runs run by run.
        m = getattr(registry.get(o), 'array_model', lambda cfgs: None)(cfgs)
        if m is None:
            return None
        models[o] = m
    return models


def vectorise_for(runs):
    """
    Whether a batch of ``runs`` runs in all is vectorised (see :data:`VECTORISE_FROM`).
    """
    return runs >= VECTORISE_FROM


def simulate_batch(cfgs, record=(), record_every=1, window_start=10.0, limit=LIMIT,
                   progress=None, vectorise=True):
    """
    Run every configuration of ``cfgs`` as one batch.

    Parameters
    ----------
    cfgs : list of dict
        Validated configurations (:func:`rosmotor.config.load`); they must agree
        on :data:`STRUCTURAL`. Every other numeric parameter, the noise seed,
        the active observer and the reference may differ from run to run.
    record : sequence of str
        Signals of :data:`SIGNALS` to keep as time series (active observer's
        estimate for ``xh1 .. th2``).
    record_every : int
        Keep every ``record_every``-th tick of the recorded signals.
    window_start : float
        Start [s] of the metrics window; the whole run if it ends before.
    limit : float
        Divergence threshold on the magnitude of states and outputs.
    progress : callable, optional
        ``progress(ticks_done, ticks_total)``, called every few hundred ticks.
    vectorise : bool
        False: run by run on the reference loop (same metrics and series, the
        floats of the nodes); observers without an array model always are.

    Returns
    -------
    BatchResult
        Recorded series, metrics and divergence of every run.
    """
    if not cfgs:
        raise BatchError('a batch needs at least one run')
    for name in record:
        if name not in SIGNALS:
            raise BatchError('unknown signal %r (known: %s)' % (name, ', '.join(SIGNALS)))
    _check_structure(cfgs)
    first = cfgs[0]
    b = len(cfgs)
    dt = float(first['sim_clock']['dt'])
    clock = Clock(dt, first['sim_clock']['duration'])
    n_ticks = clock.n
    substeps = int(first['plant']['substeps'])
    observers = tuple(first['controller']['observers'])
    if window_start >= n_ticks * dt - 0.5 * dt:
        window_start = 0.0
    k_window = int(np.ceil(window_start / dt - 1e-9))
    result = BatchResult(cfgs, observers, n_ticks, dt, window_start)

    models = array_models(cfgs) if vectorise else None
    if models is None:
        return _one_at_a_time(cfgs, record, record_every, window_start, limit, progress)
    params = _Params(cfgs, models)
    noise = _Noise(cfgs)
    refs = _References(cfgs)
    schedule = parse_schedule(first['controller']['swap_schedule'])
    active = np.array([observers.index(c['controller']['active_observer']) for c in cfgs])
    uniform_active = bool(np.all(active == active[0]))
    noisy = isinstance(params.noise, np.ndarray) or params.noise != 0.0

    # Stacked state: plant rows, then each observer's rows.
    stacked = [o for o in observers if o in params.models]
    stepping = params.stepping
    names = _state_names(stacked)
    x0 = [np.array([c['plant']['x1_0'] for c in cfgs]),
          np.array([c['plant']['x2_0'] for c in cfgs])]
    blocks = [('plant', slice(0, 2))]
    row = 2
    for o in stacked:
        x0 += list(models[o].x0)
        n = len(models[o].x0)
        blocks.append((o, slice(row, row + n)))
        row += n
    X = np.array(x0, dtype=float)

    rec_ticks = np.arange(0, n_ticks, max(1, int(record_every)))
    result.t = rec_ticks * dt
    series = {name: np.full((len(rec_ticks), b), np.nan) for name in record}
    acc = _Accumulators(b, observers)
    alive = None                      # indices of the live runs once some have diverged
    theta_final = [np.full(b, np.nan), np.full(b, np.nan)]

    sys_ = _StackedRK4(X, blocks, params, dt, substeps)
    u = y = x2 = None
    t_wall = time.perf_counter()
    rec_j = 0
    with np.errstate(all='ignore'):
        for k in range(n_ticks):
            t = k * dt
            if k:
                sys_.advance(k - 1, u, y, x2)
                for m in stepping.values():
                    m.advance(y, u, x2)
            X = sys_.X
            x1 = X[0]
            x2 = X[1].copy()
            if noisy:
                d = noise.draw()
                if noise.model == 'paper':
                    y = x1 + params.noise * x1 * d
                else:
                    y = x1 + params.noise * d
            else:
                y = x1.copy()
            est = {o: models[o].output(tuple(X[sl]), y, params.observer[o])
                   for o, sl in blocks[1:]}
            est.update((o, m.estimate(y)) for o, m in stepping.items())
            while schedule and schedule[0][0] <= t + 1e-12:
                active[:] = observers.index(schedule.pop(0)[1])
                uniform_active = True
            if uniform_active:
                e_act = est[observers[active[0]]]
            else:
                e_act = tuple(np.choose(active, [np.broadcast_to(est[o][i], active.shape)
                                                 for o in observers]) for i in range(4))
            r, dr, ddr = refs(t)
            u = control(y, e_act[1], e_act[2], e_act[3], r, dr, ddr, params.control)

            bad = ~(np.abs(X).max(axis=0) <= limit)
            bad |= ~(np.abs(u) <= limit)
            for e in est.values():
                bad |= ~(np.abs(e[1]) <= limit)
            for m in stepping.values():
                bad |= ~(np.abs(np.array(m.state())).max(axis=0) <= limit)

            if k >= k_window or rec_j < len(rec_ticks) and rec_ticks[rec_j] == k:
                u_star = control(x1, x2, params.theta[0], params.theta[1], r, dr, ddr,
                                 params.control)
            if k >= k_window:
                a = acc.a
                a['n'] += 1.0
                e1 = r - x1
                a['track'] += e1 * e1
                ev = x2 - e_act[1]
                a['vel'] += ev * ev
                np.maximum(a['vmax'], np.abs(ev), out=a['vmax'])
                eu = u - u_star
                a['torque'] += eu * eu
                if acc.u_prev is not None:
                    a['tv'] += np.abs(u - acc.u_prev)
                acc.u_prev = u
                for o, e in est.items():
                    ev = x2 - e[1]
                    acc.obs[o] += ev * ev
            if rec_j < len(rec_ticks) and rec_ticks[rec_j] == k:
                values = {'y': y, 'x1': x1, 'x2': x2, 'r': r, 'dr': dr, 'ddr': ddr, 'u': u,
                          'u_star': u_star, 'xh1': e_act[0], 'xh2': e_act[1],
                          'th1': e_act[2], 'th2': e_act[3]}
                for name, arr in series.items():
                    if alive is None:
                        arr[rec_j] = values[name]
                    else:
                        arr[rec_j, alive] = values[name]
                rec_j += 1
            if k == n_ticks - 1:
                idx = slice(None) if alive is None else alive
                theta_final[0][idx] = e_act[2] - params.theta[0]
                theta_final[1][idx] = e_act[3] - params.theta[1]
            if bad.any():
                for m in stepping.values():
                    m.keep(~bad)
                alive = _drop(bad, alive, b, k, dt, X, u, est, names, result, acc, sys_,
                              params, noise, refs)
                if not len(alive):
                    break
                keep = ~bad
                u, y, x2, active = u[keep], y[keep], x2[keep], active[keep]
            if progress is not None and (k % 500 == 0 or k == n_ticks - 1):
                progress(k + 1, n_ticks)
    result.wall = time.perf_counter() - t_wall
    _finish(result, acc, alive, b, observers, theta_final, series)
    return result


def _one_at_a_time(cfgs, record, record_every, window_start, limit, progress):
    """
    The batch run by run on the reference loop (small batches, or observers without
    an array model).

    The metrics, the recorded series and the divergence rule (non-finite, or
    beyond ``limit``) are those of the vectorised path.
    """
    from rosmotor.sim.reference import trace
    first = cfgs[0]
    b = len(cfgs)
    dt = float(first['sim_clock']['dt'])
    n_ticks = Clock(dt, first['sim_clock']['duration']).n
    observers = tuple(first['controller']['observers'])
    if window_start >= n_ticks * dt - 0.5 * dt:
        window_start = 0.0
    k_window = int(np.ceil(window_start / dt - 1e-9))
    result = BatchResult(cfgs, observers, n_ticks, dt, window_start)
    rec_ticks = np.arange(0, n_ticks, max(1, int(record_every)))
    result.t = rec_ticks * dt
    series = {name: np.full((len(rec_ticks), b), np.nan) for name in record}
    names = ('rms_tracking_error', 'rms_velocity_error', 'rms_torque_error', 'chattering',
             'max_velocity_error', 'theta1_error_final', 'theta2_error_final')
    m = {name: np.full(b, np.nan) for name in names}
    m.update({'rms_velocity_error.%s' % o: np.full(b, np.nan) for o in observers})
    t_wall = time.perf_counter()
    for i, cfg in enumerate(cfgs):
        p = cfg['plant']
        c = cfg['controller']
        cp = ControlParams(float(c['alpha1']), float(c['alpha2']), float(c['vartheta']))
        th1, th2 = p['theta1'], p['theta2']
        tr = trace(cfg)
        v = tr.values
        x1, x2, u = v[:, 1], v[:, 2], v[:, 3]
        act = v[np.arange(tr.ticks), 5 + 4 * tr.active]      # the active observer's xh2
        # Beyond the limit at a tick: the run ends before it, as a non-finite value does.
        beyond = ~((np.abs(x1) <= limit) & (np.abs(x2) <= limit) & (np.abs(u) <= limit)
                   & (np.abs(act) <= limit))
        done, ok = tr.ticks, tr.error is None
        if beyond.any():
            done, ok = int(np.argmax(beyond)), False
            tick, var = done, 'u' if not abs(u[done]) <= limit else 'x2'
        elif not ok:
            tick, var = tr.error.tick, '%s.%s' % (tr.error.node, tr.error.variable)
        if not ok:
            result.diverged[i] = True
            result.diverge_time[i] = tick * dt
            result.diverge_variable[i] = var
        table = np.full((n_ticks, len(SIGNALS) + len(observers)), np.nan)
        if done:
            # The ideal torque over arrays, as the metrics of a bag compute it.
            r = tr.refs[:done]
            u_star = control_over(x1[:done], x2[:done], th1, th2, r[:, 0], r[:, 1], r[:, 2], cp)
            e_act = np.array([tr.estimate(o)[:done] for o in observers])[
                tr.active[:done], np.arange(done)]
            table[:done, :7] = np.column_stack([v[:done, 0], x1[:done], x2[:done],
                                                tr.refs[:done], u[:done]])
            table[:done, 7] = u_star
            table[:done, 8:12] = e_act
            for j, o in enumerate(observers):
                table[:done, len(SIGNALS) + j] = x2[:done] - tr.estimate(o)[:done, 1]
        rows = {key: table[:, j] for j, key in enumerate(SIGNALS)}
        vel = {o: table[:, len(SIGNALS) + j] for j, o in enumerate(observers)}
        for name, arr in series.items():
            arr[:, i] = rows[name][rec_ticks]
        if ok:
            w = slice(k_window, n_ticks)
            ev = rows['x2'][w] - rows['xh2'][w]
            m['rms_tracking_error'][i] = np.sqrt(np.mean((rows['r'][w] - rows['x1'][w]) ** 2))
            m['rms_velocity_error'][i] = np.sqrt(np.mean(ev ** 2))
            m['rms_torque_error'][i] = np.sqrt(np.mean((rows['u'][w] - rows['u_star'][w]) ** 2))
            m['chattering'][i] = np.abs(np.diff(rows['u'][w])).sum() / (
                max(n_ticks - k_window - 1, 1) * dt)
            m['max_velocity_error'][i] = np.abs(ev).max()
            for o in observers:
                m['rms_velocity_error.%s' % o][i] = np.sqrt(np.mean(vel[o][w] ** 2))
            m['theta1_error_final'][i] = rows['th1'][-1] - p['theta1']
            m['theta2_error_final'][i] = rows['th2'][-1] - p['theta2']
        if progress is not None:
            progress(int((i + 1) * n_ticks / b), n_ticks)
    result.wall = time.perf_counter() - t_wall
    result.metrics = m
    result.series = series
    return result


def _drop(bad, alive, b, k, dt, X, u, est, names, result, acc, sys_, params, noise, refs):
    idx_full = np.arange(b) if alive is None else alive
    for j in np.flatnonzero(bad):
        run = idx_full[j]
        col = np.abs(X[:, j])
        if not np.isfinite(col).all():
            var = names[int(np.argmax(~np.isfinite(col)))]
        else:
            cand = [(float(col.max()), names[int(np.argmax(col))]), (abs(float(u[j])), 'u')]
            for o, e in est.items():
                cand.append((abs(float(e[1][j])), '%s.xh2' % o))
            var = max(cand, key=lambda c: c[0] if np.isfinite(c[0]) else np.inf)[1]
        result.diverged[run] = True
        result.diverge_time[run] = k * dt
        result.diverge_variable[run] = var
    keep = ~bad
    new_alive = idx_full[keep]
    acc.select(keep)
    params.select(new_alive)
    noise.select(new_alive)
    refs.select(new_alive)
    sys_.select(keep, params)
    return new_alive


def _finish(result, acc, alive, b, observers, theta_final, series):
    idx = np.arange(b) if alive is None else alive
    a = acc.a
    n = np.maximum(a['n'], 1.0)
    span = np.maximum(a['n'] - 1.0, 1.0) * result.dt
    m = {name: np.full(b, np.nan) for name in (
        'rms_tracking_error', 'rms_velocity_error', 'rms_torque_error', 'chattering',
        'max_velocity_error')}
    if len(idx):
        m['rms_tracking_error'][idx] = np.sqrt(a['track'] / n)
        m['rms_velocity_error'][idx] = np.sqrt(a['vel'] / n)
        m['rms_torque_error'][idx] = np.sqrt(a['torque'] / n)
        m['chattering'][idx] = a['tv'] / span
        m['max_velocity_error'][idx] = a['vmax']
    for o in observers:
        v = np.full(b, np.nan)
        if len(idx):
            v[idx] = np.sqrt(acc.obs[o] / n)
        m['rms_velocity_error.%s' % o] = v
    m['theta1_error_final'] = theta_final[0]
    m['theta2_error_final'] = theta_final[1]
    for name in ('theta1_error_final', 'theta2_error_final'):
        m[name][result.diverged] = np.nan
    result.metrics = m
    result.series = series


class _StackedRK4:
    """
    Classic RK4 on the stacked state of the plant and the observers (one column per run).

    The arithmetic is that of :func:`rosmotor.core.integrate.rk4`, in the same
    order, on whole arrays: ``x + h/2*k`` for the stages and
    ``x + h/6*(k1 + 2 k2 + 2 k3 + k4)`` for the step.
    """

    def __init__(self, X, blocks, params, dt, substeps):
        self.blocks = blocks
        self.dt, self.substeps = dt, substeps
        self.h = dt / substeps
        self._alloc(X, params)

    def _alloc(self, X, params):
        self.X = np.ascontiguousarray(X)
        self.S = np.empty_like(self.X)
        self.K = [np.empty_like(self.X) for _ in range(4)]
        self.T = np.empty_like(self.X)
        self.params = params
        self.funcs = [plant_f] + [params.models[name].f for name, _ in self.blocks[1:]]
        self.model_params = [params.plant] + [params.observer[name]
                                              for name, _ in self.blocks[1:]]
        self.x_rows = self._rows(self.X)
        self.s_rows = self._rows(self.S)
        self.k_rows = [self._rows(K) for K in self.K]

    def _rows(self, A):
        return [tuple(A[i] for i in range(sl.start, sl.stop)) for _, sl in self.blocks]

    def select(self, keep, params):
        """
        Keep the runs (columns) of the boolean mask ``keep``.
        """
        self._alloc(self.X[:, keep], params)

    def _f(self, t, rows, out, inputs):
        for f, p, x, dst, u in zip(self.funcs, self.model_params, rows, out, inputs):
            for d, v in zip(dst, f(t, x, u, p)):
                d[...] = v

    def advance(self, k, u, y, x2):
        """
        Integrate every run from t_k to t_{k+1} with u, y and x2 held.
        """
        h = self.h
        h2 = 0.5 * h
        h6 = h / 6.0
        X, S, T = self.X, self.S, self.T
        K1, K2, K3, K4 = self.K
        f = self._f
        models = self.params.models
        inputs = [(u,)] + [models[name].inputs(y, u, x2) for name, _ in self.blocks[1:]]
        t0 = k * self.dt
        for i in range(self.substeps):
            t = t0 + i * h
            f(t, self.x_rows, self.k_rows[0], inputs)
            np.multiply(K1, h2, out=S)
            S += X
            f(t + h2, self.s_rows, self.k_rows[1], inputs)
            np.multiply(K2, h2, out=S)
            S += X
            f(t + h2, self.s_rows, self.k_rows[2], inputs)
            np.multiply(K3, h, out=S)
            S += X
            f(t + h, self.s_rows, self.k_rows[3], inputs)
            np.multiply(K2, 2.0, out=T)
            T += K1
            np.multiply(K3, 2.0, out=S)
            T += S
            T += K4
            T *= h6
            X += T


def _run_chunk(args):
    cfgs, kw = args
    return simulate_batch(cfgs, **kw)


def simulate_parallel(cfgs, jobs=1, progress=None, **kw):
    """
    :func:`simulate_batch` split over ``jobs`` worker processes.

    Parameters
    ----------
    cfgs : list of dict
        Configurations of one batch structure.
    jobs : int
        Worker processes (1: in this process, with ``progress``).
    progress : callable, optional
        Progress callback, in-process runs only.
    **kw
        Passed to :func:`simulate_batch`; ``vectorise`` defaults to
        :func:`vectorise_for` of the whole batch.

    Returns
    -------
    list of BatchResult
        One per chunk, in the order of ``cfgs``.
    """
    kw.setdefault('vectorise', vectorise_for(len(cfgs)))
    jobs = max(1, min(int(jobs), len(cfgs)))
    if jobs == 1:
        return [simulate_batch(cfgs, progress=progress, **kw)]
    import concurrent.futures
    import multiprocessing
    bounds = np.linspace(0, len(cfgs), jobs + 1).round().astype(int)
    chunks = [(cfgs[a:b], kw) for a, b in zip(bounds[:-1], bounds[1:])]
    ctx = multiprocessing.get_context('fork')
    with concurrent.futures.ProcessPoolExecutor(jobs, mp_context=ctx) as ex:
        return list(ex.map(_run_chunk, chunks))
