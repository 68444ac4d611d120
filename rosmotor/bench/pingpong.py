"""
Ping-pong round trip between two processes: the floor of one DDS hop.

``ping`` publishes a JointState (raw CDR bytes, the lockstep QoS) on
/bench/ping; ``pong`` echoes it on /bench/pong; ``ping`` sends the next one
when the echo arrives. Both spin an EventsExecutor by ``spin_once`` in a loop
that checks a done flag. Run as ``python -m rosmotor.bench.pingpong ROLE``.
"""
import argparse
import json
import os
import statistics
import sys
import tempfile
import time

from rosmotor.bench import procs
from rosmotor.wire import msgs

PING, PONG = '/bench/ping', '/bench/pong'


def _node(role, total):
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from rosmotor.nodes.base import LOCKSTEP_QOS

    class PingPong(Node):
        """
        One end of the ping-pong; ``done`` after ``total`` round trips.
        """

        def __init__(self):
            super().__init__('bench_' + role)
            self.done = False
            self.seq = 0
            self.times = []
            out, inp = (PING, PONG) if role == 'ping' else (PONG, PING)
            self.pub = self.create_publisher(JointState, out, LOCKSTEP_QOS)
            self.create_subscription(JointState, inp, self._on_msg, LOCKSTEP_QOS, raw=True)

        def send(self):
            self.pub.publish(msgs.measurement(self.seq, 0.0))

        def _on_msg(self, data):
            seq = msgs.stamp_of(data)
            if role == 'pong':
                self.pub.publish(data)
                self.done = seq == total - 1
                return
            if seq != self.seq:
                return  # a transient-local repeat
            self.times.append(time.perf_counter())
            self.seq += 1
            if self.seq == total:
                self.done = True
            else:
                self.send()

    return PingPong()


def child(role, rounds, warmup, result):
    """
    Run one end until its round trips are done; ``ping`` writes the result.
    """
    import rclpy
    from rclpy.duration import Duration
    from rclpy.experimental import EventsExecutor
    rclpy.init()
    node = None
    try:
        total = warmup + rounds
        node = _node(role, total)
        ex = EventsExecutor()
        ex.add_node(node)
        if role == 'ping':
            while node.count_subscribers(PING) < 1 or node.count_publishers(PONG) < 1:
                ex.spin_once(timeout_sec=0.05)
            node.send()
        while not node.done and rclpy.ok():
            ex.spin_once(timeout_sec=0.05)
        node.pub.wait_for_all_acked(Duration(seconds=5))
        ex.remove_node(node)
        if role == 'ping':
            t = node.times[warmup - 1:]
            gaps = [b - a for a, b in zip(t, t[1:])]
            out = {'rounds': len(gaps), 'mean_us': 1e6 * (t[-1] - t[0]) / len(gaps),
                   'median_us': 1e6 * statistics.median(gaps)}
            with open(result, 'w') as f:
                json.dump(out, f)
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


def measure(rounds=5000, warmup=500, timeout=120.0):
    """
    Round-trip time of the ping-pong in two processes.

    Returns
    -------
    dict
        ``rounds``, ``mean_us`` and ``median_us`` per round trip.
    """
    with tempfile.TemporaryDirectory(prefix='rosmotor-bench-') as tmp, \
            procs.leased_env() as (env, _):
        result = os.path.join(tmp, 'ping.json')
        ps, logs = {}, {}
        for role in ('pong', 'ping'):
            logs[role] = os.path.join(tmp, role + '.log')
            ps[role] = procs.start([sys.executable, '-m', 'rosmotor.bench.pingpong', role,
                                    '--rounds', str(rounds), '--warmup', str(warmup),
                                    '--result', result], env, logs[role])
        try:
            procs.wait_all(ps, timeout, 'ping-pong')
        except procs.BenchError as e:
            raise procs.BenchError('%s\n%s' % (e, '\n'.join(procs.tail(p) for p in
                                                            logs.values())))
        with open(result) as f:
            return json.load(f)


def main(argv=None):
    """
    Entry point of one ping-pong process.
    """
    p = argparse.ArgumentParser(prog='python -m rosmotor.bench.pingpong')
    p.add_argument('role', choices=('ping', 'pong'))
    p.add_argument('--rounds', type=int, default=5000)
    p.add_argument('--warmup', type=int, default=500)
    p.add_argument('--result', default=os.devnull)
    a = p.parse_args(argv)
    return child(a.role, a.rounds, a.warmup, a.result)


if __name__ == '__main__':
    sys.exit(main())
