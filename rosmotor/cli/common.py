"""
What the commands share: the run flags, the run configuration, the usage error.
"""
import argparse
import os
import re
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple, TypeAlias

from rosmotor import config as config_mod
from rosmotor.errors import RosmotorError

#: The subcommand parsers each command module adds itself to (argparse's own type).
Subparsers: TypeAlias = 'argparse._SubParsersAction[argparse.ArgumentParser]'


class UsageError(RosmotorError):
    """
    A command-line request that cannot be carried out; printed as one line.
    """


def add_run_flags(p: argparse.ArgumentParser) -> None:
    """
    The flags shared by ``launch`` and ``reference`` (SPEC section 5).
    """
    p.add_argument('--config', metavar='FILE',
                   help='ROS 2 parameters file (default: the packaged config/paper.yaml)')
    p.add_argument('--observer', metavar='NAME',
                   help='observer the controller starts with (added to controller.observers '
                   'if it is not among them; one of %s)' % ', '.join(config_mod.OBSERVERS))
    p.add_argument('--noise', type=float, metavar='A', help='noise amplitude a')
    p.add_argument('--seed', type=int, metavar='S', help='noise seed')
    p.add_argument('--duration', type=float, metavar='S', help='simulated seconds')
    p.add_argument('--bag', metavar='DIR', help='output bag directory (must not exist)')
    p.add_argument('--param', action='append', default=[], metavar='NODE.NAME=VALUE',
                   help='set any node parameter (repeatable)')


def run_config(args: argparse.Namespace,
               base: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
    """
    The validated configuration asked for by the run flags.
    """
    overrides = [config_mod.parse_override(p) for p in args.param]
    if args.noise is not None:
        overrides.append(('plant.noise', args.noise))
    if args.seed is not None:
        overrides.append(('plant.seed', args.seed))
    if args.duration is not None:
        overrides.append(('sim_clock.duration', args.duration))
    if args.observer is not None:
        config_mod.require_observer(args.observer)
        overrides = config_mod.with_observer(args.config, overrides, args.observer, base=base)
    return config_mod.load(args.config, overrides, base=base)


def default_bag(kind: str, cfg: Dict[str, Any]) -> str:
    """
    A fresh bag path under ./bags named after the run.
    """
    name = '%s-%s-%s-noise%g' % (time.strftime('%Y%m%d-%H%M%S'), kind,
                                 cfg['controller']['active_observer'], cfg['plant']['noise'])
    path = os.path.join('bags', name)
    i = 1
    while os.path.exists(path):
        path = os.path.join('bags', '%s-%d' % (name, i))
        i += 1
    os.makedirs('bags', exist_ok=True)
    return path


def overrides(items: Sequence[str]) -> List[Tuple[str, Any]]:
    """
    ``[('NODE.NAME', value), ...]`` from ``NODE.NAME=VALUE`` items.
    """
    return [config_mod.parse_override(p) for p in items]


def check_jobs(value: Optional[int]) -> int:
    """
    ``--jobs``: None or 0 when not given (the command's default), else at least 1.
    """
    if value is None:
        return 0
    if value < 1:
        raise UsageError('--jobs %d: must be at least 1 (or left out for one per core)'
                         % value)
    return value


#: Flags whose value may start with a minus sign (a negative number), e.g. ``--values -5,10``.
NEGATIVE_OK = ('--values',)
_NEGATIVE = re.compile(r'^-(\d|\.\d|inf)')


def join_negative_values(argv: Sequence[str]) -> List[str]:
    """
    ``['--values', '-5,10']`` as ``['--values=-5,10']``, so argparse takes it as the value.

    argparse reads an argument that starts with ``-`` as a flag unless it is a
    single negative number; a list of them (``-5,10``) would be refused.
    """
    out = list(argv)
    i = 0
    while i < len(out) - 1:
        if out[i] in NEGATIVE_OK and _NEGATIVE.match(out[i + 1]):
            out[i:i + 2] = ['%s=%s' % (out[i], out[i + 1])]
        i += 1
    return out
