"""
The tables of ``rosmotor bench``: rows, ratios against the targets, BENCHMARKS.md.
"""
import math
import os
import platform
import time

PAPER_TICKS = 150000


def _cpu():
    try:
        with open('/proc/cpuinfo') as f:
            for line in f:
                if line.startswith('model name'):
                    return line.split(':', 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or 'unknown CPU'


def _rclpy_version():
    try:
        from importlib.metadata import version
        return version('ros-jazzy-rclpy')
    except Exception:  # noqa: B902  (any failure: just not shown)
        return 'unknown'


def paper_runs():
    """
    How many graph runs ``rosmotor paper`` makes: each paper observer, noise-free and noisy.
    """
    from rosmotor.observers import registry
    return 2 * len(registry.in_paper())


def paper_estimate(product, report_s):
    """
    Seconds of ``rosmotor paper``: its 150 s graph runs one at a time (start-up each)
    and the report.
    """
    run = product['startup_s'] + PAPER_TICKS / product['steady_ticks_per_s']
    return paper_runs() * run + report_s


def ratios(r):
    """
    The ratios and targets: ``[(key, label, value, target text, holds)]``.

    ``holds`` is None where there is no target.
    """
    sk, pr = r['skeleton'], r['product']
    rate = {k: v['steady_ticks_per_s'] for k, v in pr.items()}
    srate = {k: v['steady_ticks_per_s'] for k, v in sk.items()}
    lin = r['linear']
    d_ratio = lin['long']['duration'] / lin['short']['duration']
    durations = (lin['long']['duration'], lin['short']['duration'])
    big = [b for b in r['batch'] if b['jobs'] == 1][-1]
    par = r['batch'][-1]
    scalar = r['scalar']['run_s_per_s']
    est_multi = paper_estimate(pr['multi'], r['report']['wall_150s'])
    est_comp = paper_estimate(pr['composed'], r['report']['wall_150s'])
    out = [
        ('product_skeleton_multi', 'product / skeleton, multi-process',
         rate['multi'] / srate['multi'], '>= 0.7', rate['multi'] / srate['multi'] >= 0.7),
        ('product_skeleton_composed', 'product / skeleton, composed',
         rate['composed'] / srate['composed'], '', None),
        ('product_skeleton_rec_multi', 'product / skeleton with recorder sink, multi-process',
         rate['multi'] / srate['multi_rec'], '', None),
        # The composed product records a bag: its skeleton is the one with a recorder sink.
        ('product_skeleton_rec_composed', 'product / skeleton with recorder sink, composed',
         rate['composed'] / srate['composed_rec'], '>= 0.8',
         rate['composed'] / srate['composed_rec'] >= 0.8),
        ('composed_multi_product', 'composed / multi-process, product',
         rate['composed'] / rate['multi'], '>= 3', rate['composed'] / rate['multi'] >= 3),
        ('composed_multi_skeleton', 'composed / multi-process, skeleton',
         srate['composed'] / srate['multi'], '', None),
        ('core_us', "core per tick, the nodes' components one by one [us]",
         r['core']['us_per_tick'], '<= 10', r['core']['us_per_tick'] <= 10),
    ]
    if 'compiled_us_per_tick' in r['core']:
        cu = r['core']['compiled_us_per_tick']
        out.append(('core_compiled_us', 'core per tick, whole tick compiled [us]', cu, '<= 10',
                    cu <= 10))
    pe = r.get('peer')
    if pe:
        out += [
            ('peer_reference', 'python-control (RK45) / `rosmotor reference` (bag), wall',
             pe['reference_ratio'], '>= 1', pe['reference_ratio'] >= 1),
            ('peer_loop', 'python-control (RK45) / rosmotor loop alone (no bag), wall',
             pe['loop_ratio'], '>= 10', pe['loop_ratio'] >= 10),
        ]
    small = [b for b in r['batch'] if b['jobs'] == 1][0]
    out += [
        ('batch_scalar_small', 'batch (%d runs) / scalar loop' % small['runs'],
         small['run_s_per_s'] / scalar, '>= 100', small['run_s_per_s'] / scalar >= 100),
        ('batch_scalar', 'batch (%d runs) / scalar loop' % big['runs'],
         big['run_s_per_s'] / scalar, '>= 100', big['run_s_per_s'] / scalar >= 100),
        ('batch_scalar_jobs', 'batch (%d runs, jobs=%d) / scalar loop (1 core)'
         % (par['runs'], par['jobs']), par['run_s_per_s'] / scalar, '', None),
        ('linear_rate', 'steady ticks/s, %g s / %g s run' % durations,
         lin['long']['steady_ticks_per_s'] / lin['short']['steady_ticks_per_s'], '~ 1',
         abs(lin['long']['steady_ticks_per_s'] / lin['short']['steady_ticks_per_s'] - 1)
         <= 0.25),
        ('linear_halves', 'ticks/s, second / first half of the %g s run'
         % lin['long']['duration'], lin['long']['halves'][1] / lin['long']['halves'][0],
         '~ 1', abs(lin['long']['halves'][1] / lin['long']['halves'][0] - 1) <= 0.25),
        ('linear_wall', 'wall time ratio, %g s / %g s run (start-up included)' % durations,
         lin['long']['wall'] / lin['short']['wall'], '~ %g' % d_ratio,
         abs(lin['long']['wall'] / lin['short']['wall'] / d_ratio - 1) <= 0.25),
        ('linear_rss', 'peak RSS, %g s / %g s run' % durations,
         lin['long']['peak_rss_total_mb'] / lin['short']['peak_rss_total_mb'], '~ 1',
         lin['long']['peak_rss_total_mb'] / lin['short']['peak_rss_total_mb'] <= 1.2),
        ('paper_multi', '`rosmotor paper` estimate, multi-process [min]', est_multi / 60.0,
         '<= 10', est_multi <= 600),
        ('paper_composed', '`rosmotor paper` estimate, composed [min]', est_comp / 60.0,
         '<= 10', est_comp <= 600),
    ]
    h = r.get('hosts')
    if h and h.get('two_hosts'):
        out.append(('hosts', 'two hosts / one host, graph ticks/s', h['two_hosts'] / h['one_host'],
                    '', None))
    lv = r.get('live')
    if lv:
        # The goal is on the tick rate; the view's own CPU against the plain tick says
        # the same where the machine's load makes the two rates noisy.
        share = lv['view']['cpu_us'] * rate['composed'] / 1e6
        c = lv.get('composed')
        if c:
            out.append(('live_rate', 'live view: tick rate with / without, composed, one '
                        'client', c['live'] / c['plain'], '>= 0.9',
                        c['live'] >= 0.9 * c['plain']))
        out.append(('live_cpu_share', "live view: its CPU per tick / the composed product's "
                    'tick', share, '<= 0.1', share <= 0.1))
    return out


def _verdict(holds, value, target):
    if holds is None:
        return ''
    if holds:
        return 'holds'
    try:
        goal = float(target.split()[-1])
    except ValueError:
        return 'misses'
    if target.startswith('>='):
        return 'misses (%.0f%% short)' % (100 * (1 - value / goal))
    if target.startswith('<='):
        return 'misses (%.1fx over)' % (value / goal)
    return 'misses'


def _all(m, spec='%.0f'):
    vals = m.get('all', [])
    if len(vals) < 2:
        return ''
    return ' (runs: %s)' % ', '.join(spec % v for v in vals)


def rows(r):
    """
    The measurement rows: ``(label, layout, result, per tick or hop)``.
    """
    pp, sk, pr = r['pingpong'], r['skeleton'], r['product']
    out = [('ping-pong round trip (raw CDR, EventsExecutor)', '2 processes',
            '%.0f us median, %.0f us mean%s'
            % (pp['median_us'], pp['mean_us'], _all(pp, '%.0f us')),
            'hop %.0f us' % (pp['median_us'] / 2))]
    for key, layout in (('multi', '5 processes'), ('composed', '1 process'),
                        ('multi_rec', '6 processes'), ('composed_rec', '1 process')):
        m = sk[key]
        name = 'lockstep skeleton' + (' + recorder sink' if key.endswith('rec') else '')
        out.append((name, layout, '%.0f ticks/s%s' % (m['steady_ticks_per_s'], _all(m)),
                    '%.0f us' % (1e6 / m['steady_ticks_per_s'])))
    for key, layout in (('multi', '6 processes'), ('composed', '1 process')):
        m = pr[key]
        out.append(('product graph, %g s simulated' % m['duration'], layout,
                    '%.0f ticks/s%s; start-up %.1f s; peak RSS %.0f MB' % (
                        m['steady_ticks_per_s'], _all(m), m['startup_s'],
                        m['peak_rss_total_mb']),
                    '%.0f us' % (1e6 / m['steady_ticks_per_s'])))
    c = r['core']
    out.append(('core compute (plant + 2 observers + controller, %d substeps)' % c['substeps'],
                'in process', '%.1f us/tick: %s' % (c['us_per_tick'], ', '.join(
                    '%s %.1f' % (k, v) for k, v in c['us'].items())),
                '%.1f us' % c['us_per_tick']))
    if 'compiled_us_per_tick' in c:
        out.append(('core compute, the whole tick compiled (reference loop, small batches)',
                    'in process', '%.1f us/tick' % c['compiled_us_per_tick'],
                    '%.1f us' % c['compiled_us_per_tick']))
    fr = r.get('first_run')
    if fr:
        cases = ('cold', 'warm', 'python')
        out.append(("first run, fresh process: import + 2 ticks by the nodes' components",
                    'in process', 'cold numba cache %.2f s, warm cache %.2f s, Python path '
                    '%.2f s' % tuple(fr[k][0] + fr[k][1] for k in cases), ''))
        if all(len(fr[k]) > 2 for k in cases):
            out.append(('first run, fresh process: the same 2 ticks by the whole run '
                        'compiled', 'in process', 'cold numba cache %.2f s, warm cache '
                        '%.2f s, Python path %.2f s' % tuple(fr[k][2] for k in cases), ''))
    ref = r['reference']
    out.append(('reference loop (`rosmotor reference`, bag written)', 'in process',
                '%.0f ticks/s; 150 s run in %.0f s' % (ref['ticks_per_s'], ref['wall_150s']),
                '%.0f us' % (1e6 / ref['ticks_per_s'])))
    pe = r.get('peer')
    if pe:
        out.append(('python-control %s nlsys + input_output_response (RK45), continuous I&I '
                    'loop, %g s' % (pe['version'], pe['duration']), 'in process',
                    '%.2f s -> %.1f s at 150 s' % (pe['python_control_wall'],
                                                   pe['python_control_150s']), ''))
        out.append(('rosmotor reference, I&I only, bag written, same run', 'in process',
                    '%.2f s -> %.1f s at 150 s' % (pe['reference_wall'], pe['reference_150s']),
                    ''))
        out.append(('rosmotor loop alone (trace, no bag), I&I only, same run', 'in process',
                    '%.2f s -> %.1f s at 150 s' % (pe['loop_wall'], pe['loop_150s']), ''))
    sc = r['scalar']
    out.append(('plain-Python scalar loop (baseline)', '1 run',
                '%.2f run-s per wall s' % sc['run_s_per_s'],
                '%.0f us' % (1e6 * sc['wall'] / sc['ticks'])))
    for b in r['batch']:
        out.append(('batch sweep (%d runs x %g s, jobs=%d)' % (b['runs'], b['duration'],
                                                               b['jobs']),
                    'in process', '%.1f run-s per wall s (%.0fx scalar)' % (
                        b['run_s_per_s'], b['run_s_per_s'] / sc['run_s_per_s']),
                    '%.2f us per run-tick' % (1e3 / b['run_s_per_s'])))
    lin = r['linear']
    for key in ('short', 'long'):
        m = lin[key]
        out.append(('composed graph, %g s simulated (linearity)' % m['duration'], '1 process',
                    'wall %.1f s, %.0f ticks/s (halves %.0f, %.0f), peak RSS %.0f MB' % (
                        m['wall'], m['steady_ticks_per_s'], m['halves'][0], m['halves'][1],
                        m['peak_rss_total_mb']),
                    '%.0f us' % (1e6 / m['steady_ticks_per_s'])))
    lv = r.get('live')
    if lv:
        v, c = lv['view'], lv.get('composed')
        out.append(('live view alone: %d messages per tick to one subscribed client'
                    % v['messages_per_tick'], 'in process',
                    '%.1f us CPU per tick (SDK threads included), %.1f us wall'
                    % (v['cpu_us'], v['wall_us']), '%.1f us' % v['cpu_us']))
        if c:
            out.append(('composed graph with `--live`, one client subscribed to everything, '
                        '%g s' % c['duration'], '1 process', '%.0f ticks/s (without: %.0f '
                        'ticks/s); client got %d of %d messages offered' % (
                            c['live'], c['plain'], c['received'], c['offered']),
                        '%.0f us' % (1e6 / c['live'])))
    h = r.get('hosts')
    if h:
        per = '%g s simulated' % h['duration']
        out.append(('graph on one host: one `rosmotor launch`, one process per node (%s)'
                    % per, '6 processes',
                    '%.0f ticks/s' % h['one_host'], '%.0f us' % (1e6 / h['one_host'])))
        two = h.get('two_hosts')
        out.append(('the same graph on two hosts over a veth pair (network namespaces): '
                    '`launch --nodes` on each (%s)' % per, '3 + 3 processes',
                    'not measured: %s' % h['skipped'] if two is None else
                    '%.0f ticks/s' % two, '' if two is None else '%.0f us' % (1e6 / two)))
    from rosmotor.analysis.report import PAPER_EXTRAS_DURATION
    rp = r['report']
    out.append(('paper report: comparison of the %d bags (read, metrics, figures)'
                % paper_runs(),
                'in process', '%s -> %.0f s at 150 s' % (
                    ', '.join('%g s runs: %.1f s' % p for p in rp['points']),
                    rp['compare_150s']), ''))
    d, w, n = rp['extras']
    out.append(('paper report: batch runs beyond the paper (%d runs, jobs=%d)'
                % (n, rp['jobs']), 'in process',
                '%g s runs: %.1f s -> %.0f s at the %g s of `rosmotor paper`'
                % (d, w, rp['extras_150s'], PAPER_EXTRAS_DURATION), ''))
    for key, layout in (('multi', 'multi-process'), ('composed', 'composed')):
        est = paper_estimate(pr[key], rp['wall_150s'])
        out.append(('`rosmotor paper` estimate (%d x 150 s one at a time + report)'
                    % paper_runs(), layout,
                    '%.1f min' % (est / 60.0), ''))
    return out


def text_table(r):
    """
    The rows and ratios as plain text for the terminal.
    """
    lines = []
    for label, layout, result, per in rows(r):
        lines.append('%-58s %-12s %s%s' % (label, layout, result, '  [%s]' % per if per else ''))
    lines.append('')
    for _, label, value, target, holds in ratios(r):
        verdict = _verdict(holds, value, target)
        lines.append('%-62s %8.3g  %-8s %s' % (label, value, target, verdict))
    return '\n'.join(lines)


def _fmt(v):
    if not math.isfinite(v):
        return str(v)
    return '%.3g' % v


def profile_tables(r):
    """
    Markdown lines: the profile of the composed graph and of the core, the skeleton what-ifs.
    """
    pr, prof = r['product'], r['profile']
    us_c = 1e6 / pr['composed']['steady_ticks_per_s']
    md = ['', '## Where the time goes', '',
          'cProfile of the composed product graph (%g s simulated; %.0f ticks/s under the '
          'profiler). Shares of the running loop (start-up excluded), builtins charged to '
          'their callers; the last column scales the shares to the unprofiled composed '
          'tick of %.0f us (the profiler inflates Python calls more than C calls, so the '
          'Python rows are somewhat overstated).' % (prof['graph_s'], prof['graph_rate'], us_c),
          '', '| where | share | us per tick |', '|---|---|---|']
    for cat, share, us in prof['graph_shares']:
        md.append('| %s | %.0f%% | %.0f |' % (cat, 100 * share, us))
    md += ['', 'Functions with the most own time (composed graph, profiled run):', '',
           '| function | own s | calls |', '|---|---|---|']
    for name, tt, calls in prof['graph_top']:
        md.append('| `%s` | %.2f | %d |' % (name, tt, calls))
    c = r['core']
    md += ['', 'The core alone (no ROS), %.1f us per tick: %s us. Own time of its functions '
           '(cProfile):' % (c['us_per_tick'], ', '.join('%s %.1f' % kv
                                                        for kv in c['us'].items())), '',
           '| function | own s | calls |', '|---|---|---|']
    for name, tt, calls in prof['core_top']:
        md.append('| `%s` | %.2f | %d |' % (name, tt, calls))

    base = r['whatif'][0][1]['steady_ticks_per_s']
    md += ['', '## What the spin loop and the TimeSources cost', '',
           'The composed skeleton (5 nodes, no math) with one change at a time to the '
           'machinery the product shares with it:', '',
           '| composed skeleton | ticks/s | us per tick | vs as-is |', '|---|---|---|---|']
    rec_base = next((m['steady_ticks_per_s'] for label, m in r['whatif']
                     if label.startswith('+ recorder sink, as')), base)
    for label, m in r['whatif']:
        rate = m['steady_ticks_per_s']
        ref = rec_base if label.startswith('+ recorder') else base
        md.append('| %s | %.0f | %.0f | %.2fx |' % (label, rate, 1e6 / rate, rate / ref))
    return md


def markdown(r, command):
    """
    BENCHMARKS.md: the table, the ratios, where the time goes, the command and the machine.
    """
    plan = r['plan']
    date = time.strftime('%Y-%m-%d %H:%M %Z', time.localtime(r['t_start']))
    md = ['# rosmotor benchmarks', '',
          'Made by `%s` on %s (%s plan, %.0f s).' % (command, date, plan['name'],
                                                     r['t_end'] - r['t_start']), '',
          'Machine: %s, %d cores, Python %s, rclpy %s (PyPI wheels), Fast DDS, '
          'localhost discovery. Load average %.1f before and %.1f after the run%s.'
          % (_cpu(), os.cpu_count() or 0, platform.python_version(), _rclpy_version(),
             r['load_before'], r['load_after'], ''), '',
          '%s; tick rates are steady-state, after the first tenth of the ticks (start-up '
          'and discovery are reported apart).' % (
              'ROS measurements are the best of %d runs each (every run in brackets)'
              % plan['repeat'] if plan['repeat'] > 1 else 'Every measurement ran once'), '',
          '## Measurements', '',
          '| measurement | layout | result | per tick / hop |', '|---|---|---|---|']
    for label, layout, result, per in rows(r):
        md.append('| %s | %s | %s | %s |' % (label, layout, result, per))
    md += ['', '## Ratios and targets', '', '| ratio | value | target | verdict |',
           '|---|---|---|---|']
    for _, label, value, target, holds in ratios(r):
        md.append('| %s | %s | %s | %s |' % (label, _fmt(value), target,
                                             _verdict(holds, value, target)))
    md += profile_tables(r)
    return '\n'.join(md) + '\n'
