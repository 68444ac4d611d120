"""
Packed bag reading and vectorised JointState decoding against rosbags and the per-message decoder.

rosbags' reader (message by message) and :func:`rosmotor.wire.msgs.decode_joint_state`
are the oracles: the chunk-at-a-time reading must give their messages in their
order, the numpy decoding their numbers bit for bit, on the reference loop's
bags (an observer swap included) and on bags holding what does not fit.
"""
import glob
import os

import numpy as np
import pytest
from rosbags.rosbag2 import Reader

from rosmotor import config
from rosmotor.analysis import metrics
from rosmotor.sim.reference import run_to_bag
from rosmotor.wire import mcapfile, msgs
from rosmotor.wire.bag import BagError, BagWriter, Messages, read_messages, read_raw, Run
from rosmotor.wire.bag import packed as packed_mod, reader as reader_mod

OBSERVERS = ['ii_observer', 'sm_observer', 'ekf_observer']
# name: (duration, settings); 3 s is three 1 MiB chunks, so ticks straddle chunks.
RUNS = {
    'plain': (3.0, [('plant.noise', 3e-4)]),
    # I&I -> EKF lengthens the torque's frame_id, EKF -> SM shortens it.
    'swaps': (3.0, [('plant.noise', 3e-4), ('controller.observers', OBSERVERS),
                    ('controller.swap_schedule', '1.0:ekf_observer, 2.0:sm_observer')]),
}


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp('fastread')
    out = {}
    for name, (duration, extra) in RUNS.items():
        cfg = config.load(None, [('sim_clock.duration', duration)] + extra)
        out[name] = str(root / name)
        run_to_bag(cfg, out[name])
    return out


def _library(path):
    """``{topic: [(log_time_ns, bytes), ...]}`` as rosbags' reader yields the messages."""
    r = Reader(path)
    r.open()
    try:
        out = {c.topic: [] for c in r.connections}
        for conn, t, data in r.messages(connections=r.connections):
            out[conn.topic].append((t, bytes(data)))
    finally:
        r.close()
    return out


def _fast_path_taken(path):
    r = reader_mod._reader(path)
    try:
        topics = {c.topic for c in r.connections}
    finally:
        r.close()
    return packed_mod.read_indexed(path, topics) is not None


def _assert_same_series(fast, slow, topic):
    for key in ('t', 'stamp_ns', 'position', 'velocity', 'effort'):
        assert fast[key].dtype == slow[key].dtype, (topic, key)
        assert fast[key].shape == slow[key].shape, (topic, key)
        assert fast[key].tobytes() == slow[key].tobytes(), (topic, key)
    assert fast['frame_id'] == slow['frame_id'], topic


def _joint_topics(run):
    return [t for t in run.raw if t not in ('/clock', '/controller/active_observer')]


@pytest.mark.timeout(120)
@pytest.mark.parametrize('name', sorted(RUNS))
def test_packed_reading_equals_rosbags(bags, name):
    """read_messages and read_raw give rosbags' messages, in its order, by the fast path."""
    path = bags[name]
    assert _fast_path_taken(path)
    lib = _library(path)
    packed = read_messages(path)
    assert sorted(packed) == sorted(lib)
    for topic, items in lib.items():
        assert isinstance(packed[topic], Messages)
        assert len(packed[topic]) == len(items)
        assert list(packed[topic]) == items, topic
    assert read_raw(path) == lib
    some = sorted(lib)[:3]
    assert read_raw(path, some) == {t: lib[t] for t in some}


@pytest.mark.timeout(120)
@pytest.mark.parametrize('name', sorted(RUNS))
def test_vectorised_decoding_equals_the_per_message_decoder(bags, name):
    """Every JointState topic decodes at once to Run.series' numbers, bit for bit."""
    run = Run(bags[name])
    for topic in _joint_topics(run):
        m = run.raw[topic]
        fast = msgs.decode_joint_state_payloads(m.data, m.bounds)
        assert fast is not None, topic
        _assert_same_series(fast, run.series(topic), topic)
    frames = run.series('/controller/torque')['frame_id']
    if name == 'swaps':
        assert [f for i, f in enumerate(frames) if i == 0 or frames[i - 1] != f] == [
            'ii_observer', 'ekf_observer', 'sm_observer']


def _cfg():
    return config.load(None, [('sim_clock.duration', 1.0)])


def _odd_bag(path):
    """
    A bag of what the fast paths must hand on: misfit layouts, log times out of order.

    /plant/state: one message with another joint name (same size, another
    layout); /controller/torque: one message with two efforts (another size
    and width); /plant/measurement and /controller/reference: log times that
    go back and repeat across chunk boundaries; /ii_observer/estimate: empty.
    """
    cfg = _cfg()
    with BagWriter(path, ['ii_observer', 'sm_observer'], {'config': cfg}) as w:
        for i in range(30000):
            t = 10 ** 9 - (i // 7000) * 10 ** 6       # blocks of equal, falling log times
            w.write('/plant/measurement', t, msgs.measurement(i, 0.5 * i))
            w.write('/controller/reference', t, msgs.reference(i, 0.25 * i, -1.0))
            k = i * 10 ** 6
            if i == 200:
                w.write('/plant/state', k, msgs.encode_joint_state(
                    k, (1.0,), (2.0,), names=('Joint',)))
            else:
                w.write('/plant/state', k, msgs.state(k, 0.1 * i, 0.2 * i))
            if i == 300:
                w.write('/controller/torque', k, msgs.encode_joint_state(
                    k, effort=(1.0, 2.0), frame_id='ii_observer'))
            else:
                w.write('/controller/torque', k, msgs.torque(k, 0.01 * i, 'ii_observer'))
    return path


@pytest.mark.timeout(120)
def test_what_does_not_fit_is_left_to_the_general_paths(tmp_path):
    """Misfit messages and unordered log times give the library's and the decoder's answer."""
    path = _odd_bag(str(tmp_path / 'odd'))
    assert _fast_path_taken(path)
    lib = _library(path)
    assert read_raw(path) == lib
    times = [t for t, _ in lib['/plant/measurement']]
    assert times != sorted(times) or len(set(times)) < len(times)
    run = Run(path)
    for topic in ('/plant/state', '/controller/torque'):
        m = run.raw[topic]
        assert msgs.decode_joint_state_payloads(m.data, m.bounds) is None, topic
    for topic in ('/plant/state', '/controller/torque', '/plant/measurement',
                  '/controller/reference'):
        _assert_same_series(metrics._series(run, topic), run.series(topic), topic)
    assert len(run.raw['/ii_observer/estimate']) == 0
    assert msgs.decode_joint_state_payloads(run.raw['/ii_observer/estimate'].data,
                                            run.raw['/ii_observer/estimate'].bounds) is None


@pytest.mark.timeout(120)
def test_a_chunk_the_index_does_not_describe_is_read_by_the_library(bags, monkeypatch):
    """Without a usable message index the bag is read by rosbags, with the same result."""
    lib = _library(bags['swaps'])
    monkeypatch.setattr(mcapfile, 'message_index', lambda f, chunk: None)
    assert not _fast_path_taken(bags['swaps'])
    packed = read_messages(bags['swaps'])
    assert {t: list(m) for t, m in packed.items()} == lib


@pytest.mark.timeout(120)
@pytest.mark.parametrize('where', [0, 100])
def test_damaged_message_data_reads_as_the_library_reads_it(bags, tmp_path, where):
    """
    A damaged chunk (its zstd frame header, or its data) reads as rosbags reads it.

    Where rosbags fails, the error is one BagError line naming the bag, with
    rosbags' reason; where it reads the damage, the same messages.
    """
    import shutil
    path = str(tmp_path / 'damaged')
    shutil.copytree(bags['plain'], path)
    mcap = glob.glob(os.path.join(path, '*.mcap'))[0]
    with open(mcap, 'rb') as f:
        chunk = mcapfile.read_summary(f).chunks[1]
    with open(mcap, 'r+b') as f:
        f.seek(chunk.offset + 9 + 40 + len(chunk.compression) + where)
        f.write(b'\xff' * 64)
    try:
        lib = _library(path)
    except Exception as e:  # noqa: B902 - whatever rosbags raises is the expected reason
        with pytest.raises(BagError) as err:
            read_raw(path)
        assert str(err.value) == 'bag %s: unreadable message data (%s)' % (path, e)
        with pytest.raises(BagError, match='bag %s: ' % path):
            metrics.RunData(path)
    else:
        assert read_raw(path) == lib


@pytest.mark.timeout(30)
def test_messages_behave_as_the_list():
    """Messages is the list of (log_time_ns, bytes) it packs."""
    items = [(5, b'ab'), (3, b''), (7, b'cde'), (7, b'f')]
    m = Messages.of(items)
    assert len(m) == 4 and list(m) == items and m == items
    assert m[0] == (5, b'ab') and m[-1] == (7, b'f') and m[1:3] == items[1:3]
    assert m == Messages.of(list(items)) and m != Messages.of(items[:3])
    with pytest.raises(IndexError):
        m[4]
    empty = Messages.of([])
    assert len(empty) == 0 and list(empty) == [] and empty == []
    assert np.array_equal(m.bounds, [0, 2, 2, 5, 6])


@pytest.mark.timeout(120)
@pytest.mark.parametrize('name', sorted(RUNS))
def test_run_data_equals_the_one_of_the_general_paths(bags, name, monkeypatch):
    """RunData read by the fast paths holds the arrays the library and the decoder give."""
    fast = metrics.RunData(bags[name])
    monkeypatch.setattr(reader_mod, 'read_indexed', lambda path, topics: None)
    monkeypatch.setattr(msgs, 'decode_joint_state_payloads', lambda data, bounds: None)
    slow = metrics.RunData(bags[name])
    for key in ('t', 'y', 'x1', 'x2', 'r', 'dr', 'ddr', 'u', 'u_star'):
        assert getattr(fast, key).tobytes() == getattr(slow, key).tobytes(), key
    assert fast.observers == slow.observers
    for o in fast.observers:
        for key in ('xh1', 'xh2', 'th1', 'th2'):
            assert fast.est[o][key].tobytes() == slow.est[o][key].tobytes(), (o, key)
    assert list(fast.active) == list(slow.active)
    assert metrics.run_metrics(fast) == metrics.run_metrics(slow)
