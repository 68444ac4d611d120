"""
Runs the plan of ``rosmotor bench`` and collects every number in one dict.
"""
import os
import tempfile
import time

from rosmotor.bench import compute, graph, hosts, live, pingpong, profiling, skeleton

# Composed-skeleton variants: what each proposed change to the spin loop is worth.
WHATIF = (
    ('as the product (base.spin, one TimeSource per node)', {}),
    ('one shared TimeSource for the process', {'shared_clock': True}),
    ('spin_until_future_complete (no per-event Python loop)', {'spin_mode': 'future'}),
    ('shared TimeSource + spin_until_future_complete',
     {'shared_clock': True, 'spin_mode': 'future'}),
    ('no use_sim_time at all (not allowed by the SPEC; bound)',
     {'sim_time': False, 'spin_mode': 'future'}),
    ('+ recorder sink, as the product', {'recorder': True}),
    ('+ recorder sink, shared TimeSource + spin_until_future_complete',
     {'recorder': True, 'shared_clock': True, 'spin_mode': 'future'}),
)


def loadavg():
    """
    The 1-minute load average (0.0 where /proc is missing).
    """
    try:
        return os.getloadavg()[0]
    except OSError:
        return 0.0


def best(fn, repeat, key, low=False):
    """
    Best of ``repeat`` calls of ``fn()`` by ``key``; the others kept under ``all``.
    """
    runs = [fn() for _ in range(max(1, repeat))]
    pick = (min if low else max)(runs, key=lambda r: r[key])
    out = dict(pick)
    out['all'] = [r[key] for r in runs]
    return out


def run(plan, say=print):
    """
    Measure everything of ``plan`` (:mod:`rosmotor.bench.plan`).

    ``say(label, text)`` is told each result as it is measured.
    """
    r = {'plan': plan._asdict(), 'load_before': loadavg(), 't_start': time.time()}
    rep = plan.repeat

    r['pingpong'] = best(lambda: pingpong.measure(plan.pingpong_rounds, plan.pingpong_warmup),
                         rep, 'median_us', low=True)
    pp = r['pingpong']
    say('pingpong', 'ping-pong round trip, 2 processes: median %.0f us, mean %.0f us '
        '(one hop ~%.0f us)' % (pp['median_us'], pp['mean_us'], pp['median_us'] / 2))

    sk = r['skeleton'] = {}
    for key, composed, rec, ticks in (
            ('multi', False, False, plan.skeleton_multi_ticks),
            ('composed', True, False, plan.skeleton_composed_ticks),
            ('multi_rec', False, True, plan.skeleton_multi_ticks),
            ('composed_rec', True, True, plan.skeleton_composed_ticks)):
        sk[key] = best(lambda: skeleton.measure(composed, ticks, recorder=rec), rep,
                       'steady_ticks_per_s')
        say('skeleton_' + key, 'lockstep skeleton, %s%s: %.0f ticks/s' % (
            'composed' if composed else '%d processes' % sk[key]['processes'],
            ' + recorder sink' if rec else '', sk[key]['steady_ticks_per_s']))

    r['whatif'] = []
    for label, kw in WHATIF:
        m = best(lambda: skeleton.measure(True, plan.whatif_ticks, **kw), rep,
                 'steady_ticks_per_s')
        r['whatif'].append((label, m))
        say('whatif', 'composed skeleton, %s: %.0f ticks/s' % (label, m['steady_ticks_per_s']))

    pr = r['product'] = {}
    for key, composed, dur in (('multi', False, plan.product_multi_s),
                               ('composed', True, plan.product_composed_s)):
        pr[key] = best(lambda: graph.run(dur, composed), rep, 'steady_ticks_per_s')
        pr[key]['duration'] = dur
        say('product_' + key, 'product graph, %s, %g s simulated: %.0f ticks/s '
            '(start-up %.1f s)' % ('composed' if composed else '%d processes'
                                   % pr[key]['processes'], dur,
                                   pr[key]['steady_ticks_per_s'], pr[key]['startup_s']))

    r['core'] = best(lambda: compute.core_per_tick(plan.core_ticks), rep, 'us_per_tick',
                     low=True)
    say('core', 'core per tick (plant + 2 observers + controller, %d substeps): %.1f us'
        % (r['core']['substeps'], r['core']['us_per_tick']))

    r['first_run'] = compute.first_run()
    fr = r['first_run']
    say('first_run', 'first run, fresh process (import + 2 ticks, node path + whole run): '
        'cold cache %.2f s, warm cache %.2f s, Python path %.2f s' % tuple(
            sum(fr[k]) for k in ('cold', 'warm', 'python')))

    r['reference'] = best(lambda: compute.reference_loop(plan.reference_s), rep,
                          'ticks_per_s')
    say('reference', 'reference loop (bag included): %.0f ticks/s, 150 s run in %.0f s'
        % (r['reference']['ticks_per_s'], r['reference']['wall_150s']))

    r['peer'] = best(lambda: compute.python_control(plan.peer_s), rep, 'loop_ratio')
    pe = r['peer']
    say('peer', 'python-control %s (nlsys, RK45), I&I loop, %g s: %.2f s; rosmotor reference '
        '%.2f s (%.2fx), loop alone %.2f s (%.2fx)' % (
            pe['version'], pe['duration'], pe['python_control_wall'], pe['reference_wall'],
            pe['reference_ratio'], pe['loop_wall'], pe['loop_ratio']))

    r['scalar'] = best(lambda: compute.scalar_loop(plan.scalar_s), rep, 'run_s_per_s')
    say('scalar', 'plain-Python scalar loop: %.2f run-s per wall s'
        % r['scalar']['run_s_per_s'])
    r['batch'] = []
    for runs in plan.batch_runs:
        b = best(lambda: compute.batch_sweep(runs, plan.batch_s), rep, 'run_s_per_s')
        r['batch'].append(b)
        say('batch', 'batch sweep, %d runs: %.1f run-s per wall s (%.0fx the scalar loop)'
            % (runs, b['run_s_per_s'], b['run_s_per_s'] / r['scalar']['run_s_per_s']))

    jobs = os.cpu_count() or 1
    if jobs > 1:
        runs = plan.batch_runs[-1]
        b = best(lambda: compute.batch_sweep(runs, plan.batch_s, jobs), rep, 'run_s_per_s')
        r['batch'].append(b)
        say('batch', 'batch sweep, %d runs, %d jobs: %.1f run-s per wall s (%.0fx)'
            % (runs, jobs, b['run_s_per_s'], b['run_s_per_s'] / r['scalar']['run_s_per_s']))

    short = dict(pr['composed'])
    long_ = best(lambda: graph.run(plan.linear_long_s, True), plan.linear_repeat,
                 'steady_ticks_per_s')
    long_['duration'] = plan.linear_long_s
    r['linear'] = {'short': short, 'long': long_}
    say('linear', 'composed graph %g s vs %g s simulated: wall %.1f s vs %.1f s, '
        'peak RSS %.0f MB vs %.0f MB' % (short['duration'], long_['duration'], short['wall'],
                                         long_['wall'], short['peak_rss_total_mb'],
                                         long_['peak_rss_total_mb']))

    lv = r['live'] = {'view': live.in_process(plan.live_ticks)}
    say('live', 'live view, one client subscribed to everything: %.1f us CPU per tick in '
        'process' % lv['view']['cpu_us'])
    if plan.live_s > 0:
        c = lv['composed'] = live.measure(plan.live_s, True, rep)
        say('live', 'composed graph with the live view: %.0f ticks/s without, %.0f with'
            % (c['plain'], c['live']))

    h = r['hosts'] = hosts.measure(plan.hosts_s)
    say('hosts', 'graph on two hosts (veth pair), one process per node: %s; on one host '
        '%.0f ticks/s' % ('not measured: %s' % h['skipped'] if 'skipped' in h else
                          '%.0f ticks/s' % h['two_hosts'], h['one_host']))

    rp = r['report'] = compute.report_time(plan.report_s, plan.extras_s)
    say('report', 'paper report at 150 s: comparison %.0f s + batch runs %.0f s = %.0f s'
        % (rp['compare_150s'], rp['extras_150s'], rp['wall_150s']))

    with tempfile.TemporaryDirectory(prefix='rosmotor-bench-') as tmp:
        gpath, cpath = os.path.join(tmp, 'graph.prof'), os.path.join(tmp, 'core.prof')
        prof_run = graph.profile(plan.profile_graph_s, gpath)
        us = 1e6 / pr['composed']['steady_ticks_per_s']
        profiling.profile_core(cpath, plan.profile_core_ticks)
        r['profile'] = {
            'graph_rate': prof_run['steady_ticks_per_s'], 'graph_s': plan.profile_graph_s,
            'graph_shares': profiling.shares(gpath, us),
            'graph_top': profiling.top(gpath, 15),
            'core_top': profiling.top(cpath, 10, within=lambda f, n: 'bench/' not in f),
        }
    say('profile', 'profiled the composed graph (%g s simulated) and the core'
        % plan.profile_graph_s)
    r['load_after'] = loadavg()
    r['t_end'] = time.time()
    return r
