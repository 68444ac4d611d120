"""
``rosmotor paper``: the paper runs through the ROS 2 graph, then the report.
"""
import argparse
import functools
import os
import signal
import sys
import time
from typing import Any, Dict, List, Sequence, Tuple

from rosmotor import config as config_mod
from rosmotor.analysis.report import PAPER_EXTRAS_DURATION, PAPER_SEEDS
from rosmotor.cli.common import Subparsers
from rosmotor.cli.diskspace import check_room
from rosmotor.graph import domains, processes
from rosmotor.graph.launch import LaunchError
from rosmotor.progress import RunsProgress


def cmd_paper(args: argparse.Namespace) -> int:
    """
    ``rosmotor paper``: the paper runs through the ROS 2 graph, then the report.
    """
    from rosmotor.analysis.report import paper_configs, paper_report
    from rosmotor.analysis.sweep import simulate_batch
    out = os.path.abspath(args.out or os.path.join(
        'paper', time.strftime('%Y%m%d-%H%M%S')))
    if os.path.exists(os.path.join(out, 'bags')):
        raise LaunchError('paper: %s already holds bags (choose a new --out)' % out)
    overrides = [config_mod.parse_override(p) for p in args.param]
    if args.duration is not None:
        overrides.append(('sim_clock.duration', args.duration))
    runs = paper_configs(args.config, overrides)   # refuses bad values before any output
    check_room([(cfg, os.path.join(out, 'bags', name)) for name, cfg in runs])
    os.makedirs(os.path.join(out, 'bags'))
    from rosmotor.graph import cluster
    address = cluster.scheduler_address(args.scheduler)
    t0 = time.monotonic()
    client = simulate = None
    try:
        if address is not None:
            client = cluster.connect(address)
            bags = _runs_on_cluster(client, address, runs, out, args.multi_process)
            simulate = functools.partial(simulate_batch, client=client)
        else:
            bags = _runs_here(runs, out, args)
        wall_runs = time.monotonic() - t0
        print('paper: %d runs through the graph in %.0f s; writing the report'
              % (len(runs), wall_runs), file=sys.stderr)
        path = paper_report(sorted(bags), os.path.join(out, 'report'), config=args.config,
                            extras=not args.no_extras, seeds=args.seeds,
                            extras_duration=args.extras_duration, jobs=os.cpu_count() or 1,
                            progress=lambda text: print('paper: %s' % text, file=sys.stderr),
                            simulate=simulate)
    finally:
        if client is not None:
            cluster.close(client)
    print('paper: report %s (%.0f s in all)' % (path, time.monotonic() - t0))
    return 0


def _runs_on_cluster(client: Any, address: str, runs: Sequence[Tuple[str, Dict[str, Any]]],
                     out: str, multi_process: bool) -> List[str]:
    """
    The graph runs as tasks on the Dask cluster of ``client``; returns the bags.
    """
    from rosmotor.graph import cluster
    print('paper: %d runs on scheduler %s' % (len(runs), address), file=sys.stderr)
    bags, failed = cluster.run_graphs(client, [(n, c, not multi_process) for n, c in runs],
                                      os.path.join(out, 'bags'))
    if failed:
        raise LaunchError('paper: run(s) %s failed; the report needs them all'
                          % ', '.join(failed))
    return list(bags.values())


def _runs_here(runs: Sequence[Tuple[str, Dict[str, Any]]], out: str,
               args: argparse.Namespace) -> List[str]:
    """
    The graph runs on this machine, ``--jobs`` at a time; returns the bags.
    """
    exe = os.path.join(os.path.dirname(sys.executable), 'rosmotor')
    jobs = max(1, args.jobs or min(len(runs), os.cpu_count() or 1))
    pending = list(runs)
    active: Dict[str, Any] = {}
    bags, failed = [], []
    env = dict(os.environ)
    env.pop('ROS_DOMAIN_ID', None)  # each run leases a domain of its own
    show = RunsProgress(sys.stderr, 'paper')
    sizes = {name: (config_mod.ticks(cfg), cfg['sim_clock']['dt']) for name, cfg in runs}
    seen: Dict[str, int] = {}
    try:
        while pending or active:
            while pending and len(active) < jobs:
                name, cfg = pending.pop(0)
                bag = os.path.join(out, 'bags', name)
                cfg_file = os.path.join(out, 'bags', name + '.yaml')
                with open(cfg_file, 'w', encoding='utf-8') as f:
                    f.write(config_mod.to_params_yaml(cfg))
                cmd = [exe, 'launch', '--config', cfg_file, '--bag', bag, '--quiet']
                if not args.multi_process:
                    cmd.append('--composed')
                print('paper: run %s started' % name, file=sys.stderr)
                active[name] = (processes.start(name, cmd, env, log=bag + '.log'), bag,
                                time.monotonic())
            for name, (p, bag, started) in list(active.items()):
                if not p.gone():
                    continue
                del active[name]
                if p.returncode != 0:
                    failed.append(name)
                    print('paper: run %s failed:\n%s' % (name, p.tail(12)), file=sys.stderr)
                else:
                    bags.append(bag)
                    print('paper: run %s done in %.0f s (%s)'
                          % (name, time.monotonic() - started, p.tail(1).strip()),
                          file=sys.stderr)
            if show.due():
                show(_progress(active, sizes, seen), len(bags) + len(failed), len(runs))
            time.sleep(0.2)
    finally:
        # Ctrl-C: each launch stops its graph in order and closes its bag.
        processes.stop([p for p, _, _ in active.values()], signal.SIGINT, 120.0)
    if failed:
        raise LaunchError('paper: run(s) %s failed; the report needs them all' % ', '.join(failed))
    return bags


def _progress(active: Dict[str, Any], sizes: Dict[str, Tuple[Any, ...]],
              seen: Dict[str, int]) -> List[Tuple[Any, ...]]:
    # Ticks recorded by each running launch, from the marker it keeps up to date (gone
    # once its run ends: the last value seen stays).
    done = {os.path.abspath(bag): ticks for _, _, bag, ticks in domains.active_runs()}
    for name, (_, bag, _) in active.items():
        seen[name] = max(seen.get(name, 0), done.get(os.path.abspath(bag), 0))
    return [(name, seen[name]) + sizes[name] for name in active]


def register(sub: 'Subparsers') -> None:
    """
    Add ``paper`` to the subcommand parsers ``sub``.
    """
    p = sub.add_parser('paper', help='the paper runs (I&I, SM, EKF) through the graph, then '
                       'the report')
    p.add_argument('--out', metavar='DIR', help='output directory (default paper/<time>)')
    p.add_argument('--config', metavar='FILE', help='ROS 2 parameters file (default paper.yaml)')
    p.add_argument('--param', action='append', default=[], metavar='NODE.NAME=VALUE',
                   help='set any node parameter for every run (repeatable)')
    p.add_argument('--duration', type=float, metavar='S', help='simulated seconds per run')
    p.add_argument('--multi-process', action='store_true',
                   help='one process per node (default: each run composed in one process)')
    p.add_argument('--jobs', type=int, metavar='N',
                   help='runs at a time (default: one per core)')
    p.add_argument('--scheduler', metavar='ADDRESS',
                   help='run the graph runs and the batch runs as tasks on this Dask '
                   'scheduler, e.g. tcp://host:8786 (default: $DASK_SCHEDULER_ADDRESS, else '
                   'this machine)')
    p.add_argument('--no-extras', action='store_true',
                   help='skip the Monte-Carlo and excitation runs of the report')
    p.add_argument('--seeds', type=int, default=PAPER_SEEDS, metavar='N',
                   help='noise seeds of the Monte-Carlo runs (default %d)' % PAPER_SEEDS)
    p.add_argument('--extras-duration', type=float, default=PAPER_EXTRAS_DURATION, metavar='S',
                   help='simulated seconds of the Monte-Carlo and excitation runs '
                   '(default %g)' % PAPER_EXTRAS_DURATION)
    p.set_defaults(func=cmd_paper)
