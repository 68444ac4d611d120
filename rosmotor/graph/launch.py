"""
``rosmotor launch``: the node graph, one process per node, recorded to a bag.

Starts each node with ``ros2 run rosmotor <node>`` where a ROS 2 install knows
the package, else the installed executables; localhost-only discovery and a
ROS_DOMAIN_ID of its own unless the user set them. On Ctrl-C or SIGTERM it
stops the clock first, lets the recorder close the bag, then stops the rest.
A node that diverged is said beside the run description first, so that the
recorder closes the bag marked failed. Exits non-zero naming any node that died
or failed to start.

With ``nodes`` it runs only those nodes of the graph, and the rest runs
elsewhere (another host, another launcher; :mod:`rosmotor.graph.hosts`): the
launchers of one run stop together, and each says in one line why it ended.
"""
from contextlib import suppress
import copy
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from typing import List, Optional

from rosmotor import config as config_mod
from rosmotor.errors import RosmotorError
from rosmotor.graph import domains, processes
from rosmotor.progress import TickProgress
from rosmotor.wire import bag as bag_mod
from rosmotor.wire.bag import BagError, check_bag_path


#: What the nodes say once of how they compile (:func:`rosmotor.core.jit.say`), which the
#: launcher says again, once a run.
NOTE_PREFIX = 'rosmotor: '
NOTE_WORDS = ('runs in Python: numba cannot compile', 'compiled cache')


class LaunchError(RosmotorError):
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
    live : tuple of (str, int), optional
        Serve the run to Foxglove at this ``(host, port)`` (:mod:`rosmotor.nodes.live`).
    stall_timeout : float
        Wall seconds without a recorded tick after which the run is stopped as stuck.
    nodes : list of str, optional
        Run only these nodes of the graph here (the others run elsewhere).
    peers : list of str, optional
        The other hosts of the run: DDS discovery reaches them too (:func:`domains.peer_env`).
    peer_timeout : float, optional
        With ``nodes``: seconds without a word from another launcher of the run, or
        without a complete tick, after which the other side's nodes count as lost.
    """

    def __init__(self, cfg, bag, composed=False, commands=None, stream=None,
                 run_extra=None, domain=None, live=None, stall_timeout=60.0, nodes=None,
                 peers=None, peer_timeout=None):
        self.every = config_mod.run_nodes(cfg)
        self.own = [n for n in self.every if nodes is None or n in nodes]
        self.partial = self.own != self.every
        self.peers = list(peers or [])
        self.peer_timeout = peer_timeout
        self.watch = None
        self.end = None          # with nodes: why this side ended (hosts.End)
        if 'recorder' not in self.own:
            bag = None           # the bag is written where the recorder runs
        self.cfg, self.composed = cfg, composed
        self.bag = os.path.abspath(bag) if bag is not None else None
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
        self.run_file = ''
        self.lease = None
        self.bag_lease = None
        self.run_marker = None
        self.ended = set()
        self.never_started = set()
        self.stalled = False
        self.stall_timeout = stall_timeout
        self.warnings = []
        self.ticks_recorded = 0
        self.wall = 0.0
        self._ros = None
        self._ros2 = False
        self.live = live
        self.live_file = None
        self.live_shown = False
        self.notes = []
        self._log_at = {}
        self._showing = False

    # -- set-up -------------------------------------------------------------
    def _prepare(self):
        if self.bag is not None:
            try:
                self.bag_lease = domains.reserve_bag(self.bag)
            except domains.BagInUse as e:
                raise BagError(str(e))
            check_bag_path(self.bag)
        if self.live is not None:
            from rosmotor.nodes.live import check_address
            check_address(*self.live)
        self._hold_domain()
        self.workdir = tempfile.mkdtemp(prefix='rosmotor-run-')
        if self.live is not None:
            self.live_file = os.path.join(self.workdir, 'live.json')
        stored = copy.deepcopy(self.cfg)
        stored['recorder'].update(bag='', run_file='', progress_file='')
        from rosmotor.wire.beats import host_name
        run = {'source': 'graph', 'observer': self.cfg['controller']['active_observer'],
               'ticks': self.n, 'composed': self.composed, 'config': stored,
               'hosts': {host_name(): list(self.own)}}
        run.update(self.run_extra)
        self.run_file = run_file = os.path.join(self.workdir, 'run.yaml')
        with open(run_file, 'w', encoding='utf-8') as f:
            f.write(config_mod.dump_yaml(run))
        cfg = copy.deepcopy(self.cfg)
        self.progress_file = os.path.join(self.workdir, 'progress')
        cfg['recorder'].update(bag=self.bag or '', run_file=run_file,
                               progress_file=self.progress_file)
        self.params = os.path.join(self.workdir, 'params.yaml')
        with open(self.params, 'w', encoding='utf-8') as f:
            f.write(config_mod.to_params_yaml(cfg))
        self.env = domains.child_env(self.domain, peers=self.peers)
        if self.peers:
            # The launcher's own participant finds the other hosts' nodes as they do.
            os.environ.update(domains.peer_env(self.peers))
        self.run_marker = domains.register_run(self.domain, self.bag or '-')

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
        live = ['live'] if self.live is not None else []
        order = ['recorder', 'controller'] + list(self.cfg['controller']['observers']) + \
            ['plant', 'sim_clock']
        return live + [n for n in order if n in self.own]

    def _command(self, node):
        cmd = self._base_command(node)
        if self.live is not None and node in ('composed', 'live'):
            # The view's address is no parameter: the bag must not depend on it.
            where = '%s:%d' % self.live
            cmd += (['--live', where, '--live-file', self.live_file] if node == 'composed'
                    else ['--address', where, '--file', self.live_file])
        return cmd

    def _base_command(self, node):
        if node in self.commands:
            return list(self.commands[node])
        if node == 'composed':
            part = ['--nodes', ','.join(self.own)] if self.partial else []
            return [sys.executable, '-m', 'rosmotor.nodes.composed'] + part
        if node == 'live':
            return [sys.executable, '-m', 'rosmotor.nodes.live']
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
    def _read_progress(self):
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

    def clock_waits(self):
        """
        The clock's last word on what its tick waits for (it says so on a stuck tick), or ''.
        """
        log = self.tail('composed', 40) if self.composed else self.tail('sim_clock', 20)
        said = re.findall(r'tick \d+: waiting for [^\n]*', log)
        return said[-1] if said else ''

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
        if node == 'live':
            return True   # the view never ends the run
        observers = self.cfg['controller']['observers']
        if node not in observers or self.procs[node].returncode == 3:
            return False
        if node == self.cfg['controller']['active_observer'] and self._progress() == 0:
            # It never ran: a run without the observer it was asked for is no run at all.
            self.never_started.add(node)
            return False
        return any(self.procs[o].poll() is None for o in observers
                   if o != node and o in self.procs)

    def _announce_exit(self, node):
        """
        Tell the graph at once that ``node`` ended (DDS would notice only later).
        """
        from rosmotor.wire.msgs import encode_string
        self.ended.add(node)
        rc = self.procs[node].returncode
        self.stream.write('\nlaunch: WARNING: %s ended (exit code %s); the run goes on without '
                          'it\n%s\n' % (node, rc, self.tail(node)))
        self.warnings.append('%s ended (exit code %s)' % (node, rc))
        self._open_ros()
        self._ros[2].publish(encode_string(node))

    def _exits_survivable(self):
        """
        True when a node of this run can end while the run goes on (see :meth:`_survivable`).
        """
        return not self.composed and (len(self.cfg['controller']['observers']) > 1
                                      or self.live is not None)

    def _open_ros(self):
        """
        The launcher's own participant, which announces node exits, opened once.

        It is opened while every node is healthy, not after one has died: a participant
        created just after a crash can take the dead one's participant id and ports, and its
        discovery then depends on what the dead process left behind in the DDS transports.
        """
        if self._ros is not None:
            return
        import rclpy
        from rclpy.context import Context
        from rclpy.signals import SignalHandlerOptions
        from rosmotor.nodes.base import NODE_EXIT_QOS, NODE_EXIT_TOPIC
        from std_msgs.msg import String
        domains.ensure_localhost()
        context = Context()
        # The launcher handles SIGINT and SIGTERM itself (stop the clock first).
        rclpy.init(context=context, domain_id=self.domain,
                   signal_handler_options=SignalHandlerOptions.NO)
        # Hidden (a leading underscore): `ros2 node list` shows the graph's nodes only.
        n = rclpy.create_node('_rosmotor_launch_%d' % os.getpid(), context=context)
        self._ros = (context, n, n.create_publisher(String, NODE_EXIT_TOPIC, NODE_EXIT_QOS))
        if self.partial:
            from rosmotor.graph import hosts
            timeout = self.peer_timeout if self.peer_timeout is not None \
                else hosts.PEER_TIMEOUT_S
            self.watch = hosts.PeerWatch(n, self.own, self.every, self.cfg['sim_clock']['dt'],
                                         timeout, self.stream)

    def _close_ros(self):
        if self._ros is not None:
            import rclpy
            if self.watch is not None:
                self.watch.close()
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
                if not self.partial:
                    self.stream.write('\nlaunch: stopping (clock first, then recorder)\n')
                return 128 + int(self.stop_signal or signal.SIGINT)
            if self.watch is not None:
                self.watch.spin()
                self.end = self.watch.check()
                if self.end is not None:
                    return self.end.code
            p = self.procs.get(final)
            if p is not None and p.poll() is not None:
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
                self._mark_failed(fatal)
                return 0
            now = time.monotonic()
            if now - last_show > 0.25:
                self._show_live()
                self._relay_notes()
                done = self._progress()
                domains.register_run(self.domain, self.bag or '-', done)
                if show is not None:
                    show(done, self.n)
                last_show = now
                if done != last_done or self.watch is not None:
                    # Split across hosts, the watch tells a stuck run (hosts.PeerWatch).
                    last_done, last_change = done, now
                elif now - last_change > self._stall_limit():
                    self.stream.write('\nlaunch: no progress for %.0f s (stuck at tick %d); '
                                      'stopping the run\n' % (now - last_change, done))
                    waits = self.clock_waits()
                    if waits:
                        self.stream.write('launch: sim_clock: %s\n' % waits)
                    self.stalled = True
                    return 0
            time.sleep(0.05)

    def divergence(self, node: str) -> Optional[str]:
        """
        The line in which ``node`` said it diverged (tick, time, variable), or None.
        """
        if node not in self.procs or self.procs[node].returncode != 3:
            return None
        said = re.findall(r'(\S+ diverged at tick \d+.*?)(?:; stopping)?$',
                          self.tail(node, 40), re.M)
        return said[-1] if said else None

    def _mark_failed(self, nodes: List[str]) -> None:
        """
        Tell the recorder, before it is stopped, that a node diverged: it marks the bag failed.

        A node killed or crashed is not marked: the bag holds every tick up to it, as on a stop.
        """
        why = [w for w in map(self.divergence, nodes) if w]
        if why and not self.composed:
            with suppress(OSError):
                bag_mod.mark_run_failed(self.run_file, '; '.join(why))

    def _relay_notes(self):
        """
        Say here, once a run, what a node said once in its log of how it compiles.

        An observer numba cannot compile (and why), a compiled cache that cannot be
        written: a line each node process says once, in a log that is removed after
        the run. Lines said by several nodes are said once.
        """
        for node, child in self.procs.items():
            at = self._log_at.get(node, 0)
            try:
                with open(child.log, 'rb') as f:
                    f.seek(at)
                    text = f.read()
            except (OSError, TypeError):
                continue
            whole = text[:text.rfind(b'\n') + 1]
            self._log_at[node] = at + len(whole)
            for line in whole.decode('utf-8', 'replace').splitlines():
                if line.startswith(NOTE_PREFIX) and any(w in line for w in NOTE_WORDS) \
                        and line not in self.notes:
                    self.notes.append(line)
                    self.stream.write('%s%s\n' % ('\n' if self._showing else '', line))

    def _progress(self):
        if self.watch is not None and 'recorder' not in self.own:
            return self.watch.tick + 1    # the recorder runs elsewhere: what it said
        return self._read_progress()

    def _end_state(self, code):
        """
        What this side tells the other launchers of the run as it stops: state and why.
        """
        if self.end is not None:
            return ('stopping' if self.end.code == 130 else 'done' if self.end.code == 0
                    else 'lost'), self.end.line[len('launch: '):]
        if self.stop_requested:
            name = signal.Signals(self.stop_signal or signal.SIGINT).name
            return 'stopping', 'Ctrl-C' if name == 'SIGINT' else name
        if self.failed:
            node = self.failed[0]
            lost = '%s (%s)' % (node, ', '.join(self.own)) if node == 'composed' else node
            return 'failed', 'node %s exited with code %s' % (lost, self.procs[node].returncode)
        if self.stalled:
            return 'failed', 'no progress'
        return 'done', ''

    def _show_live(self):
        """
        Say once where the live view listens, as soon as it does.
        """
        if self.live_file is None or self.live_shown:
            return
        from rosmotor.nodes.live import read_summary
        info = read_summary(self.live_file)
        if info:
            self.live_shown = True
            self.stream.write('\nlaunch: live view on %s (Foxglove: Open connection, '
                              'Foxglove WebSocket)\n' % info['url'])

    def live_summary(self):
        """
        The live view's last summary (:mod:`rosmotor.nodes.live`), or None.
        """
        if self.live_file is None:
            return None
        from rosmotor.nodes.live import read_summary
        return read_summary(self.live_file)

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
                self._showing = True
            if self.partial:
                self._open_ros()    # before the nodes: their peers hear of this side at once
            for node in self._nodes():
                self._start(node)
            if self._exits_survivable():
                self._open_ros()
            code = self._watch(show)
        finally:
            if self.watch is not None:
                self.watch.report(*self._end_state(code))
            self.stop_all()
            self._relay_notes()
            if self.watch is not None:
                self.watch.spin()   # the last word of this side, with its last tick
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
                if node in self.never_started:
                    self.stream.write('launch: the active observer %s ended (exit code %s) '
                                      'before the recorder reported any tick: the run is '
                                      'stopped\n%s\n' % (node, rc, self.tail(node)))
                elif why:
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


def describe_bag(bag, held):
    """
    One phrase saying what ``bag`` holds; ``held`` is :func:`rosmotor.wire.bag.bag_holds`'s
    answer, or None where no bag was written.
    """
    if held is None:
        return 'no bag was written at %s' % bag
    closed, n = held
    if closed:
        return 'bag %s holds %d complete ticks' % (bag, n)
    return ('bag %s was not closed; %d complete ticks are readable (rosmotor bag info %s)'
            % (bag, n, bag))
