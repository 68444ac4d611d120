"""
``rosmotor launch``: the node graph, one process per node, recorded to a bag.

Starts each node with ``ros2 run rosmotor <node>`` where a ROS 2 install knows
the package, else the installed executables; localhost-only discovery and a
ROS_DOMAIN_ID of its own unless the user set them. On Ctrl-C or SIGTERM it
stops the clock first, lets the recorder close the bag, then stops the rest.
Exits non-zero naming any node that died or failed to start.
"""
import copy
import glob
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import yaml

from rosmotor import config as config_mod
from rosmotor import domains, processes
from rosmotor.bag import BagError
from rosmotor.progress import TickProgress

# The report of `rosmotor paper`: Monte-Carlo and excitation runs (batch loop).
PAPER_SEEDS = 4
PAPER_EXTRAS_DURATION = 60.0


class LaunchError(RuntimeError):
    """
    The graph could not be run; the message names the node.
    """


def _ros2_prefix():
    """
    The install prefix of rosmotor as ``ros2`` knows it, or None without a ROS 2 install.
    """
    ros2 = shutil.which('ros2')
    if not ros2:
        return None
    try:
        r = subprocess.run([ros2, 'pkg', 'prefix', 'rosmotor'], capture_output=True,
                           text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return r.stdout.strip() if r.returncode == 0 and r.stdout.strip() else None


def executable(node, ros2_prefix=False):
    """
    The command that starts ``node``: ``ros2 run`` or the installed executable.

    ``ros2_prefix`` is rosmotor's prefix as ``ros2`` knows it (False: ask
    ``ros2``; None: no ROS 2 install). An observer plugin without an
    executable of its own runs in the generic ``observer`` executable, renamed.
    """
    from rosmotor.config import OBSERVERS
    if ros2_prefix is False:
        ros2_prefix = _ros2_prefix()
    generic = ['--ros-args', '-r', '__node:=' + node] if node in OBSERVERS else None
    if ros2_prefix:
        lib = os.path.join(ros2_prefix, 'lib', 'rosmotor')
        if os.path.isfile(os.path.join(lib, node)):
            return ['ros2', 'run', 'rosmotor', node]
        if generic and os.path.isfile(os.path.join(lib, 'observer')):
            return ['ros2', 'run', 'rosmotor', 'observer'] + generic
    # Beside the running rosmotor first (a colcon install's lib/rosmotor), then the
    # ament prefixes, then this environment's.
    dirs = [os.path.dirname(os.path.abspath(sys.argv[0]))] if sys.argv and sys.argv[0] else []
    dirs += [os.path.join(p, 'lib', 'rosmotor')
             for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    dirs += [os.path.join(sys.prefix, 'lib', 'rosmotor'), os.path.dirname(sys.executable)]
    for name, extra in ((node, []), ('observer', generic)):
        if extra is None:
            continue
        for d in dirs:
            candidate = os.path.join(d, name)
            if os.path.isfile(candidate) and os.access(candidate, os.X_OK):
                return [candidate] + extra
    raise LaunchError('node %s: no executable found (is rosmotor installed? looked in %s)'
                      % (node, ', '.join(dirs)))


def check_bag_path(bag):
    """
    Refuse an output bag path that exists or whose parent is not a directory.
    """
    if os.path.lexists(bag):
        raise BagError('bag %s: already exists (choose a new directory)' % bag)
    parent = os.path.dirname(os.path.abspath(bag))
    if os.path.exists(parent) and not os.path.isdir(parent):
        raise BagError('bag %s: parent %s is not a directory' % (bag, parent))
    if not os.path.isdir(parent):
        raise BagError('bag %s: parent directory %s does not exist' % (bag, parent))


def bag_holds(path, observers):
    """
    What a bag holds, read as ``bag info`` reads it: ``(closed, complete ticks)``.

    A closed bag is counted from its metadata.yaml, an unclosed one by scanning
    its MCAP stream up to the first unreadable record.
    """
    from rosmotor import msgs
    lockstep = [t.name for t in msgs.topics(observers) if t.lockstep
                and not t.name.endswith(('/estimate', '/parameters'))]
    meta = os.path.join(path, 'metadata.yaml')
    counts = None
    closed = os.path.isfile(meta)
    if closed:
        try:
            with open(meta, encoding='utf-8') as f:
                info = yaml.safe_load(f)['rosbag2_bagfile_information']
            counts = {t['topic_metadata']['name']: t['message_count']
                      for t in info['topics_with_message_count']}
        except (OSError, yaml.YAMLError, KeyError, TypeError):
            closed = False
    if counts is None:
        from rosmotor.bagtools import scan_mcap
        files = sorted(glob.glob(os.path.join(path, '*.mcap')))
        if not files:
            return False, 0
        counts = scan_mcap(files[0])[0]
    return closed, min((counts.get(t, 0) for t in lockstep), default=0)


class Graph:
    """
    One run of the node graph.

    Parameters
    ----------
    cfg : dict
        Validated configuration (:func:`rosmotor.config.load`).
    bag : str
        Output bag directory.
    composed : bool
        All nodes in one process instead of one process per node.
    commands : dict, optional
        ``{node: argv}`` to start a node differently (tests of failure paths).
    stream : file, optional
        Where progress and warnings go (default: stderr).
    run_extra : dict, optional
        Further entries of the run description stored in the bag.
    domain : int, optional
        ROS_DOMAIN_ID of the run (default: the environment's, else a leased one).
    """

    def __init__(self, cfg, bag, composed=False, commands=None, stream=None,
                 run_extra=None, domain=None):
        self.cfg, self.bag, self.composed = cfg, os.path.abspath(bag), composed
        self.commands = commands or {}
        self.stream = stream if stream is not None else sys.stderr
        self.run_extra = run_extra or {}
        self.domain = domain
        self.procs = {}
        self.stop_requested = 0
        self.stop_signal = None
        self.failed = []
        self.killed = []
        self.n = config_mod.ticks(cfg)
        self.workdir = None
        self.lease = None
        self.bag_lease = None
        self.run_marker = None
        self.ended = set()
        self.stalled = False
        self.stall_timeout = 60.0
        self.warnings = []
        self.ticks_recorded = 0
        self.wall = 0.0
        self._ros = None
        self._ros2 = False

    # -- set-up -------------------------------------------------------------
    def _prepare(self):
        try:
            self.bag_lease = domains.reserve_bag(self.bag)
        except domains.BagInUse as e:
            raise BagError(str(e))
        check_bag_path(self.bag)
        self._hold_domain()
        self.workdir = tempfile.mkdtemp(prefix='rosmotor-run-')
        stored = copy.deepcopy(self.cfg)
        stored['recorder'].update(bag='', run_file='', progress_file='')
        run = {'source': 'graph', 'observer': self.cfg['controller']['active_observer'],
               'ticks': self.n, 'composed': self.composed, 'config': stored}
        run.update(self.run_extra)
        run_file = os.path.join(self.workdir, 'run.yaml')
        with open(run_file, 'w', encoding='utf-8') as f:
            f.write(config_mod.dump_yaml(run))
        cfg = copy.deepcopy(self.cfg)
        self.progress_file = os.path.join(self.workdir, 'progress')
        cfg['recorder'].update(bag=self.bag, run_file=run_file,
                               progress_file=self.progress_file)
        self.params = os.path.join(self.workdir, 'params.yaml')
        with open(self.params, 'w', encoding='utf-8') as f:
            f.write(config_mod.to_params_yaml(cfg))
        self.env = domains.child_env(self.domain)
        self.run_marker = domains.register_run(self.domain, self.bag)

    def _hold_domain(self):
        """
        Choose the run's domain and hold it, so no other graph of this machine joins it.
        """
        try:
            self.lease = domains.GraphDomain(self.domain)
        except domains.DomainInUse as e:
            raise LaunchError(str(e))
        self.domain = self.lease.domain_id

    def _nodes(self):
        if self.composed:
            return ['composed']
        return ['recorder', 'controller'] + list(self.cfg['controller']['observers']) + \
            ['plant', 'sim_clock']

    def _command(self, node):
        if node in self.commands:
            return list(self.commands[node])
        if node == 'composed':
            return [sys.executable, '-m', 'rosmotor.nodes.composed']
        if self._ros2 is False:
            self._ros2 = _ros2_prefix()
        return executable(node, self._ros2)

    def _start(self, node):
        cmd = self._command(node)
        cmd += ([] if '--ros-args' in cmd else ['--ros-args']) + ['--params-file', self.params]
        try:
            self.procs[node] = processes.start(node, cmd, self.env,
                                               log=os.path.join(self.workdir, node + '.log'))
        except OSError as e:
            raise LaunchError('node %s failed to start: %s (%s)' % (node, e, ' '.join(cmd)))

    # -- monitoring ---------------------------------------------------------
    def _progress(self):
        try:
            with open(self.progress_file) as f:
                return int(f.read().split()[0])
        except (OSError, ValueError, IndexError):
            return 0

    def tail(self, node, lines=8):
        """
        The last lines a node printed.
        """
        return self.procs[node].tail(lines) if node in self.procs else ''

    def _stall_limit(self):
        """
        Seconds without a recorded tick after which the run counts as stuck.
        """
        # The recorder reports every 100 ticks; start-up of six processes takes a while.
        rtf = self.cfg['sim_clock']['real_time_factor']
        paced = 100 * self.cfg['sim_clock']['dt'] / rtf if rtf > 0 else 0.0
        return max(self.stall_timeout, 3.0 * paced)

    def _survivable(self, node):
        """
        An observer that ended (not by divergence) while another one runs.
        """
        observers = self.cfg['controller']['observers']
        if node not in observers or self.procs[node].returncode == 3:
            return False
        return any(self.procs[o].poll() is None for o in observers if o != node)

    def _announce_exit(self, node):
        """
        Tell the graph at once that ``node`` ended (DDS would notice only later).
        """
        import rclpy
        from rclpy.context import Context
        from rosmotor.msgs import encode_string
        from rosmotor.nodes.base import NODE_EXIT_QOS, NODE_EXIT_TOPIC
        from std_msgs.msg import String
        self.ended.add(node)
        rc = self.procs[node].returncode
        self.stream.write('\nlaunch: WARNING: %s ended (exit code %s); the run goes on without '
                          'it\n%s\n' % (node, rc, self.tail(node)))
        self.warnings.append('%s ended (exit code %s)' % (node, rc))
        if self._ros is None:
            domains.ensure_localhost()
            context = Context()
            rclpy.init(context=context, domain_id=self.domain)
            n = rclpy.create_node('rosmotor_launch_%d' % os.getpid(), context=context)
            self._ros = (context, n, n.create_publisher(String, NODE_EXIT_TOPIC, NODE_EXIT_QOS))
        self._ros[2].publish(encode_string(node))

    def _close_ros(self):
        if self._ros is not None:
            import rclpy
            context, n, _ = self._ros
            n.destroy_node()
            rclpy.try_shutdown(context=context)
            self._ros = None

    def _signal(self, signum, frame):
        self.stop_requested += 1
        if self.stop_signal is None:
            self.stop_signal = signum
        if self.stop_requested > 1:
            self.stream.write('\nlaunch: second interrupt: killing every node now\n')
            processes.kill_all(self.procs.values())

    def _stop(self, nodes, timeout):
        def report(child):
            self.killed.append(child.name)
            self.stream.write('launch: %s did not stop within %.0f s; killing it\n'
                              % (child.name, timeout))
        processes.stop([self.procs[n] for n in nodes if n in self.procs], signal.SIGINT,
                       timeout, on_kill=report)

    def stop_all(self):
        """
        Stop the clock, let the recorder close the bag, then stop the rest.

        Each node hears SIGINT in its whole process group (through ``ros2 run``
        as when started directly); whatever is left of any node's session
        afterwards is killed, so nothing this run started outlives it.
        """
        self._stop(['sim_clock'], 10.0)
        self._stop(['recorder', 'composed'], 60.0)
        self._stop(list(self.procs), 10.0)
        left = processes.strays(self.procs.values())
        if left:
            self.stream.write('launch: killing %d leftover process(es) of the run: %s\n'
                              % (len(left), ' '.join(map(str, left))))
            processes.kill_all(self.procs.values())

    def _watch(self, show):
        """
        Watch the run until it ends or is stopped; returns the exit code so far.
        """
        last_show = 0.0
        last_done, last_change = -1, time.monotonic()
        final = 'composed' if self.composed else 'recorder'
        while True:
            if self.stop_requested:
                self.stream.write('\nlaunch: stopping (clock first, then recorder)\n')
                return 128 + int(self.stop_signal or signal.SIGINT)
            p = self.procs[final]
            if p.poll() is not None:
                if p.returncode != 0:
                    self.failed.append(final)
                return 0
            dead = [n for n, q in self.procs.items()
                    if q.poll() is not None and n not in self.ended
                    and not (n == 'sim_clock' and q.returncode == 0)]
            fatal = [n for n in dead if not self._survivable(n)]
            for n in dead:
                if n not in fatal:
                    self._announce_exit(n)
            if fatal:
                self.failed += fatal
                return 0
            now = time.monotonic()
            if now - last_show > 0.25:
                done = self._progress()
                domains.register_run(self.domain, self.bag, done)
                if show is not None:
                    show(done, self.n)
                last_show = now
                if done != last_done:
                    last_done, last_change = done, now
                elif now - last_change > self._stall_limit():
                    self.stream.write('\nlaunch: no progress for %.0f s (stuck at tick %d); '
                                      'stopping the run\n' % (now - last_change, done))
                    self.stalled = True
                    return 0
            time.sleep(0.05)

    def run(self, show_progress=True):
        """
        Run the graph to the end (or to a stop request); returns the exit code.
        """
        old = {s: signal.signal(s, self._signal) for s in (signal.SIGINT, signal.SIGTERM)}
        show = None
        t0 = time.monotonic()
        code = 0
        try:
            self._prepare()
            if show_progress:
                show = TickProgress(self.stream, self.cfg['sim_clock']['dt'], 'launch')
            for node in self._nodes():
                self._start(node)
            code = self._watch(show)
        finally:
            self.stop_all()
            self._close_ros()
            for s, h in old.items():
                signal.signal(s, h)
            if self.lease is not None:
                self.lease.release()
            if self.run_marker is not None:
                try:
                    os.remove(self.run_marker)
                except OSError:
                    pass
            if show is not None:
                show(self._progress(), self.n, final=True)
            self.wall = time.monotonic() - t0
            if self.bag_lease is not None:
                self.bag_lease.release()
        self.ticks_recorded = self._progress()
        if self.stalled:
            return 1
        if self.failed:
            for node in self.failed:
                rc = self.procs[node].returncode
                why = self.foreign_graph_line(node)
                if why:
                    self.stream.write('launch: %s\n' % why)
                else:
                    self.stream.write('launch: node %s exited with code %s\n%s\n'
                                      % (node, rc, self.tail(node)))
            return 1
        return code

    def foreign_graph_line(self, node):
        """
        The line in which ``node`` said it found another graph in the domain, or None.
        """
        if self.procs[node].returncode != domains.EXIT_FOREIGN_GRAPH:
            return None
        for line in reversed(self.tail(node, 40).splitlines()):
            if 'another graph' in line:
                return line[line.index('another graph'):]
        return None

    def cleanup(self):
        """
        Remove the run's working directory (parameters, node logs).
        """
        if self.workdir is not None:
            shutil.rmtree(self.workdir, ignore_errors=True)
            self.workdir = None


def describe_bag(bag, observers):
    """
    One phrase saying what ``bag`` holds, as ``bag info`` would find it.
    """
    if not os.path.isdir(bag):
        return 'no bag was written at %s' % bag
    closed, n = bag_holds(bag, observers)
    if closed:
        return 'bag %s holds %d complete ticks' % (bag, n)
    return ('bag %s was not closed; %d complete ticks are readable (rosmotor bag info %s)'
            % (bag, n, bag))


def cmd_launch(args):
    """
    ``rosmotor launch``.
    """
    from rosmotor.cli import default_bag, run_config
    base = None
    if args.from_bag:
        from rosmotor.bag import run_info
        base = run_info(args.from_bag)['config']
    cfg = run_config(args, base=base)
    bag = args.bag or default_bag('graph', cfg)
    # Orphans of the nodes (a node whose ``ros2 run`` ended) come back here to be reaped.
    processes.become_subreaper()
    g = Graph(cfg, bag, composed=args.composed)
    try:
        code = g.run(show_progress=not args.quiet)
    except Exception:
        g.cleanup()
        raise
    observers = cfg['controller']['observers']
    held = describe_bag(bag, observers)
    if code == 0:
        closed, n = bag_holds(bag, observers)
        print('launch: %d ticks in %.1f s wall (%.0f ticks/s%s) -> %s'
              % (n, g.wall, n / max(g.wall, 1e-9), ', composed' if args.composed else '', bag))
        if not closed:
            print('launch: %s' % held, file=sys.stderr)
            code = 1
        for w in g.warnings:
            print('launch: warning: %s' % w, file=sys.stderr)
    elif code in (128 + signal.SIGINT, 128 + signal.SIGTERM):
        print('launch: stopped at tick %d; %s' % (g.ticks_recorded, held), file=sys.stderr)
    else:
        why = ', '.join(g.failed) or ('no progress' if g.stalled else 'see above')
        print('launch: run failed (%s); %s' % (why, held), file=sys.stderr)
    if code in (0, 128 + signal.SIGINT, 128 + signal.SIGTERM):
        g.cleanup()
    elif g.workdir is not None:
        print('launch: node logs kept in %s' % g.workdir, file=sys.stderr)
    return code


def cmd_param(args):
    """
    ``rosmotor param set NODE NAME VALUE``.
    """
    from rosmotor.paramclient import set_parameter
    return set_parameter(args.node, args.name, args.value, timeout=args.timeout)


def cmd_paper(args):
    """
    ``rosmotor paper``: the four paper runs through the ROS 2 graph, then the report.
    """
    from rosmotor.analysis.report import paper_configs, paper_report
    out = os.path.abspath(args.out or os.path.join(
        'paper', time.strftime('%Y%m%d-%H%M%S')))
    if os.path.exists(os.path.join(out, 'bags')):
        raise LaunchError('paper: %s already holds bags (choose a new --out)' % out)
    overrides = [config_mod.parse_override(p) for p in args.param]
    if args.duration is not None:
        overrides.append(('sim_clock.duration', args.duration))
    runs = paper_configs(args.config, overrides)   # refuses bad values before any output
    os.makedirs(os.path.join(out, 'bags'))
    exe = os.path.join(os.path.dirname(sys.executable), 'rosmotor')
    jobs = max(1, args.jobs or min(len(runs), os.cpu_count() or 1))
    pending = list(runs)
    active = {}
    bags, failed = [], []
    t0 = time.monotonic()
    env = dict(os.environ)
    env.pop('ROS_DOMAIN_ID', None)  # each run leases a domain of its own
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
            time.sleep(0.2)
    finally:
        # Ctrl-C: each launch stops its graph in order and closes its bag.
        processes.stop([p for p, _, _ in active.values()], signal.SIGINT, 120.0)
    if failed:
        raise LaunchError('paper: run(s) %s failed; the report needs all four' % ', '.join(failed))
    wall_runs = time.monotonic() - t0
    print('paper: four runs through the graph in %.0f s; writing the report' % wall_runs,
          file=sys.stderr)
    path = paper_report(sorted(bags), os.path.join(out, 'report'), config=args.config,
                        extras=not args.no_extras, seeds=args.seeds,
                        extras_duration=args.extras_duration, jobs=os.cpu_count() or 1,
                        progress=lambda text: print('paper: %s' % text, file=sys.stderr))
    print('paper: report %s (%.0f s in all)' % (path, time.monotonic() - t0))
    return 0


def register(sub):
    """
    Add ``launch``, ``paper`` and ``param`` to the command line.
    """
    from rosmotor.cli import add_run_flags
    p = sub.add_parser('launch', help='run the ROS 2 node graph, recorded to a bag')
    add_run_flags(p)
    p.add_argument('--composed', action='store_true',
                   help='all nodes in one process on one executor')
    p.add_argument('--from-bag', metavar='BAG',
                   help='re-run the experiment a bag recorded (flags still override)')
    p.add_argument('--quiet', action='store_true', help='no progress line')
    p.set_defaults(func=cmd_launch)

    p = sub.add_parser('paper', help="the four paper runs through the graph, then the report")
    p.add_argument('--out', metavar='DIR', help='output directory (default paper/<time>)')
    p.add_argument('--config', metavar='FILE', help='ROS 2 parameters file (default paper.yaml)')
    p.add_argument('--param', action='append', default=[], metavar='NODE.NAME=VALUE',
                   help='set any node parameter for all four runs (repeatable)')
    p.add_argument('--duration', type=float, metavar='S', help='simulated seconds per run')
    p.add_argument('--multi-process', action='store_true',
                   help='one process per node (default: each run composed in one process)')
    p.add_argument('--jobs', type=int, metavar='N',
                   help='runs at a time (default: one per core)')
    p.add_argument('--no-extras', action='store_true',
                   help='skip the Monte-Carlo and excitation runs of the report')
    p.add_argument('--seeds', type=int, default=PAPER_SEEDS, metavar='N',
                   help='noise seeds of the Monte-Carlo runs (default %d)' % PAPER_SEEDS)
    p.add_argument('--extras-duration', type=float, default=PAPER_EXTRAS_DURATION, metavar='S',
                   help='simulated seconds of the Monte-Carlo and excitation runs '
                   '(default %g)' % PAPER_EXTRAS_DURATION)
    p.set_defaults(func=cmd_paper)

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
