"""The live view: a real WebSocket client against ``rosmotor launch/replay --live``."""
import filecmp
import json
import os
import re
import signal
import socket
import struct
import threading
import time

import pytest

from graphutil import rosmotor, running

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OFFERED = ['foxglove.websocket.v1', 'foxglove.sdk.v1']
# A short run, paced so that the client sees it while it runs.
RUN = ['--duration', '2', '--param', 'sim_clock.real_time_factor=2.0', '--quiet']
JOINT = 'sensor_msgs/msg/JointState'


def free_port():
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


class Client:
    """
    A foxglove WebSocket client (the ``websockets`` library) that subscribes to
    every channel and keeps what it receives on a thread of its own.

    ``rcvbuf`` and ``read=False`` make a stalled client: a tiny receive
    window and nobody reading.
    """

    def __init__(self, port, proc, timeout=120.0, read=True, rcvbuf=None):
        from websockets.sync.client import connect
        t_end = time.monotonic() + timeout
        while True:
            sock = socket.socket()
            if rcvbuf:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
            try:
                sock.connect(('127.0.0.1', port))
                break
            except ConnectionRefusedError:
                sock.close()
                assert proc.poll() is None, 'the run ended early: %s' % (proc.communicate(),)
                assert time.monotonic() < t_end, 'no live view on port %d' % port
                time.sleep(0.05)
        self.addr = '%s:%d' % sock.getsockname()
        self.ws = connect('ws://127.0.0.1:%d' % port, sock=sock, subprotocols=OFFERED,
                          proxy=None, compression=None, max_size=None,
                          max_queue=None if read else 1, open_timeout=30,
                          ping_interval=None).__enter__()
        self.channels = {}
        self.info = None
        self.messages = []   # (topic, log_time, payload)
        self.times = []
        self.closed = threading.Event()
        self._read_until_advertised()
        if read:
            self.thread = threading.Thread(target=self._read, daemon=True)
            self.thread.start()

    def _handle(self, m):
        if isinstance(m, str):
            m = json.loads(m)
            if m['op'] == 'serverInfo':
                self.info = m
            elif m['op'] == 'advertise':
                for c in m['channels']:
                    self.channels[c['id']] = c
            return
        op = m[0]
        if op == 1:
            sub, log_time = struct.unpack_from('<IQ', m, 1)
            self.messages.append((self.channels[sub]['topic'], log_time, bytes(m[13:])))
        elif op == 2:
            self.times.append(struct.unpack_from('<Q', m, 1)[0])

    def _read_until_advertised(self):
        while self.info is None or len(self.channels) < 10:
            self._handle(self.ws.recv(timeout=60))
        self.subscribe()

    def subscribe(self):
        # Subscription id = channel id, so that data frames name their channel.
        self.ws.send(json.dumps({'op': 'subscribe', 'subscriptions': [
            {'id': c, 'channelId': c} for c in self.channels]}))

    def _read(self):
        from websockets.exceptions import ConnectionClosed
        try:
            while True:
                self._handle(self.ws.recv())
        except ConnectionClosed:
            pass
        self.closed.set()


def launch_live(tmp_path, env, port, extra=(), name='live'):
    (tmp_path / name).mkdir()
    bag = str(tmp_path / name / 'bag')
    return bag, running(['launch', '--bag', bag, '--live', '127.0.0.1:%d' % port]
                        + RUN + list(extra), env)


def assert_same_bag_files(a, b):
    """
    The two bag directories hold byte-identical files (same names).
    """
    names = sorted(os.listdir(a))
    assert names == sorted(os.listdir(b))
    for n in names:
        assert filecmp.cmp(os.path.join(a, n), os.path.join(b, n), shallow=False), n


def assert_stream_matches_bag(client, bag):
    """
    Every message the client received is the bag's message of the same tick.
    """
    from rosbags.typesys import get_typestore, Stores
    from rosmotor.wire.bag import read_raw
    ts = get_typestore(Stores.ROS2_JAZZY)
    raw = read_raw(bag)
    by_time = {t: dict(rows) for t, rows in raw.items()}
    seen = {}
    for topic, log_time, payload in client.messages:
        seen[topic] = seen.get(topic, 0) + 1
        if topic == '/controller/active_observer':
            assert payload in [d for _, d in raw[topic]]
            continue
        assert payload == by_time[topic][log_time], (topic, log_time)
        msgtype = 'rosgraph_msgs/msg/Clock' if topic == '/clock' else JOINT
        got, want = (ts.deserialize_cdr(d, msgtype) for d in (payload, by_time[topic][log_time]))
        if msgtype == JOINT:
            assert got.header.stamp.sec * 10**9 + got.header.stamp.nanosec == log_time
            assert list(got.position) == list(want.position)
            assert list(got.velocity) == list(want.velocity)
            assert list(got.effort) == list(want.effort)
            assert got.header.frame_id == want.header.frame_id
        else:
            assert got.clock.sec * 10**9 + got.clock.nanosec == log_time
    # The client subscribed before the first tick: it saw most of the run on every topic.
    n = len(raw['/clock'])
    for topic in raw:
        if topic != '/controller/active_observer':
            assert seen.get(topic, 0) > n // 2, (topic, seen.get(topic), n)
    return seen


def assert_advertised_like_bag(client, bag):
    """
    Each channel has the bag's topic, type and ros2msg schema, CDR encoded.
    """
    from mcap.reader import make_reader
    mcap = [f for f in os.listdir(bag) if f.endswith('.mcap')][0]
    with open(os.path.join(bag, mcap), 'rb') as f:
        summary = make_reader(f).get_summary()
    bag_channels = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    live = {c['topic']: c for c in client.channels.values()}
    assert sorted(live) == sorted(bag_channels)
    for topic, c in live.items():
        schema = bag_channels[topic]
        assert c['encoding'] == 'cdr'
        assert c['schemaEncoding'] == 'ros2msg' == schema.encoding
        assert c['schemaName'] == schema.name
        assert c['schema'] == schema.data.decode('utf-8')


@pytest.fixture(scope='module')
def plain_bags(tmp_path_factory):
    """
    The same short runs without the live view, composed and multi-process.
    """
    from rosmotor.graph.domains import child_env, lease
    out = {}
    held = lease()
    try:
        env = child_env(held.domain_id)
        for mode, flags in (('composed', ['--composed']), ('multi', [])):
            bag = str(tmp_path_factory.mktemp('plain-' + mode) / 'bag')
            rosmotor(['launch', '--bag', bag] + RUN + flags, env)
            out[mode] = bag
    finally:
        held.release()
    return out


@pytest.mark.graph
@pytest.mark.timeout(400)
@pytest.mark.parametrize('mode', ['composed', 'multi'])
def test_live_stream_is_the_bag(tmp_path, ros_env, plain_bags, mode):
    port = free_port()
    bag, run = launch_live(tmp_path, ros_env, port, ['--composed'] if mode == 'composed' else [])
    with run as p:
        client = Client(port, p)
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    assert client.closed.wait(30), 'the server did not close the connection at the end'
    # The SDK speaks the subprotocol it names, the successor of foxglove.websocket.v1.
    assert client.ws.subprotocol == 'foxglove.sdk.v1'
    assert 'time' in client.info['capabilities']
    assert_advertised_like_bag(client, bag)
    seen = assert_stream_matches_bag(client, bag)
    assert seen.get('/controller/active_observer') == 1
    # Server time follows the sim clock: never backwards, up to the last tick the view saw
    # (multi-process, the view may lag behind the run and be stopped before its end).
    clocks = [t for topic, t, _ in client.messages if topic == '/clock']
    assert client.times and client.times == sorted(client.times)
    assert client.times[-1] == max(clocks) <= 1999000000
    assert 'live view on ws://127.0.0.1:%d' % port in err
    assert re.search(r'live: client \d+: 10 topic\(s\), \d+ messages offered', err), err
    # The view never changes the run.
    assert_same_bag_files(bag, plain_bags[mode])


@pytest.mark.graph
@pytest.mark.timeout(400)
def test_stalled_and_vanishing_clients_hold_nothing_back(tmp_path, ros_env, plain_bags):
    port = free_port()
    (tmp_path / 'live').mkdir()
    (tmp_path / 'plain').mkdir()
    bag = str(tmp_path / 'live' / 'bag')
    # Unpaced and 5 s: far more than a stalled client's socket and queue hold.
    args = ['launch', '--composed', '--bag', bag, '--live', '127.0.0.1:%d' % port,
            '--duration', '5', '--quiet']
    with running(args, ros_env) as p:
        gone = Client(port, p)
        # Vanish without a close frame as soon as data flows.
        while not gone.messages and not gone.closed.is_set():
            time.sleep(0.01)
        gone.ws.socket.shutdown(socket.SHUT_RDWR)
        gone.ws.socket.close()
        # Then one that subscribes to everything and never reads again.
        stalled = Client(port, p, read=False, rcvbuf=4096)
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    plain = str(tmp_path / 'plain' / 'bag')
    rosmotor(['launch', '--composed', '--bag', plain, '--duration', '5', '--quiet'], ros_env)
    assert_same_bag_files(bag, plain)
    # The stalled client was offered every message and fell behind; the SDK said so.
    assert 'the client at %s fell behind' % stalled.addr in err
    offered = [line for line in err.splitlines() if line.startswith('live: client ')]
    assert len(offered) == 2, err
    # The stalled client was offered far more than the SDK's queue (1024) and a 4 kB socket
    # hold (the SDK may also disconnect it once its control queue is full).
    total = max(int(line.split(', ')[1].split()[0]) for line in offered)
    assert total > 10 * 1024, err
    stalled.ws.socket.close()


@pytest.mark.timeout(60)
@pytest.mark.parametrize('value, why', [
    ('nonsense', 'expected [HOST:]PORT'),
    ('127.0.0.1:70000', 'expected [HOST:]PORT'),
    ('no.such.host.invalid:8765', 'unknown host'),
])
def test_bad_live_address_is_one_line(tmp_path, ros_env, value, why):
    r = rosmotor(['launch', '--bag', str(tmp_path / 'bag'), '--duration', '0.1', '--live', value],
                 ros_env, check=False)
    assert r.returncode == 2
    assert why in r.stderr and 'Traceback' not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not os.path.exists(str(tmp_path / 'bag'))


@pytest.mark.timeout(60)
def test_busy_port_is_refused_before_anything_starts(tmp_path, ros_env):
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        s.listen()
        port = s.getsockname()[1]
        r = rosmotor(['launch', '--bag', str(tmp_path / 'bag'), '--duration', '0.1',
                      '--live', '127.0.0.1:%d' % port], ros_env, check=False)
    assert r.returncode == 2
    assert 'cannot listen there' in r.stderr and 'Traceback' not in r.stderr
    assert not os.path.exists(str(tmp_path / 'bag'))


def test_live_defaults_to_localhost_8765():
    from rosmotor.cli.main import build_parser
    from rosmotor.nodes.live import parse_address
    args = build_parser().parse_args(['launch', '--live'])
    assert parse_address(args.live) == ('127.0.0.1', 8765)
    assert parse_address('9000') == ('127.0.0.1', 9000)
    assert parse_address('0.0.0.0:9000') == ('0.0.0.0', 9000)
    assert build_parser().parse_args(['launch']).live is None


@pytest.mark.timeout(120)
def test_bag_schemas_are_what_foxglove_reads(tmp_path):
    """A rosmotor bag opened as a file: ros2msg schemas, CDR messages, ROS 2 profile."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosmotor.nodes.live import schema_text
    from rosmotor.wire import msgs
    bag = str(tmp_path / 'ref')
    rosmotor(['reference', '--duration', '0.05', '--bag', bag], dict(os.environ))
    mcap = [f for f in os.listdir(bag) if f.endswith('.mcap')][0]
    with open(os.path.join(bag, mcap), 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        summary = reader.get_summary()
        decoded = sum(1 for _ in reader.iter_decoded_messages())
    assert header.profile == 'ros2'
    want = {t.name: t.msgtype for t in msgs.topics(['ii_observer', 'sm_observer'])}
    assert {c.topic for c in summary.channels.values()} == set(want)
    for c in summary.channels.values():
        s = summary.schemas[c.schema_id]
        assert c.message_encoding == 'cdr'
        assert s.encoding == 'ros2msg'
        assert s.name == want[c.topic]
        assert s.data.decode('utf-8') == schema_text(s.name)
    assert decoded == summary.statistics.message_count > 0


def test_layout_plots_the_papers_figures():
    """config/foxglove-layout.json: F1-F4 as plots of what the run publishes."""
    from rosmotor import config as config_mod
    from rosmotor.nodes.live import layout
    from rosmotor.wire import msgs
    observers = list(config_mod.OBSERVERS)
    with open(os.path.join(ROOT, 'config', 'foxglove-layout.json')) as f:
        text = f.read()
    # The shipped file is the one the code makes from paper.yaml.
    assert text == layout(observers)
    doc = json.loads(text)
    panels = []

    def walk(c):
        if c['type'] == 'panel':
            panels.append(c)
        else:
            for item in c['items']:
                walk(item['content'])
    walk(doc['content'])
    assert all(p['panelType'] == 'Plot' for p in panels)
    paths = {p['title'][:2]: [s['value'] for s in p['config']['paths']] for p in panels}
    assert sorted(paths) == ['F1', 'F2', 'F3', 'F4']
    assert paths['F1'] == ['/controller/reference.position[0]', '/plant/state.position[0]']
    assert paths['F2'] == ['/plant/state.velocity[0]'] + [
        '/%s/estimate.velocity[0]' % o for o in observers]
    assert paths['F3'] == ['/controller/torque.effort[0]']
    topics = {t.name: t.msgtype for t in msgs.topics(observers)}
    for v in paths['F1'] + paths['F2'] + paths['F3']:
        assert topics[v.split('.')[0]] == JOINT
    # F4: a user script per observer turns its parameters into th - theta.
    outputs = {}
    theta = config_mod.load()['plant']
    for name, script in doc['userScripts'].items():
        src = script['sourceCode']
        inp = src.split('export const inputs = ["')[1].split('"')[0]
        out = src.split('export const output = "')[1].split('"')[0]
        assert topics[inp] == JOINT and inp.endswith('/parameters')
        assert 'const THETA = [%r, %r];' % (theta['theta1'], theta['theta2']) in src
        outputs[inp.split('/')[1]] = out
    assert sorted(outputs) == sorted(observers)
    assert paths['F4'] == ['%s.theta%d_error' % (outputs[o], i) for o in observers
                           for i in (1, 2)]


@pytest.mark.graph
@pytest.mark.timeout(300)
def test_replay_live_streams_the_bag(ros_env, plain_bags):
    port = free_port()
    bag = plain_bags['composed']
    args = ['replay', bag, '--rate', '1', '--wait', '0', '--live', '127.0.0.1:%d' % port]
    with running(args, ros_env) as p:
        client = Client(port, p)
        out, err = p.communicate(timeout=200)
        assert p.returncode == 0, err
    assert client.closed.wait(30)
    assert 'replay: live view on ws://127.0.0.1:%d' % port in out
    assert_advertised_like_bag(client, bag)
    assert_stream_matches_bag(client, bag)
    clocks = [t for topic, t, _ in client.messages if topic == '/clock']
    assert client.times[-1] == max(clocks) == 1999000000


@pytest.mark.graph
@pytest.mark.timeout(300)
def test_a_dead_view_does_not_end_the_run(tmp_path, ros_env, plain_bags):
    from graphutil import children, cmdline
    port = free_port()
    bag, run = launch_live(tmp_path, ros_env, port)
    with run as p:
        Client(port, p).ws.close()   # the view listens: its process is up
        view = [c for c in children(p.pid) if 'rosmotor.nodes.live' in cmdline(c)]
        assert len(view) == 1
        os.kill(view[0], signal.SIGKILL)
        out, err = p.communicate(timeout=200)
        assert p.returncode == 0, err
    assert 'live ended (exit code -9); the run goes on without it' in err
    assert_same_bag_files(bag, plain_bags['multi'])
