"""
``rosmotor param set``: a parameter of a running node, as ``ros2 param set`` does it.
"""


def cmd_param(args):
    """
    ``rosmotor param set NODE NAME VALUE``.
    """
    from rosmotor.graph.paramclient import set_parameter
    return set_parameter(args.node, args.name, args.value, timeout=args.timeout)


def register(sub):
    """
    Add ``param`` to the subcommand parsers ``sub``.
    """
    p = sub.add_parser('param', help='parameters of a running node')
    psub = p.add_subparsers(dest='action', metavar='ACTION')
    psub.required = True
    s = psub.add_parser('set', help='set a parameter of a running node')
    s.add_argument('node', help='node name, e.g. /controller')
    s.add_argument('name', help='parameter name, e.g. active_observer')
    s.add_argument('value', help='new value (YAML syntax: 1.5, text, [a, b])')
    s.add_argument('--timeout', type=float, default=10.0,
                   help='seconds to wait for the node (default 10)')
    s.set_defaults(func=cmd_param)
