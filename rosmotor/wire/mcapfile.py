"""
A small MCAP writer and chunk reader, written on the MCAP specification (https://mcap.dev/spec).

The writer streams one file front to back: the header, then chunks of
records (schemas, channels, messages), each followed by its message index
records, and on :meth:`ChunkWriter.finish` the data end, the summary
(schemas, channels, chunk indexes, metadata index, statistics), the summary
offsets and the footer. Every CRC field is written: each chunk's (of its
records, uncompressed), the data section's (in the data end record) and the
summary's (in the footer), as CRC-32 (:func:`zlib.crc32`, the one the
specification names). A chunk is closed after the message that takes it
past ``chunk_size`` bytes, and a chunk holding only schemas and channels is
written too, as rosbags' writer does, so the files are the ones rosbags
writes but for the header's library and the CRC fields, which rosbags
leaves 0 (tested against its writer; mcap's and rosbags' readers read them
and check the CRCs).

:func:`read_summary` and :func:`chunk_records` read such a file back
through its summary, for the packed reading of :mod:`rosmotor.wire.bag`;
:func:`check_crcs` checks every CRC of a file.
"""
import struct
from typing import BinaryIO, Callable, Dict, List, NamedTuple, Optional, Sequence, Tuple
import zlib

import numpy as np

MAGIC = b'\x89MCAP0\r\n'
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL = 0x01, 0x02, 0x03, 0x04
OP_MESSAGE, OP_CHUNK, OP_MESSAGE_INDEX, OP_CHUNK_INDEX = 0x05, 0x06, 0x07, 0x08
OP_STATISTICS, OP_METADATA, OP_METADATA_INDEX = 0x0B, 0x0C, 0x0D
OP_SUMMARY_OFFSET, OP_DATA_END = 0x0E, 0x0F

#: A message record's opcode, length, channel id, sequence, log time and publish time.
MESSAGE_HEAD = struct.Struct('<BQHIQQ')
#: The message record's fields before its data (the record length counts them).
MESSAGE_FIXED = MESSAGE_HEAD.size - 9
#: Where a message record's log time and publish time start.
LOG_TIME_AT, PUBLISH_TIME_AT = 15, 23
#: The start time of a chunk or file without messages.
NO_START = 2 ** 63 - 1
_RECORD = struct.Struct('<BQ')
_PAIR = struct.Struct('<QQ')
_U16, _U32, _U64 = struct.Struct('<H'), struct.Struct('<I'), struct.Struct('<Q')
_INDEX_HEAD = struct.Struct('<BQHI')   # opcode, length, channel id, entries' byte count
_OFFSET = struct.Struct('<HQ')         # a map entry of channel id to offset or count
_CHUNK_HEAD = struct.Struct('<QQQI')   # start, end, uncompressed size, uncompressed CRC


class McapError(ValueError):
    """
    An MCAP file whose records are not what the specification lays out.
    """


class CrcError(McapError):
    """
    A chunk whose records are not those its CRC was computed on: the file is damaged.
    """


def _string(s):
    b = s.encode('utf-8')
    return _U32.pack(len(b)) + b


def _map(pairs):
    body = b''.join(_string(k) + _string(v) for k, v in pairs)
    return _U32.pack(len(body)) + body


def record(op, body):
    """
    The bytes of one record: opcode, length, body.
    """
    return _RECORD.pack(op, len(body)) + body


class ChunkWriter:
    """
    Writes one MCAP file: chunked, with message indexes and a summary.

    Parameters
    ----------
    f : binary file
        Open for writing, positioned at 0; written front to back, never sought.
    profile, library : str
        The header's profile and library fields.
    compression : str
        The chunks' compression name ('' for none).
    compress : callable or None
        ``compress(bytes) -> bytes`` for ``compression``.
    chunk_size : int
        A chunk is closed after the record that takes it beyond this many bytes.
    """

    def __init__(self, f: BinaryIO, profile: str, library: str, compression: str = '',
                 compress: Optional[Callable[[bytes], bytes]] = None,
                 chunk_size: int = 2 ** 20):
        self.f = f
        self.compression = compression
        self.compress = compress or bytes
        self.chunk_size = chunk_size
        self.pos = 0
        self.schemas: List[bytes] = []
        self.channels: List[bytes] = []
        self.chunk_indexes: List[bytes] = []
        #: Messages written per channel id, in the order the channels were added.
        self.counts: Dict[int, int] = {}
        self._start, self._end = NO_START, 0
        # The CRC of what was written since the section began (the data section first).
        self._crc = 0
        self._new_chunk()
        self._put(MAGIC + record(OP_HEADER, _string(profile) + _string(library)))

    def _put(self, data):
        self.f.write(data)
        self.pos += len(data)
        self._crc = zlib.crc32(data, self._crc)

    def _new_chunk(self):
        self.buf = bytearray()
        self.lo, self.hi = NO_START, 0
        # {channel id: [index entries as bytes]}, in the order of each channel's first
        # message in the chunk (the order of its message index records).
        self.index: Dict[int, List[bytes]] = {}

    def add_schema(self, schema_id: int, name: str, encoding: str, data: bytes) -> None:
        """
        A schema record, into the open chunk and the summary.
        """
        rec = record(OP_SCHEMA, _U16.pack(schema_id) + _string(name) + _string(encoding)
                     + _U32.pack(len(data)) + data)
        self.schemas.append(rec)
        self.buf += rec

    def add_channel(self, channel_id: int, schema_id: int, topic: str, encoding: str,
                    metadata: Sequence[Tuple[str, str]]) -> None:
        """
        A channel record, into the open chunk and the summary.
        """
        rec = record(OP_CHANNEL, _U16.pack(channel_id) + _U16.pack(schema_id) + _string(topic)
                     + _string(encoding) + _map(metadata))
        self.channels.append(rec)
        self.counts[channel_id] = 0
        self.buf += rec

    @property
    def start(self) -> int:
        """
        The earliest log time written (:data:`NO_START` before any message).
        """
        return min(self._start, self.lo)

    @property
    def end(self) -> int:
        """
        The latest log time written (0 before any message).
        """
        return max(self._end, self.hi)

    def room(self) -> int:
        """
        Bytes the open chunk takes before it closes.
        """
        return self.chunk_size - len(self.buf)

    def write(self, channel_id: int, log_time: int, data) -> None:
        """
        One message record (sequence 0, published at its log time).
        """
        buf = self.buf
        entries = self.index.get(channel_id)
        if entries is None:
            entries = self.index[channel_id] = []
        entries.append(_PAIR.pack(log_time, len(buf)))
        buf += MESSAGE_HEAD.pack(OP_MESSAGE, MESSAGE_FIXED + len(data), channel_id, 0,
                                 log_time, log_time)
        buf += data
        self.counts[channel_id] += 1
        if log_time < self.lo:
            self.lo = log_time
        if log_time > self.hi:
            self.hi = log_time
        if len(buf) > self.chunk_size:
            self.close_chunk()

    def write_ticks(self, stamps, records, channel_ids: Sequence[int],
                    sizes: Sequence[int]) -> None:
        """
        The message records of whole ticks, as :meth:`write` of each message would give them.

        Parameters
        ----------
        stamps : numpy.ndarray
            Each tick's log time (int64), every message of a tick stamped with it.
        records : bytes-like
            The ticks' message records, tick after tick (``sum(sizes)`` bytes each).
        channel_ids, sizes : sequence of int
            Each record's channel and length, in a tick's order.
        """
        width = sum(sizes)
        view = memoryview(records)
        i, m = 0, len(stamps)
        while i < m:
            fit = self.room() // width
            if fit <= 0:
                # The chunk closes within this tick: record by record.
                t, at = int(stamps[i]), i * width
                for cid, size in zip(channel_ids, sizes):
                    self.write(cid, t, view[at + MESSAGE_HEAD.size:at + size])
                    at += size
                i += 1
                continue
            j = min(m, i + fit)
            self._append_ticks(stamps[i:j], view[i * width:j * width], channel_ids, sizes,
                               width)
            i = j

    def _append_ticks(self, stamps, records, channel_ids, sizes, width):
        # Whole ticks that fit in the open chunk (none of them closes it).
        base = len(self.buf)
        stamps = np.asarray(stamps, dtype=np.int64)
        rows = base + width * np.arange(len(stamps), dtype=np.int64)
        pairs = np.empty((len(stamps), 2), dtype='<u8')
        pairs[:, 0] = stamps
        off = 0
        for cid, size in zip(channel_ids, sizes):
            pairs[:, 1] = rows + off
            entries = self.index.get(cid)
            if entries is None:
                entries = self.index[cid] = []
            entries.append(pairs.tobytes())
            self.counts[cid] += len(stamps)
            off += size
        self.buf += records
        lo, hi = int(stamps.min()), int(stamps.max())
        if lo < self.lo:
            self.lo = lo
        if hi > self.hi:
            self.hi = hi

    def close_chunk(self) -> None:
        """
        Write the open chunk, its message index records, and keep its chunk index.
        """
        raw = self.buf
        packed = self.compress(raw)
        start = self.pos
        self._put(record(OP_CHUNK, _CHUNK_HEAD.pack(self.lo, self.hi, len(raw), zlib.crc32(raw))
                         + _string(self.compression) + _U64.pack(len(packed)) + packed))
        end = self.pos
        offsets = []
        for cid, entries in self.index.items():
            offsets.append(_OFFSET.pack(cid, self.pos))
            body = b''.join(entries)
            self._put(_INDEX_HEAD.pack(OP_MESSAGE_INDEX, 6 + len(body), cid, len(body)) + body)
        offsets = b''.join(offsets)
        self.chunk_indexes.append(record(
            OP_CHUNK_INDEX, _U64.pack(self.lo) + _U64.pack(self.hi) + _U64.pack(start)
            + _U64.pack(end - start) + _U32.pack(len(offsets)) + offsets
            + _U64.pack(self.pos - end) + _string(self.compression)
            + _U64.pack(len(packed)) + _U64.pack(len(raw))))
        self._start, self._end = self.start, self.end
        self._new_chunk()

    def finish(self, metadata: Sequence[Tuple[str, Sequence[Tuple[str, str]]]] = ()) -> None:
        """
        Close the open chunk, write the metadata records, the summary and the footer.

        Parameters
        ----------
        metadata : sequence of tuple
            ``(name, [(key, value), ...])`` of each metadata record.
        """
        if self.buf:
            self.close_chunk()
        meta_index = []
        for name, pairs in metadata:
            at = self.pos
            self._put(record(OP_METADATA, _string(name) + _map(pairs)))
            meta_index.append(record(OP_METADATA_INDEX, _U64.pack(at) + _U64.pack(self.pos - at)
                                     + _string(name)))
        self._put(record(OP_DATA_END, _U32.pack(self._crc)))
        groups = []
        summary_start = self.pos
        self._crc = 0
        for op, recs in ((OP_SCHEMA, self.schemas), (OP_CHANNEL, self.channels),
                         (OP_CHUNK_INDEX, self.chunk_indexes), (OP_METADATA_INDEX, meta_index)):
            at = self.pos
            self._put(b''.join(recs))
            if recs or op == OP_METADATA_INDEX:
                groups.append((op, at, self.pos - at))
        counts = b''.join(_OFFSET.pack(c, n) for c, n in sorted(self.counts.items()))
        at = self.pos
        self._put(record(OP_STATISTICS, struct.pack(
            '<QHIIIIQQI', sum(self.counts.values()), len(self.schemas), len(self.channels), 0,
            len(meta_index), len(self.chunk_indexes), self.start, self.end, len(counts))
            + counts))
        groups.append((OP_STATISTICS, at, self.pos - at))
        offsets_start = self.pos
        self._put(b''.join(record(OP_SUMMARY_OFFSET, struct.pack('<BQQ', *g)) for g in groups))
        # The summary's CRC runs from its start through the footer's offsets.
        head = _RECORD.pack(OP_FOOTER, 20) + _U64.pack(summary_start) + _U64.pack(offsets_start)
        self._put(head + _U32.pack(zlib.crc32(head, self._crc)) + MAGIC)


class ChunkInfo(NamedTuple):
    """
    A chunk index record: where a chunk and its message index records are.
    """

    start_time: int
    end_time: int
    offset: int
    length: int
    index_offsets: Dict[int, int]
    index_length: int
    compression: str
    compressed_size: int
    uncompressed_size: int


class Summary(NamedTuple):
    """
    What a file's summary section says: ``channels`` ``{id: topic}`` and its chunks.
    """

    channels: Dict[int, str]
    chunks: List[ChunkInfo]


def _read_string(b, at):
    (n,) = _U32.unpack_from(b, at)
    if at + 4 + n > len(b):
        raise McapError('string beyond its record')
    return bytes(b[at + 4:at + 4 + n]).decode('utf-8'), at + 4 + n


def _records(b, at, end):
    # (opcode, body start, body end) of the records in b[at:end].
    while at < end:
        if at + 9 > end:
            raise McapError('record header beyond its section')
        op, length = _RECORD.unpack_from(b, at)
        if at + 9 + length > end:
            raise McapError('record beyond its section')
        yield op, at + 9, at + 9 + length
        at += 9 + length


def read_summary(f: BinaryIO) -> Summary:
    """
    The channels and chunk indexes of an MCAP file, read through its footer and summary.

    Raises
    ------
    McapError
        When the file has no footer or summary, or they are malformed.
    """
    f.seek(0, 2)
    size = f.tell()
    tail = 9 + 20 + len(MAGIC)
    if size < len(MAGIC) + tail:
        raise McapError('too short for an MCAP file with a footer')
    f.seek(size - tail)
    foot = f.read(tail)
    if foot[-len(MAGIC):] != MAGIC or foot[0] != OP_FOOTER:
        raise McapError('no footer')
    summary_start, offsets_start = struct.unpack_from('<QQ', foot, 9)
    if not summary_start or summary_start > size - tail:
        raise McapError('no summary')
    end = offsets_start or size - tail
    f.seek(summary_start)
    b = f.read(end - summary_start)
    channels, chunks = {}, []
    for op, a, z in _records(b, 0, len(b)):
        if op == OP_CHANNEL:
            (cid,) = _U16.unpack_from(b, a)
            channels[cid] = _read_string(b, a + 4)[0]
        elif op == OP_CHUNK_INDEX:
            lo, hi, offset, length, n = struct.unpack_from('<QQQQI', b, a)
            at = a + 36
            offsets = dict(struct.iter_unpack('<HQ', bytes(b[at:at + n])))
            at += n
            (index_length,) = _U64.unpack_from(b, at)
            compression, at = _read_string(b, at + 8)
            compressed, uncompressed = struct.unpack_from('<QQ', b, at)
            chunks.append(ChunkInfo(lo, hi, offset, length, offsets, index_length, compression,
                                    compressed, uncompressed))
    return Summary(channels, chunks)


def chunk_records(f: BinaryIO, chunk: ChunkInfo,
                  decompress: Dict[str, Callable[[bytes, int], bytes]]) -> bytes:
    """
    The records of one chunk, decompressed and checked against its CRC when it has one.

    Parameters
    ----------
    decompress : dict
        ``{compression: decompress(data, uncompressed_size)}`` besides '' (none).

    Raises
    ------
    McapError
        When the chunk record is not where its index says, or its data is damaged.
    """
    f.seek(chunk.offset)
    b = f.read(chunk.length)
    if len(b) != chunk.length or b[0] != OP_CHUNK:
        raise McapError('no chunk at offset %d' % chunk.offset)
    _, _, size, crc = _CHUNK_HEAD.unpack_from(b, 9)
    compression, at = _read_string(b, 9 + _CHUNK_HEAD.size)
    (n,) = _U64.unpack_from(b, at)
    data = memoryview(b)[at + 8:at + 8 + n]
    if compression:
        if compression not in decompress:
            raise McapError('unknown compression %r' % compression)
        data = decompress[compression](data, size)
    else:
        data = bytes(data)
    if len(data) != size:
        raise McapError('chunk at offset %d is damaged' % chunk.offset)
    if crc and zlib.crc32(data) != crc:
        raise CrcError('the chunk at offset %d (log times %d .. %d ns) fails its CRC check'
                       % (chunk.offset, chunk.start_time, chunk.end_time))
    return data


def message_index(f: BinaryIO, chunk: ChunkInfo):
    """
    ``(channel ids, log times, offsets)`` of a chunk's message index records, or None.
    """
    f.seek(chunk.offset + chunk.length)
    region = f.read(chunk.index_length)
    cids, entries, pos = [], [], 0
    while pos < len(region):
        if pos + _INDEX_HEAD.size > len(region):
            return None
        op, length, cid, n = _INDEX_HEAD.unpack_from(region, pos)
        if op != OP_MESSAGE_INDEX or length != 6 + n or n % 16 or pos + 9 + length > len(region):
            return None
        e = np.frombuffer(region, dtype='<u8', count=n // 8, offset=pos + 15).reshape(-1, 2)
        cids.append(np.full(len(e), cid, dtype=np.int64))
        entries.append(e)
        pos += 9 + length
    if not entries:
        return None
    e = np.concatenate(entries)
    return np.concatenate(cids), e[:, 0], e[:, 1]


class Damage(NamedTuple):
    """
    A part of an MCAP file that fails its CRC check, or a record that cannot be read.

    ``chunk`` is the chunk's number in the file (1 for the first) and its log
    times span ``start_time .. end_time`` [ns]; 0 for any other part
    (``part`` says which: 'data section', 'summary', 'record').
    """

    part: str
    chunk: int
    offset: int
    start_time: int
    end_time: int
    detail: str


class CrcCheck(NamedTuple):
    """
    What :func:`check_crcs` found: the CRCs checked, the ones not written, the damage.
    """

    chunks: int
    checked: List[str]
    absent: List[str]
    damage: List[Damage]


def check_crcs(f: BinaryIO, decompress: Dict[str, Callable[[bytes, int], bytes]]) -> CrcCheck:
    """
    Check every CRC of an MCAP file: each chunk's, the data section's and the summary's.

    The file is read front to back, record by record, without its summary or
    index, so a damaged summary does not hide a damaged chunk. A CRC field of
    0 is "not computed" (rosbags writes them so): it is listed in ``absent``.

    Parameters
    ----------
    decompress : dict
        ``{compression: decompress(data, uncompressed_size)}`` besides '' (none).
    """
    f.seek(0)
    if f.read(len(MAGIC)) != MAGIC:
        raise McapError('no MCAP magic at the start')
    data_crc = zlib.crc32(MAGIC)
    pos, chunks, summary_crc = len(MAGIC), 0, 0
    damage: List[Damage] = []
    checked: List[str] = []
    absent: List[str] = []
    data_end: Optional[int] = None
    while True:
        head = f.read(_RECORD.size)
        if len(head) < _RECORD.size:
            damage.append(Damage('record', 0, pos, 0, 0, 'the file ends within a record'))
            break
        op, length = _RECORD.unpack(head)
        body = f.read(length)
        if len(body) < length:
            damage.append(Damage('record', 0, pos, 0, 0, 'a record runs beyond the file'))
            break
        if op == OP_FOOTER:
            if length < 20:
                damage.append(Damage('record', 0, pos, 0, 0, 'the footer is too short'))
                break
            (summary_start,) = _U64.unpack_from(body, 0)
            (stored,) = _U32.unpack_from(body, 16)
            if stored and summary_start and data_end is not None:
                summary_crc = zlib.crc32(head + body[:16], summary_crc)
                _expect(stored, summary_crc, 'summary', pos, damage, checked)
            elif not stored:
                absent.append('summary')
            break
        if op == OP_DATA_END:
            data_end = pos
            (stored,) = _U32.unpack_from(body, 0) if length >= 4 else (0,)
            if stored:
                _expect(stored, data_crc, 'data section', pos, damage, checked)
            else:
                absent.append('data section')
        elif data_end is None:
            data_crc = zlib.crc32(body, zlib.crc32(head, data_crc))
        else:
            summary_crc = zlib.crc32(body, zlib.crc32(head, summary_crc))
        if op == OP_CHUNK and data_end is None:
            chunks += 1
            _check_chunk(body, chunks, pos, decompress, damage, checked, absent)
        pos += len(head) + length
    return CrcCheck(chunks, checked, absent, damage)


def _expect(stored: int, actual: int, part: str, offset: int, damage: List['Damage'],
            checked: List[str]) -> None:
    if stored == actual:
        checked.append(part)
    else:
        damage.append(Damage(part, 0, offset, 0, 0, _mismatch(stored, actual)))


def _mismatch(stored: int, actual: int) -> str:
    return 'fails its CRC check (0x%08x written, 0x%08x read)' % (stored, actual)


def _check_chunk(body: bytes, number: int, offset: int,
                 decompress: Dict[str, Callable[[bytes, int], bytes]], damage: List['Damage'],
                 checked: List[str], absent: List[str]) -> None:
    # One chunk record's body: its CRC against its records, decompressed.
    try:
        lo, hi, size, stored = _CHUNK_HEAD.unpack_from(body, 0)
        compression, at = _read_string(body, _CHUNK_HEAD.size)
        (n,) = _U64.unpack_from(body, at)
    except (struct.error, McapError, UnicodeDecodeError):
        damage.append(Damage('chunk', number, offset, 0, 0, 'its header cannot be read'))
        return
    if not stored:
        absent.append('chunk %d' % number)
        return
    records = bytes(body[at + 8:at + 8 + n])
    try:
        if compression:
            records = decompress[compression](records, size)
    except KeyError:
        damage.append(Damage('chunk', number, offset, lo, hi,
                             'unknown compression %r' % compression))
        return
    except Exception as e:  # noqa: B902 - a damaged stream raises what its codec raises
        damage.append(Damage('chunk', number, offset, lo, hi,
                             'cannot be decompressed (%s)' % (str(e) or type(e).__name__)))
        return
    actual = zlib.crc32(records)
    if stored == actual:
        checked.append('chunk %d' % number)
    else:
        damage.append(Damage('chunk', number, offset, lo, hi, _mismatch(stored, actual)))
