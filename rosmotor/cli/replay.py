"""
``rosmotor replay``: a bag on the sim clock, or an observer re-run on its data.
"""
import argparse

from rosmotor import config as config_mod, signals
from rosmotor.cli.common import Subparsers, UsageError
from rosmotor.cli.launch import add_live_flag, parse_live


def cmd_replay(args: argparse.Namespace) -> int:
    """
    ``rosmotor replay BAG``: publish, or re-estimate with ``--observer``.
    """
    from rosmotor.graph import replay
    if args.observer:
        config_mod.require_observer(args.observer)
        if not args.out_bag:
            raise UsageError('replay --observer needs --bag OUT for what the observer '
                             'estimates')
        try:
            with signals.stop_on_sigterm():
                return replay.reestimate(args.input, args.observer, args.param, args.out_bag,
                                         show_progress=not args.quiet,
                                         live=parse_live(args.live))
        except KeyboardInterrupt as e:
            from rosmotor.cli.reference import stopped
            return stopped('replay', e, args.out_bag, [args.observer])
    return replay.publish(args.input, topics=args.topic or None, rate=args.rate,
                          show_progress=not args.quiet, wait=args.wait,
                          live=parse_live(args.live))


def register(sub: 'Subparsers') -> None:
    """
    Add ``replay`` to the subcommand parsers ``sub``.
    """
    r = sub.add_parser('replay', help='replay a bag on the sim clock, or re-run an observer '
                       'on its data')
    r.add_argument('input', metavar='BAG', help='recorded bag')
    r.add_argument('--topic', action='append', metavar='TOPIC',
                   help='replay only this topic (repeatable; /clock always)')
    r.add_argument('--rate', type=float, default=1.0, metavar='RTF',
                   help='simulated seconds per wall second (default 1; 0: as fast as '
                   'possible, where a slow subscriber may miss messages, as with ros2 bag play)')
    r.add_argument('--wait', type=float, default=2.0, metavar='SEC',
                   help='wait up to SEC for subscribers before publishing (default 2)')
    r.add_argument('--observer', metavar='NAME',
                   help='drive a fresh observer node with the recorded inputs (one of %s)'
                   % ', '.join(config_mod.OBSERVERS))
    r.add_argument('--param', action='append', default=[], metavar='NODE.NAME=VALUE',
                   help='observer parameter for the re-estimation (repeatable)')
    r.add_argument('--bag', dest='out_bag', metavar='OUT',
                   help='bag for what the fresh observer estimates')
    r.add_argument('--quiet', action='store_true', help='no progress line')
    add_live_flag(r)
    r.set_defaults(func=cmd_replay)
