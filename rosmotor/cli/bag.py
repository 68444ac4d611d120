"""
``rosmotor bag info``: what a bag holds, readable or damaged.
"""
import argparse
import os

from rosmotor.cli.common import Subparsers
from rosmotor.wire.bag import BagError, RUN_FILE
from rosmotor.wire.baginfo import bag_info


def _refuse_non_bag(path: str) -> None:
    # What the readers say of such a directory points to ``bag info``: say here what it is.
    if not os.path.isdir(path):
        return
    names = os.listdir(path)
    if not names:
        raise BagError('bag %s: an empty directory, not a bag' % path)
    if 'metadata.yaml' not in names and RUN_FILE not in names:
        what = ('an MCAP file but ' if any(n.endswith('.mcap') for n in names) else '')
        raise BagError('bag %s: holds %sno metadata.yaml and no %s: not a rosmotor bag, or one '
                       'whose recorder stopped before it began' % (path, what, RUN_FILE))


def cmd_bag(args: argparse.Namespace) -> int:
    """
    ``rosmotor bag info BAG``.
    """
    _refuse_non_bag(args.bag)
    return bag_info(args.bag)


def register(sub: 'Subparsers') -> None:
    """
    Add ``bag`` to the subcommand parsers ``sub``.
    """
    p = sub.add_parser('bag', help='inspect bags')
    bsub = p.add_subparsers(dest='action', metavar='ACTION')
    bsub.required = True
    i = bsub.add_parser('info', help='topics, counts, sim-time span, the run configuration')
    i.add_argument('bag', help='bag directory')
    i.set_defaults(func=cmd_bag)
