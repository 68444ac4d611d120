"""
A graph split across hosts: each ``rosmotor launch --nodes ...`` runs part of it.

The launchers of one run find each other on the ROS graph. Each says, every
:data:`BEAT_S` seconds on :data:`~rosmotor.nodes.base.LAUNCH_TOPIC`, which host it is,
which nodes it runs and how its part is doing; the recorder stores who ran
what (``bag info`` names the hosts). :class:`PeerWatch` is one launcher's view:

- before the run starts, which nodes are not on the graph yet (said every
  :data:`WAIT_LOG_S` seconds);
- a peer's end (Ctrl-C, a failure, the last tick recorded), to stop this side too;
- a peer not heard, or no tick completed, for ``timeout`` seconds: the nodes
  of the other side are lost, and this side stops.

The last complete tick is the recorder's, heard on its progress topic.
"""
import os
import time
from typing import NamedTuple, Optional

from rosmotor.nodes.base import LAUNCH_QOS, LAUNCH_TOPIC, PROGRESS_TOPIC
from rosmotor.wire import msgs
from rosmotor.wire.beats import beat, host_name, read_beat  # noqa: F401 - host_name for others

#: Seconds between two reports of a launcher.
BEAT_S = 0.5
#: Default seconds without a word from a peer, or without a complete tick, before the
#: other side's nodes count as lost.
PEER_TIMEOUT_S = 10.0
#: Seconds between two lines naming the nodes the run still waits for.
WAIT_LOG_S = 5.0
#: The states a launcher reports; all but ``running`` end the run on every host.
ENDS = ('done', 'stopping', 'failed', 'lost')


class End(NamedTuple):
    """
    Why this side of the run ends: its exit code and its one line.
    """

    code: int
    line: str     # without the last complete tick, which the launcher adds at its end


def _names(nodes):
    return ', '.join(nodes) if nodes else 'none'


class PeerWatch:
    """
    One launcher's view of the other hosts of its run.

    Parameters
    ----------
    node : rclpy.node.Node
        The launcher's own (hidden) node; its executor is spun by :meth:`spin`.
    own : list of str
        The nodes this launcher runs.
    every : list of str
        Every node of the run.
    dt : float
        The control period (ticks from the recorder's stamps).
    timeout : float
        Seconds without a peer's word, or without a complete tick once the run
        has started, after which the other side's nodes are lost.
    stream : file
        Where the waiting lines go.
    """

    def __init__(self, node, own, every, dt, timeout, stream):
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock
        from std_msgs.msg import String
        self.node, self.own, self.every = node, list(own), list(every)
        self.others = [n for n in self.every if n not in self.own]
        self.dt_ns = int(round(dt * 1e9))
        self.timeout, self.stream = timeout, stream
        self.host = host_name()
        self.pid = os.getpid()
        self.peers = {}            # (host, pid) -> (last heard, report)
        self.tick = -1             # the last complete tick heard
        self.tick_t = None         # when it was heard (None: no tick yet)
        self.all_up = False        # every node of the run was on the graph
        self.next_wait = None
        self.state, self.why = 'running', ''
        self.last_beat = 0.0
        self._String = String
        self.pub = node.create_publisher(String, LAUNCH_TOPIC, LAUNCH_QOS)
        node.create_subscription(String, LAUNCH_TOPIC, self._on_beat, LAUNCH_QOS)
        # Only the latest tick matters: best effort, one deep (compatible with the
        # recorder's reliable publisher, and no backlog over a slow link).
        latest = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                            reliability=ReliabilityPolicy.BEST_EFFORT)
        node.create_subscription(Clock, PROGRESS_TOPIC, self._on_progress, latest, raw=True)
        self.executor = SingleThreadedExecutor(context=node.context)
        self.executor.add_node(node)

    # -- what comes in ---------------------------------------------------------------
    def _on_beat(self, msg):
        d = read_beat(msg.data)
        if d is None or (d['host'], d.get('pid')) == (self.host, self.pid):
            return
        self.peers[(d['host'], d.get('pid'))] = (time.monotonic(), d)

    def _on_progress(self, data):
        k = msgs.decode_clock(data) // self.dt_ns
        if k > self.tick:
            self.tick, self.tick_t = k, time.monotonic()

    def spin(self):
        """
        Handle what has arrived (without waiting), and report this side when due.
        """
        for _ in range(32):
            self.executor.spin_once(timeout_sec=0.0)
        if time.monotonic() - self.last_beat >= BEAT_S:
            self.report()

    def report(self, state=None, why=None):
        """
        Say this side's state (now, and then every :data:`BEAT_S` seconds).
        """
        if state is not None:
            self.state = state
        if why is not None:
            self.why = why
        self.last_beat = time.monotonic()
        self.pub.publish(self._String(data=beat(self.host, self.own, self.state, self.why,
                                                self.tick)))

    def close(self):
        """
        Stop spinning the launcher's node here.
        """
        self.executor.remove_node(self.node)
        self.executor.shutdown(timeout_sec=0.0)

    # -- what it means ---------------------------------------------------------------
    def on_graph(self):
        """
        The nodes of the run that are on the ROS graph now.
        """
        names = {n for n, ns in self.node.get_node_names_and_namespaces() if ns == '/'}
        return [n for n in self.every if n in names]

    def where(self, nodes):
        """
        ``' (on HOST)'`` for nodes that peers said they run, else ``''``.
        """
        hosts = sorted({d['host'] for _, d in self.peers.values()
                        if set(d['nodes']) & set(nodes)})
        return ' (on %s)' % ', '.join(hosts) if hosts else ''

    def _waiting(self, now):
        if self.all_up:
            return
        up = self.on_graph()
        missing = [n for n in self.every if n not in up]
        if not missing:
            self.all_up = True
            return
        if any(n in missing for n in self.own):
            return   # this side is still starting: nothing to say about the other one yet
        if self.next_wait is None or now >= self.next_wait:
            self.next_wait = now + WAIT_LOG_S
            self.stream.write('launch: waiting for nodes %s (not on the graph yet)\n'
                              % _names(missing))
            self.stream.flush()

    def check(self) -> Optional[End]:
        """
        Why this side must end now, or None while the run goes on.
        """
        now = time.monotonic()
        self._waiting(now)
        for (host, _), (_, d) in sorted(self.peers.items()):
            if d['state'] not in ENDS:
                continue
            if d['state'] == 'done':
                return End(0, 'launch: the run ended on %s' % host)
            if d['state'] == 'stopping':
                return End(130, 'launch: stopped by %s on %s' % (d['why'] or 'a stop', host))
            return End(1, 'launch: the run failed on %s (%s)' % (host, d['why'] or d['state']))
        for (host, _), (heard, d) in sorted(self.peers.items()):
            if now - heard > self.timeout:
                lost = [n for n in d['nodes'] if n not in self.own]
                return End(1, 'launch: lost %s (on %s): nothing heard for %.0f s'
                           % (_names(lost), host, now - heard))
        if self.tick_t is not None and now - self.tick_t > self.timeout:
            return End(1, 'launch: lost %s%s: no tick completed for %.0f s'
                       % (_names(self.others), self.where(self.others), now - self.tick_t))
        return None
