"""
``rosmotor bench``: measure the transport, the graph and the core, as tables and JSON.

The bench writes measured numbers only; the prose of BENCHMARKS.md is written by
hand from them.
"""
import argparse
import json
import os
import sys
from typing import Optional

from rosmotor.cli.common import Subparsers

DEFAULT_OUT = 'bench-results.md'


def cmd_bench(args: argparse.Namespace) -> int:
    """
    ``rosmotor bench [--quick] [--out FILE]``.
    """
    from rosmotor.bench import plan as plan_mod
    from rosmotor.bench import procs, report, runner
    where = _out_problem(args.out)
    if where:
        raise procs.BenchError('bench: --out %s: %s; nothing was measured' % (args.out, where))
    plan = plan_mod.QUICK if args.quick else plan_mod.FULL
    if args.repeat:
        plan = plan._replace(repeat=args.repeat)
    command = 'rosmotor bench' + (' --quick' if args.quick else '') + (
        ' --repeat %d' % args.repeat if args.repeat else '') + (
        ' --out %s' % args.out if args.out != DEFAULT_OUT else '')

    def say(key: str, text: str) -> None:
        print('bench: %s' % text, flush=True)
    try:
        results = runner.run(plan, say)
    except procs.BenchError as e:
        print('rosmotor bench: %s' % e, file=sys.stderr)
        return 1
    print('')
    print(report.text_table(results))
    with open(args.out, 'w', encoding='utf-8') as f:
        f.write(report.markdown(results, command))
    data = os.path.splitext(args.out)[0] + '.json'
    with open(data, 'w', encoding='utf-8') as f:
        json.dump(results, f, indent=1, default=str)
    print('\nbench: wrote %s and %s (tables and figures only: BENCHMARKS.md is written by '
          'hand from them)' % (args.out, data))
    return 0


def _out_problem(path: str) -> Optional[str]:
    # Why the report could not be written at ``path`` once measured, or None.
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        return 'its folder %s does not exist' % folder
    for f in (path, os.path.splitext(path)[0] + '.json'):
        if os.path.isdir(f):
            return '%s is a folder' % f
    if not os.access(folder, os.W_OK):
        return 'its folder %s cannot be written' % folder
    return None


def register(sub: 'Subparsers') -> None:
    """
    Add ``bench`` to the subcommand parsers ``sub``.
    """
    p = sub.add_parser('bench', help='benchmarks: DDS hop, lockstep floor, graph, core, batch',
                       description='Measures, in one run: the ping-pong round trip, the '
                       'lockstep skeleton (5 processes and composed), the product graph '
                       '(multi-process and composed), the core per tick, the reference loop, '
                       'the batch sweep against a plain-Python loop, cost against duration '
                       'and memory, and the estimate of `rosmotor paper`; prints the ratios '
                       'and writes a markdown report.')
    p.add_argument('--quick', action='store_true',
                   help='short durations (about two minutes; for tests)')
    p.add_argument('--repeat', type=int, default=0, metavar='N',
                   help='ROS measurements: best of N runs (default 2, --quick 1)')
    p.add_argument('--out', default=DEFAULT_OUT, metavar='FILE',
                   help='measured tables as markdown, and FILE.json (default %s)'
                   % DEFAULT_OUT)
    p.set_defaults(func=cmd_bench)
