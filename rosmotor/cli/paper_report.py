"""
``rosmotor paper-report``: the paper's report from bags or reference runs.
"""
import argparse
import os
import sys

from rosmotor.cli.common import overrides, Subparsers, UsageError


def cmd_paper_report(args: argparse.Namespace) -> int:
    """
    ``rosmotor paper-report [BAG...] --out DIR``: the paper report.
    """
    from rosmotor.analysis.report import paper_report
    if not args.bags and not args.reference:
        raise UsageError('paper-report: give the paper bags, or --reference to record them '
                         'with the reference loop')
    over = overrides(args.param)
    if args.duration is not None:
        over.append(('sim_clock.duration', args.duration))

    def say(text: str) -> None:
        if not args.quiet:
            print('paper-report: %s' % text, file=sys.stderr)

    path = paper_report(args.bags, args.out, reference=args.reference, config=args.config,
                        overrides=over, extras=not args.no_extras, seeds=args.seeds,
                        extras_duration=args.extras_duration,
                        jobs=args.jobs or os.cpu_count() or 1, progress=say)
    print('paper-report: %s' % path)
    return 0


def register(sub: 'Subparsers') -> None:
    """
    Add ``paper-report`` to the subcommand parsers ``sub``.
    """
    p = sub.add_parser('paper-report', help="the paper's report from the paper bags",
                       description='Comparison, the section 3.4 claims checked and the runs '
                       'beyond the paper (Monte-Carlo over noise seeds, a persistently '
                       'exciting reference).')
    p.add_argument('bags', nargs='*', metavar='BAG', help='bags of the paper runs')
    p.add_argument('--reference', action='store_true',
                   help='record the paper runs with the reference loop first')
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
