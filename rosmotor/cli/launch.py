"""
``rosmotor launch``: the node graph, one process per node (or composed), to a bag.
"""
import argparse
import os
import signal
import sys
from typing import Any, Dict, Optional, Tuple

from rosmotor.cli.common import add_run_flags, default_bag, run_config, Subparsers, UsageError
from rosmotor.cli.diskspace import check_room
from rosmotor.config import run_nodes
from rosmotor.graph import processes
from rosmotor.graph.launch import describe_bag, Graph
from rosmotor.nodes.live import summary_lines
from rosmotor.wire.bag import bag_holds, failed_bag


def cmd_launch(args: argparse.Namespace) -> int:
    """
    ``rosmotor launch``.
    """
    base = None
    if args.from_bag:
        from rosmotor.wire.bag import run_info
        base = run_info(args.from_bag)['config']
    cfg = run_config(args, base=base)
    nodes, peers = split_flags(args, cfg)
    if nodes is not None and 'recorder' not in nodes:
        bag = None
    else:
        bag = args.bag or default_bag('graph', cfg)
        check_room([(cfg, bag)])
    # Orphans of the nodes (a node whose ``ros2 run`` ended) come back here to be reaped.
    processes.become_subreaper()
    live = parse_live(args.live)
    g = Graph(cfg, bag, composed=args.composed, live=live, nodes=nodes, peers=peers,
              peer_timeout=args.peer_timeout)
    try:
        code = g.run(show_progress=not args.quiet)
    except Exception:
        g.cleanup()
        raise
    if g.partial:
        return _end_part(g, code)
    assert bag is not None      # a whole graph records: --bag, or the default bag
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


def split_flags(args: argparse.Namespace, cfg: Dict[str, Any]) -> Tuple[Any, Any]:
    """
    ``(nodes, peers)`` of ``--nodes`` and ``--peers`` (None when not given), checked.
    """
    from rosmotor.config import ConfigError, parse_nodes
    from rosmotor.graph.domains import parse_peers, user_domain
    nodes = peers = None
    if args.peers is not None:
        peers = parse_peers(args.peers)
    if args.peer_timeout is not None and not args.peer_timeout > 0:
        raise UsageError('--peer-timeout %g: must be a number of seconds above 0'
                         % args.peer_timeout)
    if args.nodes is None:
        return None, peers
    try:
        nodes = parse_nodes(args.nodes, cfg)
    except ConfigError as e:
        raise UsageError(str(e)) from None
    if nodes == run_nodes(cfg):
        return None, peers          # the whole graph: an ordinary launch
    if user_domain() is None:
        raise UsageError('--nodes %s: the rest of the graph runs elsewhere; export the same '
                         'ROS_DOMAIN_ID on every host of the run' % args.nodes)
    if args.live is not None:
        raise UsageError('--live serves a whole graph; run it without --nodes')
    if args.bag and 'recorder' not in nodes:
        raise UsageError('--bag %s: the recorder does not run here (--nodes %s); give --bag '
                         'where it runs' % (args.bag, args.nodes))
    return nodes, peers


def _end_part(g: Graph, code: int) -> int:
    """
    The one line of a launch that ran part of the graph; returns the exit code.
    """
    from rosmotor.wire.beats import host_name
    held = ''
    if g.bag is not None:
        observers = g.cfg['controller']['observers']
        holds = bag_holds(g.bag, observers) if os.path.isdir(g.bag) else None
        held = '; ' + describe_bag(g.bag, holds)
        if code == 0 and not (holds or (False, 0))[0]:
            code = 1
    here = '%s on %s' % (','.join(g.own), host_name())
    last = g.ticks_recorded - 1
    if g.end is not None:
        line = g.end.line
    elif code == 0:
        line = 'launch: %s: the run ended' % here
    elif code in (128 + signal.SIGINT, 128 + signal.SIGTERM):
        line = 'launch: %s: stopped by %s' % (here, g._end_state(code)[1])
    else:
        line = 'launch: %s: run failed (%s)' % (here, g._end_state(code)[1])
    line += '; last complete tick %d' % last if last >= 0 else '; no tick completed'
    if code in (0, 128 + signal.SIGINT, 128 + signal.SIGTERM):
        g.cleanup()
    elif g.workdir is not None:
        print('launch: node logs kept in %s' % g.workdir, file=sys.stderr)
    # The last line says it all: why this side ended, and what the bag holds.
    print(line + held, file=sys.stderr if code else sys.stdout)
    return code


def parse_live(value: Optional[str]) -> Optional[Tuple[str, int]]:
    """
    ``(host, port)`` of ``--live``, or None without it.
    """
    if value is None:
        return None
    from rosmotor.nodes.live import parse_address
    return parse_address(value)


def add_live_flag(p: argparse.ArgumentParser) -> None:
    """
    ``--live [[HOST:]PORT]``: serve the run to Foxglove (launch and replay).
    """
    from rosmotor.nodes.live import DEFAULT_HOST, DEFAULT_PORT
    p.add_argument('--live', nargs='?', const='%s:%d' % (DEFAULT_HOST, DEFAULT_PORT),
                   metavar='[HOST:]PORT',
                   help='watch the run live in Foxglove: a Foxglove WebSocket server on '
                   'HOST:PORT (default %s:%d; another host only when given)'
                   % (DEFAULT_HOST, DEFAULT_PORT))


def register(sub: 'Subparsers') -> None:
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
    p.add_argument('--nodes', metavar='NODE,...',
                   help='run only these nodes here; the rest of the graph runs elsewhere '
                   '(another host, with the same parameters and ROS_DOMAIN_ID); the bag is '
                   'written where the recorder runs')
    p.add_argument('--peers', metavar='HOST,...',
                   help='widen DDS discovery to these hosts (ROS_STATIC_PEERS); automatic '
                   'discovery stays on this host (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST)')
    p.add_argument('--peer-timeout', type=float, metavar='S',
                   help='with --nodes: seconds without a word from the other hosts, or '
                   'without a complete tick, before their nodes count as lost (default 10)')
    add_live_flag(p)
    p.set_defaults(func=cmd_launch)
