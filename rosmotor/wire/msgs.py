"""
The topic table (SPEC section 4) and a small CDR codec for its message types.

Nodes publish and subscribe raw CDR bytes: encoding here, with struct, is
several times cheaper than building rclpy message objects, and the reference
loop and the graph then produce identical bytes by construction. The codec is
tested against rosbags' and rclpy's own serialisers.
"""
import struct
from typing import NamedTuple

import numpy as np

JOINT_STATE = 'sensor_msgs/msg/JointState'
CLOCK = 'rosgraph_msgs/msg/Clock'
STRING = 'std_msgs/msg/String'

_CDR_LE = b'\x00\x01\x00\x00'
#: Where the header stamp (int32 sec, uint32 nsec) of a JointState or Clock starts.
STAMP_AT = len(_CDR_LE)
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


def _encode(stamp_ns, position, velocity, effort, names, frame_id):
    """
    CDR bytes of a JointState and the body offsets where its three arrays start.
    """
    parts = [_CDR_LE, struct.pack('<iI', *divmod(stamp_ns, _NS))]
    pos = _put_string(parts, 8, frame_id)
    pad = _pad(pos, 4)
    parts.append(b'\x00' * pad + struct.pack('<I', len(names)))
    pos += pad + 4
    for name in names:
        pos = _put_string(parts, pos, name)
    starts = []
    for seq in (position, velocity, effort):
        end = _put_doubles(parts, pos, seq)
        starts.append(end - 8 * len(seq))
        pos = end
    return b''.join(parts), starts


class Shape:
    """
    The fixed layout of JointState messages with given names, frame_id and
    array lengths: encodes and decodes with one precompiled struct.

    Only the stamp and the doubles vary between such messages; everything else
    (strings, counts, padding) is a constant checked on decode.
    """

    def __init__(self, n_position=0, n_velocity=0, n_effort=0, names=('joint',), frame_id=''):
        self.n = (n_position, n_velocity, n_effort)
        zeros = [(0.0,) * k for k in self.n]
        data, starts = _encode(0, zeros[0], zeros[1], zeros[2], tuple(names), frame_id)
        # Offsets in the whole message (4-byte encapsulation header first).
        cuts = [(4 + a, 4 + a + 8 * k) for a, k in zip(starts, self.n)]
        self.consts = (data[:4], data[12:cuts[0][0]], data[cuts[0][1]:cuts[1][0]],
                       data[cuts[1][1]:cuts[2][0]])
        self.struct = struct.Struct('<4siI%ds%dd%ds%dd%ds%dd' % (
            len(self.consts[1]), self.n[0], len(self.consts[2]), self.n[1],
            len(self.consts[3]), self.n[2]))
        assert self.struct.size == len(data) and cuts[2][1] == len(data)
        #: Where each double (position, velocity, effort in turn) starts in the message.
        self.double_offsets = tuple(a + 8 * j for (a, _), k in zip(cuts, self.n)
                                    for j in range(k))
        a, b, c = self.n
        self._slices = (slice(4, 4 + a), slice(5 + a, 5 + a + b), slice(6 + a + b, 6 + a + b + c))
        self._const_at = (0, 3, 4 + a, 5 + a + b)

    def encode(self, stamp_ns, position=(), velocity=(), effort=()):
        """
        CDR bytes of the message.
        """
        sec, nsec = divmod(stamp_ns, _NS)
        c0, c1, c2, c3 = self.consts
        return self.struct.pack(c0, sec, nsec, c1, *position, c2, *velocity, c3, *effort)

    def decode(self, data):
        """
        ``(stamp_ns, position, velocity, effort)``, or None if ``data`` has another layout.
        """
        if len(data) != self.struct.size:
            return None
        v = self.struct.unpack(data)
        for i, c in zip(self._const_at, self.consts):
            if v[i] != c:
                return None
        p, q, r = self._slices
        return v[1] * _NS + v[2], v[p], v[q], v[r]


_SHAPES = {}


def encode_joint_state(stamp_ns, position=(), velocity=(), effort=(), names=('joint',),
                       frame_id=''):
    """
    Serialise a sensor_msgs/msg/JointState to CDR (little endian).
    """
    key = (frame_id, tuple(names), len(position), len(velocity), len(effort))
    shape = _SHAPES.get(key)
    if shape is None:
        shape = _SHAPES[key] = Shape(key[2], key[3], key[4], key[1], frame_id)
    return shape.encode(stamp_ns, position, velocity, effort)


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


def frame_id_of(data):
    """
    The header frame_id of a JointState, without a full decode.
    """
    try:
        return _get_string(_body(data), 8)[0]
    except (struct.error, UnicodeDecodeError) as e:
        raise DecodeError(str(e))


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


def unpadded_string(data):
    """
    A std_msgs/msg/String's CDR bytes without the padding DDS may add on the wire.

    Between processes Fast DDS pads a payload to a multiple of 4 bytes; in one
    process it does not. The recorder keeps the exact serialisation, so a bag's
    bytes do not depend on the path a message took.
    """
    if len(data) < 8:
        return data
    return bytes(data[:8 + struct.unpack_from('<I', data, 4)[0]])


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
#: The layout of each message of the loop (the torque's: :func:`torque_shape`).
MEASUREMENT = Shape(1)
STATE = ESTIMATE = REFERENCE = Shape(1, 1)
PARAMETERS = Shape(2, names=THETA_NAMES)


def torque_shape(observer):
    """
    The layout of /controller/torque when ``observer`` is the active one.
    """
    key = (observer, ('joint',), 0, 0, 1)
    shape = _SHAPES.get(key)
    if shape is None:
        shape = _SHAPES[key] = Shape(0, 0, 1, frame_id=observer)
    return shape


def lockstep_layout(observers, active):
    """
    Each lockstep message of a tick, in canonical order: ``[(topic, shape), ...]``.

    ``shape`` is the message's :class:`Shape`, None for the Clock. A tick's
    doubles, message after message, are y; x1, x2; each observer's xh1, xh2
    and th1, th2; u; r, dr.
    """
    out = [('/clock', None), ('/plant/measurement', MEASUREMENT), ('/plant/state', STATE)]
    for obs in observers:
        est, par = observer_topics(obs)
        out += [(est, ESTIMATE), (par, PARAMETERS)]
    return out + [('/controller/torque', torque_shape(active)),
                  ('/controller/reference', REFERENCE)]


def measurement(stamp_ns, y):
    """
    /plant/measurement: position [y_k].
    """
    return MEASUREMENT.encode(stamp_ns, (y,))


def state(stamp_ns, x1, x2):
    """
    /plant/state: position [x1], velocity [x2] (ground truth).
    """
    return STATE.encode(stamp_ns, (x1,), (x2,))


def estimate(stamp_ns, xh1, xh2):
    """
    /<observer>/estimate: position [xh1], velocity [xh2].
    """
    return ESTIMATE.encode(stamp_ns, (xh1,), (xh2,))


def parameters(stamp_ns, th1, th2):
    """
    /<observer>/parameters: name [theta1, theta2], position [th1, th2].
    """
    return PARAMETERS.encode(stamp_ns, (th1, th2))


def torque(stamp_ns, u, observer):
    """
    /controller/torque: effort [u_k]; header.frame_id names the observer used.
    """
    return torque_shape(observer).encode(stamp_ns, (), (), (u,))


def reference(stamp_ns, r, dr):
    """
    /controller/reference: position [r(t_k)], velocity [r'(t_k)].
    """
    return REFERENCE.encode(stamp_ns, (r,), (dr,))


# Layouts the nodes exchange, tried first when decoding (a miss falls back to the
# general parser, so messages from any publisher are understood). A torque's layout
# depends on the observer's name (its frame_id): each one met joins them, up to a bound.
_BY_SIZE = {}
_LEARNED_MAX = 64
_learned = []


def _know(shape):
    _BY_SIZE.setdefault(shape.struct.size, []).append(shape)


for _s in (MEASUREMENT, STATE, PARAMETERS, Shape(0, 0, 1)):
    _know(_s)


def joint_values(data):
    """
    ``(stamp_ns, position, velocity, effort)`` of a JointState, fast for the node layouts.
    """
    for shape in _BY_SIZE.get(len(data), ()):
        v = shape.decode(data)
        if v is not None:
            return v
    m = decode_joint_state(data)
    if len(_learned) < _LEARNED_MAX:
        shape = Shape(len(m.position), len(m.velocity), len(m.effort), m.names, m.frame_id)
        if shape.decode(data) is not None:
            _learned.append(shape)
            _know(shape)
    return m.stamp_ns, m.position, m.velocity, m.effort


def gather(data, starts, sizes):
    """
    The byte ranges ``data[starts[i]:starts[i] + sizes[i]]`` end to end, in one gather.

    Parameters
    ----------
    data : numpy.ndarray
        uint8 buffer.
    starts, sizes : numpy.ndarray
        int64 start offsets and lengths of the ranges.

    Returns
    -------
    numpy.ndarray
        uint8, ``sizes.sum()`` bytes.
    """
    total = int(sizes.sum())
    if not total:
        return np.zeros(0, dtype=np.uint8)
    ends = np.cumsum(sizes)
    return data[np.repeat(starts - (ends - sizes), sizes) + np.arange(total)]


def decode_joint_states(raw):
    """
    Decode the JointState messages of one topic with numpy, or None if they vary in layout.

    Parameters
    ----------
    raw : list of tuple
        ``[(log_time_ns, bytes), ...]`` of one topic.

    Returns
    -------
    dict or None
        As :func:`decode_joint_state_payloads`.
    """
    if not raw:
        return None
    sizes = np.fromiter((len(d) for _, d in raw), dtype=np.int64, count=len(raw))
    data = np.frombuffer(b''.join(d for _, d in raw), dtype=np.uint8)
    return decode_joint_state_payloads(data, np.concatenate([[0], np.cumsum(sizes)]))


def decode_joint_state_payloads(data, bounds):
    """
    Decode one topic's JointState payloads, held end to end, with numpy; or None.

    Messages of one layout (size and frame_id length) are decoded at once
    (:func:`decode_joint_state_rows`), each layout apart (the torque's
    frame_id is the active observer's name, which a swap may lengthen), the
    results put back in message order.

    Parameters
    ----------
    data : numpy.ndarray
        The payloads one after the other, uint8.
    bounds : numpy.ndarray
        ``n + 1`` offsets: message i is ``data[bounds[i]:bounds[i + 1]]``.

    Returns
    -------
    dict or None
        As :meth:`rosmotor.wire.bag.Run.series`; None sends the caller to
        :func:`decode_joint_state` message by message (the general path):
        no messages, a message whose bytes do not fit its layout's first
        message, or layouts whose arrays differ in length.
    """
    bounds = np.asarray(bounds, dtype=np.int64)
    n = len(bounds) - 1
    if n < 1:
        return None
    sizes = np.diff(bounds)
    if (sizes == sizes[0]).all():
        s = decode_joint_state_rows(data[bounds[0]:bounds[-1]].reshape(n, int(sizes[0])))
        if s is not None:
            return s
    # A layout is a size and a frame_id length (the CDR string length after the stamp).
    frame_len = np.full(n, -1, dtype=np.int64)
    has = sizes >= 16
    at = bounds[:-1][has, None] + np.arange(12, 16)
    frame_len[has] = np.ascontiguousarray(data[at]).view('<u4')[:, 0]
    key = sizes * (1 << 33) + frame_len
    if (key == key[0]).all():
        return None
    groups = []
    for k in np.unique(key):
        which = np.flatnonzero(key == k)
        sz = int(sizes[which[0]])
        rows = gather(data, bounds[which], sizes[which]).reshape(len(which), sz)
        s = decode_joint_state_rows(rows)
        if s is None:
            return None
        groups.append((which, s))
    first = groups[0][1]
    widths = [first[f].shape[1] for f in ('position', 'velocity', 'effort')]
    if any([s[f].shape[1] for f in ('position', 'velocity', 'effort')] != widths
           for _, s in groups):
        return None
    out = {'stamp_ns': np.zeros(n, dtype=np.int64)}
    for f, w in zip(('position', 'velocity', 'effort'), widths):
        out[f] = np.zeros((n, w))
    frames = np.empty(n, dtype=object)
    for which, s in groups:
        for f in ('stamp_ns', 'position', 'velocity', 'effort'):
            out[f][which] = s[f]
        frames[which] = s['frame_id']
    out['t'] = out['stamp_ns'] * 1e-9
    out['frame_id'] = list(frames)
    return out


def _marker(i):
    return 1.0e-300 * (1.0 + 0.125 * i)


def _fits(buf, tpl, fixed):
    """
    True when every row of ``buf`` has the bytes of ``tpl`` where ``fixed`` is set.
    """
    mask = np.where(fixed, 0xff, 0).astype(np.uint8)
    want = tpl & mask
    # Compared a machine word at a time where the row length allows it.
    width = next(w for w in (8, 4, 2, 1) if buf.shape[1] % w == 0)
    if width > 1 and buf.strides[1] == 1:
        kind = '<u%d' % width
        buf, mask, want = buf.view(kind), mask.view(kind), want.view(kind)
    return not ((buf & mask) != want).any()


def decode_joint_state_rows(buf):
    """
    Decode JointState messages of one size, one per row, with numpy; or None.

    The messages of a lockstep topic share one layout (same frame_id length,
    names and array sizes); then every field sits at the same offset in every
    message and a column is one strided view. The layout is found by encoding
    a template of the first message, and every byte that is not a stamp, a
    frame_id character or a number is checked to be the template's.

    Parameters
    ----------
    buf : numpy.ndarray
        ``(n, size)`` uint8, one message a row.

    Returns
    -------
    dict or None
        As :meth:`rosmotor.wire.bag.Run.series`; None when a message has
        another layout than the first, or the first is not a JointState (or
        a frame_id is not plain UTF-8 text): the caller then leaves them to
        :func:`decode_joint_state`.
    """
    n, size = buf.shape
    try:
        m0 = decode_joint_state(buf[0].tobytes())
    except DecodeError:
        return None     # the general path names the first bad message
    counts = (len(m0.position), len(m0.velocity), len(m0.effort))
    fields, i = [], 0
    for c in counts:
        fields.append(tuple(_marker(i + j) for j in range(c)))
        i += c
    tpl = encode_joint_state(0, fields[0], fields[1], fields[2], names=m0.names,
                             frame_id=m0.frame_id)
    if len(tpl) != size:
        return None
    fixed = np.ones(size, dtype=bool)
    fixed[4:12] = False                      # header stamp (after the 4-byte encapsulation)
    nf = len(m0.frame_id.encode('utf-8'))
    fixed[16:16 + nf] = False               # frame_id characters (after its length)
    offsets = []
    for vals in fields:
        if not vals:
            offsets.append(None)
            continue
        off = tpl.find(np.array(vals, dtype='<f8').tobytes())
        if off < 0:
            return None
        fixed[off:off + 8 * len(vals)] = False
        offsets.append(off)
    if not _fits(buf, np.frombuffer(tpl, dtype=np.uint8), fixed):
        return None
    sec = np.ascontiguousarray(buf[:, 4:8]).view('<i4')[:, 0].astype(np.int64)
    nsec = np.ascontiguousarray(buf[:, 8:12]).view('<u4')[:, 0].astype(np.int64)
    stamp = sec * 1000000000 + nsec
    out = {'t': stamp * 1e-9, 'stamp_ns': stamp}
    for name, off, c in zip(('position', 'velocity', 'effort'), offsets, counts):
        if off is None:
            out[name] = np.zeros((n, 0))
        else:
            out[name] = np.ascontiguousarray(buf[:, off:off + 8 * c]).view('<f8').reshape(
                n, c).astype(float, copy=False)
    if nf:
        chars = buf[:, 16:16 + nf]
        # numpy's bytes type drops trailing NULs, which a frame_id may hold.
        if not chars.all():
            return None
        if (chars == chars[0]).all():
            # One name throughout (no swap): nothing to sort.
            out['frame_id'] = [m0.frame_id] * n
            return out
        chars = np.ascontiguousarray(chars).view('S%d' % nf)[:, 0]
        uniq, inv = np.unique(chars, return_inverse=True)
        try:
            names = np.array([u.decode('utf-8') for u in uniq], dtype=object)
        except UnicodeDecodeError:
            return None
        out['frame_id'] = list(names[inv.ravel()])
    else:
        out['frame_id'] = [''] * n
    return out


def restamper(template):
    """
    ``f(stamp_ns) -> bytes``: the serialised message ``template`` with another header stamp.
    """
    head, tail = template[:4], template[12:]
    pack = _STAMP.pack

    def stamped(ns):
        return head + pack(*divmod(ns, _NS)) + tail
    return stamped
