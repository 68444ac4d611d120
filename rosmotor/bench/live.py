"""
What the live view costs: the product graph with and without ``--live``, one
WebSocket client subscribed to every channel and reading all it gets.
"""
import json
import resource
import socket
import subprocess
import sys
import threading
import time

from rosmotor.bench import graph, procs
from rosmotor.nodes.live import SUBPROTOCOL


class _Reader(threading.Thread):
    """
    A client that connects as soon as the view listens, subscribes to everything
    and counts what it receives until the server closes.
    """

    def __init__(self, port, timeout=120.0):
        super().__init__(daemon=True)
        self.port, self.timeout = port, timeout
        self.messages = 0
        self.error = None

    def run(self):
        from websockets.exceptions import ConnectionClosed
        from websockets.sync.client import connect
        t_end = time.monotonic() + self.timeout
        while True:
            try:
                ws = connect('ws://127.0.0.1:%d' % self.port, subprotocols=[SUBPROTOCOL],
                             proxy=None, compression=None, max_size=None)
                break
            except OSError:
                if time.monotonic() > t_end:
                    self.error = 'no live view on port %d' % self.port
                    return
                time.sleep(0.02)
        channels = set()
        with ws:
            self._read(ws, channels, ConnectionClosed)

    def _read(self, ws, channels, closed):
        try:
            while True:
                m = ws.recv()
                if isinstance(m, str):
                    m = json.loads(m)
                    if m['op'] == 'advertise':
                        new = [c['id'] for c in m['channels'] if c['id'] not in channels]
                        channels.update(new)
                        ws.send(json.dumps({'op': 'subscribe', 'subscriptions': [
                            {'id': c, 'channelId': c} for c in new]}))
                        if self.on_subscribed is not None:
                            self.on_subscribed()
                elif m[0] == 1:
                    self.messages += 1
        except closed:
            pass

    on_subscribed = None


def _free_port():
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def _children_cpu():
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _run(duration, composed, live=None):
    """
    :func:`rosmotor.bench.graph.run` and the CPU seconds of the graph's processes.
    """
    c0 = _children_cpu()
    m = graph.run(duration, composed, live=live)
    return m, _children_cpu() - c0


def measure(duration, composed, repeat=1):
    """
    The graph without and with the live view (best of ``repeat``).

    The CPU time of the graph's processes (reaped children of this one) says
    what the view adds per tick even on a loaded machine, where the tick
    rates are noisy; the client's own CPU is not counted.

    Returns
    -------
    dict
        ``duration``, ``composed``, ``plain`` and ``live`` (steady ticks/s),
        ``cost`` (1 - live / plain), ``added_cpu_us`` (CPU per tick the view
        adds: the difference of the two runs' CPU over the ticks),
        ``cpu_share`` (that against the plain run's steady tick time),
        ``received`` (messages the client got) and ``offered`` (messages
        the view offered it).
    """
    plain, live, got, added = [], [], [], []
    for _ in range(max(1, repeat)):
        m0, cpu0 = _run(duration, composed)
        plain.append(m0['steady_ticks_per_s'])
        port = _free_port()
        reader = _Reader(port)
        reader.start()
        m, cpu1 = _run(duration, composed, live=('127.0.0.1', port))
        added.append(1e6 * (cpu1 - cpu0) / m['ticks'])
        reader.join(60)
        if reader.error or reader.is_alive():
            raise procs.BenchError('live view: %s' % (reader.error or 'the client never '
                                                      'saw the server close'))
        live.append(m['steady_ticks_per_s'])
        info = m['live'] or {}
        got.append((reader.messages, sum(c['offered'] for c in info.get('clients', []))))
    best_plain, best_live = max(plain), max(live)
    received, offered = got[live.index(best_live)]
    cpu_us = min(added)
    return {'duration': duration, 'composed': composed, 'plain': best_plain, 'live': best_live,
            'cost': 1.0 - best_live / best_plain, 'added_cpu_us': cpu_us,
            'cpu_share': cpu_us * best_plain / 1e6, 'received': received,
            'offered': offered, 'all_plain': plain, 'all_live': live, 'all_added_cpu_us': added}


def in_process(ticks, observers=('ii_observer', 'sm_observer')):
    """
    CPU per tick of the view itself: a tick's messages handed to it, in this
    process, with one client (a process of its own) subscribed to everything.

    Returns
    -------
    dict
        ``ticks``, ``messages_per_tick``, ``cpu_us`` (CPU of this process per
        tick, the SDK's sending threads included) and ``wall_us``.
    """
    from rosmotor.nodes.live import LiveView
    from rosmotor.wire import msgs
    view = LiveView(list(observers), '127.0.0.1', 0)
    client = subprocess.Popen([sys.executable, '-m', 'rosmotor.bench.live', str(view.port)],
                              stdout=subprocess.PIPE, text=True)
    try:
        if client.stdout.readline().strip() != 'subscribed':
            raise procs.BenchError('live view: the client did not subscribe')
        data = msgs.encode_joint_state(0, (1.0,), (2.0,))
        sinks = [view.sink(t) for t in view.topics
                 if t not in ('/clock', '/controller/active_observer')]
        clock = view.sink('/clock')
        r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        for k in range(ticks):
            clock(msgs.encode_clock(k * 1000000))
            for sink in sinks:
                sink(data)
        wall = time.perf_counter() - t0
        r1 = resource.getrusage(resource.RUSAGE_SELF)
    finally:
        view.close()
        client.communicate(timeout=60)
    cpu = r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime
    return {'ticks': ticks, 'messages_per_tick': len(sinks) + 1,
            'cpu_us': 1e6 * cpu / ticks, 'wall_us': 1e6 * wall / ticks}


if __name__ == '__main__':
    # The client of in_process(): says when it has subscribed, then reads to the end.
    reader = _Reader(int(sys.argv[1]))
    reader.on_subscribed = lambda: print('subscribed', flush=True)
    reader.run()
    print(reader.messages)
