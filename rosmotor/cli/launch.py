"""
``rosmotor launch``: the node graph, one process per node (or composed), to a bag.
"""
import os
import signal
import sys

from rosmotor.cli.common import add_run_flags, default_bag, run_config
from rosmotor.cli.diskspace import check_room
from rosmotor.graph import processes
from rosmotor.graph.launch import describe_bag, Graph
from rosmotor.wire.bag import bag_holds


def cmd_launch(args):
    """
    ``rosmotor launch``.
    """
    base = None
    if args.from_bag:
        from rosmotor.wire.bag import run_info
        base = run_info(args.from_bag)['config']
    cfg = run_config(args, base=base)
    bag = args.bag or default_bag('graph', cfg)
    check_room([(cfg, bag)])
    # Orphans of the nodes (a node whose ``ros2 run`` ended) come back here to be reaped.
    processes.become_subreaper()
    g = Graph(cfg, bag, composed=args.composed)
    try:
        code = g.run(show_progress=not args.quiet)
    except Exception:
        g.cleanup()
        raise
    observers = cfg['controller']['observers']
    # Read once: scanning an unclosed bag takes a while.
    holds = bag_holds(bag, observers) if os.path.isdir(bag) else None
    held = describe_bag(bag, holds)
    if code == 0:
        closed, n = holds or (False, 0)
        print('launch: %d ticks in %.1f s wall (%.0f ticks/s%s) -> %s'
              % (n, g.wall, n / max(g.wall, 1e-9), ', composed' if args.composed else '', bag))
        if not closed:
            print('launch: %s' % held, file=sys.stderr)
            code = 1
        for w in g.warnings:
            print('launch: warning: %s' % w, file=sys.stderr)
    elif code in (128 + signal.SIGINT, 128 + signal.SIGTERM):
        print('launch: stopped at tick %d; %s' % (g.ticks_recorded, held), file=sys.stderr)
    else:
        why = ', '.join(g.failed) or ('no progress' if g.stalled else 'see above')
        print('launch: run failed (%s); %s' % (why, held), file=sys.stderr)
    if code in (0, 128 + signal.SIGINT, 128 + signal.SIGTERM):
        g.cleanup()
    elif g.workdir is not None:
        print('launch: node logs kept in %s' % g.workdir, file=sys.stderr)
    return code


def register(sub):
    """
    Add ``launch`` to the subcommand parsers ``sub``.
    """
    p = sub.add_parser('launch', help='run the ROS 2 node graph, recorded to a bag')
    add_run_flags(p)
    p.add_argument('--composed', action='store_true',
                   help='all nodes in one process on one executor')
    p.add_argument('--from-bag', metavar='BAG',
                   help='re-run the experiment a bag recorded (flags still override)')
    p.add_argument('--quiet', action='store_true', help='no progress line')
    p.set_defaults(func=cmd_launch)
