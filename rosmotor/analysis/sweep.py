"""
Parameter sweeps of the reference loop (SPEC section 5), and batches of runs.

A sweep is a grid of values of one parameter times a number of noise seeds.
A batch runs one compiled trace per run (:mod:`rosmotor.sim.batch`), on this
machine's cores or as chunks on a Dask cluster, and keeps of every run its
metrics (:func:`rosmotor.analysis.metrics.trace_row`, the comparison's metrics)
and, if asked, a few series.
"""
import errno
import json
import math
import os
import re
import time
import uuid

import numpy as np

from rosmotor import config as config_mod
from rosmotor.analysis import metrics as metrics_mod
from rosmotor.errors import RosmotorError
from rosmotor.observers import registry
from rosmotor.sim import batch as batch_mod

#: The paper's claimed window of k1 (Appendix A): stable and performing well for k1 in (0, 88].
PAPER_K1_WINDOW = 88.0
#: How close (as a factor) the grid must bracket a claimed edge to confirm it.
RESOLUTION = 1.25


class SweepError(RosmotorError, ValueError):
    """
    A sweep request that cannot be run; the message says why.
    """


def parse_values(text):
    """
    Parse ``V1,V2,...`` or ``LO:HI:N`` (N values, evenly spaced) into floats.

    Several comma-separated items may mix both forms: ``1,10:80:8,88,100``.
    """
    out = []
    items = [s.strip() for s in str(text).split(',')]
    if not any(items):
        raise SweepError('--values: no values given')
    for item in items:
        if not item:
            raise SweepError('--values %s: an empty item (two commas in a row, or one at an '
                             'end)' % text)
        try:
            if ':' in item:
                lo, hi, n = item.split(':')
                n = int(n)
                if n < 1:
                    raise ValueError
                out += [float(v) for v in np.linspace(float(lo), float(hi), n)]
            else:
                out.append(float(item))
        except ValueError:
            raise SweepError('--values: %r is not a number or LO:HI:N' % item)
    if not out:
        raise SweepError('--values: no values given')
    if not all(math.isfinite(v) for v in out):
        raise SweepError('--values: values must be finite')
    return out


_ELEMENT = re.compile(r'^(?P<name>[^\[\]]+)\[(?P<index>[^\]]*)\]$')


def check_param(param, cfg=None):
    """
    Split and check ``NODE.NAME`` (a numeric parameter) or ``NODE.NAME[I]``.

    ``NODE.NAME[I]`` sweeps element I (from 0) of a list parameter (``float[]``),
    e.g. ``controller.sines_amplitudes[1]``; the other elements keep their
    values. With ``cfg``, I is checked against the list's length there.

    Returns
    -------
    tuple
        ``(node, name, index)``; ``index`` is None for a scalar parameter.
    """
    node, _, name = param.partition('.')
    node = node.lstrip('/')
    index = None
    m = _ELEMENT.match(name)
    if m is not None:
        name = m.group('name')
        try:
            index = int(m.group('index'))
            if index < 0:
                raise ValueError
        except ValueError:
            raise SweepError('--param %s: the index in [] must be a whole number from 0'
                             % param) from None
    if node not in config_mod.SCHEMA:
        raise SweepError('--param %s: unknown parameter, no node %r (NODE.NAME, NODE one of %s)'
                         % (param, node, ', '.join(config_mod.NODES)))
    if name not in config_mod.SCHEMA[node]:
        raise SweepError('--param %s: unknown parameter, %s has no %r (its parameters: %s)'
                         % (param, node, name, ', '.join(config_mod.SCHEMA[node])))
    kind = config_mod.SCHEMA[node][name].kind
    if index is None and kind == 'float[]':
        raise SweepError('--param %s: a list of numbers; sweep one element of it, e.g. '
                         '%s.%s[0]' % (param, node, name))
    if index is not None and kind != 'float[]':
        raise SweepError('--param %s: only a list of numbers (float[]) has elements [I]; '
                         '%s.%s is %s' % (param, node, name, kind))
    if index is None and kind not in ('float', 'int'):
        raise SweepError('--param %s: only numeric parameters can be swept' % param)
    if index is not None and cfg is not None and index >= len(cfg[node][name]):
        raise SweepError('--param %s: %s.%s has %d element(s) (indices 0 to %d)'
                         % (param, node, name, len(cfg[node][name]),
                            len(cfg[node][name]) - 1))
    return node, name, index


def needed_observers(cfg, node):
    """
    The observers the loop needs: the active one, the scheduled ones and a swept one.

    An observer the controller never uses does not act on the loop, so a sweep
    leaves it out (it would only cost time).
    """
    ctl = cfg['controller']
    want = {ctl['active_observer']}
    want.update(name for _, name in config_mod.parse_schedule(ctl['swap_schedule']))
    if node in config_mod.OBSERVERS:
        want.add(node)
    return [o for o in ctl['observers'] if o in want]


def sweep_configs(param, values, noise=None, seeds=1, duration=None, config=None,
                  overrides=(), observer=None):
    """
    The configurations of a sweep: one per (value, seed).

    Parameters
    ----------
    param : str
        NODE.NAME of a numeric parameter, or NODE.NAME[I]: element I of a list.
    values : sequence of float
        Its values.
    noise : float, optional
        Noise amplitude (default: the configuration's).
    seeds : int
        Noise seeds per value: the configuration's seed, seed + 1, ...
        (one seed only when the noise is zero: the runs would be identical).
    duration : float, optional
        Simulated seconds.
    config : str, optional
        Parameters file (default: the packaged paper.yaml).
    overrides : sequence of (str, object)
        Further ``(NODE.NAME, value)`` settings.
    observer : str, optional
        Active observer; by default the swept node if it is an observer, else
        the configuration's.

    Returns
    -------
    list of tuple
        ``(value, seed, cfg)``.
    """
    node, name, index = check_param(param)
    over = list(overrides)
    if noise is not None:
        over.append(('plant.noise', noise))
    if duration is not None:
        over.append(('sim_clock.duration', duration))
    if observer is None and node in config_mod.OBSERVERS:
        observer = node
    if observer is not None:
        over = config_mod.with_observer(config, over, observer)
    base = config_mod.load(config, over)
    obs = needed_observers(base, node)
    base = config_mod.load(None, [('controller.observers', obs)], base=base)
    if int(seeds) < 1:
        raise SweepError('--seeds: must be at least 1')
    n_seeds = int(seeds) if base['plant']['noise'] != 0.0 else 1
    seed0 = int(base['plant']['seed'])
    out = []
    check_param(param, base)
    key = '%s.%s' % (node, name)
    for v in values:
        value = v
        if index is not None:
            value = list(base[node][name])
            value[index] = float(v)
        for s in range(n_seeds):
            cfg = config_mod.load(None, [(key, value), ('plant.seed', seed0 + s)], base=base)
            out.append((float(v), seed0 + s, cfg))
    return out


class BatchResult:
    """
    What a batch computed, one element (or column) per run.

    Attributes
    ----------
    configs : list of dict
        The runs' configurations.
    observers : tuple of str
        The observers of the first run.
    t : numpy.ndarray
        Times [s] of the recorded samples.
    series : dict
        ``{signal: array (len(t), runs)}`` for the recorded signals; NaN from a
        run's divergence on.
    metrics : dict
        ``{name: array (runs,)}``: :data:`rosmotor.analysis.metrics.BATCH_METRICS`
        and ``rms_velocity_error.<observer>``, from
        :func:`rosmotor.analysis.metrics.trace_row`; NaN for a diverged run.
    diverged : numpy.ndarray of bool
    diverge_time : numpy.ndarray
        Time [s] of the divergence (NaN if none).
    diverge_variable : list of str
        The variable that diverged ('' if none).
    window_start : float
        Start [s] of the metrics window.
    wall : float
        Wall seconds the batch took.
    """

    def __init__(self, cfgs, rows, record_every=1):
        self.configs = list(cfgs)
        first = self.configs[0]
        self.observers = tuple(first['controller']['observers'])
        self.dt = float(first['sim_clock']['dt'])
        self.ticks = config_mod.ticks(first)
        self.t = np.arange(0, self.ticks, max(1, int(record_every))) * self.dt
        names = sorted({k for r in rows for k in r['metrics']})
        self.metrics = {k: np.array([r['metrics'].get(k, np.nan) for r in rows], dtype=float)
                        for k in names}
        self.series = {k: np.column_stack([r['series'][k] for r in rows])
                       for k in rows[0]['series']}
        self.diverged = np.array([r['diverged'] for r in rows], dtype=bool)
        self.diverge_time = np.array([r['diverge_time'] for r in rows], dtype=float)
        self.diverge_variable = [r['diverge_variable'] for r in rows]
        self.window_start = rows[0]['window_start']
        self.wall = 0.0

    @property
    def runs(self):
        """
        Number of runs.
        """
        return len(self.configs)


def _rows(cfgs, jobs=1, progress=None, client=None, **kw):
    """
    :func:`rosmotor.analysis.metrics.trace_row` of every run, locally or on ``client``.
    """
    metrics_mod.check_signals(kw.get('record', ()))
    if int(jobs) < 1:
        raise SweepError('jobs must be at least 1, not %r' % jobs)
    if kw.get('record') and len({(config_mod.ticks(c), c['sim_clock']['dt'])
                                 for c in cfgs}) > 1:
        raise SweepError('runs whose series are kept must share dt and duration')
    if client is not None:
        from rosmotor.graph import cluster
        return cluster.run_on(client, cfgs, metrics_mod.trace_row, chunks=jobs,
                              progress=progress, **kw)
    return batch_mod.run_local(cfgs, metrics_mod.trace_row, jobs=jobs, progress=progress,
                               **kw)


def simulate_batch(cfgs, jobs=1, progress=None, client=None, **kw):
    """
    Run every configuration of ``cfgs``: one compiled trace per run.

    Parameters
    ----------
    cfgs : list of dict
        Validated configurations; any parameter may differ between runs (runs
        whose series are kept must share dt and duration).
    jobs : int
        Worker processes of this machine; with ``client``, chunks on the cluster.
    progress : callable, optional
        ``progress(done, total)`` in run-ticks.
    client : distributed.Client, optional
        Run the chunks as tasks on this Dask cluster.
    **kw
        ``record``, ``record_every``, ``window_start``, ``limit`` of
        :func:`rosmotor.analysis.metrics.trace_row`.

    Returns
    -------
    list of BatchResult
        One, holding every run in the order of ``cfgs`` (a list, as the
        report's batch section takes it).
    """
    cfgs = list(cfgs)
    if not cfgs:
        raise SweepError('a batch needs at least one run')
    t0 = time.perf_counter()
    rows = _rows(cfgs, jobs, progress, client, **kw)
    res = BatchResult(cfgs, rows, kw.get('record_every', 1))
    res.wall = time.perf_counter() - t0
    return [res]


def run_configs(cfgs, jobs=1, progress=None, client=None, **kw):
    """
    Run configurations as a batch and give one row of metrics per run.

    Parameters
    ----------
    cfgs : list of dict
        Configurations.
    jobs : int
        Worker processes; with ``client``, the number of chunks on the cluster
        (:func:`rosmotor.graph.cluster.run_on`). The rows are the same either
        way: every run carries its own seed.
    progress : callable, optional
        ``progress(done, total)`` in run-ticks.
    client : distributed.Client, optional
        Run the batch on this Dask cluster.
    **kw
        Passed to :func:`rosmotor.analysis.metrics.trace_row`.

    Returns
    -------
    list of dict
        Per run, in the order of ``cfgs``: the metrics plus ``diverged``,
        ``diverge_time``, ``diverge_variable``, ``window_start``.
    stats : dict
        ``runs``, ``simulated_seconds`` (summed over runs), ``wall``,
        ``throughput`` (run-seconds per wall second), ``jobs``.
    """
    t0 = time.perf_counter()
    raw = _rows(cfgs, jobs, progress, client, **kw)
    wall = time.perf_counter() - t0
    rows = [_row(r) for r in raw]
    sim = sum(config_mod.ticks(c) * float(c['sim_clock']['dt']) for c in cfgs)
    stats = {'runs': len(cfgs), 'simulated_seconds': sim, 'wall': wall,
             'throughput': sim / max(wall, 1e-9), 'jobs': jobs}
    return rows, stats


def _row(r):
    row = {k: _f(v) for k, v in sorted(r['metrics'].items())}
    row.update(diverged=bool(r['diverged']), diverge_time=_f(r['diverge_time']),
               diverge_variable=r['diverge_variable'], window_start=r['window_start'])
    return row


def _f(v):
    v = float(v)
    return v if math.isfinite(v) else None


def summarise(values, runs):
    """
    One row per swept value: divergence and error statistics over its seeds.

    Parameters
    ----------
    values : list of float
        The swept value of each run.
    runs : list of dict
        Per-run results of :func:`run_configs`.

    Returns
    -------
    list of dict
        ``value``, ``runs``, ``diverged``, ``diverged_fraction``,
        ``first_divergence`` [s], ``rms_velocity_error_{median,min,max}``,
        ``rms_tracking_error_{median,max}``, ``max_velocity_error_max`` and
        ``theta1_error_final_median``, ``theta2_error_final_median`` (over the
        runs that did not diverge).
    """
    table = []
    for v in sorted(set(values)):
        rs = [r for vv, r in zip(values, runs) if vv == v]
        ok = [r for r in rs if not r['diverged']]
        div = [r['diverge_time'] for r in rs if r['diverged']]

        def stat(key, fn):
            xs = [r[key] for r in ok if r[key] is not None]
            return float(fn(xs)) if xs else None

        table.append({
            'value': v, 'runs': len(rs), 'diverged': len(div),
            'diverged_fraction': len(div) / len(rs),
            'first_divergence': min(div) if div else None,
            'rms_velocity_error_median': stat('rms_velocity_error', np.median),
            'rms_velocity_error_min': stat('rms_velocity_error', np.min),
            'rms_velocity_error_max': stat('rms_velocity_error', np.max),
            'rms_tracking_error_median': stat('rms_tracking_error', np.median),
            'rms_tracking_error_max': stat('rms_tracking_error', np.max),
            'max_velocity_error_max': stat('max_velocity_error', np.max),
            'theta1_error_final_median': stat('theta1_error_final', np.median),
            'theta2_error_final_median': stat('theta2_error_final', np.median),
        })
    return table


def window(table, claimed=None):
    """
    Where divergence starts on the grid, and what it says about a claimed upper bound.

    Parameters
    ----------
    table : list of dict
        :func:`summarise` rows, sorted by value.
    claimed : float, optional
        Claimed largest good value (the paper's 88 for k1).

    Returns
    -------
    dict
        ``stable_up_to`` (largest value below which no run diverged),
        ``first_diverged`` (smallest value with a diverged run, or None) and,
        with ``claimed``, ``edge`` (``[lo, hi]``: the grid puts the onset of
        divergence in (lo, hi]; either may be None), ``reproduces`` and
        ``verdict`` (one sentence). ``reproduces`` is True when the grid is
        stable at a value within a factor :data:`RESOLUTION` below the claim and
        diverges within that factor above it, False when it diverges
        at or below the claim or is stable above it, and None when the grid
        is too coarse to tell.
    """
    first_bad = next((r['value'] for r in table if r['diverged']), None)
    stable = [r['value'] for r in table if first_bad is None or r['value'] < first_bad]
    out = {'stable_up_to': max(stable) if stable else None, 'first_diverged': first_bad}
    if claimed is None:
        return out
    lo, hi = out['stable_up_to'], first_bad
    out['claimed'] = claimed
    out['edge'] = [lo, hi]
    if hi is not None and hi <= claimed:
        out['reproduces'] = False
        out['verdict'] = 'runs diverge at %g, inside the claimed window' % hi
    elif lo is not None and lo > claimed:
        out['reproduces'] = False
        out['verdict'] = 'no run diverges up to %g, beyond the claimed edge' % lo
    elif (lo is not None and hi is not None and lo * RESOLUTION >= claimed
          and hi <= claimed * RESOLUTION):
        out['reproduces'] = True
        out['verdict'] = 'stable at %g, diverging at %g' % (lo, hi)
    else:
        # The onset lies somewhere in (lo, hi]; the grid cannot place it near the claim.
        out['reproduces'] = None
        out['verdict'] = ('the grid cannot tell: divergence sets in somewhere in (%s, %s], '
                          'add values near %g' % ('0' if lo is None else '%g' % lo,
                                                  'beyond the grid' if hi is None
                                                  else '%g' % hi, claimed))
    return out


def verdict_text(w):
    """
    ``reproduces``, ``does not reproduce`` or ``cannot be judged on this grid``.
    """
    return {True: 'reproduces', False: 'does not reproduce'}.get(
        w['reproduces'], 'cannot be judged on this grid')


def run_sweep(param, values, noise=None, seeds=1, duration=None, config=None, overrides=(),
              observer=None, jobs=1, progress=None, client=None):
    """
    Build, run and summarise a sweep (on a Dask cluster with ``client``).

    Returns
    -------
    dict
        ``param``, ``values``, ``setup`` (dt, substeps, duration, noise, noise
        model, seeds, observers), ``runs`` (one row per run with its value and
        seed), ``table`` (:func:`summarise`), ``window`` (:func:`window`, with
        the paper's claim when the parameter is the I&I gain k1), ``stats``,
        ``complete`` and ``missing_runs``. A sweep whose scheduler went away
        keeps the runs that had finished (``complete`` False, ``stopped`` says
        why) and judges no window.
    """
    from rosmotor.graph.cluster import ClusterLost
    items = sweep_configs(param, values, noise, seeds, duration, config, overrides, observer)
    cfgs = [c for _, _, c in items]
    stopped = None
    try:
        rows, stats = run_configs(cfgs, jobs=jobs, progress=progress, client=client)
    except ClusterLost as e:
        stopped = str(e)
        rows = [None if r is None else _row(r) for r in e.done]
        stats = {'runs': sum(r is not None for r in rows), 'simulated_seconds': 0.0,
                 'wall': 0.0, 'throughput': 0.0, 'jobs': jobs}
    kept = []
    for (v, s, _), r in zip(items, rows):
        if r is not None:
            r['value'], r['seed'] = v, s
            kept.append(r)
    vals = [r['value'] for r in kept]
    table = summarise(vals, kept)
    c = cfgs[0]
    setup = {'dt': c['sim_clock']['dt'], 'substeps': c['plant']['substeps'],
             'duration': c['sim_clock']['duration'], 'noise': c['plant']['noise'],
             'noise_model': c['plant']['noise_model'],
             'seeds': sorted({s for _, s, _ in items}),
             'active_observer': c['controller']['active_observer'],
             'observers': c['controller']['observers'],
             'reference': c['controller']['reference'],
             'divergence_limit': metrics_mod.LIMIT}
    claimed = PAPER_K1_WINDOW if param.lstrip('/') == '%s.k1' % registry.by_label('I&I') \
        else None
    win = window(table, claimed)
    missing = len(items) - len(kept)
    if stopped is not None and 'claimed' in win:
        win['reproduces'] = None
        win['verdict'] = 'not judged: %d of %d runs are missing' % (missing, len(items))
    out = {'param': param, 'values': sorted(set(v for v, _, _ in items)), 'setup': setup,
           'runs': kept, 'table': table, 'window': win, 'stats': stats,
           'complete': stopped is None, 'missing_runs': missing,
           'window_start': kept[0]['window_start'] if kept else None}
    if stopped is not None:
        out['stopped'] = stopped
    return out


def _fmt(v, spec='%.3g'):
    return '-' if v is None else spec % v


def markdown(result):
    """
    The sweep as a markdown page: setup, verdict, table.
    """
    s, w, st = result['setup'], result['window'], result['stats']
    lines = ['# Sweep of %s' % result['param'], '',
             'dt = %g s, %d RK4 substeps, %g s simulated, noise a = %g (%s), seeds %s, '
             'active observer %s (running: %s), reference %s. A run diverges when a state '
             'or output is non-finite or exceeds %g in magnitude. Errors are over t >= %g s.'
             % (s['dt'], s['substeps'], s['duration'], s['noise'], s['noise_model'],
                ', '.join(map(str, s['seeds'])), s['active_observer'],
                ', '.join(s['observers']), s['reference'], s['divergence_limit'],
                result['window_start'] or 0.0), '']
    if not result.get('complete', True):
        lines += ['**Partial sweep**: %s; %d of %d runs are missing and the table holds the '
                  'finished ones only.' % (result['stopped'], result['missing_runs'],
                                           result['missing_runs'] + len(result['runs'])), '']
    lines.append('%d runs, one compiled trace each, %d process(es) or chunk(s): %.1f s wall, '
                 '%.1f run-seconds simulated per wall second.'
                 % (st['runs'], st['jobs'], st['wall'], st['throughput']))
    lines.append('')
    if not result['runs']:
        lines.append('No run finished.')
    elif w['first_diverged'] is None:
        lines.append('**No run diverged** on this grid (largest value %g).'
                     % max(r['value'] for r in result['table']))
    else:
        # The grid brackets the onset; it does not pin it to the first diverging value.
        lines.append('**First divergence on this grid at %s = %g**; %s.'
                     % (result['param'], w['first_diverged'],
                        'it diverges already at the smallest value'
                        if w['stable_up_to'] is None else
                        'no run diverged up to %g, so divergence sets in somewhere in (%g, %g]'
                        % (w['stable_up_to'], w['stable_up_to'], w['first_diverged'])))
    if 'claimed' in w:
        lines.append('')
        lines.append('Paper (Appendix A): k1 in (0, %g] is stable, larger k1 may diverge. '
                     'On this grid at dt = %g s that window **%s** (%s).'
                     % (w['claimed'], s['dt'], verdict_text(w), w['verdict']))
    lines += ['', '| %s | runs | diverged | first divergence [s] | rms x2-xh2 median (min-max) '
              '| rms r-x1 median (max) | max abs x2-xh2 | th1-theta1 | th2-theta2 |'
              % result['param'].split('.')[-1],
              '|---:|---:|---:|---:|---|---|---:|---:|---:|']
    for r in result['table']:
        lines.append('| %g | %d | %d | %s | %s (%s-%s) | %s (%s) | %s | %s | %s |' % (
            r['value'], r['runs'], r['diverged'], _fmt(r['first_divergence'], '%.3f'),
            _fmt(r['rms_velocity_error_median']), _fmt(r['rms_velocity_error_min']),
            _fmt(r['rms_velocity_error_max']), _fmt(r['rms_tracking_error_median']),
            _fmt(r['rms_tracking_error_max']), _fmt(r['max_velocity_error_max']),
            _fmt(r['theta1_error_final_median']), _fmt(r['theta2_error_final_median'])))
    lines += ['', '![observer error and divergence](sweep.png)', '']
    return '\n'.join(lines)


#: The files a sweep writes into its ``--out``.
OUTPUTS = ('sweep.json', 'sweep.md', 'sweep.png')
#: Exit code of a sweep whose files did not fit on the disk (as ``reference``'s).
EXIT_DISK = 4
DISK_FULL = (errno.ENOSPC, errno.EDQUOT)


class SweepWriteError(SweepError):
    """
    The sweep's files could not be written; names the file, the cause and what was written.
    """

    def __init__(self, text, disk_full):
        super().__init__(text)
        self.disk_full = disk_full
        self.exit_code = EXIT_DISK if disk_full else 2


def check_out(out_dir):
    """
    Refuse an ``--out`` that is a file, already holds a sweep or cannot be written.

    Called before anything is computed, so a refused sweep costs nothing; the
    directory itself is made when the files are written.
    """
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise SweepError('--out %s: is a file, not a directory' % out_dir)
    taken = [n for n in OUTPUTS if os.path.lexists(os.path.join(out_dir, n))]
    if taken:
        raise SweepError('--out %s: already holds %s (choose a new directory)'
                         % (out_dir, ', '.join(taken)))
    d = os.path.abspath(out_dir)
    while not os.path.exists(d):
        d = os.path.dirname(d)
    if not os.path.isdir(d) or not os.access(d, os.W_OK | os.X_OK):
        raise SweepError('--out %s: cannot be created or written (%s is not a writable '
                         'directory)' % (out_dir, d))


def _atomic(path, make):
    # `make(tmp)` writes the whole file under a hidden name; one rename publishes it.
    d, name = os.path.split(path)
    base, ext = os.path.splitext(name)
    tmp = os.path.join(d, '.%s.part-%s%s' % (base, uuid.uuid4().hex[:8], ext))
    try:
        make(tmp)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.remove(tmp)
        except OSError:
            pass
        raise


def _write_text(text):
    def make(tmp):
        with open(tmp, 'w', encoding='utf-8') as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
    return make


def write(result, out_dir):
    """
    Write ``sweep.json``, ``sweep.md`` and ``sweep.png`` into ``out_dir``; returns their paths.

    Each file appears whole or not at all (written under a hidden name, then
    renamed), the table first, so a disk that fills keeps what came before.

    Raises
    ------
    SweepWriteError
        On a write error (exit code 4 for a full disk), naming the file and
        what was written.
    """
    from rosmotor.analysis import figures
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as e:
        raise SweepWriteError('sweep: --out %s: cannot be created (%s); nothing written'
                              % (out_dir, e.strerror or e), e.errno in DISK_FULL) from None
    s = result['setup']
    title = ('sweep of %s: dt = %g s, %d substeps, %g s, noise %g, %d seed(s)'
             % (result['param'], s['dt'], s['substeps'], s['duration'], s['noise'],
                len(s['seeds'])))
    steps = [('sweep.json', _write_text(json.dumps(result, indent=1))),
             ('sweep.md', _write_text(markdown(result))),
             ('sweep.png', lambda tmp: figures.sweep_figure(result['table'], result['param'],
                                                            tmp, title))]
    paths = []
    for name, make in steps:
        path = os.path.join(out_dir, name)
        try:
            _atomic(path, make)
        except OSError as e:
            full = e.errno in DISK_FULL
            kept = ('; written: %s' % ', '.join(paths)) if paths else '; nothing written'
            raise SweepWriteError('sweep: cannot write %s (%s)%s' % (
                path, e.strerror or e, kept), full) from None
        paths.append(path)
    return paths
