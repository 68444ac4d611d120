"""
Writing rosmotor bags: :class:`BagWriter`, on the MCAP writer of :mod:`rosmotor.wire.mcapfile`.
"""
from collections.abc import Sequence
from contextlib import suppress
import errno
import functools
import glob
from io import StringIO
import os
import shutil
from typing import Any, Callable, Dict, Optional

import numpy as np

from rosmotor import __version__
from rosmotor.config import dump_yaml
from rosmotor.wire import mcapfile, msgs
from rosmotor.wire.bag.base import (
    BagError, BagWriteError, describe_failure, describe_os_error, FAILED, FORMAT, Layout,
    RUN_FILE, WRITE_ERROR_MARKER)
from rosmotor.wire.bag.lock import check_bag_path, reserve_bag
from rosmotor.wire.bag.reader import scan_stream

_NS = 1000000000


def _qos(latched):
    # What the nodes offer (rosmotor.nodes.base): reliable and transient-local, depth
    # 1000 on lockstep topics and 1 on the latched one; `ros2 bag play` honours it.
    # rosbag2 (Jazzy) writes an infinite duration like this.
    inf = {'sec': 9223372036, 'nsec': 854775807}
    return {'history': 'keep_last', 'depth': 1 if latched else 1000,
            'reliability': 'reliable', 'durability': 'transient_local',
            'deadline': dict(inf), 'lifespan': dict(inf), 'liveliness': 'automatic',
            'liveliness_lease_duration': dict(inf), 'avoid_ros_namespace_conventions': False}


@functools.lru_cache(maxsize=None)
def _qos_yaml(latched: bool) -> str:
    # A channel's offered_qos_profiles, the same for every channel of a kind.
    return _yaml([_qos(latched)]).strip()


def _yaml(data):
    # rosbag2's YAML as rosbags writes it (ruamel's safe dumper, block style), so the
    # bags' bytes do not depend on which library wrote them.
    from ruamel.yaml import YAML
    y = YAML(typ='safe')
    y.default_flow_style = False
    out = StringIO()
    y.dump(data, out)
    return out.getvalue()


#: The MCAP header's library field: who wrote the bag.
LIBRARY = 'rosmotor-' + __version__


class _TickPacker:
    """
    The MCAP message records of many ticks of one layout at once, with numpy.

    A template holds one tick's records with zero values; each tick is the
    template with its log times, header stamps and doubles written in, at the
    offsets the message layouts (:class:`rosmotor.wire.msgs.Shape`) give.

    Parameters
    ----------
    items : list of tuple
        ``(channel_id, shape)`` per message, ``shape`` a Shape or None for a Clock.
    """

    def __init__(self, items):
        recs, self.sizes, times, heads, doubles = [], [], [], [], []
        at = 0
        for cid, shape in items:
            if shape is None:
                data, offsets = msgs.encode_clock(0), ()
            else:
                data = shape.encode(0, *[(0.0,) * k for k in shape.n])
                offsets = shape.double_offsets
            recs.append(mcapfile.MESSAGE_HEAD.pack(mcapfile.OP_MESSAGE,
                                                   mcapfile.MESSAGE_FIXED + len(data), cid, 0,
                                                   0, 0) + data)
            times.append(at + mcapfile.LOG_TIME_AT)
            body = at + mcapfile.MESSAGE_HEAD.size
            heads.append(body + msgs.STAMP_AT)
            doubles += [body + o for o in offsets]
            self.sizes.append(len(recs[-1]))
            at += len(recs[-1])
        self.template = np.frombuffer(b''.join(recs), dtype=np.uint8)
        self.width = at
        self.times, self.heads = times, heads
        # Runs of doubles that lie end to end, each written with one copy.
        self.runs = []
        for j, off in enumerate(doubles):
            if self.runs and self.runs[-1][0] + 8 * self.runs[-1][2] == off:
                self.runs[-1][2] += 1
            else:
                self.runs.append([off, j, 1])
        self.n = len(doubles)

    def pack(self, stamps, values):
        """
        The records of ``len(stamps)`` ticks, tick i stamped ``stamps[i]`` with ``values[i]``.

        One uint8 array, tick after tick (no copy to bytes: the writer appends it).
        """
        m = len(stamps)
        buf = np.empty((m, self.width), dtype=np.uint8)
        buf[:] = self.template
        stamps = np.asarray(stamps, dtype=np.int64)
        both = np.empty((m, 2), dtype='<u8')    # log time and publish time
        both[:, 0] = stamps
        both[:, 1] = stamps
        both = both.view(np.uint8)
        head = np.empty((m, 2), dtype='<i4')    # the header's sec and nsec
        head[:, 0], head[:, 1] = np.divmod(stamps, _NS)
        head = head.view(np.uint8)
        for off in self.times:
            buf[:, off:off + 16] = both
        for off in self.heads:
            buf[:, off:off + 8] = head
        values = np.ascontiguousarray(values, dtype='<f8').reshape(m, self.n).view(np.uint8)
        for off, j, k in self.runs:
            buf[:, off:off + 8 * k] = values[:, 8 * j:8 * (j + k)]
        return buf.reshape(-1)


class BagWriter:
    """
    Streams messages into a new rosbag2/MCAP bag (chunked, zstd-compressed).

    The MCAP file is written by :class:`rosmotor.wire.mcapfile.ChunkWriter`
    and metadata.yaml on close, as rosbags' writer writes them, but signed
    by rosmotor (:data:`LIBRARY`) and with every CRC of the MCAP file
    written (tested). The bag path is reserved (:func:`reserve_bag`) for
    the writer's life.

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

    def __init__(self, path: str, observers: Sequence[str], run: Dict[str, Any]):
        from backports import zstd
        from rosbags.typesys import get_typestore, Stores
        self.path = path
        self._w = None
        self._lease = reserve_bag(path, handed_over=True)
        try:
            check_bag_path(path)
            try:
                os.mkdir(path, 0o755)
            except OSError as e:
                raise BagError('bag %s: cannot be created (%s)' % (path, describe_os_error(e)))
        except BaseException:
            self._lease.release()
            raise
        self.lockstep = [t.name for t in msgs.topics(observers) if t.lockstep]
        self.run = dict(run, format=FORMAT)
        self.mcap_name = os.path.basename(os.path.normpath(path)) + '.mcap'
        try:
            f = open(os.path.join(path, self.mcap_name), 'xb')
            try:
                self._w = mcapfile.ChunkWriter(f, 'ros2', LIBRARY, 'zstd', zstd.compress)
                with open(os.path.join(path, RUN_FILE), 'w', encoding='utf-8') as run_file:
                    run_file.write(dump_yaml(self.run))
            except BaseException:
                f.close()
                raise
        except OSError as e:
            # Nothing of the run is written yet: leave no half-made bag behind.
            self._w = None
            shutil.rmtree(path, ignore_errors=True)
            self._lease.release()
            raise BagWriteError(path, e, 0, 'bag %s: cannot be written (%s); nothing '
                                'recorded' % (path, describe_os_error(e))) from None
        ts = get_typestore(Stores.ROS2_JAZZY)
        self.topics = msgs.topics(observers)
        self._cid, schemas = {}, {}
        for cid, t in enumerate(self.topics, 1):
            if t.msgtype not in schemas:
                msgdef, _ = ts.generate_msgdef(t.msgtype, ros_version=2)
                schemas[t.msgtype] = (len(schemas) + 1, ts.hash_rihs01(t.msgtype))
                idl = msgdef.startswith('=' * 80 + '\nIDL: ')
                self._w.add_schema(schemas[t.msgtype][0], t.msgtype,
                                   'ros2idl' if idl else 'ros2msg', msgdef.encode('utf-8'))
            self._w.add_channel(cid, schemas[t.msgtype][0], t.name, 'cdr', [
                ('offered_qos_profiles', _qos_yaml(t.latched))])
            self._cid[t.name] = cid
        self._digest = {t.name: schemas[t.msgtype][1] for t in self.topics}

    @property
    def closed(self) -> bool:
        """
        True once the bag is closed (or given up).
        """
        return self._w is None

    def set_run(self, key: str, value: Any) -> None:
        """
        Change one entry of the run description while the bag is open (and on disk now).
        """
        self.run[key] = value
        self._rewrite_run_file()

    def _rewrite_run_file(self):
        name = os.path.join(self.path, RUN_FILE)
        with open(name + '.tmp', 'w', encoding='utf-8') as f:
            f.write(dump_yaml(self.run))
        os.replace(name + '.tmp', name)

    def _open(self):
        if self._w is None:
            raise BagError('bag %s: is closed' % self.path)
        return self._w

    def write(self, topic: str, log_time_ns: int, data: bytes) -> None:
        """
        Append one serialised message.

        Raises
        ------
        BagWriteError
            When the file cannot be written (full disk, I/O error); the bag
            is then given up, unclosed, with everything written before it.
        """
        w = self._open()
        try:
            w.write(self._cid[topic], log_time_ns, data)
        except OSError as e:
            raise self._give_up(e) from None

    def tick_writer(self, layout: Layout) -> Callable[[int, Sequence[float]], None]:
        """
        ``write(log_time_ns, doubles)``: a tick's messages of one fixed layout at once.

        Parameters
        ----------
        layout : list of tuple
            ``[(topic, shape), ...]`` (:func:`rosmotor.wire.msgs.lockstep_layout`).

        Returns
        -------
        callable
            ``write`` gives the bag what :meth:`write` of each message, in
            order, gives it (same bytes; tested); ``doubles`` are the
            messages' values in the layout's order.
        """
        many = self._packed_writer(layout)

        def write(log_time_ns, doubles):
            many(np.array([log_time_ns], dtype=np.int64), np.asarray([doubles], dtype=float))
        return write

    def ticks_writer(self, layout: Layout) -> Callable[[Any, Any], None]:
        """
        ``write(stamps, doubles)``: many ticks of one fixed layout at once.

        ``stamps`` are the ticks' log times [ns] (int64 array), ``doubles`` an
        array with one row of :meth:`tick_writer`'s values per tick. The bag
        gets the bytes :meth:`write` of each message gives it (tested).
        """
        return self._packed_writer(layout)

    def _packed_writer(self, layout):
        cids = [self._cid[topic] for topic, _ in layout]
        packer = _TickPacker([(c, shape) for c, (_, shape) in zip(cids, layout)])

        def write(stamps, doubles):
            w = self._open()
            if not len(stamps):
                return
            try:
                w.write_ticks(stamps, packer.pack(stamps, doubles), cids, packer.sizes)
            except OSError as e:
                raise self._give_up(e) from None
        return write

    def close(self, failed: Optional[str] = None) -> None:
        """
        Write the MCAP summary and metadata.yaml.

        Parameters
        ----------
        failed : str or None
            Why the run failed: the bag is then closed marked failed
            (``failed`` in its run description and metadata.yaml's
            custom_data), with every message written before.

        Raises
        ------
        BagWriteError
            When they cannot be written; the bag is then left unclosed.
        """
        if self._w is None:
            return
        if failed is not None:
            self.run[FAILED] = str(failed)
        text = dump_yaml(self.run)
        info = self._metadata(text)
        try:
            self._w.finish([('rosbag2', [('serialized_metadata',
                                          _yaml(info['rosbag2_bagfile_information']).strip())])])
            self._w.f.close()
            if failed is not None:
                self._rewrite_run_file()
            meta = os.path.join(self.path, 'metadata.yaml')
            with open(meta + '.tmp', 'w', encoding='utf-8') as f:
                f.write(_yaml(info))
            os.replace(meta + '.tmp', meta)
        except OSError as e:
            raise self._give_up(e) from None
        self._w = None
        self._lease.release()

    def _metadata(self, text):
        # metadata.yaml as rosbag2 (version 9) lays it out, in rosbags' words.
        w = self._w
        duration = max(0, w.end - w.start)
        count = sum(w.counts.values())
        custom = {'rosmotor': text}
        if FAILED in self.run:
            custom['rosmotor_' + FAILED] = self.run[FAILED]
        return {'rosbag2_bagfile_information': {
            'version': 9, 'storage_identifier': 'mcap',
            'relative_file_paths': [self.mcap_name],
            'duration': {'nanoseconds': duration},
            'starting_time': {'nanoseconds_since_epoch': w.start},
            'message_count': count,
            'topics_with_message_count': [
                {'topic_metadata': {'name': t.name, 'type': t.msgtype,
                                    'serialization_format': 'cdr',
                                    'offered_qos_profiles': [_qos(t.latched)],
                                    'type_description_hash': self._digest[t.name]},
                 'message_count': w.counts[self._cid[t.name]]} for t in self.topics],
            'compression_format': '', 'compression_mode': '',
            'files': [{'path': self.mcap_name,
                       'starting_time': {'nanoseconds_since_epoch': w.start},
                       'duration': {'nanoseconds': duration}, 'message_count': count}],
            'custom_data': custom, 'ros_distro': 'rosbags'}}

    def _give_up(self, cause):
        w, self._w = self._w, None
        # Close the file without its summary: what reached the disk stays a readable
        # MCAP stream (rosmotor bag info scans it).
        with suppress(Exception):
            w.f.close()
        self._lease.release()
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

    def __exit__(self, kind, error, tb):
        # A run that raised closes its bag marked failed, keeping what it wrote; one the
        # user stopped (Ctrl-C, SIGTERM) is closed as it stands.
        failed = isinstance(error, Exception)
        self.close(failed=describe_failure(error) if failed else None)
