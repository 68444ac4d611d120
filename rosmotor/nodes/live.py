"""
live: the run as a Foxglove WebSocket server (``rosmotor launch --live``).

Every lockstep topic and /controller/active_observer is advertised with its
ros2msg schema (the one the bag stores) and streamed as the CDR bytes the
graph published, with log time = the message's sim time; the server's time
follows /clock, so Foxglove's timeline shows sim time.

The view only listens. Composed, the other nodes hand it what they publish;
multi-process, this node subscribes to the topics. Handing a message to the
server never waits for a client: the foxglove-sdk keeps a bounded queue per
client and drops that client's oldest messages when it is full. The SDK does
not count those drops, so the view counts what it offered each client and
records each "outbox full" report the SDK logs; the summary (``--file``)
says both.
"""
import argparse
import json
import logging
import os
import socket
import sys
import threading
import time

from rosmotor.errors import RosmotorError
from rosmotor.wire import msgs

DEFAULT_HOST = '127.0.0.1'
DEFAULT_PORT = 8765
#: The subprotocol the SDK's server speaks (the successor of foxglove.websocket.v1).
SUBPROTOCOL = 'foxglove.sdk.v1'
#: Wall seconds between two bursts of messages (and server-time broadcasts) to the server.
FLUSH_S = 0.02
#: Seconds the server may take to stop before its client connections are shut under it.
STOP_S = 2.0
# Loggers of the SDK: its per-client queue ("outbox ... full") and its client register.
_SDK_LOGGERS = ('foxglove.websocket.connected_client.send_lossy', 'foxglove.websocket.server')


class LiveError(RosmotorError):
    """
    The live view cannot be served at the address asked for.
    """


def parse_address(text):
    """
    ``(host, port)`` from ``PORT`` or ``HOST:PORT`` (host default 127.0.0.1).
    """
    host, sep, port = str(text).rpartition(':')
    host = host.strip('[]') if sep else DEFAULT_HOST
    try:
        value = int(port)
    except ValueError:
        value = -1
    if not host or not 0 <= value <= 65535:
        raise LiveError('--live %s: expected [HOST:]PORT with a port from 0 to 65535 '
                        '(e.g. 127.0.0.1:8765)' % text)
    return host, value


def check_address(host, port):
    """
    Raise :class:`LiveError` unless a server can listen on ``host:port`` now.
    """
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as e:
        raise LiveError('--live %s:%d: unknown host (%s)' % (host, port, e.strerror))
    family, _, _, _, addr = infos[0]
    s = socket.socket(family, socket.SOCK_STREAM)
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(addr)
    except OSError as e:
        raise LiveError('--live %s:%d: cannot listen there (%s)' % (host, port, e.strerror))
    finally:
        s.close()


def schema_text(msgtype):
    """
    The ros2msg schema of ``msgtype``, with its dependencies, as a rosmotor bag stores it.
    """
    from rosbags.typesys import get_typestore, Stores
    text, _ = get_typestore(Stores.ROS2_JAZZY).generate_msgdef(msgtype, ros_version=2)
    return text


class _SdkLog(logging.Handler):
    """
    Keeps what the SDK logs about clients: who connected, whose queue overflowed.
    """

    def __init__(self):
        super().__init__(logging.INFO)
        self.registered = []
        self.full = {}

    def emit(self, record):
        text = record.getMessage()
        if text.startswith('outbox for client '):
            addr = text.split()[3]
            self.full[addr] = self.full.get(addr, 0) + 1
        elif text.startswith('Registered client '):
            self.registered.append(text.split()[2])


class LiveView:
    """
    A Foxglove WebSocket server that shows the topics of a run.

    Parameters
    ----------
    observers : sequence of str
        The run's observers (decides the topics).
    host, port : str, int
        Where to listen (port 0: any free port).
    end_ns : int, optional
        Sim time of the run's last tick: its server time is always sent.
    """

    def __init__(self, observers, host=DEFAULT_HOST, port=DEFAULT_PORT, end_ns=None):
        import foxglove
        from foxglove.websocket import Capability
        self.topics = [t.name for t in msgs.topics(observers)]
        self.log = _SdkLog()
        for name in _SDK_LOGGERS:
            lg = logging.getLogger(name)
            lg.setLevel(logging.INFO)
            lg.addHandler(self.log)
            lg.propagate = False   # the summary says it; keep node logs quiet
        self._lock = threading.Lock()
        self.counts = [0] * len(self.topics)
        self._index = {}
        self._open = {}        # (client, channel) -> count when it subscribed
        self.offered = {}      # client -> messages offered on closed subscriptions
        self.channels_of = {}  # client -> channels subscribed at some time
        self.now = 0
        self._next_flush = 0.0
        self._pending = []
        self._at_end = 0
        self.end_ns = end_ns
        self.errors = 0
        self.context = foxglove.Context()
        self.channels = {}
        for i, t in enumerate(msgs.topics(observers)):
            schema = foxglove.Schema(name=t.msgtype, encoding='ros2msg',
                                     data=schema_text(t.msgtype).encode('utf-8'))
            ch = foxglove.Channel(t.name, schema=schema, message_encoding='cdr',
                                  context=self.context)
            self.channels[t.name] = ch
            self._index[ch.id()] = i
        try:
            self.server = foxglove.start_server(
                name='rosmotor', host=host, port=port, capabilities=[Capability.Time],
                server_listener=self, supported_encodings=['cdr'], context=self.context)
        except Exception as e:  # noqa: B902 - the SDK raises its own error types
            raise LiveError('--live %s:%d: cannot listen there (%s)' % (host, port, e))
        self.host, self.port = host, self.server.port
        self.url = 'ws://%s:%d' % (host if ':' not in host else '[%s]' % host, self.port)

    # -- what the SDK calls (its own thread) -----------------------------------
    def on_subscribe(self, client, channel):
        """
        A client subscribed to a channel: its offered count starts here.
        """
        i = self._index.get(channel.id)
        if i is None:
            return
        with self._lock:
            self._open[(client.id, channel.id)] = self.counts[i]
            self.channels_of.setdefault(client.id, set()).add(channel.topic)
            self.offered.setdefault(client.id, 0)

    def on_unsubscribe(self, client, channel):
        """
        A client unsubscribed (or left): add what it was offered on the channel.
        """
        with self._lock:
            start = self._open.pop((client.id, channel.id), None)
            if start is not None:
                self.offered[client.id] += self.counts[self._index[channel.id]] - start

    # -- what the graph calls ---------------------------------------------------
    def sink(self, topic):
        """
        ``callback(data)`` that shows one CDR message of ``topic``.

        It never raises and never waits: the view cannot stop or slow the run.
        Messages are handed to the server in bursts (:meth:`flush`, every
        :data:`FLUSH_S` of wall time, on /clock): the SDK's sending thread then
        wakes once per burst, not once per message.
        """
        i = self.topics.index(topic)
        log = self.channels[topic].base.log
        append = self._pending.append
        if topic == '/controller/active_observer':
            def show(data):
                append((log, msgs.unpadded_string(data), self.now, i))
            return show
        stamp_of = msgs.stamp_of
        if topic == '/clock':
            monotonic, end = time.monotonic, self.end_ns

            def show(data):
                try:
                    t = stamp_of(data)
                except Exception:  # noqa: B902 - the view never stops the run
                    self.errors += 1
                    return
                append((log, bytes(data), t, i))
                if t > self.now:
                    self.now = t
                if monotonic() >= self._next_flush or t == end:
                    self.flush()
            return show

        end = self.end_ns
        lockstep = len(self.topics) - 2   # not /clock, not the latched string

        def show(data):
            try:
                t = stamp_of(data)
            except Exception:  # noqa: B902 - the view never stops the run
                self.errors += 1
                return
            append((log, bytes(data), t, i))
            if t == end:
                # The last tick's messages go out as soon as the last of them is here.
                self._at_end += 1
                if self._at_end == lockstep:
                    self.flush()
        return show

    def flush(self):
        """
        Hand the messages shown since the last flush to the server; send the sim time.
        """
        self._next_flush = time.monotonic() + FLUSH_S
        batch = self._pending[:]
        del self._pending[:]
        counts = self.counts
        for log, data, t, i in batch:
            try:
                log(data, t, None)
                counts[i] += 1
            except Exception:  # noqa: B902 - the view never stops the run
                self.errors += 1
        try:
            self.server.broadcast_time(self.now)
        except Exception:  # noqa: B902 - the view never stops the run
            self.errors += 1

    def summary(self):
        """
        What the view served: per client, the messages offered; the SDK's reports.
        """
        with self._lock:
            offered = dict(self.offered)
            for (client, ch), start in self._open.items():
                offered[client] += self.counts[self._index[ch]] - start
            clients = [{'id': c, 'channels': sorted(self.channels_of.get(c, ())),
                        'offered': n} for c, n in sorted(offered.items())]
        return {'url': self.url, 'host': self.host, 'port': self.port,
                'messages': sum(self.counts), 'sim_time_ns': self.now,
                'clients': clients, 'connections': list(self.log.registered),
                'outbox_full': dict(self.log.full), 'errors': self.errors}

    def close(self):
        """
        Hand over what is pending and stop the server, within about :data:`STOP_S`.

        The SDK's stop waits for every client to take its close frame; a
        stalled client never does. After :data:`STOP_S` its connections are
        shut down under it (the sockets of this process on the server's port).
        """
        try:
            self.flush()
        finally:
            stopper = threading.Thread(target=self.server.stop, daemon=True)
            stopper.start()
            stopper.join(STOP_S)
            if stopper.is_alive():
                _shut_connections(self.port)
                stopper.join(STOP_S)
        for name in _SDK_LOGGERS:
            logging.getLogger(name).removeHandler(self.log)


_ERRORS_SCRIPT = """// F4 of the paper: parameter errors of %(label)s, estimate minus plant value.
import { Input } from "./types.ts";

// plant.theta1, plant.theta2 of the configuration the layout was made from
const THETA = [%(theta1)r, %(theta2)r];

type Output = { theta1_error: number; theta2_error: number };

export const inputs = ["/%(name)s/parameters"];
export const output = "/foxglove_script/%(name)s/parameter_errors";

export default function script(event: Input<"/%(name)s/parameters">): Output {
  const p = event.message.position;
  return { theta1_error: p[0] - THETA[0], theta2_error: p[1] - THETA[1] };
}
"""


def layout(observers, cfg=None):
    """
    The Foxglove layout of the paper's F1-F4 as live plots (JSON text).

    F1: r and x1; F2: x2 and every observer's xh2; F3: u; F4: every
    observer's parameter errors, computed in Foxglove by a user script per
    observer from the plant's theta1, theta2 of ``cfg`` (default: paper.yaml).
    """
    import foxglove.layouts as fl
    from rosmotor import config as config_mod
    from rosmotor.observers import registry
    plant = (cfg or config_mod.load())['plant']

    def plot(title, series):
        return fl.PlotPanel(title=title, config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=v, label=lab) for v, lab in series]))
    labels = [(o, registry.label(o)) for o in observers]
    f1 = plot('F1: reference r and position x1', [
        ('/controller/reference.position[0]', 'r'), ('/plant/state.position[0]', 'x1')])
    f2 = plot('F2: velocity x2 and the estimates xh2', [('/plant/state.velocity[0]', 'x2')]
              + [('/%s/estimate.velocity[0]' % o, 'xh2 %s' % lab) for o, lab in labels])
    f3 = plot('F3: torque u', [('/controller/torque.effort[0]', 'u')])
    f4 = plot('F4: parameter errors', [
        ('/foxglove_script/%s/parameter_errors.theta%d_error' % (o, i), 'theta%d %s' % (i, lab))
        for o, lab in labels for i in (1, 2)])
    scripts = {'%s_parameter_errors' % o: fl.UserScript(
        name='%s parameter errors' % lab, source_code=_ERRORS_SCRIPT % {
            'label': lab, 'name': o, 'theta1': plant['theta1'], 'theta2': plant['theta2']})
        for o, lab in labels}

    def row(a, b):
        return fl.SplitContainer(direction='row', items=[fl.SplitItem(content=a),
                                                         fl.SplitItem(content=b)])
    grid = fl.SplitContainer(direction='column', items=[
        fl.SplitItem(content=row(f1, f2)), fl.SplitItem(content=row(f3, f4))])
    return json.dumps(json.loads(fl.Layout(content=grid, user_scripts=scripts).to_json()),
                      indent=2) + '\n'


def _shut_connections(port):
    """
    Shut down this process's established TCP connections on local ``port``.
    """
    inodes = set()
    for table in ('/proc/net/tcp', '/proc/net/tcp6'):
        try:
            with open(table) as f:
                rows = f.read().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            cols = row.split()
            # local address, state 01 = ESTABLISHED, inode
            if int(cols[1].rsplit(':', 1)[1], 16) == port and cols[3] == '01':
                inodes.add(cols[9])
    for fd in os.listdir('/proc/self/fd'):
        try:
            link = os.readlink('/proc/self/fd/' + fd)
        except OSError:
            continue
        if link.startswith('socket:[') and link[8:-1] in inodes:
            s = socket.socket(fileno=int(fd))
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            finally:
                s.detach()


def write_summary(path, info):
    """
    Write ``info`` (JSON) to ``path`` atomically.
    """
    tmp = path + '.tmp'
    with open(tmp, 'w', encoding='utf-8') as f:
        json.dump(info, f)
    os.replace(tmp, path)


def read_summary(path):
    """
    The view's summary at ``path``, or None while there is none.
    """
    try:
        with open(path, encoding='utf-8') as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def summary_lines(info):
    """
    The lines that report a view's summary at the end of a run.
    """
    if not info:
        return ['live: the view wrote no summary']
    clients = info.get('clients', [])
    out = ['live: %s: %d messages handed to the server; %d client(s) subscribed, '
           '%d connection(s)' % (info['url'], info['messages'], len(clients),
                                 len(info.get('connections', [])))]
    for c in clients:
        out.append('live: client %d: %d topic(s), %d messages offered' % (
            c['id'], len(c['channels']), c['offered']))
    for addr in sorted(info.get('outbox_full', {})):
        out.append('live: the client at %s fell behind: its queue was full and the SDK '
                   'dropped its oldest messages (the SDK does not count them, and reports '
                   'this at most once per 30 s for all clients)' % addr)
    if info.get('errors'):
        out.append('live: %d message(s) could not be handed to the server' % info['errors'])
    return out


def for_run(cfg, host, port):
    """
    The live view of a run of configuration ``cfg``.
    """
    from rosmotor.core.loop import Clock
    clock = Clock(cfg['sim_clock']['dt'], cfg['sim_clock']['duration'])
    return LiveView(list(cfg['controller']['observers']), host, port,
                    end_ns=clock.stamp(clock.n - 1))


def _config(ros_args):
    from rosmotor import config as config_mod
    files = [a for i, a in enumerate(ros_args) if i and ros_args[i - 1] == '--params-file']
    return config_mod.load(files[-1] if files else None)


def main(args=None):
    """
    Run the live view of a multi-process graph until it is stopped.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.node import Node
    from rclpy.utilities import remove_ros_args
    from rosmotor.nodes.base import LATCHED_QOS, LOCKSTEP_QOS, MSG_TYPES
    from rosmotor.nodes.env import die_with_parent_if_asked, ensure_localhost
    argv = sys.argv if args is None else args
    p = argparse.ArgumentParser(prog='live', description=__doc__.strip().splitlines()[0])
    p.add_argument('--address', default='%s:%d' % (DEFAULT_HOST, DEFAULT_PORT),
                   metavar='[HOST:]PORT')
    p.add_argument('--file', metavar='FILE', help='where the summary goes (JSON)')
    opts = p.parse_args(remove_ros_args(argv)[1:])
    ros_args = argv[argv.index('--ros-args'):] if '--ros-args' in argv else []
    ensure_localhost()
    die_with_parent_if_asked()
    view = None
    node = None
    try:
        cfg = _config(ros_args)
        view = for_run(cfg, *parse_address(opts.address))
    except RosmotorError as e:
        print('live: %s' % e, file=sys.stderr)
        return e.exit_code
    if opts.file:
        write_summary(opts.file, view.summary())
    rclpy.init(args=argv)
    try:
        node = Node('live')
        for t in msgs.topics(cfg['controller']['observers']):
            node.create_subscription(MSG_TYPES[t.msgtype], t.name, view.sink(t.name),
                                     LATCHED_QOS if t.latched else LOCKSTEP_QOS, raw=True)
        from rclpy.experimental import EventsExecutor
        ex = EventsExecutor()
        ex.add_node(node)
        while rclpy.ok():
            ex.spin_once(timeout_sec=FLUSH_S)
            if time.monotonic() >= view._next_flush:
                view.flush()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        if opts.file:
            write_summary(opts.file, view.summary())
        view.close()
    return 0


if __name__ == '__main__':
    sys.exit(main())
