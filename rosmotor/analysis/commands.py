"""
Subcommands ``compare``, ``sweep`` and ``paper-report`` of the rosmotor command line.

matplotlib and the analysis modules are imported inside the handlers only.
"""
import os
import sys
import time

from rosmotor import config as config_mod


def _usage_error(text):
    from rosmotor.cli import UsageError
    return UsageError(text)


def cmd_compare(args):
    """
    ``rosmotor compare BAG... --out DIR``.
    """
    from rosmotor.analysis.report import check_window, compare
    check_window(args.window)
    out = compare(args.bags, args.out, window_start=args.window,
                  jobs=args.jobs or os.cpu_count() or 1)
    print('compare: %d run(s) -> %s (%d figures), %s'
          % (len(out['metrics']), out['metrics_path'], len(out['figures']), out['report']))
    return 0


def _overrides(items):
    from rosmotor import config as config_mod
    return [config_mod.parse_override(p) for p in items]


def cmd_sweep(args):
    """
    ``rosmotor sweep --param NODE.NAME --values V1,V2,... --out DIR``.
    """
    from rosmotor.analysis import sweep
    from rosmotor.sim.batch import BatchError
    try:
        values = sweep.parse_values(args.values)
        sweep.check_param(args.param)
    except sweep.SweepError as e:
        raise _usage_error(str(e))
    prog = None if args.quiet else _TickProgress(sys.stderr)
    try:
        result = sweep.run_sweep(args.param, values, noise=args.noise, seeds=args.seeds,
                                 duration=args.duration, config=args.config,
                                 overrides=_overrides(args.set), observer=args.observer,
                                 jobs=args.jobs or os.cpu_count() or 1, progress=prog)
    except (sweep.SweepError, BatchError) as e:
        raise _usage_error(str(e))
    paths = sweep.write(result, args.out)
    w, st = result['window'], result['stats']
    text = ('no run diverged' if w['first_diverged'] is None
            else 'first divergence on the grid at %g' % w['first_diverged'])
    if 'reproduces' in w:
        text += '; paper window (0, %g] %s (%s)' % (w['claimed'], sweep.verdict_text(w),
                                                    w['verdict'])
    print('sweep: %d runs, %s; %.1f run-s per wall s -> %s'
          % (st['runs'], text, st['throughput'], ', '.join(paths)))
    return 0


class _TickProgress:
    """
    Progress of the batches on one line: ticks done, ticks per second.
    """

    def __init__(self, stream):
        self.stream = stream
        self.start = self.last = time.monotonic()

    def __call__(self, done, total):
        now = time.monotonic()
        if now - self.last < 0.5 and done < total:
            return
        self.last = now
        rate = done / max(now - self.start, 1e-9)
        self.stream.write('\rsweep: tick %d / %d  %6.0f ticks/s ' % (done, total, rate))
        if done >= total:
            self.stream.write('\n')
            self.start = now
        self.stream.flush()


def cmd_paper_report(args):
    """
    ``rosmotor paper-report [BAG...] --out DIR``: the paper report.
    """
    from rosmotor.analysis.report import paper_report
    if not args.bags and not args.reference:
        raise _usage_error('paper-report: give the four paper bags, or --reference to record '
                           'them with the reference loop')
    over = _overrides(args.param)
    if args.duration is not None:
        over.append(('sim_clock.duration', args.duration))

    def say(text):
        if not args.quiet:
            print('paper-report: %s' % text, file=sys.stderr)

    path = paper_report(args.bags, args.out, reference=args.reference, config=args.config,
                        overrides=over, extras=not args.no_extras, seeds=args.seeds,
                        extras_duration=args.extras_duration,
                        jobs=args.jobs or os.cpu_count() or 1, progress=say)
    print('paper-report: %s' % path)
    return 0


def register(sub):
    """
    Add ``compare``, ``sweep`` and ``paper-report`` to the subcommand parsers ``sub``.
    """
    p = sub.add_parser('compare', help='offline comparison of bags: metrics, figures, report',
                       description='Reads rosmotor bags and writes DIR/metrics.json, the '
                       "paper's figures F1-F4 per run and I&I vs SM overlays (PNG) and "
                       'DIR/report.md.')
    p.add_argument('bags', nargs='+', metavar='BAG', help='rosmotor bag directories')
    p.add_argument('--out', required=True, metavar='DIR', help='output directory')
    p.add_argument('--window', type=float, default=10.0, metavar='S',
                   help='start of the metrics window [s] (default 10)')
    p.add_argument('--jobs', type=int, default=0, metavar='N',
                   help='processes reading the bags (default: one per CPU)')
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser('sweep', help='batch runs of the reference loop over a parameter grid',
                       description='Runs the reference loop, vectorised over the batch, for '
                       'every value and noise seed; writes DIR/sweep.json, sweep.md and '
                       'sweep.png (observer error and divergence against the parameter).')
    p.add_argument('--param', required=True, metavar='NODE.NAME',
                   help='numeric parameter to sweep, e.g. %s.k1' % config_mod.OBSERVERS[0])
    p.add_argument('--values', required=True, metavar='V1,V2,...',
                   help='values (items may be LO:HI:N for N evenly spaced values)')
    p.add_argument('--noise', type=float, metavar='A', help='noise amplitude a')
    p.add_argument('--seeds', type=int, default=1, metavar='N',
                   help='noise seeds per value (seed, seed+1, ...; default 1)')
    p.add_argument('--duration', type=float, metavar='S', help='simulated seconds')
    p.add_argument('--config', metavar='FILE', help='ROS 2 parameters file')
    p.add_argument('--observer', choices=config_mod.OBSERVERS,
                   help='active observer (default: the swept one, else the config\'s)')
    p.add_argument('--set', action='append', default=[], metavar='NODE.NAME=VALUE',
                   help='fixed setting for every run, e.g. sim_clock.dt=1e-4 (repeatable)')
    p.add_argument('--jobs', type=int, default=0, metavar='N',
                   help='worker processes (default: one per CPU)')
    p.add_argument('--out', required=True, metavar='DIR', help='output directory')
    p.add_argument('--quiet', action='store_true', help='no progress line')
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser('paper-report', help="the paper's report from the four paper bags",
                       description='Comparison, the section 3.4 claims checked and the runs '
                       'beyond the paper (Monte-Carlo over noise seeds, a persistently '
                       'exciting reference).')
    p.add_argument('bags', nargs='*', metavar='BAG', help='bags of the four paper runs')
    p.add_argument('--reference', action='store_true',
                   help='record the four runs with the reference loop first')
    p.add_argument('--out', required=True, metavar='DIR', help='output directory')
    p.add_argument('--config', metavar='FILE', help='ROS 2 parameters file')
    p.add_argument('--duration', type=float, metavar='S',
                   help='simulated seconds of the reference runs')
    p.add_argument('--param', action='append', default=[], metavar='NODE.NAME=VALUE',
                   help='setting of the reference runs (repeatable)')
    p.add_argument('--seeds', type=int, default=8, metavar='N',
                   help='noise seeds of the Monte-Carlo runs (default 8)')
    p.add_argument('--extras-duration', type=float, metavar='S',
                   help='simulated seconds of the batch runs (default: the config\'s)')
    p.add_argument('--no-extras', action='store_true', help='skip the batch runs')
    p.add_argument('--jobs', type=int, default=0, metavar='N',
                   help='worker processes of the batch runs (default: one per CPU)')
    p.add_argument('--quiet', action='store_true', help='no progress messages')
    p.set_defaults(func=cmd_paper_report)
