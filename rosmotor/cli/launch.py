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
from rosmotor.nodes.live import summary_lines
from rosmotor.wire.bag import bag_holds, failed_bag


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
    live = parse_live(args.live)
    g = Graph(cfg, bag, composed=args.composed, live=live)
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
        marked = failed_bag(bag, observers) if holds and holds[0] else None
        if marked is not None:
            held = 'bag %s closed marked failed, with the %d tick(s) computed before' % (
                bag, marked)
        print('launch: run failed (%s); %s' % (why, held), file=sys.stderr)
    if live is not None:
        for line in summary_lines(g.live_summary()):
            print(line, file=sys.stderr)
    if code in (0, 128 + signal.SIGINT, 128 + signal.SIGTERM):
        g.cleanup()
    elif g.workdir is not None:
        print('launch: node logs kept in %s' % g.workdir, file=sys.stderr)
    return code


def parse_live(value):
    """
    ``(host, port)`` of ``--live``, or None without it.
    """
    if value is None:
        return None
    from rosmotor.nodes.live import parse_address
    return parse_address(value)


def add_live_flag(p):
    """
    ``--live [[HOST:]PORT]``: serve the run to Foxglove (launch and replay).
    """
    from rosmotor.nodes.live import DEFAULT_HOST, DEFAULT_PORT
    p.add_argument('--live', nargs='?', const='%s:%d' % (DEFAULT_HOST, DEFAULT_PORT),
                   metavar='[HOST:]PORT',
                   help='watch the run live in Foxglove: a Foxglove WebSocket server on '
                   'HOST:PORT (default %s:%d; another host only when given)'
                   % (DEFAULT_HOST, DEFAULT_PORT))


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
    add_live_flag(p)
    p.set_defaults(func=cmd_launch)
