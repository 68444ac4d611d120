"""
rosmotor bags: rosbag2 directories with MCAP storage.

rosmotor writes them itself (:class:`BagWriter`, on the MCAP writer of
:mod:`rosmotor.wire.mcapfile`), byte for byte as rosbags' writer would, and
reads them with numpy through the MCAP summary, or with rosbags' reader
where a bag is not one rosmotor writes. Every bag holds the run's full
configuration twice: in metadata.yaml's ``custom_data`` (written on close)
and in ``rosmotor_run.yaml`` beside the MCAP file (written on open, so it
survives a killed recorder). A bag whose run failed is closed with
``failed`` in both.
"""
from collections.abc import Sequence
from contextlib import suppress
import errno
import fcntl
import glob
import hashlib
from io import StringIO
import os
import shutil
import struct
import tempfile
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np
import yaml

from rosmotor.config import dump_yaml
from rosmotor.errors import RosmotorError
from rosmotor.wire import mcapfile, msgs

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
#: ``[(topic, shape), ...]`` of a tick (:func:`rosmotor.wire.msgs.lockstep_layout`).
Layout = List[Tuple[str, Optional[msgs.Shape]]]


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
    # rosbag2 (Jazzy) writes an infinite duration like this.
    inf = {'sec': 9223372036, 'nsec': 854775807}
    return {'history': 'keep_last', 'depth': 1 if latched else 1000,
            'reliability': 'reliable', 'durability': 'transient_local',
            'deadline': dict(inf), 'lifespan': dict(inf), 'liveliness': 'automatic',
            'liveliness_lease_duration': dict(inf), 'avoid_ros_namespace_conventions': False}


def _yaml(data):
    # rosbag2's YAML as rosbags writes it (ruamel's safe dumper, block style), so the
    # bags' bytes do not depend on which library wrote them.
    from ruamel.yaml import YAML
    y = YAML(typ='safe')
    y.default_flow_style = False
    out = StringIO()
    y.dump(data, out)
    return out.getvalue()


def check_bag_path(bag: str) -> None:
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


class BagInUse(BagError):
    """
    Another rosmotor process on this machine is writing the same bag.
    """


#: The process whose reservations the processes it starts may write (see reserve_bag).
HOLDER_ENV = 'ROSMOTOR_BAG_HOLDER'


def _lock_path(path):
    d = os.path.join(tempfile.gettempdir(), 'rosmotor-bags')
    os.makedirs(d, exist_ok=True)
    real = os.path.realpath(path)
    return os.path.join(d, hashlib.sha256(real.encode('utf-8', 'surrogateescape'))
                        .hexdigest()[:32] + '.lock')


class BagReservation:
    """
    A held output bag path; :meth:`release` (or the process's exit) gives it back.

    Attributes
    ----------
    path : str
        The bag.
    held : bool
        False when a parent process holds the path (this one writes for it).
    """

    def __init__(self, path, lock, fd):
        self.path, self._lock, self._fd = path, lock, fd
        self.held = fd is not None

    def release(self) -> None:
        """
        Give the bag back and remove its lock file.
        """
        if self._fd is not None:
            # Removed while still held: a process that opened it meanwhile finds, once it
            # gets the lock, that the path names another file, and starts again.
            with suppress(OSError):
                os.unlink(self._lock)
            os.close(self._fd)
            self._fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()


def reserve_bag(path: str, handed_over: bool = False, share: bool = False) -> 'BagReservation':
    """
    Hold the output bag ``path`` for this process, atomically.

    Two runs started together into the same bag both see it absent; only one
    gets the reservation, so the other is refused before anything is written.
    The reservation is an flock on ``$TMPDIR/rosmotor-bags/<hash>.lock``, a
    file removed on :meth:`BagReservation.release`.

    Parameters
    ----------
    handed_over : bool
        Accept a bag held by the process named in :data:`HOLDER_ENV` (the
        launcher of this recorder) instead of refusing it.
    share : bool
        Name this process in :data:`HOLDER_ENV`, so that the processes it
        starts from now on (a launcher's recorder) may write its bags.

    Raises
    ------
    BagInUse
        If another rosmotor process holds it.
    """
    lock = _lock_path(path)
    for _ in range(100):
        fd = os.open(lock, os.O_CREAT | os.O_RDWR, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.pread(fd, 32, 0).strip()
            os.close(fd)
            if handed_over and holder and holder == os.environ.get(HOLDER_ENV, '').encode():
                return BagReservation(path, lock, None)
            raise BagInUse('bag %s: another rosmotor run is writing it (choose a new '
                           'directory)' % path) from None
        try:
            same = os.stat(lock).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            me = str(os.getpid()).encode()
            os.ftruncate(fd, 0)
            os.pwrite(fd, me + b'\n', 0)
            if share:
                os.environ[HOLDER_ENV] = me.decode()
            return BagReservation(path, lock, fd)
        # Its holder removed the file between our open and our lock: open it anew.
        os.close(fd)
    raise BagInUse('bag %s: its reservation %s keeps changing' % (path, lock))


#: The rosbag2 header's library field, as rosbags writes it: the bags keep the bytes
#: they had when rosbags' writer made them.
LIBRARY = 'rosbags-0.11.9'
#: The custom_data key and run-description key of a bag whose run failed.
FAILED = 'failed'
#: The file beside a graph run's run description in which the launcher says why the run
#: failed (a node diverged): the recorder then closes the bag marked failed.
FAILED_MARKER = 'failed'


def mark_run_failed(run_file: str, why: str) -> None:
    """
    Say, beside the run description ``run_file``, that the run failed and why.

    Written whole (a temporary file, then renamed), so a reader sees all of it or nothing.
    """
    marker = os.path.join(os.path.dirname(run_file), FAILED_MARKER)
    with open(marker + '.tmp', 'w', encoding='utf-8') as f:
        f.write(why.strip() + '\n')
    os.replace(marker + '.tmp', marker)


def run_failure(run_file: str) -> Optional[str]:
    """
    Why the run of ``run_file`` failed (:func:`mark_run_failed`), or None.
    """
    if not run_file:
        return None
    try:
        with open(os.path.join(os.path.dirname(run_file), FAILED_MARKER),
                  encoding='utf-8') as f:
            return f.read().strip() or None
    except OSError:
        return None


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
        return buf.tobytes()


class BagWriter:
    """
    Streams messages into a new rosbag2/MCAP bag (chunked, zstd-compressed).

    The MCAP file is written by :class:`rosmotor.wire.mcapfile.ChunkWriter`
    and metadata.yaml on close, as rosbags' writer writes them (the same
    bytes; tested). The bag path is reserved (:func:`reserve_bag`) for the
    writer's life.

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
                ('offered_qos_profiles', _yaml([_qos(t.latched)]).strip())])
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


def describe_failure(error: BaseException) -> str:
    """
    One line for what ended a run: its own message, or its type and message.
    """
    if isinstance(error, RosmotorError):
        text = error.describe() if hasattr(error, 'describe') else str(error)
        return text or type(error).__name__
    text = str(error)
    return type(error).__name__ + (': ' + text if text else '')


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


def _decompressors():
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
    raw = mcapfile.chunk_records(f, chunk, _decompressors())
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


def _mcap_of(path):
    """
    The one MCAP file of a rosbag2 bag whose metadata.yaml names it, or None.
    """
    with open(os.path.join(path, 'metadata.yaml'), encoding='utf-8') as f:
        info = yaml.safe_load(f)['rosbag2_bagfile_information']
    files = info.get('relative_file_paths') or []
    if info.get('storage_identifier') != 'mcap' or len(files) != 1 or \
            info.get('compression_mode') or info.get('compression_format'):
        return None
    return os.path.join(path, os.path.basename(files[0]))


def _read_indexed(path, topics):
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
            if len({c.topic for c in conns}) == len(conns):
                fast = _read_indexed(path, set(out))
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
