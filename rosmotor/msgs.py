"""
The topic table (SPEC section 4) and a small CDR codec for its message types.

Nodes publish and subscribe raw CDR bytes: encoding here, with struct, is
several times cheaper than building rclpy message objects, and the reference
loop and the graph then produce identical bytes by construction. The codec is
tested against rosbags' and rclpy's own serialisers.
"""
import struct
from typing import NamedTuple

JOINT_STATE = 'sensor_msgs/msg/JointState'
CLOCK = 'rosgraph_msgs/msg/Clock'
STRING = 'std_msgs/msg/String'

_CDR_LE = b'\x00\x01\x00\x00'
_NS = 1000000000


class Topic(NamedTuple):
    """
    One row of the topic table.
    """

    name: str
    msgtype: str
    lockstep: bool        # one message per tick, stamped t_k
    latched: bool = False  # transient-local durability


def observer_topics(observer):
    """
    Topics an observer node publishes: its estimate and its parameters.
    """
    return ('/%s/estimate' % observer, '/%s/parameters' % observer)


def topics(observers):
    """
    The recorded topics of a run with the given observers, in canonical order.
    """
    out = [Topic('/clock', CLOCK, True),
           Topic('/plant/measurement', JOINT_STATE, True),
           Topic('/plant/state', JOINT_STATE, True)]
    for obs in observers:
        out += [Topic(t, JOINT_STATE, True) for t in observer_topics(obs)]
    out += [Topic('/controller/torque', JOINT_STATE, True),
            Topic('/controller/reference', JOINT_STATE, True),
            Topic('/controller/active_observer', STRING, False, latched=True)]
    return out


def _pad(n, align):
    return (-n) % align


def _put_string(parts, pos, s):
    b = s.encode('utf-8') + b'\x00'
    pad = _pad(pos, 4)
    parts.append(b'\x00' * pad + struct.pack('<I', len(b)) + b)
    return pos + pad + 4 + len(b)


def _put_doubles(parts, pos, values):
    pad = _pad(pos, 4)
    n = len(values)
    head = b'\x00' * pad + struct.pack('<I', n)
    pos += pad + 4
    if n:
        pad8 = _pad(pos, 8)
        head += b'\x00' * pad8
        pos += pad8
    parts.append(head + struct.pack('<%dd' % n, *values))
    return pos + 8 * n


def encode_joint_state(stamp_ns, position=(), velocity=(), effort=(), names=('joint',),
                       frame_id=''):
    """
    Serialise a sensor_msgs/msg/JointState to CDR (little endian).
    """
    parts = [_CDR_LE, struct.pack('<iI', *divmod(stamp_ns, _NS))]
    pos = _put_string(parts, 8, frame_id)
    pad = _pad(pos, 4)
    parts.append(b'\x00' * pad + struct.pack('<I', len(names)))
    pos += pad + 4
    for name in names:
        pos = _put_string(parts, pos, name)
    for seq in (position, velocity, effort):
        pos = _put_doubles(parts, pos, seq)
    return b''.join(parts)


class JointState(NamedTuple):
    """
    A decoded JointState.
    """

    stamp_ns: int
    frame_id: str
    names: tuple
    position: tuple
    velocity: tuple
    effort: tuple


class DecodeError(ValueError):
    """
    Bytes that are not the expected CDR message.
    """


def _get_string(buf, pos):
    pos += _pad(pos, 4)
    (n,) = struct.unpack_from('<I', buf, pos)
    pos += 4
    if n == 0 or pos + n > len(buf):
        raise DecodeError('bad string length %d' % n)
    if buf[pos + n - 1] != 0:
        raise DecodeError('string is not NUL-terminated')
    return bytes(buf[pos:pos + n - 1]).decode('utf-8'), pos + n


def _body(data):
    # Little-endian plain CDR is the only encapsulation rclpy and rosbags produce here.
    if bytes(data[:2]) != _CDR_LE[:2]:
        raise DecodeError('not little-endian CDR (encapsulation %r)' % bytes(data[:4]))
    return memoryview(data)[4:]


def _get_doubles(buf, pos):
    pos += _pad(pos, 4)
    (n,) = struct.unpack_from('<I', buf, pos)
    pos += 4
    if n:
        pos += _pad(pos, 8)
    if pos + 8 * n > len(buf):
        raise DecodeError('bad sequence length %d' % n)
    return struct.unpack_from('<%dd' % n, buf, pos), pos + 8 * n


def decode_joint_state(data):
    """
    Parse CDR bytes of a sensor_msgs/msg/JointState.
    """
    buf = _body(data)
    try:
        sec, nsec = struct.unpack_from('<iI', buf, 0)
        frame_id, pos = _get_string(buf, 8)
        pos += _pad(pos, 4)
        (n,) = struct.unpack_from('<I', buf, pos)
        pos += 4
        if n > len(buf):
            raise DecodeError('bad name count %d' % n)
        names = []
        for _ in range(n):
            s, pos = _get_string(buf, pos)
            names.append(s)
        position, pos = _get_doubles(buf, pos)
        velocity, pos = _get_doubles(buf, pos)
        effort, pos = _get_doubles(buf, pos)
    except (struct.error, UnicodeDecodeError) as e:
        raise DecodeError(str(e))
    return JointState(sec * _NS + nsec, frame_id, tuple(names), position, velocity, effort)


_STAMP = struct.Struct('<iI')


def stamp_of(data):
    """
    The header stamp [ns] of a JointState or Clock message, without a full decode.
    """
    sec, nsec = _STAMP.unpack_from(data, 4)
    return sec * _NS + nsec


def encode_clock(stamp_ns):
    """
    Serialise a rosgraph_msgs/msg/Clock.
    """
    return _CDR_LE + _STAMP.pack(*divmod(stamp_ns, _NS))


def decode_clock(data):
    """
    Parse CDR bytes of a rosgraph_msgs/msg/Clock: the time [ns].
    """
    buf = _body(data)
    if len(buf) < _STAMP.size:
        raise DecodeError('Clock message too short (%d bytes)' % len(data))
    sec, nsec = _STAMP.unpack_from(buf, 0)
    return sec * _NS + nsec


def encode_string(text):
    """
    Serialise a std_msgs/msg/String.
    """
    parts = [_CDR_LE]
    _put_string(parts, 0, text)
    return b''.join(parts)


def decode_string(data):
    """
    Parse CDR bytes of a std_msgs/msg/String.
    """
    try:
        return _get_string(_body(data), 0)[0]
    except (struct.error, UnicodeDecodeError) as e:
        raise DecodeError(str(e))


# The messages of the loop, one function per topic, shared by nodes and the reference loop.
THETA_NAMES = ('theta1', 'theta2')


def measurement(stamp_ns, y):
    """
    /plant/measurement: position [y_k].
    """
    return encode_joint_state(stamp_ns, position=(y,))


def state(stamp_ns, x1, x2):
    """
    /plant/state: position [x1], velocity [x2] (ground truth).
    """
    return encode_joint_state(stamp_ns, position=(x1,), velocity=(x2,))


def estimate(stamp_ns, xh1, xh2):
    """
    /<observer>/estimate: position [xh1], velocity [xh2].
    """
    return encode_joint_state(stamp_ns, position=(xh1,), velocity=(xh2,))


def parameters(stamp_ns, th1, th2):
    """
    /<observer>/parameters: name [theta1, theta2], position [th1, th2].
    """
    return encode_joint_state(stamp_ns, position=(th1, th2), names=THETA_NAMES)


def torque(stamp_ns, u, observer):
    """
    /controller/torque: effort [u_k]; header.frame_id names the observer used.
    """
    return encode_joint_state(stamp_ns, effort=(u,), frame_id=observer)


def reference(stamp_ns, r, dr):
    """
    /controller/reference: position [r(t_k)], velocity [r'(t_k)].
    """
    return encode_joint_state(stamp_ns, position=(r,), velocity=(dr,))
