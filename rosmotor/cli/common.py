"""
What the commands share: the run flags, the run configuration, the usage error.
"""
import os
import time

from rosmotor import config as config_mod
from rosmotor.errors import RosmotorError


class UsageError(RosmotorError):
    """
    A command-line request that cannot be carried out; printed as one line.
    """


def add_run_flags(p):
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


def run_config(args, base=None):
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


def default_bag(kind, cfg):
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


def overrides(items):
    """
    ``[('NODE.NAME', value), ...]`` from ``NODE.NAME=VALUE`` items.
    """
    return [config_mod.parse_override(p) for p in items]
