"""
The comparison report of recorded runs, and the paper report.

:func:`compare` is ``rosmotor compare``: metrics.json, the figures and
report.md for any rosmotor bags. :func:`paper_report` adds what reproduces
the paper: the section 3.4 claims checked on the four paper runs and, beyond
the paper, Monte-Carlo bands over noise seeds and a persistently exciting
reference, both from the batch loop.
"""
import json
import math
import os
import re

import numpy as np

from rosmotor import config as config_mod
from rosmotor.analysis import claims as claims_mod
from rosmotor.analysis.metrics import load_runs, run_metrics, WINDOW_START
from rosmotor.errors import RosmotorError
from rosmotor.observers import registry
from rosmotor.wire.bag import DISK_FULL, EXIT_DISK

PAPER_NOISE = 3e-4
# The report of `rosmotor paper`: Monte-Carlo and excitation runs (batch loop).
PAPER_SEEDS = 4
PAPER_EXTRAS_DURATION = 60.0


def _safe(text):
    return re.sub(r'[^A-Za-z0-9_.-]+', '_', text).strip('_') or 'run'


def _fmt(v, spec='%.3g'):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return '-'
    return spec % v


def _cell(text):
    # A '|' in a table cell (|th1 - theta1|) would end the cell: markdown escapes it.
    return str(text).replace('|', '\\|')


def _obs(name):
    return '->'.join(registry.label(n) for n in name.split('->'))


#: Lists, one path a line, the files a compare wrote into its output directory; the
#: next compare into the same directory removes exactly these first.
MANIFEST = 'compare-files.txt'
#: Lists, while a compare writes, the files that were in its output directory before it
#: began; a compare that finds it (the last one failed part-way) removes every other file.
PENDING = 'compare-writing.txt'
#: Marks the cells of a replay bag's row that belong to the recorded closed loop.
LOOP_MARK = ' (loop)'


class ReportError(RosmotorError):
    """
    A comparison or report that cannot be made; the message names the cause.
    """


class ReportWriteError(ReportError):
    """
    Writing the report failed part-way (exit code 4 for a full disk, else 2).
    """

    def __init__(self, out_dir, cause):
        where = ''
        if cause.filename:
            where = ' ' + re.sub(r'\.part$', '', os.path.relpath(str(cause.filename), out_dir))
        super().__init__('--out %s: cannot write%s (%s); the report is incomplete, and a '
                         'compare into the same --out removes what this one left'
                         % (out_dir, where, cause.strerror or cause))
        self.cause = cause
        if cause.errno in DISK_FULL:
            self.exit_code = EXIT_DISK


def _usage(text):
    return ReportError(text)


def check_window(window_start):
    """
    Refuse a metrics window start that is not a finite number >= 0.
    """
    try:
        w = float(window_start)
    except (TypeError, ValueError):
        w = math.nan
    if not (math.isfinite(w) and w >= 0.0):
        raise _usage('--window %s: must be a finite number >= 0 (the start of the metrics '
                     'window [s])' % window_start)
    return w


def _listing(out_dir):
    # The files compare may have written: the top level and figures/.
    found = set()
    for sub in ('', 'figures'):
        d = os.path.join(out_dir, sub)
        if os.path.isdir(d):
            found.update(os.path.join(sub, n) for n in os.listdir(d)
                         if os.path.isfile(os.path.join(d, n)))
    return found


def _read_list(path):
    with open(path, encoding='utf-8') as f:
        return [line.rstrip('\n') for line in f if line.strip()]


def _write_atomic(path, text):
    # A half-written list would make the next compare remove the wrong files.
    part = path + '.part'
    try:
        with open(part, 'w', encoding='utf-8') as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(part, path)
    finally:
        if os.path.exists(part):
            os.remove(part)


def _remove(out_dir, rels):
    root = os.path.realpath(out_dir)
    for rel in rels:
        path = os.path.realpath(os.path.join(out_dir, rel))
        if os.path.dirname(path) in (root, os.path.join(root, 'figures')) and \
                os.path.isfile(path):
            os.remove(path)


def prepare_out(out_dir):
    """
    Make ``out_dir`` ready for a report; returns the files already in it (not ours).

    A directory holding an earlier compare's report loses exactly the files
    that compare listed in :data:`MANIFEST`; anything else in it is kept. One
    that a compare left part-way (:data:`PENDING`) loses every file that was
    not there before that compare began. A report without either list, a
    file, or a path that cannot be created is refused with one line. On
    return, :data:`PENDING` lists the files kept.
    """
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise _usage('--out %s: is a file, not a directory' % out_dir)
    manifest = os.path.join(out_dir, MANIFEST)
    pending = os.path.join(out_dir, PENDING)
    if os.path.isfile(pending):
        keep = set(_read_list(pending))
        _remove(out_dir, sorted(_listing(out_dir) - keep - {PENDING}))
    elif os.path.isfile(manifest):
        _remove(out_dir, _read_list(manifest))
        if os.path.isfile(manifest):
            os.remove(manifest)
    elif os.path.isdir(out_dir):
        theirs = [n for n in ('metrics.json', 'report.md', 'report.html') if
                  os.path.exists(os.path.join(out_dir, n))]
        fig_dir = os.path.join(out_dir, 'figures')
        if os.path.isdir(fig_dir) and os.listdir(fig_dir):
            theirs.append('figures/')
        if theirs:
            raise _usage('--out %s: already holds %s that compare did not list as its own; '
                         'choose a new directory or remove them' % (out_dir, ', '.join(theirs)))
    try:
        os.makedirs(os.path.join(out_dir, 'figures'), exist_ok=True)
    except OSError as e:
        raise _usage('--out %s: cannot be created (%s)' % (out_dir, e.strerror or e))
    before = _listing(out_dir) - {PENDING, MANIFEST}
    try:
        _write_atomic(pending, ''.join('%s\n' % p for p in sorted(before)))
    except OSError as e:
        raise ReportWriteError(out_dir, e)
    return before


def _loop(m, text):
    return text + LOOP_MARK if m.get('open_loop') and text != '-' else text


def _observer_cell(m):
    if m.get('open_loop'):
        return '%s, re-estimated open loop (loop: %s)' % (
            _obs(m['observer']), _obs(m['loop_observer']))
    return _obs(m['observer'])


def _run_cell(m):
    # A run that failed part-way says so, with its tick and cause, in its own row.
    failed = m.get('failed')
    return m['label'] if not failed else '%s (%s)' % (m['label'], _cell(failed))


def metrics_table(metrics):
    """
    The metrics of the runs as a markdown table (one row per run).

    For a replay bag the velocity and parameter errors are the re-estimated
    observer's; the cells that belong to the recorded closed loop (tracking,
    torque, TV(u), steps) carry :data:`LOOP_MARK`.
    """
    lines = ['| run | observer | noise a | rms r-x1 | rms x2-xh2 | rms u-u* | TV(u) [1/s] '
             '| th1-theta1 (end) | th2-theta2 (end) | step 0 s: overshoot, 2 % settling '
             '| step 50 s: overshoot, 2 % settling |',
             '|---|---|---:|---:|---:|---:|---:|---:|---:|---|---|']
    for m in metrics:
        steps = {s['t_step']: s for s in m['steps']}
        cells = []
        for ts in (0.0, 50.0):
            s = steps.get(ts)
            if s is None:
                cells.append('-')
            else:
                settle = ('%.2f s' % s['settling_time'] if s['settling_time'] is not None
                          else 'not settled by %g s' % s['segment_end'])
                cells.append(_loop(m, '%s %%, %s' % (_fmt(s['overshoot_pct'], '%.2f'),
                                                     settle)))
        th = m['theta_error_final']
        lines.append('| %s | %s | %g | %s | %s | %s | %s | %s | %s | %s | %s |' % (
            _run_cell(m), _observer_cell(m), m['noise'],
            _loop(m, _fmt(m['rms_tracking_error'])), _fmt(m['rms_velocity_error']),
            _loop(m, _fmt(m['rms_torque_error'])), _loop(m, _fmt(m['chattering'])),
            _fmt(th[0], '%+.3g'), _fmt(th[1], '%+.3g'), cells[0], cells[1]))
    return '\n'.join(lines)


def _groups(runs):
    """
    ``{noise: [run, ...]}``: one run per observer (registry order) where two or more ran.
    """
    by = {}
    for r in runs:
        if getattr(r, 'open_loop', False):
            continue  # a re-estimation has no closed loop of its own to overlay
        if '->' not in r.observer:
            by.setdefault(r.noise, {}).setdefault(r.observer, r)
    order = {n: i for i, n in enumerate(registry.names())}
    return {n: [d[o] for o in sorted(d, key=lambda o: (order.get(o, len(order)), o))]
            for n, d in sorted(by.items()) if len(d) >= 2}


def compare(bags, out_dir, window_start=WINDOW_START, title='rosmotor comparison',
            sections=None, runs=None, jobs=1):
    """
    Compare recorded runs: metrics.json, figures (PNG), report.md and report.html.

    report.html is report.md as one self-contained page with the figures of
    the runs and overlays drawn interactively (:mod:`rosmotor.analysis.html`).
    A write that fails (a full disk) leaves the directory to the next compare
    into it, which removes what this one wrote.

    Parameters
    ----------
    bags : list of str
        rosmotor bag directories.
    out_dir : str
        Output directory (created).
    window_start : float
        Start [s] of the metrics window.
    title : str
        Heading of the report.
    sections : callable, optional
        ``sections(metrics, runs, fig_dir) -> [markdown, ...]``: further
        sections placed after the metrics table.
    runs : list of RunData, optional
        Already loaded runs (then ``bags`` is ignored).
    jobs : int
        Processes reading the bags.

    Returns
    -------
    dict
        ``metrics`` (list), ``metrics_path``, ``report``, ``html``, ``figures`` (paths).

    Raises
    ------
    rosmotor.wire.bag.BagError
        Naming the first bag that is not a readable rosmotor run.
    ReportWriteError
        A file of the report could not be written.
    """
    window_start = check_window(window_start)
    if runs is None:
        runs = load_runs(bags, jobs)
    before = prepare_out(out_dir)
    try:
        out = _write(runs, out_dir, window_start, title, sections)
        # Everything new in the directory is this compare's (its sections' files too).
        written = sorted(_listing(out_dir) - before - {MANIFEST, PENDING})
        _write_atomic(os.path.join(out_dir, MANIFEST), ''.join('%s\n' % p for p in written))
        os.remove(os.path.join(out_dir, PENDING))
    except OSError as e:
        raise ReportWriteError(out_dir, e)
    return out


def _figures(specs, fig_dir, stem, interactive):
    from rosmotor.analysis import figures
    paths = []
    for spec in specs:
        path = figures.draw_png(spec, os.path.join(fig_dir, '%s_%s.png' % (stem, spec.key)))
        interactive[os.path.relpath(path, os.path.dirname(fig_dir))] = spec
        paths.append(path)
    return paths


def _write(runs, out_dir, window_start, title, sections):
    fig_dir = os.path.join(out_dir, 'figures')
    from rosmotor.analysis import figures, html
    metrics = [run_metrics(r, window_start) for r in runs]
    interactive = {}
    per_run = []
    for i, r in enumerate(runs):
        stem = '%02d-%s' % (i + 1, _safe(r.label))
        per_run.append(_figures(figures.run_specs(r), fig_dir, stem, interactive))
    overlays = []
    for noise, pair in _groups(runs).items():
        stem = 'overlay-noise%g' % noise
        overlays.append((noise, pair, _figures(figures.overlay_specs(pair, noise), fig_dir,
                                               stem, interactive)))
    for m, paths in zip(metrics, per_run):
        m['figures'] = [os.path.relpath(p, out_dir) for p in paths]
    mpath = os.path.join(out_dir, 'metrics.json')
    _write_atomic(mpath, json.dumps(metrics, indent=1))

    w = sorted({m['window_start'] for m in metrics})
    md = ['# %s' % title, '',
          '%d run(s). Errors, rms and total variation are over t >= %s s (the whole run if '
          'it is shorter); u* is the ideal law with the true x2 and theta (offline). Steps: '
          'overshoot in %% of the step, settling into 2 %% of it until the next change of r.'
          % (len(runs), ', '.join('%g' % x for x in w)), '', '## Metrics', '',
          metrics_table(metrics), '']
    replays = [(r, m) for r, m in zip(runs, metrics) if m['open_loop']]
    if replays:
        md += ['## Open-loop re-estimations', '',
               'These bags come from `rosmotor replay --observer`: the observer was driven '
               'with the measurement and torque of a recorded closed loop and did not act on '
               'the plant. rms x2-xh2 and the parameter errors compare its estimates with the '
               'recorded ground truth. rms r-x1, rms u-u*, TV(u) and the steps, marked '
               '"%s", are those of the recorded closed loop and its observer.'
               % LOOP_MARK.strip(), '']
        md += ['- %s: %s re-estimated on the %s loop of `%s`.'
               % (r.label, _obs(m['observer']), _obs(m['loop_observer']), m['replay_of'])
               for r, m in replays]
        md.append('')
    if sections is not None:
        md += sections(metrics, runs, fig_dir)
    if overlays:
        md += ['## %s' % ' vs '.join(registry.label(r.observer) for r in overlays[0][1]), '',
               'The same figures with every observer on the same axes, one set per noise '
               'level.', '']
        for noise, pair, paths in overlays:
            md += ['### noise a = %g (%s)' % (noise, ', '.join(r.label for r in pair)), '']
            md += ['![%s](%s)' % (os.path.basename(p), os.path.relpath(p, out_dir))
                   for p in paths]
            md.append('')
    md += ['## Runs', '',
           "The paper's figures for every run: F1 r, x1 and r - x1; F2 x2, xh2 and x2 - xh2; "
           'F3 u and u - u*; F4 the parameter errors (active observer).', '']
    for r, m, paths in zip(runs, metrics, per_run):
        md += ['### %s' % r.label, '',
               '`%s`: %s, noise a = %g (%s, seed %s), reference %s, %g s, source %s.'
               % (r.path, _observer_cell(m), m['noise'], m['noise_model'], m['seed'],
                  m['reference'], m['duration'], m['source']), '']
        if m['failed']:
            md += ['**%s** (%d of %s planned ticks).'
                   % (m['failed'], m['ticks'], r.info.get('ticks', '?')), '']
        md += ['![%s](%s)' % (os.path.basename(p), os.path.relpath(p, out_dir))
               for p in paths]
        md.append('')
    rpath = os.path.join(out_dir, 'report.md')
    text = '\n'.join(md)
    _write_atomic(rpath, text)
    hpath = html.write_report(text, out_dir, interactive, os.path.join(out_dir, 'report.html'),
                              title)
    figs = [p for ps in per_run for p in ps] + [p for _, _, ps in overlays for p in ps]
    return {'metrics': metrics, 'metrics_path': mpath, 'report': rpath, 'html': hpath,
            'figures': figs}


def paper_configs(config=None, overrides=(), noise=PAPER_NOISE):
    """
    The paper runs: ``[(name, cfg), ...]``, each paper observer noise-free and noisy.

    Parameters
    ----------
    config : str, optional
        Parameters file (default: the packaged paper.yaml).
    overrides : sequence of (str, object)
        Further ``(NODE.NAME, value)`` settings (e.g. a shorter duration).
    noise : float
        Amplitude of the noisy case.

    Returns
    -------
    list of tuple
        Names like ``<observer>-noise0.0003`` and their configurations.
    """
    out = []
    for obs in registry.in_paper():
        for a in (0.0, noise):
            over = config_mod.with_observer(config, overrides, obs)
            cfg = config_mod.load(config, over + [('plant.noise', a)])
            out.append(('%s-noise%g' % (obs, a), cfg))
    return out


def reference_bags(out_dir, config=None, overrides=(), progress=None):
    """
    Record the paper runs with the in-process reference loop; returns the bag paths.
    """
    from rosmotor.sim.reference import run_to_bag
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for name, cfg in paper_configs(config, overrides):
        path = os.path.join(out_dir, name)
        if progress is not None:
            progress('reference run %s' % name)
        run_to_bag(cfg, path)
        paths.append(path)
    return paths


def claims_section(metrics):
    """
    Markdown: the section 3.4 claims, criterion, our numbers, verdict.
    """
    if not claims_mod.complete(metrics):
        return ['## The paper\'s claims', '',
                'Not checked: the claims need the four paper runs (I&I and SM, with and '
                'without noise) among the bags.', '']
    rows = claims_mod.table(metrics)
    md = ['## The paper\'s claims (section 3.4)', '',
          'Each claim with a threshold taken from its wording ("barely" = within x%g, '
          '"several-fold" >= x%g, "almost perfectly" <= %g %% of rms(x2), converged = final '
          'error within %g %% of the true value).' % (
              claims_mod.BARELY, claims_mod.SEVERAL, 100 * claims_mod.ALMOST_PERFECT,
              100 * claims_mod.CONVERGED), '',
          '| claim | criterion | we see | verdict |', '|---|---|---|---|']
    for c in rows:
        verdict = '**differs**' if c['verdict'] == 'differs' else c['verdict']
        md.append('| %s | %s | %s | %s |' % tuple(
            _cell(x) for x in (c['claim'], c['criterion'], c['observed'], verdict)))
    md += ['', claims_mod.summary(rows), '']
    return md


def _ratio_text(name, mine, others):
    parts = []
    for label, v in others:
        if mine is not None and v:
            parts.append('%s %.3g (x%.2g)' % (label, v, mine / v))
        else:
            parts.append('%s %s' % (label, _fmt(v)))
    return '%s %s; %s' % (name, _fmt(mine), ', '.join(parts))


def three_way_section(metrics):
    """
    Markdown: what the EKF does better or worse than I&I and SM, with the numbers.

    Every sentence is a comparison of the runs' metrics (ratios EKF / other,
    below 1 means the EKF's error is smaller); nothing is said that no run shows.
    """
    ekf, ii, sm = (registry.by_label(x) for x in ('EKF', 'I&I', 'SM'))
    closed = [m for m in metrics if not m['open_loop'] and '->' not in m['observer']]
    by = {(m['observer'], m['noise'] > 0): m for m in closed}
    if not all((o, n) in by for o in (ekf, ii, sm) for n in (False, True)):
        return []
    md = ['## The EKF against I&I and SM', '',
          'The EKF (SPEC section 1, one tuning for every case) on the same scenario. Ratios '
          'are EKF / other: below 1 the EKF does better. Over t >= %g s; parameter errors at '
          'the end; "converged" = within %g %% of the true value.'
          % (closed[0]['window_start'], 100 * claims_mod.CONVERGED), '']
    for noisy in (False, True):
        e, i, s = by[(ekf, noisy)], by[(ii, noisy)], by[(sm, noisy)]
        others = (('I&I', i), ('SM', s))
        md.append('**%s**' % ('noise a = %g' % e['noise'] if noisy else 'noise-free'))
        md.append('')
        for key, name in (('rms_tracking_error', 'rms(r - x1)'),
                          ('rms_velocity_error', 'rms(x2 - xh2)'),
                          ('rms_torque_error', 'rms(u - u*)'),
                          ('chattering', 'TV(u) per s')):
            md.append('- %s.' % _ratio_text(name + ': EKF', e[key],
                                            [(lab, m[key]) for lab, m in others]))
        for j, th in enumerate(('theta1', 'theta2')):
            true = e['theta_true'][j]
            words = []
            for lab, m in (('EKF', e),) + others:
                err = m['theta_error_final'][j]
                if err is None:
                    words.append('%s -' % lab)
                    continue
                ok = abs(err) <= claims_mod.CONVERGED * abs(true)
                verdict = 'converged' if ok else 'not converged'
                words.append('%s %+.3g (%s)' % (lab, err, verdict))
            md.append('- final %s error (true %g): %s.' % (th, true, ', '.join(words)))
        md.append('')
    return md


def beyond_configs(config=None, seeds=8, duration=None, noise=PAPER_NOISE):
    """
    The runs beyond the paper: each paper observer x (paper, sines reference) x noise seeds.

    Returns
    -------
    list of tuple
        ``(reference, observer, noise, seed, cfg)``; the noise-free case has one seed.
    """
    over = []
    if duration is not None:
        over.append(('sim_clock.duration', duration))
    out = []
    for ref in ('paper', 'sines'):
        for obs in registry.in_paper():
            for a, ss in ((0.0, [0]), (noise, list(range(seeds)))):
                for s in ss:
                    # One batch: every run runs every observer of the paper report.
                    cfg = config_mod.load(config, over + [
                        ('controller.observers', list(registry.in_paper())),
                        ('controller.active_observer', obs), ('controller.reference', ref),
                        ('plant.noise', a), ('plant.seed', s)])
                    out.append((ref, obs, a, s, cfg))
    return out


def beyond(out_dir, config=None, seeds=8, duration=None, jobs=1, progress=None,
           simulate=None):
    """
    Monte-Carlo over noise seeds and the persistently exciting reference, by the batch loop.

    Parameters
    ----------
    out_dir : str
        Where the figures go (``figures/`` below it) and ``beyond.json``.
    config : str, optional
        Parameters file.
    seeds : int
        Noise seeds per noisy case.
    duration : float, optional
        Simulated seconds (default: the configuration's).
    jobs : int
        Worker processes.
    progress : callable, optional
        Batch progress callback.
    simulate : callable, optional
        ``simulate(cfgs, progress=..., **kw)`` returning the batch results in
        order (default :func:`rosmotor.analysis.sweep.simulate_batch` on ``jobs``
        processes; ``rosmotor paper --scheduler`` passes the cluster's).

    Returns
    -------
    list of str
        Markdown lines of the section.
    """
    from rosmotor.analysis import figures
    from rosmotor.analysis.sweep import simulate_batch
    items = beyond_configs(config, seeds, duration)
    cfgs = [c for *_, c in items]
    n = config_mod.ticks(cfgs[0])
    every = max(1, n // 1500)
    if simulate is None:
        def simulate(cfgs, **kw):
            return simulate_batch(cfgs, jobs=jobs, **kw)
    results = simulate(cfgs, progress=progress, record=('x1', 'x2', 'r', 'xh2', 'th1', 'th2'),
                       record_every=every)
    t = results[0].t
    series = {k: np.concatenate([r.series[k] for r in results], axis=1)
              for k in results[0].series}
    met = {k: np.concatenate([r.metrics[k] for r in results]) for k in results[0].metrics}
    diverged = np.concatenate([r.diverged for r in results])
    wall = sum(r.wall for r in results)
    fig_dir = os.path.join(out_dir, 'figures')
    os.makedirs(fig_dir, exist_ok=True)
    theta = (cfgs[0]['plant']['theta1'], cfgs[0]['plant']['theta2'])

    def sel(ref, obs, noisy):
        return np.array([i for i, (rr, oo, a, _, _) in enumerate(items)
                         if rr == ref and oo == obs and (a > 0) == noisy])

    rows, figs = [], []
    for ref in ('paper', 'sines'):
        for obs in registry.in_paper():
            for noisy in (False, True):
                idx = sel(ref, obs, noisy)

                def stat(key, i=None):
                    v = met[key][idx]
                    v = v[np.isfinite(v)]
                    if not len(v):
                        return None
                    return [float(np.median(v)), float(v.min()), float(v.max())]
                rows.append({'reference': ref, 'observer': obs, 'noisy': noisy,
                             'runs': int(len(idx)), 'diverged': int(diverged[idx].sum()),
                             'rms_tracking_error': stat('rms_tracking_error'),
                             'rms_velocity_error': stat('rms_velocity_error'),
                             'theta1_error_final': stat('theta1_error_final'),
                             'theta2_error_final': stat('theta2_error_final')})
        label = {'paper': "paper's reference", 'sines': 'sines reference (persistently '
                 'exciting)'}[ref]
        specs = [('tracking', 'r - x1', lambda i: series['r'][:, i] - series['x1'][:, i]),
                 ('observer', 'x2 - xh2', lambda i: series['x2'][:, i] - series['xh2'][:, i]),
                 ('theta1', 'th1 - theta1', lambda i: series['th1'][:, i] - theta[0]),
                 ('theta2', 'th2 - theta2', lambda i: series['th2'][:, i] - theta[1])]
        for key, ylabel, get in specs:
            groups = []
            for obs in registry.in_paper():
                idx = sel(ref, obs, True)
                groups.append(('%s, noise %g' % (registry.label(obs), PAPER_NOISE),
                               registry.colour(obs), get(idx)))
            path = os.path.join(fig_dir, 'mc-%s-%s.png' % (ref, key))
            figures.band_figure(t, groups, path, '%s: %s over %d noise seeds' % (
                label, ylabel, seeds), ylabel)
            figs.append(path)
    with open(os.path.join(out_dir, 'beyond.json'), 'w', encoding='utf-8') as f:
        json.dump({'seeds': seeds, 'duration': cfgs[0]['sim_clock']['duration'],
                   'noise': PAPER_NOISE, 'rows': rows, 'wall': wall}, f, indent=1)

    def cell(v, spec='%.3g'):
        if v is None:
            return '-'
        return '%s (%s .. %s)' % (spec % v[0], spec % v[1], spec % v[2])

    md = ['## Beyond the paper', '',
          'Batch runs of the reference loop (%d runs, %g s each, %.0f s of batch time): each '
          'observer (%s) on the paper\'s reference and on a persistently exciting one (r = %g + '
          '%s), noise-free and with the paper\'s noise over %d seeds. Cells: median (min .. '
          'max) over seeds; errors over t >= %g s, parameter errors at the end.'
          % (len(cfgs), cfgs[0]['sim_clock']['duration'], wall,
             ', '.join(registry.label(o) for o in cfgs[0]['controller']['observers']),
             cfgs[0]['controller']['reference_value'],
             ' + '.join('%g sin(%g t)' % (a, w) for a, w in zip(
                 cfgs[0]['controller']['sines_amplitudes'],
                 cfgs[0]['controller']['sines_frequencies'])),
             seeds, results[0].window_start), '',
          '| reference | observer | noise | runs | diverged | rms r-x1 | rms x2-xh2 '
          '| th1-theta1 | th2-theta2 |', '|---|---|---|---:|---:|---|---|---|---|']
    for r in rows:
        md.append('| %s | %s | %s | %d | %d | %s | %s | %s | %s |' % (
            r['reference'], registry.label(r['observer']), '%g' % PAPER_NOISE if r['noisy']
            else '0', r['runs'], r['diverged'], cell(r['rms_tracking_error']),
            cell(r['rms_velocity_error']), cell(r['theta1_error_final'], '%+.3g'),
            cell(r['theta2_error_final'], '%+.3g')))
    md.append('')
    md += _convergence_text(rows, theta)
    md += ['![%s](%s)' % (os.path.basename(p), os.path.relpath(p, out_dir)) for p in figs]
    md.append('')
    return md


def _convergence_text(rows, theta):
    out = []
    for r in rows:
        if r['reference'] != 'sines' or r['theta1_error_final'] is None:
            continue
        e1, e2 = r['theta1_error_final'][0], r['theta2_error_final'][0]
        ok1 = abs(e1) <= claims_mod.CONVERGED * theta[0]
        ok2 = abs(e2) <= claims_mod.CONVERGED * theta[1]
        out.append('- sines reference, %s, %s: th1 %s (%+.3g), th2 %s (%+.3g).' % (
            registry.label(r['observer']),
            'noise %g' % PAPER_NOISE if r['noisy'] else 'noise-free',
            'converges' if ok1 else 'does not converge', e1,
            'converges' if ok2 else 'does not converge', e2))
    if out:
        out = ['With a persistently exciting reference (converged = within %g %% of the true '
               'value at the end, median over seeds):' % (100 * claims_mod.CONVERGED), ''] \
            + out + ['']
    return out


def paper_report(bags, out_dir, reference=False, config=None, overrides=(), extras=True,
                 seeds=8, extras_duration=None, jobs=1, progress=None, simulate=None):
    """
    The paper report: comparison, the section 3.4 claims and the runs beyond the paper.

    ``rosmotor paper`` calls it with the bags of the four graph runs; with
    ``reference=True`` (or no bags) the four runs are recorded first by the
    in-process reference loop into ``out_dir/bags``.

    Parameters
    ----------
    bags : list of str or None
        Bags of the four paper runs (I&I and SM, noise-free and noisy); others
        may be added, they appear in the comparison.
    out_dir : str
        Output directory.
    reference : bool
        Record the four runs with the reference loop (ignores ``bags``).
    config : str, optional
        Parameters file for the reference runs and the batch runs.
    overrides : sequence of (str, object)
        Settings for the reference runs (e.g. ``('sim_clock.duration', 20.0)``).
    extras : bool
        Add the Monte-Carlo and persistent-excitation section (batch runs).
    seeds : int
        Noise seeds of the Monte-Carlo runs.
    extras_duration : float, optional
        Simulated seconds of the batch runs (default: the configuration's).
    jobs : int
        Worker processes of the batch runs and of reading the bags.
    progress : callable, optional
        ``progress(text)`` for one-line status messages.
    simulate : callable, optional
        How the batch runs beyond the paper are computed (see :func:`beyond`).

    Returns
    -------
    str
        Path of ``report.md``.
    """
    say = progress or (lambda text: None)
    if reference or not bags:
        bags = reference_bags(os.path.join(out_dir, 'bags'), config, overrides, progress=say)

    def sections(metrics, runs, fig_dir):
        md = claims_section(metrics) + three_way_section(metrics)
        if extras:
            say('batch runs beyond the paper (%d seeds)' % seeds)
            md += beyond(out_dir, config, seeds, extras_duration, jobs, simulate=simulate)
        return md

    say('comparing %d bag(s)' % len(bags))
    out = compare(bags, out_dir, title='Ortega, Fang, Romero: I&I vs sliding-mode adaptive '
                  'observers, reproduced', sections=sections, jobs=jobs)
    return out['report']
