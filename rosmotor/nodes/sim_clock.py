"""
sim_clock: the lockstep clock of the graph.

Publishes /clock t_k and advances to t_{k+1} only when every tick-k output it
waits for has arrived, matched by header stamp: /controller/torque and each
running observer's estimate and parameters (and, within ``recorder_window``
ticks, the recorder's progress). Pacing: as fast as possible, or
``real_time_factor`` simulated seconds per wall second.

Tick 0 waits until every node of the run (plant, the observers, controller,
recorder) is on the ROS graph, wherever it runs; until then the clock says every
:data:`NODES_WAIT_LOG_S` seconds which nodes it still waits for.
"""
import sys
import time

from rosmotor.nodes.base import PROGRESS_TOPIC, RosmotorNode, run_node
from rosmotor.nodes.env import EXIT_FOREIGN_GRAPH
from rosmotor.wire import msgs

# Wall seconds between two looks at the ROS graph for a foreign graph.
GRAPH_CHECK_S = 0.5
GRAPH_NODES = ('sim_clock', 'plant', 'controller', 'recorder')
#: Wall seconds between two lines naming the nodes that tick 0 still waits for.
NODES_WAIT_LOG_S = 5.0
#: Wall seconds between two looks at the graph while tick 0 waits for nodes.
NODES_POLL_S = 0.05


class SimClockNode(RosmotorNode):
    """
    Lockstep clock: one tick per complete set of outputs.
    """

    def __init__(self, **kwargs):
        super().__init__('sim_clock', **kwargs)
        self.n = self.clock_ticks.n
        self.k = -1
        self.got = 0             # bits of the outputs of tick k heard so far
        self.recorded = -1
        self.pub = self.raw_pub('/clock', msgs.CLOCK)
        waits = ['/controller/torque']
        for name in self.cfg['observers']:
            waits += list(msgs.observer_topics(name))
        self.full = (1 << len(waits)) - 1
        self.bits = {}
        for bit, topic in enumerate(waits):
            self.bits[topic] = 1 << bit
            self.raw_sub(topic, msgs.JOINT_STATE, self._marker(topic, 1 << bit))
        self.on_node_exit(self._on_node_exit)
        # The nodes tick 0 waits for; an observer announced ended is no longer waited for.
        self.required = ['plant'] + list(self.cfg['observers']) + ['controller', 'recorder']
        self.wait_log = None     # when the clock next says which nodes it waits for
        self.raw_sub(PROGRESS_TOPIC, msgs.CLOCK, self._on_progress)
        self.t0 = None
        self.next_check = 0.0
        self.seen_k, self.seen_t = -1, 0.0   # the tick poll() last saw, and since when
        self.said = None                     # what the clock last said that tick waits for
        # Each of these has exactly one publisher in a graph: a second one is another graph's.
        self.single = ['/clock'] + [t.name for t in msgs.topics(self.cfg['observers'])
                                    if t.lockstep and t.name != '/clock']

    def _marker(self, topic, bit):
        tick = self.clock_ticks.tick

        def callback(data):
            k = tick(msgs.stamp_of(data))
            if k != self.k:
                # This graph's nodes answer only the tick just published, and the clock
                # waits for all of it: any other tick is another graph's (or late, from
                # an observer already given up).
                if k > self.k:
                    self._stop_foreign('%s for tick %d, ahead of this clock' % (topic, k))
                return
            self.got |= bit
            self._advance()
        return callback

    def _on_node_exit(self, name):
        if name not in self.cfg['observers']:
            return
        if name in self.required:
            self.required.remove(name)
        for topic in msgs.observer_topics(name):
            self.full &= ~self.bits.get(topic, 0)
        self.get_logger().warning('%s ended: no longer waiting for it (tick %d)'
                                  % (name, self.k))
        self._advance()

    def _on_progress(self, data):
        k = self.clock_ticks.tick(msgs.decode_clock(data))
        if k > self.k:
            # This graph's recorder reports a tick once it holds that tick's /clock.
            self._stop_foreign('%s at tick %d, ahead of this clock' % (PROGRESS_TOPIC, k))
            return
        self.recorded = max(self.recorded, k)
        self._advance()

    def _publish(self, k):
        self.k = k
        self.got = 0
        self.pub.publish(msgs.encode_clock(self.clock_ticks.stamp(k)))

    def _wait(self):
        """
        Seconds of wall time before the next tick is due (pacing), or 0.
        """
        rtf = self.cfg['real_time_factor']
        if rtf <= 0.0:
            return 0.0
        due = self.t0 + self.clock_ticks.time(self.k + 1) / rtf
        return max(0.0, due - time.monotonic())

    def _advance(self):
        while self.k >= 0 and not self.done and self.got & self.full == self.full:
            window = self.cfg['recorder_window']
            if self.k == self.n - 1:
                # Stay until the recorder holds the last tick: our /clock history
                # must outlive every subscriber still catching up.
                self.done = not window or self.recorded >= self.k
                return
            if window and self.recorded < self.k + 1 - window:
                return
            if self._wait() > 0.0:
                self.wake()   # paced: poll() says when the tick is due
                return
            self._publish(self.k + 1)

    def foreign_graph(self):
        """
        What shows another graph in this domain (a second publisher, a twin node), or None.
        """
        for topic in self.single:
            n = self.count_publishers(topic)
            if n > 1:
                return '%d publishers on %s' % (n, topic)
        names = [name for name, ns in self.get_node_names_and_namespaces() if ns == '/']
        for name in GRAPH_NODES:
            if names.count(name) > 1:
                return '%d nodes named /%s' % (names.count(name), name)
        return None

    def _check_graph(self):
        now = time.monotonic()
        if now < self.next_check:
            return
        self.next_check = now + GRAPH_CHECK_S
        found = self.foreign_graph()
        if found:
            self._stop_foreign(found)

    def _stop_foreign(self, found):
        if self.done:
            return
        self.get_logger().error(
            'another graph runs in ROS_DOMAIN_ID=%d (%s); stopping at tick %d. Stop the '
            'other graph, or run this one in another domain (unset ROS_DOMAIN_ID for a '
            'free one)' % (self.context.get_domain_id(), found, self.k))
        self.exit_code = EXIT_FOREIGN_GRAPH
        self.done = True
        RosmotorNode.failed = True

    def missing(self):
        """
        What tick k still waits for: the topics not heard yet, and the recorder if it lags.
        """
        what = [t for t, bit in self.bits.items() if self.full & bit and not self.got & bit]
        window = self.cfg['recorder_window']
        if window and self.recorded < self.k + 1 - window:
            what.append('%s (at tick %d)' % (PROGRESS_TOPIC, self.recorded))
        return what

    def _check_stall(self):
        now = time.monotonic()
        if self.k != self.seen_k:
            self.seen_k, self.seen_t, self.said = self.k, now, None
        elif now - self.seen_t > self.cfg['stall_log']:
            what = self.missing()
            if what and what != self.said:
                # Once per stuck tick, and again if what it waits for changes (nodes still
                # starting answer later): the launcher quotes the last line when it stops.
                self.said, self.seen_t = what, now
                self.get_logger().warning('tick %d: waiting for %s' % (self.k, ', '.join(what)))

    def missing_nodes(self):
        """
        The nodes of the run that are not on the ROS graph (yet), in graph order.
        """
        names = {name for name, ns in self.get_node_names_and_namespaces() if ns == '/'}
        return [n for n in self.required if n not in names]

    def _nodes_ready(self):
        """
        True once every node of the run is on the graph; says every 5 s which are not.
        """
        missing = self.missing_nodes()
        now = time.monotonic()
        if not missing:
            return True
        if self.wait_log is None:
            self.wait_log = now + NODES_WAIT_LOG_S
        elif now >= self.wait_log:
            self.wait_log = now + NODES_WAIT_LOG_S
            self.get_logger().warning('tick 0: waiting for nodes %s (not on the graph yet)'
                                      % ', '.join(missing))
        return False

    def poll(self):
        self._check_graph()
        if self.done:
            return None
        if self.k < 0:
            if not self._nodes_ready():
                return NODES_POLL_S
            self.t0 = time.monotonic()
            self._publish(0)
        self._check_stall()
        self._advance()
        wait = self._wait()
        return wait if wait > 0.0 else None

    def on_parameter(self, name, value):
        if name == 'real_time_factor':
            # Re-anchor the pacing so a new factor applies from now on.
            self.t0 = time.monotonic() - (self.clock_ticks.time(self.k + 1) / value
                                          if value > 0.0 else 0.0)


def main(args=None):
    """
    Run the sim_clock node.
    """
    return run_node(SimClockNode, 'sim_clock', __doc__, args)


if __name__ == '__main__':
    sys.exit(main())
