"""
The packed reading of a rosmotor bag: each MCAP chunk's messages cut out at once with numpy.
"""
from collections.abc import Sequence
import os
import struct
from typing import Callable, Dict

import numpy as np
import yaml

from rosmotor.wire import mcapfile, msgs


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


def decompressors() -> Dict[str, Callable[[bytes, int], bytes]]:
    """
    ``{compression: decompress(data, uncompressed_size)}`` of the compressions bags use.
    """
    from backports import zstd
    return {'zstd': lambda data, size: zstd.decompress(data)}


#: The bytes of a message record read to check it: opcode, length, channel id, log time.
_HEAD_BYTES = np.r_[0:11, 15:23]


def _other_records(raw, a, b):
    """
    True when ``raw[a:b]`` is whole records none of which is a message (schemas, channels).
    """
    while a < b:
        if raw[a] == mcapfile.OP_MESSAGE or a + 9 > b:
            return False
        a += 9 + struct.unpack_from('<Q', raw, a + 1)[0]
    return a == b


def _chunk_messages(f, chunk, wanted):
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
    index = mcapfile.message_index(f, chunk)
    if index is None:
        return None
    raw = mcapfile.chunk_records(f, chunk, decompressors())
    size = len(raw)
    buf = np.frombuffer(raw, dtype=np.uint8)
    cids, times, offs = index
    order = np.argsort(offs, kind='stable')
    cids, times, offs = cids[order], times[order], offs[order]
    # Every message record of the chunk must be indexed and the records must follow one
    # another to the chunk's end, as a scan of the chunk (what rosbags does) finds them.
    head_size = mcapfile.MESSAGE_HEAD.size
    if size < head_size or offs[-1] > size - head_size:
        return None
    o = offs.astype(np.int64)
    head = buf[o[:, None] + _HEAD_BYTES]
    length = np.ascontiguousarray(head[:, 1:9]).view('<u8')[:, 0]
    if (head[:, 0] != mcapfile.OP_MESSAGE).any() or (length < mcapfile.MESSAGE_FIXED).any() \
            or (length > size).any():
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
    keep = (topic >= 0) & (times >= chunk.start_time) & (times < chunk.end_time + 1)
    by = np.flatnonzero(keep)
    by = by[np.argsort(topic[by], kind='stable')]
    topic = topic[by]
    cut = np.flatnonzero(np.r_[True, topic[1:] != topic[:-1], True])
    out = []
    for a, b in zip(cut[:-1], cut[1:]):
        k = by[a:b]
        sizes = (length[k] - mcapfile.MESSAGE_FIXED).astype(np.int64)
        out.append((int(topic[a]), times[k], sizes, _cut(buf, o[k] + head_size, sizes)))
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


_SAFE_LOADER = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)


def _mcap_of(path):
    """
    The one MCAP file of a rosbag2 bag whose metadata.yaml names it, or None.
    """
    with open(os.path.join(path, 'metadata.yaml'), encoding='utf-8') as f:
        # libyaml's safe loader where PyYAML has it: the same data, a tenth of the time.
        info = yaml.load(f, Loader=_SAFE_LOADER)['rosbag2_bagfile_information']
    files = info.get('relative_file_paths') or []
    if info.get('storage_identifier') != 'mcap' or len(files) != 1 or \
            info.get('compression_mode') or info.get('compression_format'):
        return None
    return os.path.join(path, os.path.basename(files[0]))


def read_indexed(path, topics):
    """
    What rosbags' reader yields of ``topics``, per topic, read a chunk at a time with numpy.

    rosbags reads an MCAP bag chunk by chunk, each chunk's messages sorted
    by log time, the chunks merged by log time (ties: the earlier chunk
    first), one Python object per message. Here the file's summary
    (:func:`rosmotor.wire.mcapfile.read_summary`) gives its chunks; each
    chunk's message records are located through the chunk's message index,
    checked to be every message record of the chunk (the others, schemas and
    channels, it skips as the library does), and each topic's payloads are
    cut out at once (one strided copy when they are evenly spaced, as a
    lockstep topic's are); a stable sort by log time of each topic gives the
    library's order. Tested against the library's reading.

    Returns
    -------
    dict or None
        ``{topic: Messages}``; None when the bag is not a single chunked,
        indexed MCAP file with one channel per topic, or anything in it is
        not as expected (then the library reads it).
    """
    name = _mcap_of(path)
    if name is None:
        return None
    with open(name, 'rb') as f:
        summary = mcapfile.read_summary(f)
        if not summary.chunks:
            return None
        chans = {cid: t for cid, t in summary.channels.items() if t in topics}
        if len(set(chans.values())) != len(chans):
            return None
        names = sorted(set(chans.values()))
        wanted = {cid: names.index(topic) for cid, topic in chans.items()}
        chunks = sorted(summary.chunks, key=lambda c: c.offset)
        starts = [c.offset for c in chunks]
        if len(set(starts)) != len(starts):
            return None
        parts = [[] for _ in names]
        for chunk in chunks:
            if not any(cid in chunk.index_offsets for cid in wanted):
                continue
            got = _chunk_messages(f, chunk, wanted)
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
