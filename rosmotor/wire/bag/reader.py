"""
Reading rosmotor bags: the run description, the messages, and what an unclosed bag holds.
"""
from contextlib import suppress
import glob
import os
from typing import Optional, Sequence

import numpy as np
import yaml

from rosmotor.wire import msgs
from rosmotor.wire.bag.base import BagError, FAILED, FORMAT, RUN_FILE
from rosmotor.wire.bag.packed import Messages, read_indexed


def scan_stream(mcap_path):
    """
    Count the readable messages of an MCAP file, tolerating a truncated tail.

    Reads the record stream from the start (no summary, no index needed),
    checking each chunk's CRC: the count stops before a damaged chunk.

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
            for rec in StreamReader(f, validate_crcs=True).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    topic = channels.get(rec.channel_id, '?')
                    counts[topic] = counts.get(topic, 0) + 1
                    last[topic] = rec.log_time
        except Exception as e:  # noqa: B902 - any decode error ends the readable part
            problem = type(e).__name__ + (': %s' % e if str(e) else ' (truncated)')
    return counts, last, problem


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


def failed_bag(path: str, observers: Sequence[str]) -> Optional[int]:
    """
    The complete ticks of a closed bag marked failed, or None for any other bag.
    """
    try:
        if not run_info(path).get(FAILED):
            return None
    except (BagError, OSError):
        return None
    closed, n = bag_holds(path, observers)
    return n if closed else None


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


def read_messages(path, topics=None):
    """
    All messages of a bag: ``{topic: Messages}`` (see :class:`Messages`), in log-time order.

    What :func:`read_raw` gives, packed; a chunked, indexed MCAP bag (every
    rosmotor bag) is read a chunk at a time with numpy, any other through
    rosbags' reader message by message.

    Raises
    ------
    BagError
        When the bag or its message data is unreadable, or a chunk fails its CRC check.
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
            # reading is the reference, and whose errors are reported. A chunk that fails
            # its CRC (mcapfile.CrcError) is too: rosbags checks the CRC as well, and
            # refuses the chunk rather than decode it.
            if len({c.topic for c in conns}) == len(conns):
                fast = read_indexed(path, set(out))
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
