"""
``rosmotor sweep``: batch runs of the reference loop over a parameter grid.
"""
import argparse
import os
import sys

from rosmotor import config as config_mod
from rosmotor.cli.common import check_jobs, overrides, Subparsers, UsageError
from rosmotor.progress import TickProgress


def cmd_sweep(args: argparse.Namespace) -> int:
    """
    ``rosmotor sweep --param NODE.NAME --values V1,V2,... --out DIR``.
    """
    from rosmotor.analysis import sweep
    config_mod.check_plugin(args.param.partition('.')[0].lstrip('/'))
    if args.observer is not None:
        config_mod.require_observer(args.observer)
    try:
        values = sweep.parse_values(args.values)
        sweep.check_param(args.param)
        jobs = check_jobs(args.jobs)
        # Every configuration is built (and refused) before anything runs or connects.
        sweep.sweep_configs(args.param, values, args.noise, args.seeds, args.duration,
                            args.config, overrides(args.set), args.observer)
        sweep.check_out(args.out)
    except sweep.SweepError as e:
        raise UsageError(str(e))
    from rosmotor.graph import cluster
    address = cluster.scheduler_address(args.scheduler)
    client = None
    jobs = jobs or os.cpu_count() or 1
    if address is not None:
        # Batch chunks go to the cluster: by default one per worker thread.
        client = cluster.connect(address)
    prog = None if args.quiet else TickProgress(sys.stderr, label='sweep')
    try:
        if client is not None:
            jobs = args.jobs or cluster.worker_threads(client)
        result = sweep.run_sweep(args.param, values, noise=args.noise, seeds=args.seeds,
                                 duration=args.duration, config=args.config,
                                 overrides=overrides(args.set), observer=args.observer,
                                 jobs=jobs, progress=prog, client=client)
    except sweep.SweepError as e:
        raise UsageError(str(e))
    finally:
        if client is not None:
            cluster.close(client)
    if not result['complete']:
        # The runs that finished are kept; the sweep says it is partial.
        if not result['runs']:
            raise cluster.ClusterError('%s; nothing written' % result['stopped'])
        paths = sweep.write(result, args.out)
        raise cluster.ClusterError('%s, kept in %s (a partial sweep)'
                                   % (result['stopped'], paths[0]))
    paths = sweep.write(result, args.out)
    w, st = result['window'], result['stats']
    text = ('no run diverged' if w['first_diverged'] is None
            else 'first divergence on the grid at %g' % w['first_diverged'])
    if 'reproduces' in w:
        text += '; paper window (0, %g] %s (%s)' % (w['claimed'], sweep.verdict_text(w),
                                                    w['verdict'])
    print('sweep: %d runs, %s; %.1f run-s per wall s -> %s'
          % (st['runs'], text, st['throughput'], ', '.join(paths)))
    return 0


def register(sub: 'Subparsers') -> None:
    """
    Add ``sweep`` to the subcommand parsers ``sub``.
    """
    p = sub.add_parser('sweep', help='batch runs of the reference loop over a parameter grid',
                       description='Runs the compiled reference loop once for every value '
                       'and noise seed, spread over the cores (or a Dask cluster); writes '
                       'DIR/sweep.json, '
                       'sweep.md and sweep.png (observer error and divergence against the '
                       'parameter).')
    p.add_argument('--param', required=True, metavar='NODE.NAME',
                   help='numeric parameter to sweep, e.g. %s.k1, or one element of a list '
                   'parameter, e.g. controller.sines_amplitudes[1]' % config_mod.OBSERVERS[0])
    p.add_argument('--values', required=True, metavar='V1,V2,...',
                   help='values (items may be LO:HI:N for N evenly spaced values; negative '
                   'values as they are: --values -5,10)')
    p.add_argument('--noise', type=float, metavar='A', help='noise amplitude a')
    p.add_argument('--seeds', type=int, default=1, metavar='N',
                   help='noise seeds per value (seed, seed+1, ...; default 1)')
    p.add_argument('--duration', type=float, metavar='S', help='simulated seconds')
    p.add_argument('--config', metavar='FILE', help='ROS 2 parameters file')
    p.add_argument('--observer', metavar='NAME',
                   help='active observer (default: the swept one, else the config\'s; one of '
                   '%s)' % ', '.join(config_mod.OBSERVERS))
    p.add_argument('--set', action='append', default=[], metavar='NODE.NAME=VALUE',
                   help='fixed setting for every run, e.g. sim_clock.dt=1e-4 (repeatable)')
    p.add_argument('--jobs', type=int, metavar='N',
                   help='worker processes (default: one per CPU); with --scheduler, batch '
                   'chunks (default: one per worker thread)')
    p.add_argument('--scheduler', metavar='ADDRESS',
                   help='run the batches on this Dask scheduler, e.g. tcp://host:8786 '
                   '(default: $DASK_SCHEDULER_ADDRESS, else this machine)')
    p.add_argument('--out', required=True, metavar='DIR', help='output directory')
    p.add_argument('--quiet', action='store_true', help='no progress line')
    p.set_defaults(func=cmd_sweep)
