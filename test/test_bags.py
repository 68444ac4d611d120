"""Bags you can trust: complete after Ctrl-C/SIGTERM, readable after SIGKILL, replayable."""
import os
import random
import signal
import time

import pytest

from graphutil import (
    alive, assert_same_bag, children, cmdline, rosmotor, running, start, wait_for_ticks)
from rosmotor.wire import msgs
from rosmotor.wire.bag import read_raw, Run
from rosmotor.wire.baginfo import integrity

pytestmark = pytest.mark.graph
RUN = ['--observer', 'ii_observer', '--noise', '3e-4', '--quiet']
LOCKSTEP = [t.name for t in msgs.topics(['ii_observer', 'sm_observer']) if t.lockstep]


@pytest.fixture(scope='module')
def ref_bag(tmp_path_factory):
    bag = str(tmp_path_factory.mktemp('ref') / 'bag')
    rosmotor(['reference', '--bag', bag, '--duration', '2'] + RUN, dict(os.environ))
    return bag


@pytest.mark.timeout(240)
@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_stop_signal_leaves_complete_bag(sig, tmp_path, ros_env):
    bag = str(tmp_path / 'stopped')
    p = start(['launch', '--bag', bag, '--duration', '60'] + RUN, ros_env)
    target = random.randint(200, 1500)
    try:
        reached = wait_for_ticks(p, target)
        kids = children(p.pid)
        assert len(kids) == 6
        p.send_signal(sig)
        out, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 128 + sig, err
    assert not [k for k in kids if alive(k)], 'orphan node processes'
    info = rosmotor(['bag', 'info', bag], ros_env)
    assert 'complete' in info.stdout
    raw = read_raw(bag)
    n, problems, ended = integrity(raw, 1000000, LOCKSTEP)
    assert problems == [] and ended == {}
    assert reached <= n < 60000
    # The last line says what the bag holds, as read from it.
    assert 'holds %d complete ticks' % n in err.strip().splitlines()[-1], err


@pytest.mark.timeout(240)
def test_killed_recorder_loses_at_most_its_last_chunk(tmp_path, ros_env):
    bag = str(tmp_path / 'killed')
    with running(['launch', '--bag', bag, '--duration', '60'] + RUN, ros_env) as p:
        reached = wait_for_ticks(p, 3000)
        recorder = [k for k in children(p.pid) if 'recorder' in cmdline(k)]
        assert len(recorder) == 1
        os.kill(recorder[0], signal.SIGKILL)
        out, err = p.communicate(timeout=120)
    assert p.returncode != 0
    assert 'recorder' in err and 'Traceback' not in err
    info = rosmotor(['bag', 'info', bag], ros_env, check=False)
    assert info.returncode == 1
    assert 'NOT CLOSED' in info.stdout
    readable = int(info.stdout.split('readable: ')[1].split()[0])
    # The launcher claims no more than bag info finds.
    assert 'was not closed; %d complete ticks are readable' % readable in err, err
    # A chunk holds about 1 MiB of messages (~900 ticks); at most the open one is lost.
    assert reached - 1500 <= readable
    assert readable > 0


@pytest.mark.timeout(240)
@pytest.mark.parametrize('observer', ['ii_observer', 'sm_observer'])
def test_reestimation_with_recorded_parameters_is_exact(observer, ref_bag, tmp_path, ros_env):
    out = str(tmp_path / 're')
    rosmotor(['replay', ref_bag, '--observer', observer, '--bag', out, '--quiet'], ros_env)
    topics = list(msgs.observer_topics(observer)) + ['/plant/measurement', '/controller/torque']
    assert_same_bag(ref_bag, out, topics)
    assert Run(out).info['replay_of'] == os.path.abspath(ref_bag)


@pytest.mark.timeout(240)
def test_reestimation_with_other_gain_differs(ref_bag, tmp_path, ros_env):
    out = str(tmp_path / 're')
    rosmotor(['replay', ref_bag, '--observer', 'ii_observer', '--param', 'ii_observer.k1=5.0',
              '--bag', out, '--quiet'], ros_env)
    a, b = Run(ref_bag), Run(out)
    va = a.series('/ii_observer/estimate')['velocity'][:, 0]
    vb = b.series('/ii_observer/estimate')['velocity'][:, 0]
    assert len(va) == len(vb) == 2000
    assert (va != vb).sum() > 1000
    assert b.config['ii_observer']['k1'] == 5.0


@pytest.mark.timeout(240)
def test_from_bag_reproduces_the_bag(ref_bag, tmp_path, ros_env):
    bag = str(tmp_path / 'again')
    rosmotor(['launch', '--from-bag', ref_bag, '--bag', bag, '--quiet'], ros_env)
    assert_same_bag(ref_bag, bag)


@pytest.mark.timeout(120)
def test_replay_publishes_every_recorded_message(ref_bag, ros_env, domain):
    """`rosmotor replay BAG --topic T` delivers every message of T to a subscriber."""
    import rclpy
    from rclpy.context import Context
    from rclpy.experimental import EventsExecutor
    from sensor_msgs.msg import JointState
    from rosmotor.nodes.base import LOCKSTEP_QOS
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    ctx = Context()
    rclpy.init(context=ctx)
    got = []
    try:
        node = rclpy.create_node('replay_probe', context=ctx)
        node.create_subscription(JointState, '/plant/measurement',
                                 lambda m: got.append(m.position[0]), LOCKSTEP_QOS)
        ex = EventsExecutor(context=ctx)
        ex.add_node(node)
        # Waits for the subscriber (up to 30 s: discovery is slow on a loaded machine).
        p = start(['replay', ref_bag, '--topic', '/plant/measurement', '--rate', '2',
                   '--wait', '30'], ros_env)
        deadline = time.monotonic() + 60.0
        try:
            while len(got) < 2000 and time.monotonic() < deadline:
                ex.spin_once(timeout_sec=0.1)
            p.wait(timeout=60)
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
        assert p.returncode == 0
        ex.remove_node(node)
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    expected = Run(ref_bag).series('/plant/measurement')['position'][:, 0].tolist()
    assert len(got) == len(expected)
    assert got == expected


@pytest.mark.timeout(60)
def test_second_reader_agrees_with_rosbags(ref_bag):
    """The mcap library with its ROS 2 decoder reads the same messages as rosbags."""
    import glob
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.typesys import get_typestore, Stores
    ts = get_typestore(Stores.ROS2_JAZZY)
    raw = read_raw(ref_bag)
    seen = {}
    with open(glob.glob(os.path.join(ref_bag, '*.mcap'))[0], 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(
                log_time_order=True):
            seen.setdefault(channel.topic, []).append((message.log_time, decoded))
    assert sorted(seen) == sorted(raw)
    for topic, items in raw.items():
        assert len(items) == len(seen[topic])
        msgtype = next(t.msgtype for t in msgs.topics(['ii_observer', 'sm_observer'])
                       if t.name == topic)
        for (t1, data), (t2, m2) in zip(items, seen[topic]):
            m1 = ts.deserialize_cdr(data, msgtype)
            assert t1 == t2
            if msgtype == msgs.JOINT_STATE:
                assert list(m1.position) == list(m2.position)
                assert list(m1.velocity) == list(m2.velocity)
                assert list(m1.effort) == list(m2.effort)
                assert m1.header.stamp.sec == m2.header.stamp.sec
                assert m1.header.stamp.nanosec == m2.header.stamp.nanosec
                assert m1.header.frame_id == m2.header.frame_id
            elif msgtype == msgs.STRING:
                assert m1.data == m2.data
            else:
                assert m1.clock.nanosec == m2.clock.nanosec


@pytest.mark.timeout(60)
def test_recorded_qos_is_what_the_nodes_offer(ref_bag):
    """metadata.yaml's offered_qos_profiles match the publishers' QoS, for `ros2 bag play`."""
    import yaml
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
    from rosmotor.nodes.base import LATCHED_QOS, LOCKSTEP_QOS
    with open(os.path.join(ref_bag, 'metadata.yaml')) as f:
        meta = yaml.safe_load(f)['rosbag2_bagfile_information']
    seen = 0
    for entry in meta['topics_with_message_count']:
        topic = entry['topic_metadata']
        (qos,) = topic['offered_qos_profiles']
        want = LATCHED_QOS if topic['name'] == '/controller/active_observer' else LOCKSTEP_QOS
        assert qos['depth'] == want.depth
        assert qos['history'] == 'keep_last'
        assert want.reliability == ReliabilityPolicy.RELIABLE and qos['reliability'] == 'reliable'
        assert want.durability == DurabilityPolicy.TRANSIENT_LOCAL
        assert qos['durability'] == 'transient_local'
        seen += 1
    assert seen == len(msgs.topics(['ii_observer', 'sm_observer']))
