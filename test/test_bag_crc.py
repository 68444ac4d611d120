"""
A bag says who wrote it and carries every CRC; a damaged copy is named, never read as data.

The CRCs are checked against the mcap library (its readers validate the
chunks' and the data section's CRCs), rosbags' reader (the chunks') and
zlib here (the summary's, which neither reader checks). Damaged copies of a
bag flip one bit: in a chunk's compressed records where the chunk still
decompresses to its size (so that only its CRC can tell), in a message index
(the data section's CRC) and in the summary (the summary's CRC).
"""
import glob
import io
import os
import shutil
import struct
import zlib

from backports import zstd
import pytest
from rosbags.rosbag2 import Reader
import yaml

import rosmotor
from rosmotor import config
from rosmotor.sim.reference import run_to_bag
from rosmotor.wire.bag import BagError, read_raw
from rosmotor.wire.baginfo import bag_info

DT_NS = 1000000
#: 3 s of ticks: four chunks of 1 MiB, ticks straddling their edges.
DURATION = 3.0
_RECORD = struct.Struct('<BQ')


@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    """A reference bag of several chunks, written once for the module."""
    path = str(tmp_path_factory.mktemp('crc') / 'bag')
    run_to_bag(config.load(None, [('sim_clock.duration', DURATION), ('plant.noise', 3e-4)]),
               path)
    return path


def _mcap(path):
    (name,) = glob.glob(os.path.join(path, '*.mcap'))
    return name


def _records(data):
    """``[(opcode, offset, body start, body end), ...]`` of the file's top-level records."""
    out, at = [], 8
    while at < len(data) - 8:
        op, n = _RECORD.unpack_from(data, at)
        out.append((op, at, at + 9, at + 9 + n))
        at += 9 + n
    return out


def _chunk(data, rec):
    """A chunk record's ``(start, end, size, crc, compressed records' start, end)``."""
    _, _, a, z = rec
    lo, hi, size, crc = struct.unpack_from('<QQQI', data, a)
    (k,) = struct.unpack_from('<I', data, a + 28)
    return lo, hi, size, crc, a + 32 + k + 8, z


def _copy(src, dst, edit):
    shutil.copytree(src, dst)
    with open(_mcap(dst), 'rb') as f:
        data = bytearray(f.read())
    edit(data)
    with open(_mcap(dst), 'wb') as f:
        f.write(data)
    return dst


def _info(path):
    out, err = io.StringIO(), io.StringIO()
    code = bag_info(path, stream=out, err=err)
    return code, out.getvalue(), err.getvalue()


def _message_count(path):
    with open(os.path.join(path, 'metadata.yaml'), encoding='utf-8') as f:
        return yaml.safe_load(f)['rosbag2_bagfile_information']['message_count']


@pytest.mark.timeout(120)
def test_a_bag_is_signed_by_rosmotor_and_carries_every_crc(bag):
    """The header names rosmotor and its version; each CRC is the CRC-32 of what it covers."""
    from mcap.records import Header
    from mcap.stream_reader import StreamReader
    with open(_mcap(bag), 'rb') as f:
        data = f.read()
        f.seek(0)
        header = next(r for r in StreamReader(f).records if isinstance(r, Header))
    assert header.library == 'rosmotor-%s' % rosmotor.__version__
    assert header.profile == 'ros2'
    recs = _records(data)
    chunks = [_chunk(data, r) for r in recs if r[0] == 0x06]
    assert len(chunks) >= 3
    for lo, hi, size, crc, a, z in chunks:
        records = zstd.decompress(data[a:z])
        assert len(records) == size
        assert crc == zlib.crc32(records) != 0
    (end,) = [r for r in recs if r[0] == 0x0F]
    assert struct.unpack_from('<I', data, end[2])[0] == zlib.crc32(data[:end[1]]) != 0
    summary_start, _, summary_crc = struct.unpack_from('<QQI', data, len(data) - 8 - 20)
    assert summary_start == end[3]
    assert summary_crc == zlib.crc32(data[summary_start:len(data) - 8 - 4]) != 0


@pytest.mark.timeout(120)
def test_the_mcap_and_rosbags_readers_check_the_crcs_and_read_every_message(bag):
    """mcap's readers with CRC validation and rosbags' reader read every message."""
    from mcap.reader import NonSeekingReader, SeekingReader
    n = _message_count(bag)
    assert n > 3000 * 9
    for kind in (NonSeekingReader, SeekingReader):
        with open(_mcap(bag), 'rb') as f:
            assert sum(1 for _ in kind(f, validate_crcs=True).iter_messages()) == n, kind
    with Reader(bag) as r:
        assert sum(1 for _ in r.messages()) == n
    code, out, err = _info(bag)
    assert code == 0 and err == ''
    chunks = sum(1 for r in _records(open(_mcap(bag), 'rb').read()) if r[0] == 0x06)
    assert ('crc:      the CRCs of %d chunk(s), the data section and the summary check out\n'
            % chunks) in out


def _flip_in_chunk(data, which):
    """
    Flip one bit of chunk ``which``'s compressed records so that it still decompresses.

    Returns the chunk's log times and its records before and after.
    """
    chunks = [_chunk(data, r) for r in _records(data) if r[0] == 0x06]
    lo, hi, size, crc, a, z = chunks[which - 1]
    before = zstd.decompress(bytes(data[a:z]))
    for i in range(z - 1, a, -1):
        data[i] ^= 0x10
        try:
            after = zstd.decompress(bytes(data[a:z]))
        except Exception:  # noqa: B902 - this flip breaks the stream: try the next byte
            after = None
        if after is not None and len(after) == size and after != before:
            return lo, hi, before, after
        data[i] ^= 0x10
    raise AssertionError('no bit of chunk %d flips into records of its size' % which)


@pytest.mark.timeout(120)
def test_a_flipped_bit_in_a_chunk_is_named_with_its_ticks(bag, tmp_path):
    """
    Only the CRC tells the damaged chunk: every reader refuses it, bag info names its ticks.
    """
    from mcap.stream_reader import CRCValidationError, StreamReader
    found = {}

    def edit(data):
        found['chunk'] = _flip_in_chunk(data, 2)
    bad = _copy(bag, str(tmp_path / 'bad'), edit)
    lo, hi, before, after = found['chunk']
    # The flip still decompresses, to records of the same size that differ from the
    # ones written: without the CRC they would be read as data.
    assert len(after) == len(before) and after != before
    with open(_mcap(bad), 'rb') as f, pytest.raises(CRCValidationError):
        for _ in StreamReader(f, validate_crcs=True).records:
            pass
    with Reader(bad) as r, pytest.raises(Exception, match='checksum mismatch'):
        for _ in r.messages():
            pass
    # rosmotor's readers leave the chunk to rosbags' reader, which refuses it as well.
    with pytest.raises(BagError, match=r'^bag %s: unreadable message data \(Chunk checksum '
                       'mismatch' % bad):
        read_raw(bad)
    code, out, err = _info(bad)
    assert code == 1
    chunks = sum(1 for r in _records(open(_mcap(bad), 'rb').read()) if r[0] == 0x06)
    named = 'chunk 2 of %d (offset ' % chunks
    ticks = 'ticks %d .. %d) fails its CRC check' % (lo // DT_NS, hi // DT_NS)
    lines = err.splitlines()
    assert len(lines) == 1 and 'Traceback' not in err
    assert lines[0].startswith('rosmotor: bag %s: DAMAGED (the MCAP file fails its CRC check: '
                               % bad)
    assert named in lines[0] and ticks in lines[0]
    assert 'state:    DAMAGED' in out and named in out and ticks in out
    # What the stream holds before the damaged chunk stays readable: every tick that
    # ended before the chunk began.
    assert 0 < lo // DT_NS < DURATION * 1000
    assert 'readable: %d complete ticks' % (lo // DT_NS) in out


@pytest.mark.timeout(120)
@pytest.mark.parametrize('where', ['message index', 'summary'])
def test_a_flipped_bit_outside_the_chunks_is_named(bag, tmp_path, where):
    """A flip in a message index fails the data section's CRC; one in the summary, its CRC."""
    def edit(data):
        recs = _records(data)
        if where == 'message index':
            (_, _, a, _) = next(r for r in recs if r[0] == 0x07)
            data[a + 6 + 4 + 3] ^= 0x01     # a byte of its first entry's log time
        else:
            (_, _, a, _) = next(r for r in recs if r[0] == 0x0B)
            data[a] ^= 0x01                 # the statistics' message count
    bad = _copy(bag, str(tmp_path / 'bad'), edit)
    code, out, err = _info(bad)
    assert code == 1
    part = 'data section' if where == 'message index' else 'summary'
    assert ('DAMAGED (the MCAP file fails its CRC check: the %s fails its CRC check' % part
            in _one(err))
    assert 'chunk' not in _one(err).split('DAMAGED')[1].split(';')[0]
    # The chunks are sound: every tick stays readable from the stream.
    assert 'readable: %d complete ticks' % int(DURATION * 1000) in out


def _one(err):
    lines = err.splitlines()
    assert len(lines) == 1 and 'Traceback' not in err, err
    return lines[0]


@pytest.mark.timeout(120)
def test_a_bag_without_crcs_is_read_and_said_so(bag, tmp_path):
    """A bag framed as rosbags writes it (every CRC 0, "not computed") reads as before."""
    def edit(data):
        for op, at, a, z in _records(data):
            if op == 0x06:
                struct.pack_into('<I', data, a + 24, 0)
            elif op == 0x0F:
                struct.pack_into('<I', data, a, 0)
        struct.pack_into('<I', data, len(data) - 8 - 4, 0)
    old = _copy(bag, str(tmp_path / 'old'), edit)
    assert read_raw(old) == read_raw(bag)
    code, out, err = _info(old)
    assert code == 0 and err == ''
    chunks = sum(1 for r in _records(open(_mcap(old), 'rb').read()) if r[0] == 0x06)
    assert ('crc:      no CRC checked; none written (0, not computed) for %d chunk(s), the '
            'data section and the summary\n' % chunks) in out
