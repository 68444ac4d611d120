"""
``rosmotor grid FILE``: a list of graph runs, on a Dask cluster or a local pool, then the report.
"""
import argparse
import os
import re
import sys
import time
from typing import Any, Callable, Dict, List, Optional, Tuple

from rosmotor import config as config_mod
from rosmotor.cli.common import check_jobs, Subparsers
from rosmotor.cli.diskspace import check_room
from rosmotor.errors import RosmotorError

#: Keys of one run of a grid file.
RUN_KEYS = ('name', 'observer', 'noise', 'seed', 'duration', 'param', 'mode')
MODES = ('composed', 'multi-process')
_NAME = re.compile(r'^[A-Za-z0-9][A-Za-z0-9._+-]*$')


class GridError(RosmotorError):
    """
    A grid file or grid request that cannot be run; the message says why.
    """


def _where(path: str, i: int) -> str:
    return '%s: run %d' % (path, i + 1)


def _number(path: str, i: int, key: str, value: Any, kind: Callable[[Any], Any]) -> Any:
    if isinstance(value, bool) or not isinstance(value, (int, float) if kind is float else int):
        raise GridError('%s: %s must be %s, not %r' % (
            _where(path, i), key, 'a number' if kind is float else 'an integer', value))
    return kind(value)


def run_name(i: int, cfg: Dict[str, Any]) -> str:
    """
    The deterministic name of run ``i`` (from 0) when the grid file gives none.

    ``NN-<observer>-noise<a>-seed<s>``: the position keeps runs that differ
    only in their ``param`` overrides apart.
    """
    return '%02d-%s-noise%g-seed%d' % (i + 1, cfg['controller']['active_observer'],
                                       cfg['plant']['noise'], cfg['plant']['seed'])


def load_grid(path: str, config: Optional[str] = None) -> List[Any]:
    """
    Read and validate a grid file: a YAML list of graph runs.

    Each run is a mapping with any of ``name``, ``observer``, ``noise``,
    ``seed``, ``duration``, ``param`` (a list of ``NODE.NAME=VALUE``) and
    ``mode`` (``composed``, the default, or ``multi-process``).

    Parameters
    ----------
    path : str
        The grid file.
    config : str, optional
        Parameters file every run starts from (default: the packaged paper.yaml).

    Returns
    -------
    list of tuple
        ``(name, cfg, composed)`` per run, in the file's order.

    Raises
    ------
    GridError
        Naming the file, the run and what is wrong with it.
    """
    import yaml
    try:
        with open(path, encoding='utf-8') as f:
            doc = yaml.safe_load(f)
    except OSError as e:
        raise GridError('grid file %s: cannot be read (%s)' % (path, e.strerror or e))
    except yaml.YAMLError as e:
        raise GridError('grid file %s: is not YAML (%s)' % (path, str(e).splitlines()[0]))
    if not isinstance(doc, list) or not doc:
        raise GridError('grid file %s: must be a non-empty YAML list of runs' % path)
    runs, names = [], set()
    for i, entry in enumerate(doc):
        if not isinstance(entry, dict):
            raise GridError('%s: must be a mapping with keys among %s'
                            % (_where(path, i), ', '.join(RUN_KEYS)))
        unknown = sorted(set(map(str, entry)) - set(RUN_KEYS))
        if unknown:
            raise GridError('%s: unknown key %s (keys: %s)'
                            % (_where(path, i), ', '.join(unknown), ', '.join(RUN_KEYS)))
        params = entry.get('param', [])
        if isinstance(params, str):
            params = [params]
        if not isinstance(params, list) or not all(isinstance(p, str) for p in params):
            raise GridError('%s: param must be a list of NODE.NAME=VALUE' % _where(path, i))
        mode = entry.get('mode', 'composed')
        if mode not in MODES:
            raise GridError('%s: mode must be one of %s, not %r'
                            % (_where(path, i), ', '.join(MODES), mode))
        try:
            over = [config_mod.parse_override(p) for p in params]
            if 'noise' in entry:
                over.append(('plant.noise', _number(path, i, 'noise', entry['noise'], float)))
            if 'seed' in entry:
                over.append(('plant.seed', _number(path, i, 'seed', entry['seed'], int)))
            if 'duration' in entry:
                over.append(('sim_clock.duration',
                             _number(path, i, 'duration', entry['duration'], float)))
            if 'observer' in entry:
                if entry['observer'] not in config_mod.OBSERVERS:
                    raise GridError('%s: observer must be one of %s, not %r' % (
                        _where(path, i), ', '.join(config_mod.OBSERVERS), entry['observer']))
                over = config_mod.with_observer(config, over, entry['observer'])
            cfg = config_mod.load(config, over)
        except GridError:
            raise
        except RosmotorError as e:
            raise GridError('%s: %s' % (_where(path, i), e))
        name = entry.get('name')
        if name is None:
            name = run_name(i, cfg)
        name = str(name)
        if not _NAME.match(name):
            raise GridError('%s: name %r must start with a letter or digit and hold only '
                            'letters, digits and . _ + -' % (_where(path, i), name))
        if name in names or name == 'report':
            raise GridError('%s: name %s is %s' % (
                _where(path, i), name, 'taken by the report' if name == 'report'
                else 'used twice'))
        names.add(name)
        runs.append((name, cfg, mode == 'composed'))
    return runs


def make_client(scheduler: Optional[str], jobs: int) -> Tuple[Any, str]:
    """
    A Dask client: of the scheduler at ``scheduler`` (or ``$DASK_SCHEDULER_ADDRESS``), else
    of a local pool of ``jobs`` workers. Returns ``(client, where)``.
    """
    from rosmotor.graph import cluster
    address = cluster.scheduler_address(scheduler)
    if address is not None:
        client = cluster.connect(address)
        cluster.worker_threads(client)
        return client, 'scheduler %s' % address
    return cluster.local_client(jobs), 'a local pool of %d' % jobs


def cmd_grid(args: argparse.Namespace) -> int:
    """
    ``rosmotor grid FILE --out DIR``.
    """
    from rosmotor.analysis.report import compare
    from rosmotor.graph import cluster
    jobs = check_jobs(args.jobs)
    runs = load_grid(args.file, args.config)
    out = os.path.abspath(args.out)
    if os.path.exists(out) and not os.path.isdir(out):
        raise GridError('--out %s: is a file, not a directory' % args.out)
    taken = [n for n, _, _ in runs if os.path.lexists(os.path.join(out, n))]
    if taken:
        raise GridError('--out %s: already holds %s (choose a new directory)'
                        % (args.out, ', '.join(taken)))
    # Every bag is written under --out, wherever its run runs: they must fit there together.
    check_room([(cfg, os.path.join(out, name)) for name, cfg, _ in runs])
    jobs = jobs or min(len(runs), os.cpu_count() or 1)
    t0 = time.monotonic()
    client, where = make_client(args.scheduler, jobs)
    try:
        try:
            os.makedirs(out, exist_ok=True)
        except OSError as e:
            raise GridError('--out %s: cannot be created (%s)' % (args.out, e.strerror or e))
        print('grid: %d run(s) on %s' % (len(runs), where), file=sys.stderr)
        try:
            bags, failed = cluster.run_graphs(client, runs, out, quiet=args.quiet)
        except cluster.ClusterLost as e:
            raise GridError('%s; %s' % (e, 'their bags are in %s' % out if e.done
                                        else 'no bag was written')) from None
    finally:
        cluster.close(client)
    wall = time.monotonic() - t0
    done = [bags[n] for n, _, _ in runs if n in bags]
    print('grid: %d of %d run(s) in %.1f s wall' % (len(done), len(runs), wall),
          file=sys.stderr)
    report = None
    if done and not args.no_report:
        report = compare(done, os.path.join(out, 'report'), title='rosmotor grid %s'
                         % os.path.basename(args.file))['report']
    if failed:
        raise GridError('grid: run(s) %s failed%s' % (
            ', '.join(failed), '; report of the others: %s' % report if report else ''))
    print('grid: %d bag(s) in %s%s' % (len(done), out,
                                       '; report %s' % report if report else ''))
    return 0


def register(sub: 'Subparsers') -> None:
    """
    Add ``grid`` to the subcommand parsers ``sub``.
    """
    p = sub.add_parser('grid', help='a list of graph runs (a grid file), on a Dask cluster or '
                       'locally, then their comparison',
                       description='Runs every graph run of FILE (a YAML list; each run may '
                       'set name, observer, noise, seed, duration, param: [NODE.NAME=VALUE, '
                       '...] and mode: composed | multi-process) and writes one bag per run '
                       'to DIR/<name>, then the comparison report to DIR/report.')
    p.add_argument('file', metavar='FILE', help='grid file (YAML list of runs)')
    p.add_argument('--out', required=True, metavar='DIR', help='output directory')
    p.add_argument('--config', metavar='FILE',
                   help='ROS 2 parameters file every run starts from (default paper.yaml)')
    p.add_argument('--scheduler', metavar='ADDRESS',
                   help='Dask scheduler, e.g. tcp://host:8786 (default: '
                   '$DASK_SCHEDULER_ADDRESS, else a local pool)')
    p.add_argument('--jobs', type=int, metavar='N',
                   help='runs at a time in the local pool (default: one per core)')
    p.add_argument('--no-report', action='store_true', help='bags only, no comparison')
    p.add_argument('--quiet', action='store_true', help='no progress display')
    p.set_defaults(func=cmd_grid)
