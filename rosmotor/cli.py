"""
The ``rosmotor`` command line.

Every subcommand reports bad input as one line naming what is wrong and exits
non-zero; tracebacks are for bugs only.
"""
import argparse
import importlib
import os
import sys
import time

from rosmotor import config as config_mod

# Modules that add subcommands: each has ``register(subparsers)`` and imports its
# heavy dependencies (rclpy, matplotlib) only inside the command handlers.
COMMAND_MODULES = (
    'rosmotor.launch',
    'rosmotor.bagtools',
    'rosmotor.analysis.commands',
    'rosmotor.bench.commands',
)


class UsageError(RuntimeError):
    """
    A command-line request that cannot be carried out; printed as one line.
    """


def add_run_flags(p):
    """
    The flags shared by ``launch`` and ``reference`` (SPEC section 5).
    """
    p.add_argument('--config', metavar='FILE',
                   help='ROS 2 parameters file (default: the packaged config/paper.yaml)')
    p.add_argument('--observer', choices=config_mod.OBSERVERS,
                   help='observer the controller starts with (added to controller.observers '
                   'if it is not among them)')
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


def cmd_reference(args):
    """
    ``rosmotor reference``: the in-process reference loop, recorded to a bag.
    """
    from rosmotor.bag import BagWriteError, EXIT_DISK
    from rosmotor.sim.reference import Progress, run_to_bag
    cfg = run_config(args)
    bag = args.bag or default_bag('reference', cfg)
    t0 = time.monotonic()
    prog = Progress(sys.stderr, cfg['sim_clock']['dt'], 'reference') if not args.quiet else None
    try:
        n = run_to_bag(cfg, bag, progress=prog)
    except BagWriteError as e:
        # The bag names the path, the cause and what stays readable; a full disk has a
        # code of its own (as the recorder's).
        if prog is not None:
            sys.stderr.write('\n')
        print('rosmotor: reference: %s' % e, file=sys.stderr)
        return EXIT_DISK if e.disk_full else 2
    print('reference: %d ticks in %.1f s wall -> %s' % (n, time.monotonic() - t0, bag))
    return 0


def build_parser():
    """
    The argument parser of every subcommand.
    """
    p = argparse.ArgumentParser(prog='rosmotor', description=(
        'I&I vs sliding-mode adaptive observers in a ROS 2 closed loop '
        '(Ortega, Fang, Romero).'))
    sub = p.add_subparsers(dest='command', metavar='COMMAND')
    sub.required = True

    ref = sub.add_parser('reference', help='in-process reference loop (no ROS) to a bag')
    add_run_flags(ref)
    ref.add_argument('--quiet', action='store_true', help='no progress line')
    ref.set_defaults(func=cmd_reference)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return p


def main(argv=None):
    """
    Entry point of the ``rosmotor`` console script.
    """
    from rosmotor.bag import BagError
    from rosmotor.core.loop import DivergenceError
    from rosmotor.launch import LaunchError
    args = build_parser().parse_args(argv)
    try:
        return args.func(args) or 0
    except config_mod.ConfigError as e:
        print('rosmotor: configuration error: %s' % e, file=sys.stderr)
        return 2
    except (BagError, UsageError, LaunchError) as e:
        print('rosmotor: %s' % e, file=sys.stderr)
        return 2
    except DivergenceError as e:
        print('rosmotor: %s; run stopped' % e, file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print('rosmotor: interrupted', file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader of our output went away (``| head``): stop quietly, as cat does.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == '__main__':
    sys.exit(main())
