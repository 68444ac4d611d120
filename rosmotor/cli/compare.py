"""
``rosmotor compare``: metrics, figures and a report from any rosmotor bags.

matplotlib and the analysis modules are imported inside the handler only.
"""
import argparse
import os

from rosmotor.cli.common import Subparsers


def cmd_compare(args: argparse.Namespace) -> int:
    """
    ``rosmotor compare BAG... --out DIR``.
    """
    from rosmotor.analysis.report import check_window, compare
    from rosmotor.wire.baginfo import failure_note
    check_window(args.window)
    for bag in args.bags:
        note = failure_note(bag)
        if note is not None:
            print('compare: %s' % note)
    out = compare(args.bags, args.out, window_start=args.window,
                  jobs=args.jobs or os.cpu_count() or 1)
    print('compare: %d run(s) -> %s (%d figures), %s, %s'
          % (len(out['metrics']), out['metrics_path'], len(out['figures']), out['report'],
             out['html']))
    return 0


def register(sub: 'Subparsers') -> None:
    """
    Add ``compare`` to the subcommand parsers ``sub``.
    """
    p = sub.add_parser('compare', help='offline comparison of bags: metrics, figures, report',
                       description='Reads rosmotor bags and writes DIR/metrics.json, the '
                       "paper's figures F1-F4 per run and I&I vs SM overlays (PNG), "
                       'DIR/report.md and DIR/report.html (the same report with its figures '
                       'interactive, in one self-contained file).')
    p.add_argument('bags', nargs='+', metavar='BAG', help='rosmotor bag directories')
    p.add_argument('--out', required=True, metavar='DIR', help='output directory')
    p.add_argument('--window', type=float, default=10.0, metavar='S',
                   help='start of the metrics window [s] (default 10)')
    p.add_argument('--jobs', type=int, default=0, metavar='N',
                   help='processes reading the bags (default: one per CPU)')
    p.set_defaults(func=cmd_compare)
