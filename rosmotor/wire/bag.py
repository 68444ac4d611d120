"""
rosmotor bags: rosbag2 directories with MCAP storage, written and read with rosbags.

Every bag holds the run's full configuration twice: in metadata.yaml's
``custom_data`` (written on close) and in ``rosmotor_run.yaml`` beside the
MCAP file (written on open, so it survives a killed recorder).
"""
from collections import defaultdict
from collections.abc import Sequence
from contextlib import suppress
import errno
import glob
from io import BytesIO
from itertools import chain
import os
import re
import shutil
import struct

import numpy as np
import yaml

from rosmotor.config import dump_yaml
from rosmotor.errors import RosmotorError
from rosmotor.wire import msgs

RUN_FILE = 'rosmotor_run.yaml'
FORMAT = 'rosmotor-bag-1'
#: Left in the bag directory when writing failed part-way; its name ends with the errno
#: name (a full disk may leave no room for its text, but a name needs no data block).
WRITE_ERROR_MARKER = 'rosmotor_write_error'
#: Errors that mean the disk (or the user's quota) is full.
DISK_FULL = (errno.ENOSPC, errno.EDQUOT)
_NS = 1000000000
#: Exit code of a command or node stopped because its bag's disk is full.
EXIT_DISK = 4


class BagError(RosmotorError):
    """
    A bag that cannot be written or read; the message names the file and the problem.
    """


class BagWriteError(BagError):
    """
    Writing a bag failed part-way; what was written before stays readable.

    Attributes
    ----------
    path : str
        The bag directory.
    cause : OSError
        The error of the write.
    readable : int
        Complete ticks readable from the MCAP stream after the failure.
    """

    def __init__(self, path, cause, readable, text=None):
        super().__init__(text or 'bag %s: cannot write (%s); the bag is not closed, %d '
                         'complete tick(s) are readable (rosmotor bag info %s)'
                         % (path, describe_os_error(cause), readable, path))
        self.path, self.cause, self.readable = path, cause, readable

    @property
    def disk_full(self):
        """
        True when the cause is a full disk or quota.
        """
        return self.cause.errno in DISK_FULL


def describe_os_error(e):
    """
    ``strerror [ENAME]`` of an OSError, or its text.
    """
    if e.errno is None:
        return str(e)
    return '%s [%s]' % (e.strerror or os.strerror(e.errno),
                        errno.errorcode.get(e.errno, e.errno))


def scan_stream(mcap_path):
    """
    Count the readable messages of an MCAP file, tolerating a truncated tail.

    Reads the record stream from the start (no summary, no index needed).

    Returns
    -------
    tuple
        ``(counts {topic: n}, last_log_time {topic: ns}, problem or None)``.
    """
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader
    counts, last, channels = {}, {}, {}
    problem = None
    with open(mcap_path, 'rb') as f:
        try:
            for rec in StreamReader(f).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    topic = channels.get(rec.channel_id, '?')
                    counts[topic] = counts.get(topic, 0) + 1
                    last[topic] = rec.log_time
        except Exception as e:  # noqa: B902 - any decode error ends the readable part
            problem = type(e).__name__ + (': %s' % e if str(e) else ' (truncated)')
    return counts, last, problem


def write_error(path):
    """
    The write error a writer left in bag directory ``path``, or None.
    """
    found = sorted(glob.glob(os.path.join(glob.escape(path), WRITE_ERROR_MARKER + '*')))
    if not found:
        return None
    text = ''
    with suppress(OSError):
        with open(found[0], encoding='utf-8', errors='replace') as f:
            text = f.read().strip()
    if text:
        return text
    name = os.path.basename(found[0])[len(WRITE_ERROR_MARKER) + 1:]
    code = getattr(errno, name, None) if name.isupper() else None
    if code is not None:
        return '%s [%s]' % (os.strerror(code), name)
    return 'cause not recorded'


def _qos(latched):
    # What the nodes offer (rosmotor.nodes.base): reliable and transient-local, depth
    # 1000 on lockstep topics and 1 on the latched one; `ros2 bag play` honours it.
    from rosbags.interfaces import (
        Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime)
    # rosbag2 (Jazzy) writes an infinite duration like this.
    inf = QosTime(9223372036, 854775807)
    return Qos(QosHistory.KEEP_LAST, 1 if latched else 1000, QosReliability.RELIABLE,
               QosDurability.TRANSIENT_LOCAL, inf, inf, QosLiveliness.AUTOMATIC, inf, False)


def check_bag_path(bag):
    """
    Refuse an output bag path that exists or whose parent is not a directory.
    """
    if os.path.lexists(bag):
        raise BagError('bag %s: already exists (choose a new directory)' % bag)
    parent = os.path.dirname(os.path.abspath(bag))
    if os.path.exists(parent) and not os.path.isdir(parent):
        raise BagError('bag %s: parent %s is not a directory' % (bag, parent))
    if not os.path.isdir(parent):
        raise BagError('bag %s: parent directory %s does not exist' % (bag, parent))


# Message records go into rosbags' own MCAP writer with one struct pack each.
_MESSAGE = struct.Struct('<BQHIQQ')   # opcode, length, channel id, sequence, log/publish time
_MESSAGE_OP = 0x05
_MESSAGE_FIXED = 2 + 4 + 8 + 8        # the record's fields before the data
_CHUNK_BYTES = 2 ** 20                # rosbags closes a chunk beyond this many bytes
_INDEX_HEAD = struct.Struct('<BQHI')   # opcode, length, channel id, entries' byte count
_OFFSET = struct.Struct('<HQ')        # a chunk index's channel id and message index offset


def _tick_format(items):
    # The struct format of a tick's message records, the expression packing each
    # of its fields ('t', 'sec', 'nsec', 'd[i]' or a constant's name), the
    # constants, and the length of each record.
    fmt, args, consts, sizes, n = ['<'], [], {}, [], 0

    def const(value):
        name = '_k%d' % len(consts)
        consts[name] = value
        return name

    for cid, shape in items:
        if shape is None:
            body, head = msgs.clock_format()
            values, size = [const(head), 'sec', 'nsec'], struct.calcsize('<' + body)
        else:
            body, size = shape.struct.format.lstrip('<'), shape.struct.size
            c = [const(v) for v in shape.consts]
            values = [c[0], 'sec', 'nsec']
            for k, ck in zip(shape.n, c[1:]):
                values += [ck] + ['d[%d]' % i for i in range(n, n + k)]
                n += k
        fmt.append('BQHIQQ' + body)
        args += [str(_MESSAGE_OP), str(_MESSAGE_FIXED + size), str(cid), '0', 't', 't'] + values
        sizes.append(_MESSAGE.size + size)
    return ''.join(fmt), args, consts, sizes, n


def _tick_packer(items):
    """
    One struct for the MCAP message records of one tick, every message stamped t.

    Parameters
    ----------
    items : list of tuple
        ``(channel_id, shape)`` per message, ``shape`` a :class:`msgs.Shape`
        or None for a Clock.

    Returns
    -------
    pack : callable
        ``pack(t, sec, nsec, doubles)``: the records' bytes, ``doubles`` being
        every message's position, velocity and effort values in turn.
    sizes : list of int
        The length of each record.
    """
    fmt, args, consts, sizes, _ = _tick_format(items)
    namespace = dict(consts, _pack=struct.Struct(fmt).pack)
    exec('def pack(t, sec, nsec, d):\n    return _pack(%s)\n' % ', '.join(args), namespace)
    return namespace['pack'], sizes


_FIELD = re.compile(r'(\d*)([xbBhHiIqQds])')


def _tick_block_packer(items):
    """
    The records of many ticks at once: :func:`_tick_packer`'s bytes, tick after tick.

    Returns
    -------
    pack : callable
        ``pack(stamps, doubles)``: the records of ``len(stamps)`` ticks, tick i
        stamped ``stamps[i]`` (int64 array) with the values ``doubles[i]``.
    sizes : list of int
        The length of each record of a tick.
    """
    fmt, args, _, _, n = _tick_format(items)
    one, sizes = _tick_packer(items)
    template = np.frombuffer(one(0, 0, 0, [0.0] * n), dtype=np.uint8)
    fields = {'t': [], 'sec': [], 'nsec': []}
    doubles = []
    at, i = 0, 0
    for count, code in _FIELD.findall(fmt[1:]):
        count = int(count or 1)
        if code == 'x':
            at += count
            continue
        if code == 's':
            at, i = at + count, i + 1
            continue
        size = struct.calcsize('<' + code)
        for _ in range(count):
            a = args[i]
            if a in fields:
                fields[a].append((at, '<' + {'t': 'u8', 'sec': 'i4', 'nsec': 'u4'}[a]))
            elif a.startswith('d['):
                doubles.append((at, int(a[2:-1])))
            at, i = at + size, i + 1
    if at != len(template) or i != len(args):
        raise ValueError('tick record layout not understood')
    width = len(template)

    def pack(stamps, values):
        m = len(stamps)
        buf = np.empty((m, width), dtype=np.uint8)
        buf[:] = template
        stamps = np.asarray(stamps, dtype=np.int64)
        sec, nsec = np.divmod(stamps, _NS)
        for name, column in (('t', stamps), ('sec', sec), ('nsec', nsec)):
            for off, dtype in fields[name]:
                col = column.astype(dtype)
                buf[:, off:off + col.itemsize] = col.view(np.uint8).reshape(m, col.itemsize)
        values = np.asarray(values, dtype='<f8')
        for off, j in doubles:
            buf[:, off:off + 8] = np.ascontiguousarray(values[:, j]).view(np.uint8).reshape(m, 8)
        return buf.tobytes()
    return pack, sizes


def _close_chunk(st):
    """
    ``McapWriter.close_chunk`` of the pinned rosbags, its message index packed at once.

    The chunk record, the message index records and the chunk index entry are
    those of the library (tested byte for byte); only the index entries, one
    pair of integers per message, are packed by one struct call per channel
    instead of two writes per message.
    """
    from rosbags.rosbag2.storage_mcap import (
        PendingChunk, write_record, write_string, write_uint32, write_uint64)
    chunk = st.chunk
    rec = BytesIO()
    write_uint64(rec, chunk.message_start_time)
    write_uint64(rec, chunk.message_end_time)
    write_uint64(rec, chunk.bio.tell())
    write_uint32(rec, 0)
    compressed = st.compressor(chunk.bio.getvalue())
    write_string(rec, st.compression)
    write_uint64(rec, len(compressed))
    rec.write(compressed)
    bio = st.bio
    chunk_start = bio.tell()
    write_record(bio, 0x06, rec)
    chunk_end = bio.tell()
    offsets = []
    for cid, entries in chunk.msgs.items():
        offsets.append((cid, bio.tell()))
        n = 16 * len(entries)
        bio.write(_INDEX_HEAD.pack(0x07, 6 + n, cid, n))
        bio.write(struct.pack('<%dQ' % (2 * len(entries)), *chain.from_iterable(entries)))
    rec = BytesIO()
    write_uint64(rec, chunk.message_start_time)
    write_uint64(rec, chunk.message_end_time)
    write_uint64(rec, chunk_start)
    write_uint64(rec, chunk_end - chunk_start)
    write_uint32(rec, len(offsets) * 10)
    for cid, offset in offsets:
        rec.write(_OFFSET.pack(cid, offset))
    write_uint64(rec, bio.tell() - chunk_end)
    write_string(rec, st.compression)
    write_uint64(rec, len(compressed))
    write_uint64(rec, chunk.bio.tell())
    st.chunks.append(rec)
    st.chunk = PendingChunk(2 ** 63 - 1, 0, BytesIO(), defaultdict(list))


def _appender(writer):
    """
    ``(append, append_tick)`` into the open rosbags ``writer``, or None.

    ``append(channel_id, log_time_ns, data)`` does per message exactly what
    ``Writer.write`` and its ``McapWriter.write`` do in the pinned rosbags
    (counts, time bounds, chunk index, the record, the chunk closed beyond
    1 MiB) with one struct pack for the record's header instead of a record
    built field by field, so the bag's bytes are the same (tested against the
    library's own write). ``append_tick(log_time_ns, records, cids, sizes)``
    does the same for the packed records of one tick (:func:`_tick_packer`),
    ``append_ticks(stamps, records, cids, sizes, width)`` for the records of
    whole ticks that fit in the open chunk (:func:`_tick_block_packer`), and
    ``room()`` is the number of bytes the open chunk still takes. None, and
    the library's write is used, when the writer is not that one.
    """
    from rosbags.rosbag2.enums import CompressionMode
    from rosbags.rosbag2.storage_mcap import McapWriter
    st = getattr(writer, 'storage', None)
    if type(st) is not McapWriter or writer.compression_mode == CompressionMode.MESSAGE:
        return None
    needed = ('chunk', 'chunks', 'channel_stats', 'message_start_time', 'message_end_time',
              'bio', 'compressor', 'compression')
    if not all(hasattr(st, a) for a in needed) or not all(
            hasattr(writer, a) for a in ('counts', 'min_timestamp', 'max_timestamp')):
        return None
    pack, stats, counts = _MESSAGE.pack, st.channel_stats, writer.counts

    def append(cid, t, data):
        if t < st.message_start_time:
            st.message_start_time = t
        if t > st.message_end_time:
            st.message_end_time = t
        stats[cid] += 1
        chunk = st.chunk
        if t < chunk.message_start_time:
            chunk.message_start_time = t
        if t > chunk.message_end_time:
            chunk.message_end_time = t
        bio = chunk.bio
        chunk.msgs[cid].append((t, bio.tell()))
        bio.write(pack(_MESSAGE_OP, _MESSAGE_FIXED + len(data), cid, 0, t, t))
        bio.write(data)
        if bio.tell() > _CHUNK_BYTES:
            _close_chunk(st)
        counts[cid] += 1
        if t < writer.min_timestamp:
            writer.min_timestamp = t
        if t > writer.max_timestamp:
            writer.max_timestamp = t

    def append_tick(t, records, cids, sizes):
        chunk = st.chunk
        bio = chunk.bio
        at = bio.tell()
        if at + len(records) > _CHUNK_BYTES:
            # A chunk closes within this tick: message by message, as the library does.
            view = memoryview(records)
            for cid, size in zip(cids, sizes):
                append(cid, t, view[_MESSAGE.size:size])
                view = view[size:]
            return
        index = chunk.msgs
        for cid, size in zip(cids, sizes):
            stats[cid] += 1
            counts[cid] += 1
            index[cid].append((t, at))
            at += size
        bio.write(records)
        widen(t, t, chunk)

    def widen(lo, hi, chunk):
        # The time bounds of the file, the chunk and the writer take [lo, hi] in.
        for obj in (st, chunk):
            if lo < obj.message_start_time:
                obj.message_start_time = lo
            if hi > obj.message_end_time:
                obj.message_end_time = hi
        if lo < writer.min_timestamp:
            writer.min_timestamp = lo
        if hi > writer.max_timestamp:
            writer.max_timestamp = hi

    def append_ticks(stamps, records, cids, sizes, width):
        # Whole ticks that all fit in the open chunk (the caller checks).
        m = len(stamps)
        bio = st.chunk.bio
        at = bio.tell()
        index = st.chunk.msgs
        starts = (at + width * np.arange(m, dtype=np.int64)).tolist()
        off = 0
        for cid, size in zip(cids, sizes):
            stats[cid] += m
            counts[cid] += m
            index[cid].extend(zip(stamps, [a + off for a in starts]))
            off += size
        bio.write(records)
        widen(min(stamps), max(stamps), st.chunk)

    def room():
        return _CHUNK_BYTES - st.chunk.bio.tell()
    return append, append_tick, append_ticks, room


class BagWriter:
    """
    Streams messages into a new rosbag2/MCAP bag (chunked, zstd-compressed).

    Parameters
    ----------
    path : str
        Bag directory; must not exist.
    observers : sequence of str
        The run's observers (decides the topic list).
    run : dict
        What the run was: ``config`` (the full configuration), ``source``
        (reference, graph or replay), ``observer`` and anything else worth keeping.
    """

    def __init__(self, path, observers, run):
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
        from rosbags.typesys import get_typestore, Stores
        check_bag_path(path)
        ts = get_typestore(Stores.ROS2_JAZZY)
        self.path = path
        self.lockstep = [t.name for t in msgs.topics(observers) if t.lockstep]
        self._w = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._w.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        run = dict(run, format=FORMAT)
        text = dump_yaml(run)
        self._w.set_custom_data('rosmotor', text)
        try:
            self._w.open()
        except Exception as e:  # noqa: B902 - rosbags raises several types here
            raise BagError('bag %s: cannot be created (%s)' % (path, e))
        try:
            with open(os.path.join(path, RUN_FILE), 'w', encoding='utf-8') as f:
                f.write(text)
        except OSError as e:
            # Nothing of the run is written yet: leave no half-made bag behind.
            w, self._w = self._w, None
            with suppress(Exception):
                w.abort()
            shutil.rmtree(path, ignore_errors=True)
            raise BagWriteError(path, e, 0, 'bag %s: cannot be written (%s); nothing '
                                'recorded' % (path, describe_os_error(e))) from None
        self.conn = {}
        for t in msgs.topics(observers):
            self.conn[t.name] = self._w.add_connection(
                t.name, t.msgtype, typestore=ts, offered_qos_profiles=[_qos(t.latched)])
        fast = _appender(self._w)
        self._append, self._append_tick, self._append_ticks, self._room = (
            fast if fast is not None else (None,) * 4)
        self._cid = {topic: c.id for topic, c in self.conn.items()}

    def write(self, topic, log_time_ns, data):
        """
        Append one serialised message.

        Raises
        ------
        BagWriteError
            When the file cannot be written (full disk, I/O error); the bag
            is then given up, unclosed, with everything written before it.
        """
        if self._w is None:
            raise BagError('bag %s: is closed' % self.path)
        try:
            if self._append is not None:
                self._append(self._cid[topic], log_time_ns, data)
            else:
                self._w.write(self.conn[topic], log_time_ns, data)
        except OSError as e:
            raise self._give_up(e) from None

    def tick_writer(self, layout):
        """
        ``write(log_time_ns, doubles)``: a tick's messages of one fixed layout at once, or None.

        Parameters
        ----------
        layout : list of tuple
            ``[(topic, shape), ...]`` (:func:`rosmotor.wire.msgs.lockstep_layout`).

        Returns
        -------
        callable or None
            ``write`` gives the bag what :meth:`write` of each message, in
            order, gives it (same bytes; tested); ``doubles`` are the
            messages' values in the layout's order. None where only
            :meth:`write` is available.
        """
        if self._append_tick is None:
            return None
        cids = [self._cid[topic] for topic, _ in layout]
        pack, sizes = _tick_packer([(c, shape) for c, (_, shape) in zip(cids, layout)])
        append_tick = self._append_tick

        def write(log_time_ns, doubles):
            if self._w is None:
                raise BagError('bag %s: is closed' % self.path)
            sec, nsec = divmod(log_time_ns, _NS)
            try:
                append_tick(log_time_ns, pack(log_time_ns, sec, nsec, doubles), cids, sizes)
            except OSError as e:
                raise self._give_up(e) from None
        return write

    def ticks_writer(self, layout):
        """
        ``write(stamps, doubles)``: many ticks of one fixed layout at once, or None.

        ``stamps`` are the ticks' log times [ns] (int64 array), ``doubles`` an
        array with one row of :meth:`tick_writer`'s values per tick. The bag
        gets the bytes :meth:`tick_writer`'s ``write`` gives it tick by tick
        (tested): whole ticks go in at once while they fit in the open chunk,
        and the tick that would overflow it goes in message by message, as
        the library would write it.
        """
        one = self.tick_writer(layout)
        if one is None:
            return None
        cids = [self._cid[topic] for topic, _ in layout]
        items = [(c, shape) for c, (_, shape) in zip(cids, layout)]
        pack, sizes = _tick_block_packer(items)
        width = sum(sizes)
        append_ticks, room = self._append_ticks, self._room

        def write(stamps, doubles):
            stamps = np.asarray(stamps, dtype=np.int64)
            i, m = 0, len(stamps)
            while i < m:
                if self._w is None:
                    raise BagError('bag %s: is closed' % self.path)
                fit = room() // width
                if fit <= 0:
                    one(int(stamps[i]), doubles[i].tolist())
                    i += 1
                    continue
                j = min(m, i + fit)
                try:
                    append_ticks(stamps[i:j].tolist(), pack(stamps[i:j], doubles[i:j]), cids,
                                 sizes, width)
                except OSError as e:
                    raise self._give_up(e) from None
                i = j
        return write

    def close(self):
        """
        Write the MCAP summary and metadata.yaml.

        Raises
        ------
        BagWriteError
            When they cannot be written; the bag is then left unclosed.
        """
        if self._w is not None:
            try:
                self._w.close()
            except OSError as e:
                raise self._give_up(e) from None
            self._w = None

    def _give_up(self, cause):
        w, self._w = self._w, None
        # Close the file without its summary: what reached the disk stays a readable
        # MCAP stream (rosmotor bag info scans it).
        with suppress(Exception):
            w.abort()
        name = WRITE_ERROR_MARKER
        if cause.errno in errno.errorcode:
            name += '.' + errno.errorcode[cause.errno]
        with suppress(OSError):
            with open(os.path.join(self.path, name), 'w', encoding='utf-8') as f:
                f.write(describe_os_error(cause) + '\n')
        readable = 0
        files = sorted(glob.glob(os.path.join(glob.escape(self.path), '*.mcap')))
        if files:
            counts = scan_stream(files[0])[0]
            readable = min((counts.get(t, 0) for t in self.lockstep), default=0)
        return BagWriteError(self.path, cause, readable)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def bag_holds(path, observers):
    """
    What a bag holds, read as ``bag info`` reads it: ``(closed, complete ticks)``.

    A closed bag is counted from its metadata.yaml, an unclosed one by scanning
    its MCAP stream up to the first unreadable record.
    """
    lockstep = [t.name for t in msgs.topics(observers) if t.lockstep
                and not t.name.endswith(('/estimate', '/parameters'))]
    meta = os.path.join(path, 'metadata.yaml')
    counts = None
    closed = os.path.isfile(meta)
    if closed:
        try:
            with open(meta, encoding='utf-8') as f:
                info = yaml.safe_load(f)['rosbag2_bagfile_information']
            counts = {t['topic_metadata']['name']: t['message_count']
                      for t in info['topics_with_message_count']}
        except (OSError, yaml.YAMLError, KeyError, TypeError):
            closed = False
    if counts is None:
        files = sorted(glob.glob(os.path.join(glob.escape(path), '*.mcap')))
        if not files:
            return False, 0
        counts = scan_stream(files[0])[0]
    return closed, min((counts.get(t, 0) for t in lockstep), default=0)


def _reader(path):
    from rosbags.rosbag2 import Reader
    if not os.path.exists(path):
        raise BagError('bag %s: no such file or directory' % path)
    if not os.path.isdir(path):
        raise BagError('bag %s: not a rosbag2 directory (expected metadata.yaml and .mcap)'
                       % path)
    if not os.path.isfile(os.path.join(path, 'metadata.yaml')):
        raise BagError('bag %s: no metadata.yaml (not a rosbag2 bag, or a bag that was not '
                       'closed: recorder killed or stopped by a write error; `rosmotor bag '
                       'info` shows what is readable)' % path)
    try:
        r = Reader(path)
        r.open()
    except Exception as e:  # noqa: B902 - rosbags raises many types for broken bags
        err = BagError('bag %s: unreadable (%s; `rosmotor bag info` shows what is readable)'
                       % (path, e))
        err.reason = str(e)
        raise err
    return r


def run_info(path):
    """
    The run description stored in a bag (configuration, source, observer).
    """
    text = None
    side = os.path.join(path, RUN_FILE)
    if os.path.isfile(side):
        with open(side, encoding='utf-8') as f:
            text = f.read()
    else:
        _reader(path).close()     # a readable rosbag2 bag, else BagError
        with open(os.path.join(path, 'metadata.yaml'), encoding='utf-8') as f:
            meta = yaml.safe_load(f)
        info = meta.get('rosbag2_bagfile_information') if isinstance(meta, dict) else None
        text = ((info or {}).get('custom_data') or {}).get('rosmotor')
    if not text:
        raise BagError('bag %s: not a rosmotor bag (no run description)' % path)
    try:
        run = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise BagError('bag %s: run description is malformed (%s)' % (path, e))
    if not isinstance(run, dict) or run.get('format') != FORMAT or 'config' not in run:
        raise BagError('bag %s: not a rosmotor bag (unknown run description)' % path)
    return run


class Messages(Sequence):
    """
    The messages of one topic, ``(log_time_ns, bytes)`` in log-time order, kept packed.

    A sequence like the list :func:`read_raw` gives (equal to it, item for
    item), held as one array of log times and one buffer of the payloads end
    to end, so a topic of a million messages is three arrays, not a million
    objects.

    Parameters
    ----------
    times : numpy.ndarray
        Log times [ns], int64.
    data : numpy.ndarray
        The payloads one after the other, uint8.
    bounds : numpy.ndarray
        ``len(times) + 1`` int64 offsets in ``data``: message i is
        ``data[bounds[i]:bounds[i + 1]]``.
    """

    __slots__ = ('times', 'data', 'bounds')

    def __init__(self, times, data, bounds):
        self.times, self.data, self.bounds = times, data, bounds

    @classmethod
    def of(cls, items):
        """
        The packed form of ``[(log_time_ns, bytes), ...]``.
        """
        items = list(items)
        sizes = np.fromiter((len(d) for _, d in items), dtype=np.int64, count=len(items))
        return cls(np.fromiter((t for t, _ in items), dtype=np.int64, count=len(items)),
                   np.frombuffer(b''.join(d for _, d in items), dtype=np.uint8),
                   np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64))

    def __len__(self):
        return len(self.times)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(len(self)))]
        t = int(self.times[i])     # IndexError beyond the end, as a list
        i = i % len(self)
        return t, self.data[self.bounds[i]:self.bounds[i + 1]].tobytes()

    def __iter__(self):
        blob = self.data.tobytes()
        b = self.bounds.tolist()
        return zip(self.times.tolist(), (blob[b[k]:b[k + 1]] for k in range(len(self))))

    def __eq__(self, other):
        if isinstance(other, Messages):
            return (np.array_equal(self.times, other.times)
                    and np.array_equal(self.bounds - self.bounds[0],
                                       other.bounds - other.bounds[0])
                    and np.array_equal(self.data[self.bounds[0]:self.bounds[-1]],
                                       other.data[other.bounds[0]:other.bounds[-1]]))
        if isinstance(other, (list, tuple)):
            return list(self) == list(other)
        return NotImplemented

    __hash__ = None

    def __repr__(self):
        return 'Messages(%d)' % len(self)


def _storage_conns(r, conns):
    """
    ``{storage channel id: topic}`` of the MCAP channels ``r.messages(conns)`` reads.

    The pinned rosbags' DirectoryReader matching of the bag's topics to the
    file's channels (topic, type, QoS and digest).
    """
    storage = r.storage.storages[0]
    out = {}
    for x in storage.connections:
        for y in conns:
            if y.topic == x.topic and y.msgtype == x.msgtype and y.ext == x.ext and (
                    not x.digest or not y.digest or y.digest == x.digest):
                out[x.id] = y.topic
                break
    return out


def _message_index(st, chunk):
    """
    ``(channel ids, log times, offsets)`` of a chunk's message index records, or None.
    """
    from rosbags.rosbag2.storage_mcap import read_exact
    st.bio.seek(chunk.chunk_start_offset + chunk.chunk_length)
    region = read_exact(st.bio, chunk.message_index_length)
    cids, entries, pos = [], [], 0
    while pos < len(region):
        op, length, cid, n = _INDEX_HEAD.unpack_from(region, pos)
        if op != 0x07 or length != 6 + n or n % 16 or pos + 9 + length > len(region):
            return None
        e = np.frombuffer(region, dtype='<u8', count=n // 8, offset=pos + 15).reshape(-1, 2)
        cids.append(np.full(len(e), cid, dtype=np.int64))
        entries.append(e)
        pos += 9 + length
    if not entries:
        return None
    e = np.concatenate(entries)
    return np.concatenate(cids), e[:, 0], e[:, 1]


#: The bytes of a message record read to check it: opcode, length, channel id, log time.
_HEAD_BYTES = np.r_[0:11, 15:23]


def _other_records(raw, a, b):
    """
    True when ``raw[a:b]`` is whole records none of which is a message (schemas, channels).
    """
    while a < b:
        if raw[a] == _MESSAGE_OP or a + 9 > b:
            return False
        a += 9 + struct.unpack_from('<Q', raw, a + 1)[0]
    return a == b


def _chunk_messages(st, chunk, wanted):
    """
    The messages of one MCAP chunk that rosbags' reader yields, found through its index.

    Returns
    -------
    list or None
        ``[(topic number, log times, payload sizes, payloads end to end), ...]``
        (the numbers of ``wanted``), each topic's messages in record order;
        None when the index does not describe every message record of the
        chunk (then the library reads the bag).
    """
    from rosbags.rosbag2.storage_mcap import decompress, deserialize_uint32, read_exact
    index = _message_index(st, chunk)
    if index is None:
        return None
    bio = st.bio
    bio.seek(chunk.chunk_start_offset + 9 + 24)
    crc = deserialize_uint32(read_exact(bio, 4))[0]
    bio.seek(chunk.chunk_start_offset + 9 + 40 + len(chunk.compression))
    raw = decompress(read_exact(bio, chunk.compressed_size), chunk.compression,
                     chunk.uncompressed_size, crc)
    size = len(raw)
    buf = np.frombuffer(raw, dtype=np.uint8)
    cids, times, offs = index
    order = np.argsort(offs, kind='stable')
    cids, times, offs = cids[order], times[order], offs[order]
    # Every message record of the chunk must be indexed and the records must follow one
    # another to the chunk's end, as a scan of the chunk (what rosbags does) finds them.
    if size < _MESSAGE.size or offs[-1] > size - _MESSAGE.size:
        return None
    o = offs.astype(np.int64)
    head = buf[o[:, None] + _HEAD_BYTES]
    length = np.ascontiguousarray(head[:, 1:9]).view('<u8')[:, 0]
    if (head[:, 0] != _MESSAGE_OP).any() or (length < _MESSAGE_FIXED).any() or \
            (length > size).any():
        return None
    ends = o + 9 + length.astype(np.int64)
    gap_start, gap_end = np.r_[0, ends], np.r_[o, size]
    for a, b in zip(gap_start[gap_start != gap_end], gap_end[gap_start != gap_end]):
        if not _other_records(raw, int(a), int(b)):
            return None
    if (np.ascontiguousarray(head[:, 9:11]).view('<u2')[:, 0] != cids).any() or \
            (np.ascontiguousarray(head[:, 11:19]).view('<u8')[:, 0] != times).any():
        return None
    number = np.full(int(cids.max()) + 1, -1, dtype=np.int64)
    for cid, k in wanted.items():
        if cid < len(number):
            number[cid] = k
    topic = number[cids]
    keep = (topic >= 0) & (times >= chunk.message_start_time) & \
        (times < chunk.message_end_time + 1)
    by = np.flatnonzero(keep)
    by = by[np.argsort(topic[by], kind='stable')]
    topic = topic[by]
    cut = np.flatnonzero(np.r_[True, topic[1:] != topic[:-1], True])
    out = []
    for a, b in zip(cut[:-1], cut[1:]):
        k = by[a:b]
        sizes = (length[k] - _MESSAGE_FIXED).astype(np.int64)
        out.append((int(topic[a]), times[k], sizes, _cut(buf, o[k] + _MESSAGE.size, sizes)))
    return out


def _cut(buf, starts, sizes):
    # A topic's messages in a chunk of a lockstep bag are one tick apart: one strided copy.
    n, size = len(starts), int(sizes[0])
    if n > 1 and (sizes == size).all():
        step = np.diff(starts)
        if (step == step[0]).all() and step[0] >= size:
            rows = np.lib.stride_tricks.as_strided(buf[starts[0]:], (n, size),
                                                   (int(step[0]), 1), writeable=False)
            return np.ascontiguousarray(rows).reshape(-1)
    return msgs.gather(buf, starts, sizes)


def _read_indexed(r, conns):
    """
    What ``r.messages(conns)`` yields, per topic, read a chunk at a time with numpy.

    The pinned rosbags reads an MCAP bag chunk by chunk, each chunk's messages
    sorted by log time, the chunks merged by log time (ties: the earlier
    chunk first), one Python object per message. Here each chunk's message
    records are located through the chunk's message index, checked to be
    every message record of the chunk (the others, schemas and channels, it
    skips as the library does), and each topic's payloads are cut out at once
    (one strided copy when they are evenly spaced, as a lockstep topic's are);
    a stable sort by log time of each topic gives the library's order.
    Tested against the library's reading.

    Returns
    -------
    dict or None
        ``{topic: Messages}``; None when the bag is not a single chunked,
        indexed MCAP file of the expected reader (then the library reads it).
    """
    from rosbags.rosbag2.reader import DirectoryReader
    from rosbags.rosbag2.storage_mcap import McapReader
    d = r.storage
    if type(d) is not DirectoryReader or len(d.storages) != 1 or \
            d.metadata.compression_mode == 'message':
        return None
    st = d.storages[0]
    if type(st) is not McapReader or st.bio is None or not st.chunks:
        return None
    chans = _storage_conns(r, conns)
    names = sorted(set(chans.values()))
    wanted = {cid: names.index(topic) for cid, topic in chans.items()}
    chunks = sorted(st.chunks, key=lambda c: c.chunk_start_offset)
    starts = [c.chunk_start_offset for c in chunks]
    if len(set(starts)) != len(starts):
        return None
    parts = [[] for _ in names]
    for chunk in chunks:
        if not any(chunk.channel_count.get(cid, 0) for cid in wanted):
            continue
        got = _chunk_messages(st, chunk, wanted)
        if got is None:
            return None
        for k, times, sizes, data in got:
            parts[k].append((times, sizes, data))
    out = {}
    for k, topic in enumerate(names):
        if not parts[k]:
            out[topic] = Messages(np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.uint8),
                                  np.zeros(1, dtype=np.int64))
            continue
        times = np.concatenate([p[0] for p in parts[k]])
        if times.max() >= 2 ** 63:
            return None
        times = times.astype(np.int64)
        sizes = np.concatenate([p[1] for p in parts[k]])
        data = np.concatenate([p[2] for p in parts[k]])
        bounds = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        if (np.diff(times) < 0).any():
            # Out of log-time order in the file: the library's merge order.
            order = np.argsort(times, kind='stable')
            data = msgs.gather(data, bounds[:-1][order], sizes[order])
            times, sizes = times[order], sizes[order]
            bounds = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        out[topic] = Messages(times, data, bounds)
    return out


def read_messages(path, topics=None):
    """
    All messages of a bag: ``{topic: Messages}`` (see :class:`Messages`), in log-time order.

    What :func:`read_raw` gives, packed; a chunked, indexed MCAP bag (every
    rosmotor bag) is read a chunk at a time with numpy, any other through
    rosbags' reader message by message.

    Raises
    ------
    BagError
        When the bag or its message data is unreadable.
    """
    r = _reader(path)
    try:
        conns = [c for c in r.connections if topics is None or c.topic in topics]
        out = {c.topic: None for c in conns}
        if not conns:
            return {}
        fast = None
        with suppress(Exception):
            # Anything amiss (a broken file included) is left to the library, whose
            # reading is the reference, and whose errors are reported.
            fast = _read_indexed(r, conns)
        if fast is not None:
            return {topic: fast.get(topic) or Messages.of(()) for topic in out}
        lists = {topic: [] for topic in out}
        try:
            for conn, t, data in r.messages(connections=conns):
                lists[conn.topic].append((t, bytes(data)))
        except Exception as e:  # noqa: B902
            raise BagError('bag %s: unreadable message data (%s)' % (path, e))
        return {topic: Messages.of(v) for topic, v in lists.items()}
    finally:
        r.close()


def read_raw(path, topics=None):
    """
    All messages of a bag: ``{topic: [(log_time_ns, bytes), ...]}`` in log-time order.
    """
    return {topic: list(m) for topic, m in read_messages(path, topics).items()}


class Run:
    """
    A rosmotor bag as numpy arrays, one decoded series per topic.

    ``series(topic)`` returns a dict with ``t`` [s] and the JointState fields
    as 2-D arrays (``position``, ``velocity``, ``effort``; one column per
    element) plus ``frame_id`` (list).
    """

    def __init__(self, path):
        self.path = path
        self.info = run_info(path)
        self.config = self.info['config']
        self.raw = read_messages(path)
        self._cache = {}

    def series(self, topic):
        """
        Decoded messages of one JointState topic.
        """
        if topic not in self._cache:
            if topic not in self.raw:
                raise BagError('bag %s: has no topic %s' % (self.path, topic))
            rows = [msgs.decode_joint_state(d) for _, d in self.raw[topic]]
            out = {'t': np.array([m.stamp_ns for m in rows], dtype=np.int64) * 1e-9,
                   'stamp_ns': np.array([m.stamp_ns for m in rows], dtype=np.int64),
                   'frame_id': [m.frame_id for m in rows]}
            for field in ('position', 'velocity', 'effort'):
                vals = [getattr(m, field) for m in rows]
                width = max((len(v) for v in vals), default=0)
                out[field] = np.array([list(v) + [np.nan] * (width - len(v)) for v in vals],
                                      dtype=float).reshape(len(rows), width)
            self._cache[topic] = out
        return self._cache[topic]

    def strings(self, topic):
        """
        ``[(log_time_ns, text), ...]`` of a std_msgs/String topic.
        """
        return [(t, msgs.decode_string(d)) for t, d in self.raw.get(topic, [])]
