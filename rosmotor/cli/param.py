"""
``rosmotor param``: the parameters of the nodes, from the schema or from a running graph.

``param set`` changes one of a running node, as ``ros2 param set`` does;
``param list`` lists them with their kinds, values and what each allows.
"""
import argparse
import sys
from typing import Any, List, Optional, Sequence, Tuple

from rosmotor.cli.common import Subparsers, UsageError


def cmd_param(args: argparse.Namespace) -> int:
    """
    ``rosmotor param set NODE NAME VALUE``.
    """
    from rosmotor.graph.paramclient import set_parameter
    return set_parameter(args.node, args.name, args.value, timeout=args.timeout)


def _text(value: Any) -> str:
    if isinstance(value, str):
        return value if value else "''"
    if isinstance(value, (list, tuple)):
        return '[%s]' % ', '.join(_text(v) for v in value)
    return repr(value)


def offline_rows(node: Optional[str] = None,
                 path: Optional[str] = None) -> List[Tuple[Any, ...]]:
    """
    ``[(node, name, kind, value, allowed, change, description), ...]`` from the schema.

    Values are those of the configuration (``path``, default the packaged paper.yaml)
    with the defaults the observer plugins declare.
    """
    from rosmotor import config as config_mod
    nodes = config_mod.NODES
    if node is not None:
        node = node.lstrip('/')
        config_mod.check_plugin(node)
        if node not in config_mod.SCHEMA:
            raise UsageError('param list: no node %r (nodes: %s)'
                             % (node, ', '.join(config_mod.NODES)))
        nodes = [node]
    cfg = config_mod.load(path)
    return [(n, name, spec.kind, cfg[n][name], config_mod.rule_text(n, name),
             'runtime' if spec.runtime else 'read-only', spec.description)
            for n in nodes for name, spec in config_mod.SCHEMA[n].items()]


def table(rows: Sequence[Sequence[str]]) -> str:
    """
    The rows as aligned text, one parameter a line.
    """
    head = ('PARAMETER', 'KIND', 'VALUE', 'ALLOWED', 'CHANGE', 'DESCRIPTION')
    cells = [head] + [('%s.%s' % (r[0], r[1]), r[2], _text(r[3]), r[4] or '-', r[5], r[6])
                      for r in rows]
    widths = [max(len(c[i]) for c in cells) for i in range(len(head) - 1)]
    return '\n'.join('  '.join(c.ljust(w) for c, w in zip(line, widths)) + '  ' + line[-1]
                     for line in cells)


def cmd_list(args: argparse.Namespace) -> int:
    """
    ``rosmotor param list [NODE] [--live]``.
    """
    if args.live:
        from rosmotor import config as config_mod
        from rosmotor.graph.paramclient import live_parameters
        if args.config:
            raise UsageError('param list --live reads the running nodes; --config is for '
                             'the offline listing')
        rows = live_parameters(None if args.node is None else [args.node], args.timeout,
                               known=config_mod.NODES)
        where = 'the running graph'
    else:
        rows = offline_rows(args.node, args.config)
        where = 'the schema, values from %s' % (args.config or 'the packaged paper.yaml')
    print('# parameters from %s' % where)
    sys.stdout.write(table(rows) + '\n')
    return 0


def register(sub: 'Subparsers') -> None:
    """
    Add ``param`` to the subcommand parsers ``sub``.
    """
    p = sub.add_parser('param', help='parameters of the nodes')
    psub = p.add_subparsers(dest='action', metavar='ACTION')
    psub.required = True
    s = psub.add_parser('set', help='set a parameter of a running node')
    s.add_argument('node', help='node name, e.g. /controller')
    s.add_argument('name', help='parameter name, e.g. active_observer')
    s.add_argument('value', help='new value (YAML syntax: 1.5, text, [a, b])')
    s.add_argument('--timeout', type=float, default=10.0,
                   help='seconds to wait for the node (default 10)')
    s.set_defaults(func=cmd_param)
    ls = psub.add_parser('list', help="a node's parameters (every node's without NODE): kind, "
                         'value, what it allows, whether it may change during a run')
    ls.add_argument('node', nargs='?', help='node name, e.g. ii_observer or /controller')
    ls.add_argument('--live', action='store_true',
                    help='ask the running graph (as param set finds it) instead of the schema')
    ls.add_argument('--config', metavar='FILE',
                    help='values from this parameters file (offline; default paper.yaml)')
    ls.add_argument('--timeout', type=float, default=10.0,
                    help='seconds to wait for the nodes (--live; default 10)')
    ls.set_defaults(func=cmd_list)
