"""
``rosmotor bag info``: what a bag holds, readable or damaged.
"""
from rosmotor.wire.baginfo import bag_info


def cmd_bag(args):
    """
    ``rosmotor bag info BAG``.
    """
    return bag_info(args.bag)


def register(sub):
    """
    Add ``bag`` to the subcommand parsers ``sub``.
    """
    p = sub.add_parser('bag', help='inspect bags')
    bsub = p.add_subparsers(dest='action', metavar='ACTION')
    bsub.required = True
    i = bsub.add_parser('info', help='topics, counts, sim-time span, the run configuration')
    i.add_argument('bag', help='bag directory')
    i.set_defaults(func=cmd_bag)
