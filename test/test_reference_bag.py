"""
The bag of ``rosmotor reference`` against the contract and an independent implementation.

The bags are written by the installed ``rosmotor`` executable and read back
with rosbags (and the mcap library). The trajectories are recomputed here by a
straightforward implementation of SPEC sections 1-3 that shares no code with
rosmotor.core: same inputs, same numbers.
"""
import io
import math
import os
import shutil
import struct
import subprocess
import sys

import numpy as np
import pytest
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores
import yaml

import rosmotor
from rosmotor import config
from rosmotor.wire import msgs
from rosmotor.wire.bag import BagError, BagWriter, read_raw, Run, RUN_FILE, run_info

TS = get_typestore(Stores.ROS2_JAZZY)
ROSMOTOR = os.path.join(os.path.dirname(sys.executable), 'rosmotor')
OBSERVERS = ('ii_observer', 'sm_observer')
DT_NS = 1000000
DURATION = 1.0
N = 1000

# SPEC section 2, written out again here on purpose.
PAPER = dict(theta1=0.4, theta2=1.0, vartheta=100.0, x1_0=0.1, x2_0=0.5, alpha1=0.49,
             alpha2=1.4, k1=1.0, c1=0.5, c2=25.0, theta_bar=(0.2, 0.5), xh1_0=0.0, xh2_0=0.1,
             theta_hat_0=(-0.5, -9.306852821501208), gamma_0=(500.0, 500.0), dt=1e-3,
             substeps=10, seed=0)

# name -> (rosmotor reference flags, what the independent implementation needs)
RUNS = {
    'ii': (['--observer', 'ii_observer', '--noise', '3e-4'],
           dict(active='ii_observer', noise=3e-4)),
    'sm': (['--observer', 'sm_observer', '--noise', '3e-4'],
           dict(active='sm_observer', noise=3e-4)),
    'sm_estimate_sign': (['--observer', 'sm_observer', '--noise', '3e-4', '--param',
                          'sm_observer.velocity_sign_source=estimate'],
                         dict(active='sm_observer', noise=3e-4, true_sign=False)),
    'swap': (['--noise', '3e-4', '--param', 'controller.swap_schedule=0.5:sm_observer'],
             dict(active='ii_observer', noise=3e-4, swaps=((0.5, 'sm_observer'),))),
    'noise_free_seed': (['--observer', 'ii_observer', '--noise', '0', '--seed', '5'],
                        dict(active='ii_observer', noise=0.0, seed=5)),
}


# --- An independent implementation of SPEC sections 1-3 ------------------------------------

def _logcosh(z):
    a = abs(z)
    return a + math.log1p(math.exp(-2.0 * a)) - math.log(2.0)


def _sign(z):
    return 1.0 if z > 0.0 else (-1.0 if z < 0.0 else 0.0)


def _rk4(f, x, dt, substeps):
    """
    ``substeps`` classic RK4 steps over dt of the autonomous f (inputs are held).
    """
    h = dt / substeps
    for _ in range(substeps):
        k1 = f(x)
        k2 = f([a + 0.5 * h * b for a, b in zip(x, k1)])
        k3 = f([a + 0.5 * h * b for a, b in zip(x, k2)])
        k4 = f([a + h * b for a, b in zip(x, k3)])
        x = [a + h / 6.0 * (b + 2.0 * c + 2.0 * d + e) for a, b, c, d, e in zip(x, k1, k2, k3, k4)]
    return x


def _paper_reference(t):
    if t < 50.0:
        return 1.0, 0.0, 0.0
    if t < 90.0:
        return 1.5, 0.0, 0.0
    if t < 110.0:
        return 1.5 - (t - 90.0) / 20.0, -0.05, 0.0
    return 0.5, 0.0, 0.0


def independent_run(n, active, noise, seed=PAPER['seed'], true_sign=True, swaps=()):
    """
    The closed loop of SPEC section 3, ticks 0..n-1, both observers running.

    Returns
    -------
    dict of numpy.ndarray
        ``y, x1, x2, u, r, dr`` and per observer ``<obs>.xh1``, ``.xh2``, ``.th1``,
        ``.th2``; ``active`` is the list of observer names used per tick.
    """
    P = PAPER
    th1p, th2p, v, k1 = P['theta1'], P['theta2'], P['vartheta'], P['k1']
    c1, c2, (tb1, tb2) = P['c1'], P['c2'], P['theta_bar']
    dt, sub = P['dt'], P['substeps']
    rng = np.random.default_rng(seed)
    x = [P['x1_0'], P['x2_0']]
    ii = [0.0, 0.0, 0.0]                                       # x2I, theta1I, theta2I
    sm = [P['xh1_0'], P['xh2_0'], P['theta_hat_0'][0] - tb1, P['theta_hat_0'][1] - tb2,
          P['gamma_0'][0], 0.0, P['gamma_0'][1]]              # xh1, xh2, d1, d2, G11, G12, G22

    def ii_map(s, y):
        xh2 = s[0] + k1 * y
        return xh2, s[1] - v / (2.0 * k1) * xh2 * xh2, s[2] - _logcosh(v * xh2) / k1

    out = {k: [] for k in ('y', 'x1', 'x2', 'u', 'r', 'dr', 'active')}
    for name in OBSERVERS:
        for q in ('xh1', 'xh2', 'th1', 'th2'):
            out['%s.%s' % (name, q)] = []
    u = y_held = x2_held = None
    for k in range(n):
        t = k * dt
        if k > 0:
            uh, yh, x2h = u, y_held, x2_held

            def plant(s):
                return [s[1], -th1p * s[1] - th2p * math.tanh(v * s[1]) + uh]

            def ii_rhs(s):
                xh2, th1, th2 = ii_map(s, yh)
                dx2i = -(th1 + k1) * xh2 - th2 * math.tanh(v * xh2) + uh
                return [dx2i, v / k1 * xh2 * (dx2i + k1 * xh2),
                        v / k1 * math.tanh(v * xh2) * (dx2i + k1 * xh2)]

            def sm_rhs(s):
                xh1, xh2, d1, d2, g11, g12, g22 = s
                e = yh - xh1
                phi1 = -xh2
                phi2 = -math.tanh(v * (x2h if true_sign else xh2))
                gp1 = g11 * phi1 + g12 * phi2
                gp2 = g12 * phi1 + g22 * phi2
                w = -(phi1 * d1 + phi2 * d2) + c1 * _sign(e)
                return [xh2 + c2 * math.sqrt(abs(e)) * _sign(e),
                        uh + phi1 * tb1 + phi2 * tb2 + c1 * _sign(e),
                        gp1 * w, gp2 * w, -gp1 * gp1, -gp1 * gp2, -gp2 * gp2]

            x = _rk4(plant, x, dt, sub)
            ii = _rk4(ii_rhs, ii, dt, sub)
            sm = _rk4(sm_rhs, sm, dt, sub)
        y = x[0] + noise * x[0] * rng.uniform(-1.0, 1.0)
        est = {'ii_observer': (y,) + ii_map(ii, y),
               'sm_observer': (sm[0], sm[1], sm[2] + tb1, sm[3] + tb2)}
        for ts, name in swaps:
            if t >= ts - 1e-12:
                active = name
        _, xh2, th1, th2 = est[active]
        r, dr, ddr = _paper_reference(t)
        u = (th1 * xh2 + th2 * math.tanh(v * xh2) + ddr - P['alpha1'] * (y - r)
             - P['alpha2'] * (xh2 - dr))
        for key, val in (('y', y), ('x1', x[0]), ('x2', x[1]), ('u', u), ('r', r), ('dr', dr),
                         ('active', active)):
            out[key].append(val)
        for name in OBSERVERS:
            for q, val in zip(('xh1', 'xh2', 'th1', 'th2'), est[name]):
                out['%s.%s' % (name, q)].append(val)
        y_held, x2_held = y, x[1]
    return {k: (v if k == 'active' else np.array(v)) for k, v in out.items()}


# --- Bags ------------------------------------------------------------------------------------

def read_bag(path):
    """
    Every message of a bag with rosbags: ``{topic: [(log_time_ns, msgtype, msg), ...]}``.
    """
    out = {}
    with Reader(path) as r:
        for conn in r.connections:
            out.setdefault(conn.topic, [])
        for conn, t, raw in r.messages():
            out[conn.topic].append((t, conn.msgtype, TS.deserialize_cdr(raw, conn.msgtype)))
        out['__types__'] = {c.topic: c.msgtype for c in r.connections}
        out['__count__'] = r.message_count
    with open(os.path.join(path, 'metadata.yaml'), encoding='utf-8') as f:
        out['__storage__'] = yaml.safe_load(f)['rosbag2_bagfile_information'][
            'storage_identifier']
    return out


@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    """
    ``bag(name)``: the bag of run ``name`` of RUNS (written once per module) as read_bag gives.
    """
    assert os.path.exists(ROSMOTOR), 'rosmotor is not installed in %s' % sys.prefix
    root = tmp_path_factory.mktemp('bags')
    cache = {}

    def get(name):
        if name not in cache:
            path = str(root / name)
            proc = subprocess.run(
                [ROSMOTOR, 'reference', '--quiet', '--duration', str(DURATION), '--bag', path]
                + RUNS[name][0], capture_output=True, text=True, timeout=120, cwd=str(root))
            assert proc.returncode == 0, proc.stderr
            cache[name] = dict(read_bag(path), __path__=path)
        return cache[name]
    return get


def _stamp(msg):
    s = msg.clock if hasattr(msg, 'clock') else msg.header.stamp
    return s.sec * 1000000000 + s.nanosec


def _series(b, topic, field, i=0):
    return np.array([getattr(m, field)[i] for _, _, m in b[topic]])


@pytest.mark.timeout(120)
@pytest.mark.parametrize('name', ['ii', 'sm'])
def test_bag_topics_counts_and_stamps(bag, name):
    """
    N messages per lockstep topic, log time == header stamp == k*dt_ns; one active_observer.
    """
    b = bag(name)
    table = msgs.topics(OBSERVERS)
    assert b['__storage__'] == 'mcap'
    assert b['__types__'] == {t.name: t.msgtype for t in table}
    want = [k * DT_NS for k in range(N)]
    for t in table:
        if not t.lockstep:
            continue
        rows = b[t.name]
        assert len(rows) == N, t.name
        assert [lt for lt, _, _ in rows] == want, t.name
        assert [_stamp(m) for _, _, m in rows] == want, t.name
    active = b['/controller/active_observer']
    assert [(lt, m.data) for lt, _, m in active] == [(0, RUNS[name][1]['active'])]
    assert b['__count__'] == N * (len(table) - 1) + 1
    # the joint names and frame ids of SPEC section 4
    assert {tuple(m.name) for _, _, m in b['/plant/measurement']} == {('joint',)}
    assert {tuple(m.name) for _, _, m in b['/sm_observer/parameters']} == {('theta1', 'theta2')}
    assert {m.header.frame_id for _, _, m in b['/controller/torque']} == {RUNS[name][1]['active']}


@pytest.mark.timeout(120)
@pytest.mark.parametrize('name', list(RUNS))
def test_bag_matches_independent_implementation(bag, name):
    """
    Every recorded trajectory equals the independent implementation's to 1e-9.
    """
    b = bag(name)
    want = independent_run(N, **RUNS[name][1])
    got = {'y': _series(b, '/plant/measurement', 'position'),
           'x1': _series(b, '/plant/state', 'position'),
           'x2': _series(b, '/plant/state', 'velocity'),
           'u': _series(b, '/controller/torque', 'effort'),
           'r': _series(b, '/controller/reference', 'position'),
           'dr': _series(b, '/controller/reference', 'velocity')}
    for obs in OBSERVERS:
        got[obs + '.xh1'] = _series(b, '/%s/estimate' % obs, 'position')
        got[obs + '.xh2'] = _series(b, '/%s/estimate' % obs, 'velocity')
        got[obs + '.th1'] = _series(b, '/%s/parameters' % obs, 'position', 0)
        got[obs + '.th2'] = _series(b, '/%s/parameters' % obs, 'position', 1)
    for key, series in got.items():
        np.testing.assert_allclose(series, want[key], rtol=1e-9, atol=1e-9, err_msg=key)
    assert [m.header.frame_id for _, _, m in b['/controller/torque']] == want['active']
    # the runs are not trivial: the loop moves and the observers estimate
    assert np.ptp(want['x1']) > 0.1 and np.ptp(want['sm_observer.th2']) > 1.0
    if RUNS[name][1]['noise'] == 0.0:
        np.testing.assert_array_equal(got['y'], got['x1'])
    else:
        assert np.any(got['y'] != got['x1'])


@pytest.mark.timeout(120)
def test_scheduled_swap_is_recorded(bag):
    """
    A swap scheduled at 0.5 s is on /controller/active_observer at 0.5 s; frame_id follows.
    """
    b = bag('swap')
    active = [(lt, m.data) for lt, _, m in b['/controller/active_observer']]
    assert active == [(0, 'ii_observer'), (500 * DT_NS, 'sm_observer')]
    frames = [m.header.frame_id for _, _, m in b['/controller/torque']]
    assert frames == ['ii_observer'] * 500 + ['sm_observer'] * 500
    assert b['__count__'] == N * (len(msgs.topics(OBSERVERS)) - 1) + 2


@pytest.mark.timeout(120)
def test_bag_readable_with_mcap_ros2(bag):
    """
    The mcap library with its ROS 2 decoder reads the same messages, log time = stamp.
    """
    from mcap_ros2.reader import read_ros2_messages
    b = bag('ii')
    path = b['__path__']
    mcap = [f for f in os.listdir(path) if f.endswith('.mcap')]
    assert len(mcap) == 1
    counts = {}
    for m in read_ros2_messages(os.path.join(path, mcap[0])):
        counts[m.channel.topic] = counts.get(m.channel.topic, 0) + 1
        if m.channel.topic != '/controller/active_observer':
            assert _stamp(m.ros_msg) == m.log_time_ns
    assert counts == {t: len(b[t]) for t in b['__types__']}
    with open(os.path.join(path, 'metadata.yaml'), encoding='utf-8') as f:
        meta = yaml.safe_load(f)['rosbag2_bagfile_information']
    assert meta['storage_identifier'] == 'mcap'
    assert meta['message_count'] == sum(counts.values())


@pytest.mark.timeout(120)
def test_divergence_stops_run_naming_node_and_tick(tmp_path, rosmotor_bin):
    """
    A diverging observer stops the run: non-zero exit, node and tick named, a readable bag.
    """
    path = str(tmp_path / 'bag')
    proc = subprocess.run([rosmotor_bin, 'reference', '--quiet', '--duration', '1', '--bag',
                           path, '--param', 'ii_observer.k1=1e5'], capture_output=True,
                          text=True, timeout=60, cwd=str(tmp_path))
    assert proc.returncode != 0
    assert 'ii_observer' in proc.stderr and 'tick 1' in proc.stderr, proc.stderr
    assert 'Traceback' not in proc.stderr
    b = read_bag(path)
    assert [lt for lt, _, _ in b['/clock']] == [0]


@pytest.mark.timeout(120)
def test_bag_module_reads_what_rosbags_reads(bag):
    """
    rosmotor.wire.bag.Run gives the series rosbags decodes, the swaps and the run's configuration.
    """
    b = bag('swap')
    run = Run(b['__path__'])
    for topic, field in (('/plant/state', 'position'), ('/plant/state', 'velocity'),
                         ('/sm_observer/parameters', 'position'),
                         ('/controller/torque', 'effort')):
        s = run.series(topic)
        want = np.array([list(getattr(m, field)) for _, _, m in b[topic]])
        np.testing.assert_array_equal(s[field], want)
        assert list(s['stamp_ns']) == [lt for lt, _, _ in b[topic]]
        np.testing.assert_allclose(s['t'], np.arange(N) * 1e-3, rtol=0, atol=1e-12)
    assert run.series('/controller/torque')['frame_id'] == [
        m.header.frame_id for _, _, m in b['/controller/torque']]
    assert run.strings('/controller/active_observer') == [
        (0, 'ii_observer'), (500 * DT_NS, 'sm_observer')]
    want_cfg = config.load(overrides=[('plant.noise', 3e-4), ('sim_clock.duration', DURATION),
                                      ('controller.swap_schedule', '0.5:sm_observer')])
    assert run.config == want_cfg
    assert run.info['source'] == 'reference' and run.info['ticks'] == N


@pytest.mark.timeout(120)
def test_run_description_survives_in_metadata(bag, tmp_path):
    """
    Without the side file, the run description comes from metadata.yaml's custom_data.
    """
    copy = str(tmp_path / 'copy')
    shutil.copytree(bag('ii')['__path__'], copy)
    with_file = run_info(copy)
    os.remove(os.path.join(copy, RUN_FILE))
    assert run_info(copy) == with_file
    assert with_file['config']['controller']['active_observer'] == 'ii_observer'


@pytest.mark.timeout(30)
def test_bag_errors_name_the_problem(tmp_path):
    """
    Missing, non-directory and unclosed bags, and an existing output path, raise BagError.
    """
    with pytest.raises(BagError, match='no such file'):
        read_raw(str(tmp_path / 'nothing'))
    plain = tmp_path / 'plain.txt'
    plain.write_text('x')
    with pytest.raises(BagError, match='not a rosbag2 directory'):
        read_raw(str(plain))
    (tmp_path / 'empty').mkdir()
    with pytest.raises(BagError, match='no metadata.yaml'):
        read_raw(str(tmp_path / 'empty'))
    with pytest.raises(BagError, match='no metadata.yaml'):
        Run(str(tmp_path / 'empty'))
    foreign = str(tmp_path / 'foreign')
    with Writer(foreign, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection('/clock', msgs.CLOCK, typestore=TS)
        w.write(conn, 0, msgs.encode_clock(0))
    assert read_raw(foreign) == {'/clock': [(0, msgs.encode_clock(0))]}
    with pytest.raises(BagError, match='not a rosmotor bag'):
        Run(foreign)
    with pytest.raises(BagError, match='already exists'):
        BagWriter(str(tmp_path / 'empty'), OBSERVERS, {'config': {}})
    with pytest.raises(BagError, match='parent directory'):
        BagWriter(str(tmp_path / 'no' / 'such' / 'bag'), OBSERVERS, {'config': {}})


def _rosbags_copy(src, dst):
    """
    The bag ``src`` written again by rosbags' own Writer: every message in file order.

    The MCAP stream's record order is the order rosmotor's writer was given the
    messages, so rosbags' writer gets the same calls; the topics, QoS, custom
    data and compression are those rosmotor declares.
    """
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader
    from rosbags.interfaces import (
        Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime)
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
    inf = QosTime(9223372036, 854775807)
    run = run_info(src)
    w = Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP)
    w.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    w.set_custom_data('rosmotor', open(os.path.join(src, RUN_FILE), encoding='utf-8').read())
    w.open()
    conns = {}
    for t in msgs.topics(run['config']['controller']['observers']):
        qos = Qos(QosHistory.KEEP_LAST, 1 if t.latched else 1000, QosReliability.RELIABLE,
                  QosDurability.TRANSIENT_LOCAL, inf, inf, QosLiveliness.AUTOMATIC, inf, False)
        conns[t.name] = w.add_connection(t.name, t.msgtype, typestore=TS,
                                         offered_qos_profiles=[qos])
    topic = {}
    name = os.path.basename(src)
    with open(os.path.join(src, name + '.mcap'), 'rb') as f:
        for rec in StreamReader(f).records:
            if isinstance(rec, Channel):
                topic[rec.id] = rec.topic
            elif isinstance(rec, Message):
                w.write(conns[topic[rec.channel_id]], rec.log_time, rec.data)
    w.close()


def _signed_with_crcs(data, library):
    """
    The MCAP file ``data`` that rosbags wrote, signed ``library`` and with every CRC filled in.

    rosbags writes every CRC field 0 ("not computed"); rosmotor writes them.
    Written here on the specification (https://mcap.dev/spec), apart from
    rosmotor's writer: the header's library replaced (the offsets after it
    moved by the change of its length), each chunk's CRC-32 of its
    decompressed records, the data end's of every byte before it, the
    footer's of the summary through the footer's offsets.
    """
    import zlib

    from backports import zstd
    u32, u64 = struct.Struct('<I'), struct.Struct('<Q')
    out, at, delta = bytearray(data[:8]), 8, 0
    summary_start = None

    def shift(body, where):
        (v,) = u64.unpack_from(body, where)
        if v:
            u64.pack_into(body, where, v + delta)

    while at < len(data) - 8:
        op, n = struct.unpack_from('<BQ', data, at)
        body = bytearray(data[at + 9:at + 9 + n])
        at += 9 + n
        if op == 0x01:      # header: profile, library
            k = u32.unpack_from(body, 0)[0]
            lib = library.encode()
            delta = len(lib) - u32.unpack_from(body, 4 + k)[0]
            body = body[:4 + k] + u32.pack(len(lib)) + lib
        elif op == 0x06:    # chunk: times, size, CRC, compression, records
            assert u32.unpack_from(body, 24)[0] == 0
            k = u32.unpack_from(body, 28)[0]
            assert bytes(body[32:32 + k]) == b'zstd'
            records = zstd.decompress(bytes(body[32 + k + 8:]))
            u32.pack_into(body, 24, zlib.crc32(records))
        elif op == 0x08:    # chunk index: its chunk's offset, the message indexes' offsets
            shift(body, 16)
            for e in range(36, 36 + u32.unpack_from(body, 32)[0], 10):
                shift(body, e + 2)
        elif op == 0x0D:    # metadata index: the metadata record's offset
            shift(body, 0)
        elif op == 0x0E:    # summary offset: the group's offset
            shift(body, 1)
        elif op == 0x0F:    # data end
            assert u32.unpack_from(body, 0)[0] == 0
            u32.pack_into(body, 0, zlib.crc32(bytes(out)))
            summary_start = len(out) + 9 + n
        elif op == 0x02:    # footer: the summary's and the summary offsets' offsets, CRC
            assert u32.unpack_from(body, 16)[0] == 0
            shift(body, 0)
            shift(body, 8)
            assert u64.unpack_from(body, 0)[0] == summary_start
            head = struct.pack('<BQ', op, n) + bytes(body[:16])
            u32.pack_into(body, 16, zlib.crc32(head, zlib.crc32(bytes(out[summary_start:]))))
        out += struct.pack('<BQ', op, len(body)) + body
    assert data[at:] == data[:8]
    return bytes(out + data[at:])


@pytest.mark.timeout(120)
@pytest.mark.parametrize('path', ['block', 'tick', 'message'])
def test_bag_writer_writes_the_bytes_rosbags_writes(path, tmp_path, monkeypatch):
    """
    BagWriter's own MCAP writer gives the bag rosbags' Writer.write gives, byte for byte.

    Byte for byte but for what rosmotor writes and rosbags does not: the
    header's library (rosmotor's, not rosbags') and the CRC fields, which
    rosbags leaves 0; :func:`_signed_with_crcs` fills them into rosbags'
    file on the specification, so that every other byte is compared as it is.

    ``block``: the reference loop's blocks of packed ticks (a swap changes the
    torque's layout); ``tick``: the same ticks packed one at a time;
    ``message``: one record per write, as the recorder node writes.
    Long enough for several 1 MiB chunks, so chunks close within packed ticks;
    the two bags have one name, in two folders, so that every byte can be
    compared, the CRCs over the file names inside metadata records included.
    rosbags' writer gets the same messages in the same
    order (:func:`_rosbags_copy`).
    """
    from rosmotor.sim.reference import run_to_bag
    cfg = config.load(None, [('sim_clock.duration', 4.0), ('plant.noise', 3e-4),
                             ('controller.swap_schedule', '1.5:sm_observer')])
    (tmp_path / 'fast').mkdir()
    (tmp_path / 'libr').mkdir()
    fast, lib = str(tmp_path / 'fast' / 'bag'), str(tmp_path / 'libr' / 'bag')
    if path == 'message':
        from rosmotor.wire.bag import writer as writer_mod

        def by_message(self, layout):
            # Each message of the packed ticks given to write() on its own.
            packer = writer_mod._TickPacker([(0, shape) for _, shape in layout])

            def write(stamps, doubles):
                for k, s in enumerate(stamps.tolist()):
                    view, at = memoryview(packer.pack(stamps[k:k + 1], doubles[k:k + 1])), 0
                    for (topic, _), size in zip(layout, packer.sizes):
                        self.write(topic, s, view[at + 31:at + size])
                        at += size
            return write
        monkeypatch.setattr(BagWriter, 'ticks_writer', by_message)
    if path == 'tick':
        def ticks_writer(self, layout):
            one = self.tick_writer(layout)

            def write(stamps, doubles):
                for s, d in zip(stamps.tolist(), doubles.tolist()):
                    one(s, d)
            return write
        monkeypatch.setattr(BagWriter, 'ticks_writer', ticks_writer)
    run_to_bag(cfg, fast)
    _rosbags_copy(fast, lib)
    with open(os.path.join(lib, 'bag.mcap'), 'rb') as f:
        raw = f.read()
    with open(os.path.join(lib, 'bag.mcap'), 'wb') as f:
        f.write(_signed_with_crcs(raw, 'rosmotor-' + rosmotor.__version__))

    def files(d):
        name = os.path.basename(d)
        return {f.replace(name + '.mcap', '*.mcap'): open(os.path.join(d, f), 'rb').read()
                .replace(name.encode() + b'.mcap', b'*.mcap') for f in os.listdir(d)}
    a, b = files(fast), files(lib)
    # The helper's offsets after a header of another length: mcap's readers, through the
    # summary and front to back, read every message with its CRCs checked.
    from mcap.reader import NonSeekingReader, SeekingReader
    longer = _signed_with_crcs(raw, 'a library of another length')
    with open(os.path.join(fast, 'bag.mcap'), 'rb') as f:
        ours = f.read()
    counts = [sum(1 for _ in kind(io.BytesIO(data), validate_crcs=True).iter_messages())
              for kind in (NonSeekingReader, SeekingReader) for data in (longer, ours)]
    assert counts == [counts[0]] * 4 and counts[0] > 4000 * 9
    assert sorted(a) == ['*.mcap', 'metadata.yaml', RUN_FILE]
    assert len(a['*.mcap']) > 3 * 2 ** 20 / 4   # several chunks (zstd takes about 4x)
    del a[RUN_FILE]
    assert a == b


def test_tick_messages_are_the_nodes_messages():
    """The reference's tick, from the layout, is what each node's own encoder publishes."""
    from rosmotor.core.loop import Clock
    from rosmotor.sim.reference import tick_messages
    clock = Clock(1e-3, 1.0)
    est = {'ii_observer': (0.1, 0.2, 0.3, 0.4), 'sm_observer': (0.5, 0.6, 0.7, 0.8)}
    v = {'y': 1.5, 'x1': 1.25, 'x2': -0.5, 'u': 2.0, 'r': 1.0, 'dr': 0.25, 'ddr': 0.0,
         'active': 'sm_observer', 'changed': True, 'estimates': est}
    s = clock.stamp(7)
    want = [('/clock', msgs.encode_clock(s)), ('/plant/measurement', msgs.measurement(s, 1.5)),
            ('/plant/state', msgs.state(s, 1.25, -0.5))]
    for name in OBSERVERS:
        xh1, xh2, th1, th2 = est[name]
        want += [('/%s/estimate' % name, msgs.estimate(s, xh1, xh2)),
                 ('/%s/parameters' % name, msgs.parameters(s, th1, th2))]
    want += [('/controller/torque', msgs.torque(s, 2.0, 'sm_observer')),
             ('/controller/reference', msgs.reference(s, 1.0, 0.25)),
             ('/controller/active_observer', msgs.encode_string('sm_observer'))]
    assert tick_messages(clock, 7, v, OBSERVERS) == want


def test_rosmotor_uses_no_private_part_of_rosbags():
    """The bags go through rosbags' public interfaces only (typestore, Reader, Writer)."""
    import ast
    root = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                        'rosmotor')
    found = []
    for folder, _, names in os.walk(root):
        for name in names:
            if not name.endswith('.py'):
                continue
            path = os.path.join(folder, name)
            tree = ast.parse(open(path, encoding='utf-8').read())
            for node in ast.walk(tree):
                if isinstance(node, ast.ImportFrom) and (node.module or '').startswith(
                        'rosbags'):
                    mods = [node.module] + ['%s.%s' % (node.module, a.name) for a in node.names]
                    if any('storage_' in m or '._' in m or m.endswith('Writer') and
                           'storage' in m for m in mods):
                        found.append('%s: from %s import ...' % (path, node.module))
                # The state of rosbags' reader and writer that the bags once went through.
                if isinstance(node, ast.Attribute) and node.attr in (
                        'storage', 'storages', 'bio', 'channel_stats', 'compressor',
                        'min_timestamp', 'max_timestamp'):
                    found.append('%s:%d: .%s' % (path, node.lineno, node.attr))
    assert found == []
