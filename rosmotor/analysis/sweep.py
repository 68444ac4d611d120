"""
Parameter sweeps of the reference loop (SPEC section 5), run as vectorised batches.

A sweep is a grid of values of one parameter times a number of noise seeds;
every run is a column of :func:`rosmotor.sim.batch.simulate_batch`. Runs
that differ in a parameter that shapes the loop itself (dt, substeps,
duration) are run as separate batches.
"""
import json
import math
import os
import time

import numpy as np

from rosmotor import config as config_mod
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
    for item in filter(None, (s.strip() for s in str(text).split(','))):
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


def check_param(param):
    """
    Split and check ``NODE.NAME``; it must be a numeric parameter.
    """
    node, _, name = param.partition('.')
    node = node.lstrip('/')
    if node not in config_mod.SCHEMA:
        raise SweepError('--param %s: unknown parameter, no node %r (NODE.NAME, NODE one of %s)'
                         % (param, node, ', '.join(config_mod.NODES)))
    if name not in config_mod.SCHEMA[node]:
        raise SweepError('--param %s: unknown parameter, %s has no %r (its parameters: %s)'
                         % (param, node, name, ', '.join(config_mod.SCHEMA[node])))
    if config_mod.SCHEMA[node][name].kind not in ('float', 'int'):
        raise SweepError('--param %s: only numeric parameters can be swept' % param)
    return node, name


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
        NODE.NAME of a numeric parameter.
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
    node, name = check_param(param)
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
    for v in values:
        for s in range(n_seeds):
            cfg = config_mod.load(None, [(param, v), ('plant.seed', seed0 + s)], base=base)
            out.append((float(v), seed0 + s, cfg))
    return out


def _group_key(cfg):
    return tuple(repr(cfg[n][k]) for n, k in batch_mod.STRUCTURAL)


def run_configs(cfgs, jobs=1, progress=None, client=None, **kw):
    """
    Run configurations as batches (one per group of equal loop structure).

    Parameters
    ----------
    cfgs : list of dict
        Configurations.
    jobs : int
        Worker processes; each takes a share of every batch.
    progress : callable, optional
        ``progress(done, total)`` in ticks of the largest batch.
    client : distributed.Client, optional
        Run the batches on this Dask cluster instead, in chunks of about
        ``len(batch) / jobs`` runs (:func:`rosmotor.graph.cluster.simulate_on`).
        The rows are the same: every run carries its own seed.
    **kw
        Passed to :func:`rosmotor.sim.batch.simulate_batch`.

    Returns
    -------
    list of dict
        Per run, in the order of ``cfgs``: the metrics of the batch loop plus
        ``diverged``, ``diverge_time``, ``diverge_variable``.
    stats : dict
        ``runs``, ``simulated_seconds`` (summed over runs), ``wall``,
        ``throughput`` (run-seconds per wall second), ``batches``, ``jobs``.
    """
    groups = {}
    for i, c in enumerate(cfgs):
        groups.setdefault(_group_key(c), []).append(i)
    rows = [None] * len(cfgs)
    t0 = time.perf_counter()
    sim = 0.0
    if client is not None:
        from rosmotor.graph import cluster
    for idx in groups.values():
        if client is not None:
            results = cluster.simulate_on(client, [cfgs[i] for i in idx], progress=progress,
                                          chunks=jobs, **kw)
        else:
            results = batch_mod.simulate_parallel([cfgs[i] for i in idx], jobs=jobs,
                                                  progress=progress, **kw)
        for res in results:
            sim += res.runs * res.ticks * res.dt
        flat = [(res, j) for res in results for j in range(res.runs)]
        for i, (res, j) in zip(idx, flat):
            row = {k: _f(v[j]) for k, v in res.metrics.items()}
            row.update(diverged=bool(res.diverged[j]), diverge_time=_f(res.diverge_time[j]),
                       diverge_variable=res.diverge_variable[j],
                       window_start=res.window_start)
            rows[i] = row
    wall = time.perf_counter() - t0
    stats = {'runs': len(cfgs), 'simulated_seconds': sim, 'wall': wall,
             'throughput': sim / max(wall, 1e-9), 'batches': len(groups), 'jobs': jobs}
    return rows, stats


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
        the paper's claim when the parameter is the I&I gain k1) and ``stats``.
    """
    items = sweep_configs(param, values, noise, seeds, duration, config, overrides, observer)
    cfgs = [c for _, _, c in items]
    rows, stats = run_configs(cfgs, jobs=jobs, progress=progress, client=client)
    for (v, s, _), r in zip(items, rows):
        r['value'], r['seed'] = v, s
    vals = [v for v, _, _ in items]
    table = summarise(vals, rows)
    c = cfgs[0]
    setup = {'dt': c['sim_clock']['dt'], 'substeps': c['plant']['substeps'],
             'duration': c['sim_clock']['duration'], 'noise': c['plant']['noise'],
             'noise_model': c['plant']['noise_model'],
             'seeds': sorted({s for _, s, _ in items}),
             'active_observer': c['controller']['active_observer'],
             'observers': c['controller']['observers'],
             'reference': c['controller']['reference'],
             'divergence_limit': batch_mod.LIMIT}
    claimed = PAPER_K1_WINDOW if param.lstrip('/') == '%s.k1' % registry.by_label('I&I') \
        else None
    return {'param': param, 'values': sorted(set(vals)), 'setup': setup, 'runs': rows,
            'table': table, 'window': window(table, claimed), 'stats': stats}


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
                result['runs'][0]['window_start']), '']
    lines.append('%d runs in %d batch(es), %d process(es): %.1f s wall, %.1f run-seconds '
                 'simulated per wall second.' % (st['runs'], st['batches'], st['jobs'],
                                                 st['wall'], st['throughput']))
    lines.append('')
    if w['first_diverged'] is None:
        lines.append('**No run diverged** on this grid (largest value %g).'
                     % result['values'][-1])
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


def write(result, out_dir):
    """
    Write ``sweep.json``, ``sweep.md`` and ``sweep.png`` into ``out_dir``; returns their paths.
    """
    from rosmotor.analysis import figures
    os.makedirs(out_dir, exist_ok=True)
    pj = os.path.join(out_dir, 'sweep.json')
    with open(pj, 'w', encoding='utf-8') as f:
        json.dump(result, f, indent=1)
    pm = os.path.join(out_dir, 'sweep.md')
    with open(pm, 'w', encoding='utf-8') as f:
        f.write(markdown(result))
    s = result['setup']
    pp = figures.sweep_figure(result['table'], result['param'],
                              os.path.join(out_dir, 'sweep.png'),
                              'sweep of %s: dt = %g s, %d substeps, %g s, noise %g, %d seed(s)'
                              % (result['param'], s['dt'], s['substeps'], s['duration'],
                                 s['noise'], len(s['seeds'])))
    return [pj, pm, pp]
