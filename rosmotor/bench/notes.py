"""
The prose of BENCHMARKS.md around the tables, with the measured numbers.

Where the time goes, what was done, and what each proposed change is worth.
"""
from rosmotor.observers import registry


def load_note(r):
    """
    A remark on the load of the shared machine, for the machine line.
    """
    peak = max(r['load_before'], r['load_after'])
    if peak > 1.5:
        return (' (a shared machine: other test runs were active, so absolute numbers are '
                'pessimistic and vary between runs; ratios measured in one run are the more '
                'telling)')
    return ''


def _batch_fit(r):
    """
    ``(fixed us per tick, us per run-tick, runs needed for 100x)`` of the batch rows.
    """
    pts = [(b['runs'], b['wall'] / (b['duration'] * 1e3)) for b in r['batch']
           if b['jobs'] == 1]
    if len(pts) < 2:
        return None
    (b1, w1), (b2, w2) = pts[-2], pts[-1]
    per = max((w2 - w1) / (b2 - b1), 1e-12)
    fixed = max(w1 - per * b1, 0.0)
    dt = 1e-3
    goal = 100.0 * r['scalar']['run_s_per_s']
    need = goal * fixed / (dt - goal * per) if dt > goal * per else float('inf')
    return 1e6 * fixed, 1e6 * per, need


def sections(r):
    """
    Markdown lines of the sections after the tables.
    """
    sk, pr, prof = r['skeleton'], r['product'], r['profile']
    us_c = 1e6 / pr['composed']['steady_ticks_per_s']
    us_m = 1e6 / pr['multi']['steady_ticks_per_s']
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
    md += ['', 'Per tick, each of the 6 nodes with `use_sim_time` receives /clock through '
           'its own TimeSource: one more executor event, a Clock message built in Python and '
           '`set_ros_time_override` per node and tick. The loop of '
           '`rosmotor.nodes.base.spin` returns to Python for every event (22 events a tick '
           'in the skeleton, 33 in the product with the recorder), calls `until()` and the '
           'clock\'s `poll()` after each.']

    md += ['', '## Already done', '',
           '- RK4 as straight-line code generated per state length (bit-identical results): '
           'about 1.6x faster core.',
           '- The spin loop polls only nodes with timed work (the clock) and checks the '
           'context every 64 events: composed went from about 456 to about 750 ticks/s on a '
           'loaded machine.',
           '- Raw CDR on every lockstep topic (no message objects), noise drawn in blocks.',
           '- Fixed-layout CDR (`rosmotor.msgs.Shape`): each node message is packed and '
           'unpacked with one precompiled struct, the general parser as fallback (encode '
           'about 4x, decode about 4.5x faster).',
           '- Composed graph: one TimeSource per process drives every node\'s clock '
           '(`composed.share_time_source`; `use_sim_time` stays true), and the stop check '
           'after each event is one flag instead of a loop over the nodes. On the composed '
           'skeleton the shared TimeSource alone is worth %.2fx (table above).'
           % (r['whatif'][1][1]['steady_ticks_per_s'] / base)]

    fit = _batch_fit(r)
    md += ['', '## Proposals (for the owners of rosmotor/nodes and rosmotor/core)', '',
           'Measured above; in order of what they are worth per tick.', '']
    fut = r['whatif'][2][1]['steady_ticks_per_s']
    both = r['whatif'][3][1]['steady_ticks_per_s']
    md += [
        '1. **Keep the event loop in C++** (`rosmotor/nodes/base.py` `spin`): run '
        '`executor.spin_until_future_complete(future, timeout_sec=0.5)` in the loop, with a '
        '`rclpy.task.Future` that the nodes complete when they set `done` or `exit_code` '
        '(a `done` property or a `finish()` method on RosmotorNode), instead of a Python '
        '`spin_once` + `until()` + `poll()` per event. The clock\'s timed work (tick 0, '
        'pacing at `real_time_factor`) moves to a timer on a steady clock '
        '(`create_timer(period, cb, clock=rclpy.clock.Clock(clock_type=ClockType.'
        'STEADY_TIME))`) or is published before the spin. Skeleton: %.0f -> %.0f ticks/s '
        '(%.2fx); with a shared TimeSource (done in the product): %.0f ticks/s (%.2fx). '
        'The stop stays by done flags (a future, never an exception in a callback); the '
        'stop path must be tested as today.'
        % (base, fut, fut / base, both, both / base),
        '2. **Core: scalar fast path of the models** (`rosmotor/core/models.py`, '
        '`integrate.py`): the I&I observer costs %.1f us per tick against %.1f us for the '
        'plant, because `ii_f` calls `ii_output` and `logcosh` through `p.ops` every stage '
        '(40 stages a tick). Generating, like the RK4, one straight-line function per model '
        'for floats (model body inlined into the RK4 stage, `math.tanh` and parameters bound '
        'as locals once per `advance`) removes 3 calls and about 10 attribute look-ups per '
        'stage; the same generation keeps the array path for the batch. A hand-written '
        'prototype of the fused I&I step ran in about half the time of '
        '`IIObserver.advance`, with bit-identical states after 100 ticks.'
        % (c['us'][registry.by_label('I&I')], c['us']['plant']),
    ]
    if fit is not None:
        fixed, per, need = fit
        md.append(
            '3. **Batch** (`rosmotor/core/batch.py`): the batch costs about %.0f us per tick '
            'whatever its size plus %.2f us per run-tick, so it is bound by numpy call '
            'overhead (some 60 array operations per RK4 stage, 40 stages a tick) until '
            'batches are large: %s. '
            'Fewer operations per stage (the 12 `d[...] = v` row copies of `_StackedRK4._f` '
            'could go by letting the models write into the stage rows) lowers the fixed '
            'part; `rosmotor sweep` also splits a batch over the CPUs (jobs), which halves '
            'the batch size per process.'
            % (fixed, per, '100x the scalar loop needs about %.0f runs in one batch' % need
               if need != float('inf') else 'on one core it stays below 100x the scalar '
               'loop at any size'))
    md.append(
        '4. **The recorder in the composed graph** (`rosmotor/nodes/recorder.py`, '
        '`composed.py`): the recorder\'s 9 lockstep subscriptions are 9 more executor '
        'events a tick (plus its TimeSource); adding the recorder sink to the composed '
        'skeleton takes it from %.0f to %.0f ticks/s. In one process the publishing nodes '
        'could hand the bytes they publish to the recorder directly (a hook in '
        '`RosmotorNode.raw_pub` that the composed build sets), the recorder keeping its '
        'subscriptions for the multi-process graph; the bag stays byte-identical.'
        % (sk['composed']['steady_ticks_per_s'], sk['composed_rec']['steady_ticks_per_s']))
    md += findings(r)
    md += ['', 'Multi-process: the 6 node processes share 2 cores, so every microsecond of '
           'Python per message in any node lowers the tick rate; the product tick is %.0f us '
           'against %.0f us for the skeleton in the same layout.'
           % (us_m, 1e6 / sk['multi']['steady_ticks_per_s'])]
    return md


def findings(r):
    """
    Markdown lines: which targets hold, which miss, and why, from the numbers.
    """
    from rosmotor.bench.report import PAPER_RUNS, PAPER_TICKS
    from rosmotor.launch import PAPER_EXTRAS_DURATION
    sk, pr, lin, rp = r['skeleton'], r['product'], r['linear'], r['report']
    rate = {k: v['steady_ticks_per_s'] for k, v in pr.items()}
    srate = {k: v['steady_ticks_per_s'] for k, v in sk.items()}
    scalar = r['scalar']['run_s_per_s']
    fit = _batch_fit(r)
    graph_m = PAPER_RUNS * (pr['multi']['startup_s'] + PAPER_TICKS / rate['multi'])
    graph_c = PAPER_RUNS * (pr['composed']['startup_s'] + PAPER_TICKS / rate['composed'])
    md = ['', '## Reading the targets', '',
          '- **product / skeleton >= 0.7**: %.2f multi-process, %.2f composed against the '
          '5-node skeleton the target names; against the skeleton with a recorder sink (the '
          'product has a recorder) %.2f and %.2f. The recorder\'s subscriptions alone cost '
          'the composed skeleton %.0f%% of its rate; the rest of the gap is the per-message '
          'Python of the nodes: CDR, the core, bag writing and the matching (profile above).'
          % (rate['multi'] / srate['multi'], rate['composed'] / srate['composed'],
             rate['multi'] / srate['multi_rec'], rate['composed'] / srate['composed_rec'],
             100 * (1 - srate['composed_rec'] / srate['composed'])),
          '- **composed / multi-process >= 3**: %.2f for the product, %.2f for the skeleton. '
          'The composed process carries the Python work of every node on one core, while '
          'the multi-process graph spreads it over both; the more Python per tick, the '
          'smaller the ratio. Proposals 1 and 4 act on the composed graph only.'
          % (rate['composed'] / rate['multi'], srate['composed'] / srate['multi']),
          '- **core <= 100 us**: %.1f us per tick; the observers are %.0f%% of it '
          '(proposal 2).' % (r['core']['us_per_tick'], 100 * (
              sum(v for k, v in r['core']['us'].items() if k not in ('plant', 'controller')))
              / r['core']['us_per_tick'])]
    if fit is not None:
        per = fit[1]
        one = [b for b in r['batch'] if b['jobs'] == 1][-1]
        md.append(
            '- **batch >= 100x the scalar loop**: %.0fx at %d runs on one core. The batch '
            'costs %.2f us per run-tick at large sizes against %.0f us per tick for the '
            'scalar loop, so one core tops out near %.0fx whatever the size; with every '
            'core (`rosmotor sweep` default) %.0fx.'
            % (one['run_s_per_s'] / scalar, one['runs'], per, 1e3 / scalar,
               1e3 / per / scalar, r['batch'][-1]['run_s_per_s'] / scalar))
    md += [
        '- **cost linear in duration, memory flat**: %g s and %g s composed runs at %.0f and '
        '%.0f ticks/s, the halves of the long run at %.0f and %.0f ticks/s; peak RSS %.0f '
        'and %.0f MB. Differences in rate follow the load of the shared machine, not the '
        'length of the run.'
        % (lin['short']['duration'], lin['long']['duration'],
           lin['short']['steady_ticks_per_s'], lin['long']['steady_ticks_per_s'],
           lin['long']['halves'][0], lin['long']['halves'][1],
           lin['short']['peak_rss_total_mb'], lin['long']['peak_rss_total_mb']),
        '- **`rosmotor paper` <= 10 min**: the four graph runs take %.1f min multi-process '
        'or %.1f min composed; the report adds %.1f min, of which %.1f min are its batch '
        'runs beyond the paper (%d runs of %g s, jobs=%d), batches too small for the '
        'vectorisation to pay (proposal 3).'
        % (graph_m / 60, graph_c / 60, rp['wall_150s'] / 60, rp['extras_150s'] / 60,
           rp['extras'][2], PAPER_EXTRAS_DURATION, rp['jobs']),
    ]
    return md
