"""
rosmotor bags: rosbag2 directories with MCAP storage, written and read with rosbags.

Every bag holds the run's full configuration twice: in metadata.yaml's
``custom_data`` (written on close) and in ``rosmotor_run.yaml`` beside the
MCAP file (written on open, so it survives a killed recorder).
"""
import os

import numpy as np
import yaml

from rosmotor import msgs
from rosmotor.config import dump_yaml

RUN_FILE = 'rosmotor_run.yaml'
FORMAT = 'rosmotor-bag-1'


class BagError(RuntimeError):
    """
    A bag that cannot be written or read; the message names the file and the problem.
    """


def _qos(latched):
    # What the nodes offer (rosmotor.nodes.base): reliable and transient-local, depth
    # 1000 on lockstep topics and 1 on the latched one; `ros2 bag play` honours it.
    from rosbags.interfaces import (
        Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime)
    # rosbag2 (Jazzy) writes an infinite duration like this.
    inf = QosTime(9223372036, 854775807)
    return Qos(QosHistory.KEEP_LAST, 1 if latched else 1000, QosReliability.RELIABLE,
               QosDurability.TRANSIENT_LOCAL, inf, inf, QosLiveliness.AUTOMATIC, inf, False)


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
        if os.path.exists(path):
            raise BagError('bag %s: already exists (choose a new directory)' % path)
        parent = os.path.dirname(os.path.abspath(path))
        if not os.path.isdir(parent):
            raise BagError('bag %s: parent directory %s does not exist' % (path, parent))
        ts = get_typestore(Stores.ROS2_JAZZY)
        self.path = path
        self._w = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._w.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        run = dict(run, format=FORMAT)
        text = dump_yaml(run)
        self._w.set_custom_data('rosmotor', text)
        try:
            self._w.open()
        except Exception as e:  # noqa: B902 - rosbags raises several types here
            raise BagError('bag %s: cannot be created (%s)' % (path, e))
        with open(os.path.join(path, RUN_FILE), 'w', encoding='utf-8') as f:
            f.write(text)
        self.conn = {}
        for t in msgs.topics(observers):
            self.conn[t.name] = self._w.add_connection(
                t.name, t.msgtype, typestore=ts, offered_qos_profiles=[_qos(t.latched)])

    def write(self, topic, log_time_ns, data):
        """
        Append one serialised message.
        """
        self._w.write(self.conn[topic], log_time_ns, data)

    def close(self):
        """
        Write the MCAP summary and metadata.yaml.
        """
        if self._w is not None:
            self._w.close()
            self._w = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _reader(path):
    from rosbags.rosbag2 import Reader
    if not os.path.exists(path):
        raise BagError('bag %s: no such file or directory' % path)
    if not os.path.isdir(path):
        raise BagError('bag %s: not a rosbag2 directory (expected metadata.yaml and .mcap)'
                       % path)
    if not os.path.isfile(os.path.join(path, 'metadata.yaml')):
        raise BagError('bag %s: no metadata.yaml (not a rosbag2 bag, or a recorder that was '
                       'killed before closing it: `rosmotor bag info` shows what is readable)'
                       % path)
    try:
        r = Reader(path)
        r.open()
    except Exception as e:  # noqa: B902 - rosbags raises many types for broken bags
        raise BagError('bag %s: unreadable (%s)' % (path, e))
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


def read_raw(path, topics=None):
    """
    All messages of a bag: ``{topic: [(log_time_ns, bytes), ...]}`` in log-time order.
    """
    r = _reader(path)
    out = {}
    try:
        conns = [c for c in r.connections if topics is None or c.topic in topics]
        for c in r.connections:
            if topics is None or c.topic in topics:
                out.setdefault(c.topic, [])
        for conn, t, data in r.messages(connections=conns):
            out[conn.topic].append((t, bytes(data)))
    except Exception as e:  # noqa: B902
        raise BagError('bag %s: unreadable message data (%s)' % (path, e))
    finally:
        r.close()
    return out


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
        self.raw = read_raw(path)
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
