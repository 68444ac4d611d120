"""
``rosmotor launch``: the node graph, one process per node, recorded to a bag.

Starts each node with ``ros2 run rosmotor <node>`` where a ROS 2 install knows
the package, else the installed executables; localhost-only discovery and a
ROS_DOMAIN_ID of its own unless the user set them. On Ctrl-C or SIGTERM it
stops the clock first, lets the recorder close the bag, then stops the rest.
Exits non-zero naming any node that died or failed to start.
"""
import copy
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time


from rosmotor import config as config_mod
from rosmotor import domains
from rosmotor.bag import BagError

STOP_ORDER_HEAD = ('sim_clock', 'recorder')
# The report of `rosmotor paper`: Monte-Carlo and excitation runs (batch loop).
PAPER_SEEDS = 4
PAPER_EXTRAS_DURATION = 60.0


class LaunchError(RuntimeError):
    """
    The graph could not be run; the message names the node.
    """


def _ros2_knows_rosmotor():
    ros2 = shutil.which('ros2')
    if not ros2:
        return False
    try:
        r = subprocess.run([ros2, 'pkg', 'prefix', 'rosmotor'], capture_output=True,
                           timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return r.returncode == 0


def executable(node):
    """
    The command that starts ``node``: ``ros2 run`` or the installed executable.
    """
    if _ros2_knows_rosmotor():
        return ['ros2', 'run', 'rosmotor', node]
    # Beside the running rosmotor first (a colcon install's lib/rosmotor), then the
    # ament prefixes, then this environment's.
    dirs = [os.path.dirname(os.path.abspath(sys.argv[0]))] if sys.argv and sys.argv[0] else []
    dirs += [os.path.join(p, 'lib', 'rosmotor')
             for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    dirs += [os.path.join(sys.prefix, 'lib', 'rosmotor'), os.path.dirname(sys.executable)]
    for d in dirs:
        candidate = os.path.join(d, node)
        if os.path.isfile(candidate) and os.access(candidate, os.X_OK):
            return [candidate]
    raise LaunchError('node %s: no executable found (is rosmotor installed? looked in %s)'
                      % (node, ', '.join(dirs)))


def _die_with_parent():
    # Runs in the child before exec: a node never outlives a killed launcher.
    try:
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM)   # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def popen_node(cmd, env, log):
    """
    Start one node process: own session (a terminal Ctrl-C reaches only the
    launcher, which stops the nodes in order), output to ``log``, and SIGTERM
    should the launcher itself die.
    """
    return subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, start_new_session=True,
                            preexec_fn=_die_with_parent)


def check_bag_path(bag):
    """
    Refuse an output bag path that exists or whose parent is missing.
    """
    if os.path.exists(bag):
        raise BagError('bag %s: already exists (choose a new directory)' % bag)
    parent = os.path.dirname(os.path.abspath(bag))
    if not os.path.isdir(parent):
        raise BagError('bag %s: parent directory %s does not exist' % (bag, parent))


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
    """

    def __init__(self, cfg, bag, composed=False, commands=None, stream=sys.stderr,
                 run_extra=None):
        self.cfg, self.bag, self.composed = cfg, os.path.abspath(bag), composed
        self.commands = commands or {}
        self.stream = stream
        self.run_extra = run_extra or {}
        self.procs = {}
        self.logs = {}
        self.stop_requested = 0
        self.failed = []
        self.n = config_mod.ticks(cfg)
        self.workdir = None
        self.lease = None
        self.ended = set()
        self.stalled = False
        self.stall_timeout = 60.0
        self.warnings = []
        self._ros = None

    # -- set-up -------------------------------------------------------------
    def _prepare(self):
        check_bag_path(self.bag)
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
        if 'ROS_DOMAIN_ID' in os.environ:
            self.domain = int(os.environ['ROS_DOMAIN_ID'])
        else:
            self.lease = domains.lease()
            self.domain = self.lease.domain_id
        self.env = domains.child_env(self.domain)
        self.run_marker = domains.register_run(self.domain, self.bag)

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
        return executable(node)

    def _start(self, node):
        cmd = self._command(node) + ['--ros-args', '--params-file', self.params]
        log = open(os.path.join(self.workdir, node + '.log'), 'wb')
        self.logs[node] = log.name
        try:
            self.procs[node] = popen_node(cmd, self.env, log)
        except OSError as e:
            raise LaunchError('node %s failed to start: %s (%s)' % (node, e, ' '.join(cmd)))
        finally:
            log.close()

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
        try:
            with open(self.logs[node], 'rb') as f:
                text = f.read().decode('utf-8', 'replace').strip().splitlines()
        except (OSError, KeyError):
            return ''
        return '\n'.join('    ' + s for s in text[-lines:])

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
            os.environ['ROS_DOMAIN_ID'] = str(self.domain)
            domains.ensure_localhost()
            context = Context()
            rclpy.init(context=context)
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
        if self.stop_requested > 1:
            self.stream.write('\nlaunch: second interrupt: killing every node now\n')
            for p in self.procs.values():
                if p.poll() is None:
                    p.kill()

    def _stop(self, node, sig=signal.SIGINT, timeout=10.0):
        p = self.procs.get(node)
        if p is None or p.poll() is not None:
            return
        try:
            p.send_signal(sig)
            p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.stream.write('launch: %s did not stop within %.0f s; killing it\n'
                              % (node, timeout))
            p.kill()
            p.wait(timeout=10)

    def stop_all(self):
        """
        Stop the clock, let the recorder close the bag, then stop the rest.
        """
        for node in STOP_ORDER_HEAD + ('composed',):
            self._stop(node, timeout=60.0 if node in ('recorder', 'composed') else 10.0)
        for node in list(self.procs):
            self._stop(node)

    def run(self, show_progress=True):
        """
        Run the graph to the end (or to a stop request); returns the exit code.
        """
        self._prepare()
        old = {s: signal.signal(s, self._signal) for s in (signal.SIGINT, signal.SIGTERM)}
        from rosmotor.reference_loop import Progress
        show = Progress(self.stream, self.cfg['sim_clock']['dt'], 'launch')
        t0 = time.monotonic()
        last_show = 0.0
        last_done, last_change = -1, t0
        code = 0
        try:
            for node in self._nodes():
                self._start(node)
            final = 'composed' if self.composed else 'recorder'
            while True:
                if self.stop_requested:
                    self.stream.write('\nlaunch: stopping (clock first, then recorder)\n')
                    code = 130
                    break
                p = self.procs[final]
                if p.poll() is not None:
                    if p.returncode != 0:
                        self.failed.append(final)
                    break
                dead = [n for n, q in self.procs.items()
                        if q.poll() is not None and n not in self.ended
                        and not (n == 'sim_clock' and q.returncode == 0)]
                fatal = [n for n in dead if not self._survivable(n)]
                for n in dead:
                    if n not in fatal:
                        self._announce_exit(n)
                if fatal:
                    self.failed += fatal
                    break
                now = time.monotonic()
                if now - last_show > 0.25:
                    done = self._progress()
                    domains.register_run(self.domain, self.bag, done)
                    if show_progress:
                        show(done, self.n)
                    last_show = now
                    if done != last_done:
                        last_done, last_change = done, now
                    elif now - last_change > self._stall_limit():
                        self.stream.write('\nlaunch: no progress for %.0f s (stuck at tick %d); '
                                          'stopping the run\n' % (now - last_change, done))
                        self.stalled = True
                        break
                time.sleep(0.05)
        finally:
            self.stop_all()
            self._close_ros()
            for s, h in old.items():
                signal.signal(s, h)
            if self.lease is not None:
                self.lease.release()
            try:
                os.remove(self.run_marker)
            except OSError:
                pass
        done = self._progress()
        if show_progress:
            show(done, self.n, final=True)
        self.ticks_recorded = done
        self.wall = time.monotonic() - t0
        if self.stalled:
            return 1
        if self.failed:
            for node in self.failed:
                rc = self.procs[node].returncode
                self.stream.write('launch: node %s exited with code %s\n%s\n'
                                  % (node, rc, self.tail(node)))
            return 1
        return code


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
    g = Graph(cfg, bag, composed=args.composed)
    code = g.run(show_progress=not args.quiet)
    rate = g.ticks_recorded / max(g.wall, 1e-9)
    if code == 0:
        print('launch: %d ticks in %.1f s wall (%.0f ticks/s%s) -> %s'
              % (g.ticks_recorded, g.wall, rate, ', composed' if args.composed else '', bag))
        for w in g.warnings:
            print('launch: warning: %s' % w, file=sys.stderr)
    elif code == 130:
        print('launch: stopped at tick %d; bag %s holds every tick up to the stop'
              % (g.ticks_recorded, bag), file=sys.stderr)
    else:
        why = ', '.join(g.failed) or ('no progress' if g.stalled else 'see above')
        print('launch: run failed (%s); bag %s holds %d ticks'
              % (why, bag, g.ticks_recorded), file=sys.stderr)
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
    os.makedirs(os.path.join(out, 'bags'))
    overrides = [config_mod.parse_override(p) for p in args.param]
    if args.duration is not None:
        overrides.append(('sim_clock.duration', args.duration))
    runs = paper_configs(args.config, overrides)
    exe = os.path.join(os.path.dirname(sys.executable), 'rosmotor')
    jobs = max(1, args.jobs or min(len(runs), os.cpu_count() or 1))
    pending = list(runs)
    active = {}
    bags, failed = [], []
    t0 = time.monotonic()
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
                env = dict(os.environ)
                env.pop('ROS_DOMAIN_ID', None)  # each run leases a domain of its own
                print('paper: run %s started' % name, file=sys.stderr)
                active[name] = (subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE,
                                                 stderr=subprocess.PIPE, text=True), bag,
                                time.monotonic())
            for name, (p, bag, started) in list(active.items()):
                if p.poll() is None:
                    continue
                outs, errs = p.communicate()
                del active[name]
                if p.returncode != 0:
                    failed.append(name)
                    print('paper: run %s failed:\n%s' % (name, errs.strip()), file=sys.stderr)
                else:
                    bags.append(bag)
                    print('paper: run %s done in %.0f s (%s)'
                          % (name, time.monotonic() - started, outs.strip()), file=sys.stderr)
            time.sleep(0.2)
    except KeyboardInterrupt:
        for p, _, _ in active.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p, _, _ in active.values():
            p.wait(timeout=120)
        raise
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
