"""
The CDR codec of rosmotor.wire.msgs against rosbags' and rclpy's own serialisers.
"""
import math
import struct

import numpy as np
import pytest
from rosbags.typesys import get_typestore, Stores

from rosmotor.wire import msgs

TS = get_typestore(Stores.ROS2_JAZZY)
JS = 'sensor_msgs/msg/JointState'

CASES = [
    dict(stamp_ns=0),
    dict(stamp_ns=1, position=(0.1,)),
    dict(stamp_ns=999999999, position=(1.5,), velocity=(-0.05,)),
    dict(stamp_ns=1000000000, effort=(-2.75,), frame_id='sm_observer'),
    dict(stamp_ns=150 * 10 ** 9 - 10 ** 6, position=(-0.5, -9.306852821501208),
         names=('theta1', 'theta2')),
    dict(stamp_ns=(2 ** 31 - 1) * 10 ** 9 + 5, position=(1e-300, -0.0, math.inf),
         velocity=(1.0, 2.0), effort=(3.0,), names=(), frame_id='frame'),
    dict(stamp_ns=42, position=(), velocity=(7.0,), names=('a', 'bc', 'def', 'gelenk-\u00e4'),
         frame_id='\u00fcber'),
    dict(stamp_ns=123456789012, position=(float('nan'),), names=('joint',), frame_id='x' * 9),
]


def _fields(case):
    return (case['stamp_ns'], case.get('frame_id', ''), tuple(case.get('names', ('joint',))),
            tuple(case.get('position', ())), tuple(case.get('velocity', ())),
            tuple(case.get('effort', ())))


def _encode(case):
    c = dict(case)
    return msgs.encode_joint_state(c.pop('stamp_ns'), **c)


def _assert_same_floats(a, b):
    np.testing.assert_array_equal(np.asarray(a, dtype=float), np.asarray(b, dtype=float))
    # -0.0 and 0.0 compare equal: compare the bits too
    assert struct.pack('<%dd' % len(a), *a) == struct.pack('<%dd' % len(b), *b)


def _rosbags_joint_state(case):
    stamp, frame_id, names, pos, vel, eff = _fields(case)
    Time = TS.types['builtin_interfaces/msg/Time']
    Header = TS.types['std_msgs/msg/Header']
    JointState = TS.types[JS]
    sec, nsec = divmod(stamp, 10 ** 9)
    return JointState(header=Header(stamp=Time(sec=sec, nanosec=nsec), frame_id=frame_id),
                      name=list(names), position=np.array(pos, dtype=np.float64),
                      velocity=np.array(vel, dtype=np.float64),
                      effort=np.array(eff, dtype=np.float64))


@pytest.mark.timeout(10)
@pytest.mark.parametrize('case', CASES)
def test_joint_state_round_trip(case):
    """
    decode(encode(m)) gives back every field.
    """
    data = _encode(case)
    m = msgs.decode_joint_state(data)
    stamp, frame_id, names, pos, vel, eff = _fields(case)
    assert m.stamp_ns == stamp and msgs.stamp_of(data) == stamp
    assert m.frame_id == frame_id
    assert m.names == names
    for got, want in ((m.position, pos), (m.velocity, vel), (m.effort, eff)):
        _assert_same_floats(got, want)


@pytest.mark.timeout(10)
@pytest.mark.parametrize('case', CASES)
def test_joint_state_bytes_equal_rosbags(case):
    """
    Our bytes are exactly rosbags' serialize_cdr of the same message, and rosbags reads them.
    """
    ours = _encode(case)
    theirs = TS.serialize_cdr(_rosbags_joint_state(case), JS)
    assert ours == bytes(theirs)
    back = TS.deserialize_cdr(ours, JS)
    stamp, frame_id, names, pos, vel, eff = _fields(case)
    assert back.header.stamp.sec * 10 ** 9 + back.header.stamp.nanosec == stamp
    assert back.header.frame_id == frame_id and tuple(back.name) == names
    _assert_same_floats(tuple(back.position), pos)


@pytest.mark.timeout(30)
@pytest.mark.parametrize('case', CASES)
def test_joint_state_against_rclpy(case):
    """
    The rclpy deserializer reads our fields back; we decode rclpy's bytes to the same fields.

    rclpy's serializer leaves uninitialised bytes in the CDR padding, so its
    bytes are compared through their decoded values.
    """
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import JointState
    data = _encode(case)
    m = deserialize_message(data, JointState)
    stamp, frame_id, names, pos, vel, eff = _fields(case)
    assert m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec == stamp
    assert m.header.frame_id == frame_id
    assert tuple(m.name) == names
    for got, want in ((m.position, pos), (m.velocity, vel), (m.effort, eff)):
        _assert_same_floats(tuple(got), want)
    ours = msgs.decode_joint_state(serialize_message(m))
    assert ours[:3] == (stamp, frame_id, names)
    for got, want in zip(ours[3:], (pos, vel, eff)):
        _assert_same_floats(got, want)


@pytest.mark.timeout(30)
@pytest.mark.parametrize('stamp_ns', [0, 1, 999999999, 1000000000, 150 * 10 ** 9 + 7])
def test_clock_codec(stamp_ns):
    """
    Clock: round trip, rosbags bytes, rclpy fields.
    """
    from rclpy.serialization import deserialize_message, serialize_message
    from rosgraph_msgs.msg import Clock
    data = msgs.encode_clock(stamp_ns)
    assert msgs.decode_clock(data) == stamp_ns == msgs.stamp_of(data)
    sec, nsec = divmod(stamp_ns, 10 ** 9)
    rb = TS.types['rosgraph_msgs/msg/Clock'](
        clock=TS.types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec))
    assert data == bytes(TS.serialize_cdr(rb, 'rosgraph_msgs/msg/Clock'))
    m = deserialize_message(data, Clock)
    assert (m.clock.sec, m.clock.nanosec) == (sec, nsec)
    assert msgs.decode_clock(serialize_message(m)) == stamp_ns


@pytest.mark.timeout(30)
@pytest.mark.parametrize('text', ['', 'ii_observer', 'sm_observer', 'abc', '\u00e4\u00f6\u00fc'])
def test_string_codec(text):
    """
    String: round trip, rosbags bytes, rclpy fields.
    """
    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import String
    data = msgs.encode_string(text)
    assert msgs.decode_string(data) == text
    assert data == bytes(TS.serialize_cdr(TS.types['std_msgs/msg/String'](data=text),
                                          'std_msgs/msg/String'))
    assert deserialize_message(data, String).data == text
    assert msgs.decode_string(serialize_message(String(data=text))) == text


@pytest.mark.timeout(10)
def test_topic_messages_follow_the_table():
    """
    The per-topic helpers put each value where SPEC section 4 says.
    """
    s = 1234000000
    m = msgs.decode_joint_state(msgs.measurement(s, 0.25))
    assert (m.stamp_ns, m.names, m.position, m.velocity, m.effort) == (
        s, ('joint',), (0.25,), (), ())
    m = msgs.decode_joint_state(msgs.state(s, 1.0, -2.0))
    assert (m.names, m.position, m.velocity) == (('joint',), (1.0,), (-2.0,))
    m = msgs.decode_joint_state(msgs.estimate(s, 0.5, 0.75))
    assert (m.position, m.velocity) == ((0.5,), (0.75,))
    m = msgs.decode_joint_state(msgs.parameters(s, 0.4, 1.0))
    assert (m.names, m.position) == (('theta1', 'theta2'), (0.4, 1.0))
    m = msgs.decode_joint_state(msgs.torque(s, -3.5, 'sm_observer'))
    assert (m.frame_id, m.effort, m.position) == ('sm_observer', (-3.5,), ())
    m = msgs.decode_joint_state(msgs.reference(s, 1.5, -0.05))
    assert (m.position, m.velocity) == ((1.5,), (-0.05,))


@pytest.mark.timeout(10)
def test_topic_table():
    """
    The recorded topics, their types, lockstep and latched flags (SPEC section 4).
    """
    table = {t.name: t for t in msgs.topics(('ii_observer', 'sm_observer'))}
    want = {'/clock': msgs.CLOCK, '/plant/measurement': msgs.JOINT_STATE,
            '/plant/state': msgs.JOINT_STATE, '/ii_observer/estimate': msgs.JOINT_STATE,
            '/ii_observer/parameters': msgs.JOINT_STATE,
            '/sm_observer/estimate': msgs.JOINT_STATE,
            '/sm_observer/parameters': msgs.JOINT_STATE,
            '/controller/torque': msgs.JOINT_STATE, '/controller/reference': msgs.JOINT_STATE,
            '/controller/active_observer': msgs.STRING}
    assert {n: t.msgtype for n, t in table.items()} == want
    assert [n for n, t in table.items() if not t.lockstep] == ['/controller/active_observer']
    assert [n for n, t in table.items() if t.latched] == ['/controller/active_observer']
    only_ii = {t.name for t in msgs.topics(('ii_observer',))}
    assert only_ii == set(want) - {'/sm_observer/estimate', '/sm_observer/parameters'}
    for msgtype in set(want.values()):
        assert msgtype in TS.types


def _malformed_joint_states():
    good = _encode(dict(stamp_ns=5, position=(1.0, 2.0), effort=(3.0,), names=('a', 'bc'),
                        frame_id='xyz'))
    out = [('prefix%d' % n, good[:n]) for n in range(len(good))]
    out.append(('big-endian header', b'\x00\x00' + good[2:]))
    out.append(('garbage header', b'\xff\xff' + good[2:]))
    frame = 12           # offset of the frame_id length (4 header + 8 stamp)
    out.append(('huge string length', good[:frame] + struct.pack('<I', 10 ** 6)
                + good[frame + 4:]))
    out.append(('zero string length', good[:frame] + struct.pack('<I', 0) + good[frame + 4:]))
    out.append(('no NUL terminator', good[:frame + 4 + 3] + b'!' + good[frame + 8:]))
    out.append(('bad utf-8', good[:frame + 4] + b'\xff\xfe\xfd' + good[frame + 7:]))
    names = frame + 8    # name count (after 'xyz\0')
    out.append(('huge name count', good[:names] + struct.pack('<I', 2 ** 31)
                + good[names + 4:]))
    pos = names + 4 + 4 + 2 + 2 + 4 + 3 + 1    # 'a\0' + pad, 'bc\0' + pad -> position count
    assert struct.unpack_from('<I', good, pos)[0] == 2
    out.append(('huge double count', good[:pos] + struct.pack('<I', 10 ** 7) + good[pos + 4:]))
    return out


@pytest.mark.timeout(10)
@pytest.mark.parametrize('what,data', _malformed_joint_states(),
                         ids=[w for w, _ in _malformed_joint_states()])
def test_malformed_joint_state_raises_decode_error(what, data):
    """
    Truncated or corrupted JointState bytes raise msgs.DecodeError (and nothing else).
    """
    with pytest.raises(msgs.DecodeError):
        msgs.decode_joint_state(data)


@pytest.mark.timeout(10)
def test_malformed_string_and_clock_raise_decode_error():
    """
    Truncated or corrupted String and Clock bytes raise msgs.DecodeError.
    """
    good = msgs.encode_string('ii_observer')
    bad = [good[:n] for n in range(len(good))]
    bad += [b'\x00\x00' + good[2:], good[:-1] + b'x', good[:4] + struct.pack('<I', 99)
            + good[8:], good[:8] + b'\xff' + good[9:]]
    for data in bad:
        with pytest.raises(msgs.DecodeError):
            msgs.decode_string(data)
    clock = msgs.encode_clock(3 * 10 ** 9)
    for data in [clock[:n] for n in range(len(clock))] + [b'\x00\x00' + clock[2:]]:
        with pytest.raises(msgs.DecodeError):
            msgs.decode_clock(data)


@pytest.mark.timeout(30)
def test_fast_layouts_agree_with_the_general_parser():
    """joint_values (precompiled layouts) equals the general parser on every node message,
    and falls back to it for any other layout, including one of the same size."""
    cases = [msgs.measurement(7, 0.25), msgs.state(8, 0.1, -0.2), msgs.estimate(9, 1.0, 2.0),
             msgs.parameters(10, 0.4, 1.0), msgs.torque(11, -3.5, 'ii_observer'),
             msgs.torque(12, 3.5, 'sm_observer'), msgs.reference(13, 1.5, -0.05),
             msgs.encode_joint_state(14, position=(1.0,), names=('other',)),
             msgs.encode_joint_state(15, effort=(2.0,), frame_id='xx_observer'),
             msgs.encode_joint_state(16, position=(1.0, 2.0, 3.0), velocity=(4.0,),
                                     names=('a', 'bb', 'ccc'), frame_id='base')]
    for data in cases:
        m = msgs.decode_joint_state(data)
        assert msgs.joint_values(data) == (m.stamp_ns, m.position, m.velocity, m.effort)
    same_size = msgs.encode_joint_state(17, position=(5.0,), names=('jOint',))
    assert len(same_size) == len(msgs.measurement(0, 0.0))
    assert msgs.Shape(1).decode(same_size) is None
    assert msgs.joint_values(same_size) == (17, (5.0,), (), ())


def test_restamper_gives_the_encoder_bytes_with_another_stamp():
    """The skeleton's re-stamped templates are the messages the encoder writes."""
    for make in (lambda s: msgs.measurement(s, 0.25), lambda s: msgs.torque(s, 1.5, 'x'),
                 lambda s: msgs.encode_clock(s)):
        again = msgs.restamper(make(0))
        for stamp in (0, 1, 999999999, 1000000000, 150 * 10 ** 9 - 10 ** 6):
            assert again(stamp) == make(stamp)


def test_frame_id_of_reads_the_header_alone():
    for name in ('', 'ii_observer', 'ekf_observer', 'x' * 13):
        data = msgs.torque(1500000000, 0.25, name)
        assert msgs.frame_id_of(data) == msgs.decode_joint_state(data).frame_id == name
    with pytest.raises(msgs.DecodeError):
        msgs.frame_id_of(msgs.torque(0, 0.0, 'abc')[:14])


@pytest.mark.timeout(60)
def test_the_wire_format_does_not_ask_the_observer_registry():
    """Importing the codec loads no observer; a torque's layout is learnt where it is met."""
    import subprocess
    import sys
    r = subprocess.run([sys.executable, '-c', 'import sys; import rosmotor.wire.msgs; '
                        'print(sorted(m for m in sys.modules if m.startswith("rosmotor.")))'],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "['rosmotor.wire', 'rosmotor.wire.msgs']"
    data = msgs.torque(21, 1.25, 'a_plugin_of_any_name')
    assert msgs.joint_values(data) == (21, (), (), (1.25,))
    learnt = [s for s in msgs._BY_SIZE[len(data)] if s.decode(data) is not None]
    assert len(learnt) == 1
    assert msgs.joint_values(msgs.torque(22, -2.0, 'a_plugin_of_any_name')) == (
        22, (), (), (-2.0,))
