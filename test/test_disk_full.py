"""
A full disk and damaged bags: one line naming the bag and the cause, what was written readable.

The full disk is injected (the MCAP writer's file takes a set number of bytes,
then fails with ENOSPC after a short write, as a real disk does) and, when the
suite runs as root, met for real on a 2 MB tmpfs.
"""
import errno
import os
import shutil
import subprocess

import pytest

from graphutil import mounted_tmpfs
from rosmotor import config
from rosmotor.cli import main as cli
from rosmotor.sim.reference import run_to_bag
from rosmotor.wire import bag as bag_mod
from rosmotor.wire.bag import BagWriteError, EXIT_DISK, scan_stream
from rosmotor.wire.bag import writer as writer_mod
from rosmotor.wire.baginfo import bag_info

LOCKSTEP = ['/clock', '/plant/measurement', '/plant/state', '/controller/torque']


class _FullDisk:
    """
    A file that takes ``room`` more bytes, then fails like a full disk.
    """

    def __init__(self, f, room):
        self.f, self.room = f, room

    def write(self, data):
        data = bytes(data)
        if len(data) > self.room:
            self.f.write(data[:self.room])
            self.room = 0
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.room -= len(data)
        return self.f.write(data)

    def tell(self):
        return self.f.tell()

    def close(self):
        self.f.close()


@pytest.fixture
def disk_room(monkeypatch):
    """
    ``set(n)``: from now on every MCAP file written has room for n bytes only.
    """
    from rosmotor.wire import mcapfile
    orig = mcapfile.ChunkWriter.__init__

    def room(n):
        def init(self, *args, **kwargs):
            orig(self, *args, **kwargs)
            self.f = _FullDisk(self.f, n)
        monkeypatch.setattr(mcapfile.ChunkWriter, '__init__', init)
    return room


def _info(path):
    import io
    out, err = io.StringIO(), io.StringIO()
    code = bag_info(path, stream=out, err=err)
    if code:
        # Scripts that read stderr only still learn which bag and why, in one line.
        assert _one_line(err.getvalue()).startswith('rosmotor: bag %s: ' % path)
    return code, out.getvalue()


def _readable(text):
    return int(text.split('readable: ')[1].split()[0])


def _one_line(err):
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert 'Traceback' not in err
    return lines[0]


@pytest.mark.timeout(60)
@pytest.mark.parametrize('room, where', [(400000, 'write'), (30000, 'close')])
def test_reference_on_a_full_disk_gives_one_line_and_keeps_what_was_written(
        tmp_path, capsys, disk_room, room, where):
    """A full disk mid-run (or while closing): exit 4, one line, the written ticks readable."""
    bag = str(tmp_path / 'bag')
    disk_room(room)
    duration = '3' if where == 'write' else '0.5'
    code = cli.main(['reference', '--duration', duration, '--bag', bag, '--quiet'])
    err = capsys.readouterr().err
    assert code == EXIT_DISK
    line = _one_line(err)
    assert bag in line and 'No space left on device' in line
    assert os.path.isdir(bag) and not os.path.exists(os.path.join(bag, 'metadata.yaml'))
    info_code, text = _info(bag)
    assert info_code == 1
    assert 'write error: No space left on device' in text
    assert 'killed' not in text
    n = _readable(text)
    assert '%d complete tick(s) are readable' % n in line
    if where == 'write':
        assert 0 < n < 3000
    else:
        # Everything sat in the one open chunk: nothing reached the disk before the end.
        assert n == 0


@pytest.mark.timeout(60)
def test_reference_on_a_disk_full_from_the_start(tmp_path, capsys, monkeypatch):
    """No room even for the run file: one line, exit 4, no half-made bag."""
    real_open = open

    def full_open(path, mode='r', *args, **kwargs):
        f = real_open(path, mode, *args, **kwargs)
        if 'w' in mode and str(path).endswith(bag_mod.RUN_FILE):
            f.close()
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return f
    monkeypatch.setattr(writer_mod, 'open', full_open, raising=False)
    bag = str(tmp_path / 'bag')
    code = cli.main(['reference', '--duration', '0.5', '--bag', bag, '--quiet'])
    line = _one_line(capsys.readouterr().err)
    assert code == EXIT_DISK
    assert bag in line and 'No space left on device' in line and 'nothing recorded' in line
    assert not os.path.exists(bag)


@pytest.mark.timeout(60)
def test_writer_error_carries_the_cause_and_the_readable_ticks(tmp_path, disk_room):
    """BagWriteError: the path, the cause, the complete ticks that the stream holds."""
    disk_room(300000)
    cfg = config.load(None, [('sim_clock.duration', 3.0)])
    bag = str(tmp_path / 'bag')
    with pytest.raises(BagWriteError) as info:
        run_to_bag(cfg, bag)
    e = info.value
    assert e.disk_full and e.path == bag and e.cause.errno == errno.ENOSPC
    counts = scan_stream(os.path.join(bag, 'bag.mcap'))[0]
    assert e.readable == min(counts[t] for t in LOCKSTEP) > 0
    assert bag_mod.write_error(bag) == 'No space left on device [ENOSPC]'


@pytest.mark.timeout(60)
def test_empty_marker_still_names_the_cause(tmp_path):
    """On a full disk the marker may be empty: its name still says ENOSPC."""
    os.makedirs(tmp_path / 'b')
    (tmp_path / 'b' / (bag_mod.WRITE_ERROR_MARKER + '.ENOSPC')).write_text('')
    assert bag_mod.write_error(str(tmp_path / 'b')) == 'No space left on device [ENOSPC]'
    assert bag_mod.write_error(str(tmp_path)) is None


@pytest.fixture(scope='module')
def ref_bag(tmp_path_factory):
    bag = str(tmp_path_factory.mktemp('ref') / 'bag')
    run_to_bag(config.load(None, [('sim_clock.duration', 3.0)]), bag)
    return bag


@pytest.mark.timeout(60)
def test_truncated_mcap_is_scanned_with_or_without_metadata(ref_bag, tmp_path):
    """A truncated MCAP: bag info reads the same complete ticks whether metadata.yaml exists."""
    bag = str(tmp_path / 'cut')
    shutil.copytree(ref_bag, bag)
    mcap = os.path.join(bag, 'bag.mcap')
    os.truncate(mcap, os.path.getsize(mcap) * 2 // 3)
    code, with_meta = _info(bag)
    assert code == 1
    assert 'DAMAGED' in with_meta and 'File end magic is invalid' in with_meta
    n = _readable(with_meta)
    assert 0 < n < 3000
    os.remove(os.path.join(bag, 'metadata.yaml'))
    code, without = _info(bag)
    assert code == 1 and _readable(without) == n
    # A bag that simply was not closed: no claim about why.
    assert 'killed or stopped by an error' in without


@pytest.mark.timeout(60)
def test_recorder_on_a_full_disk_stops_with_one_line_and_exit_4(tmp_path, capsys, disk_room,
                                                                domain, monkeypatch):
    """The recorder node, fed tick by tick, meets ENOSPC: one line, EXIT_DISK, bag readable."""
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from rosmotor.core.loop import Clock
    from rosmotor.nodes import recorder as recorder_mod
    from rosmotor.nodes.base import RosmotorNode
    from rosmotor.sim.reference import simulate, tick_messages
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))
    monkeypatch.setattr(RosmotorNode, 'failed', False)
    monkeypatch.setattr(recorder_mod, '_write_failure', [0])
    assert recorder_mod.EXIT_DISK == 4
    cfg = config.load(None, [('sim_clock.duration', 3.0)])
    observers = cfg['controller']['observers']
    clock = Clock(cfg['sim_clock']['dt'], cfg['sim_clock']['duration'])
    ticks = []
    simulate(cfg, lambda k, v: ticks.append(tick_messages(clock, k, v, observers)))
    bag = str(tmp_path / 'bag')
    progress = str(tmp_path / 'progress')
    run_file = str(tmp_path / 'run.yaml')
    with open(run_file, 'w', encoding='utf-8') as f:
        f.write(config.dump_yaml({'source': 'graph', 'ticks': clock.n, 'config': cfg}))
    disk_room(400000)
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        node = recorder_mod.RecorderNode(context=ctx, parameter_overrides=[
            Parameter('bag', value=bag), Parameter('progress_file', value=progress),
            Parameter('run_file', value=run_file),
            Parameter('duration', value=3.0)])
        try:
            feed = {name: cb for name, cb in zip(
                node.lockstep, [node._storer(i) for i in range(len(node.lockstep))])}
            for messages in ticks:
                for topic, data in messages:
                    if topic == '/controller/active_observer':
                        node._on_string(data)
                    else:
                        feed[topic](data)
                if node.done:
                    break
            assert node.done and node.exit_code == recorder_mod.EXIT_DISK
            assert RosmotorNode.failed
            node.close()     # as run_node does at exit: must not raise or write again
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    line = _one_line(capsys.readouterr().err)
    assert line.startswith('recorder: bag %s: cannot write (No space left on device' % bag)
    code, text = _info(bag)
    n = _readable(text)
    assert code == 1 and 0 < n < 3000
    assert 'write error: No space left on device' in text
    # The progress file says what the bag holds, not what was handed to the writer.
    with open(progress) as f:
        assert f.read().split()[0] == str(n)


@pytest.fixture
def small_disk(tmp_path):
    """
    A real 2 MB tmpfs (root only; skipped otherwise), unmounted afterwards.
    """
    yield from mounted_tmpfs(str(tmp_path / 'small'), '2m')


@pytest.mark.timeout(120)
def test_reference_on_a_real_full_tmpfs(small_disk, rosmotor_bin):
    """
    A 2 MB tmpfs fills mid-run; then a second run is refused before it starts.

    12 s pass the check before tick 0 (their bag takes at least 1.7 MB) but need
    about 3 MB.
    """
    bag = os.path.join(small_disk, 'bag')
    p = subprocess.run([rosmotor_bin, 'reference', '--duration', '12', '--bag', bag,
                        '--quiet'], capture_output=True, text=True, timeout=100)
    assert p.returncode == EXIT_DISK, p.stderr
    line = _one_line(p.stderr)
    assert bag in line and 'No space left on device' in line
    code, text = _info(bag)
    assert code == 1 and 'write error: No space left on device' in text
    n = _readable(text)
    assert 0 < n < 12000 and '%d complete tick(s)' % n in line
    bag2 = os.path.join(small_disk, 'bag2')
    p = subprocess.run([rosmotor_bin, 'reference', '--duration', '1', '--bag', bag2,
                        '--quiet'], capture_output=True, text=True, timeout=60)
    assert p.returncode == EXIT_DISK
    line = _one_line(p.stderr)
    assert 'would take at least' in line and '%s has' % small_disk in line
    assert not os.path.exists(bag2)


@pytest.mark.graph
@pytest.mark.timeout(180)
def test_launch_on_a_real_full_tmpfs(small_disk, ros_env):
    """The graph's recorder meets a full disk: it names the bag and the cause, exits 4."""
    from graphutil import rosmotor
    bag = os.path.join(small_disk, 'bag')
    p = rosmotor(['launch', '--duration', '12', '--bag', bag, '--quiet'], ros_env,
                 timeout=170, check=False)
    assert p.returncode != 0
    assert 'Traceback' not in p.stderr, p.stderr
    assert 'recorder: bag %s: cannot write (No space left on device' % bag in p.stderr
    assert 'code 4' in p.stderr or 'code %d' % EXIT_DISK in p.stderr, p.stderr
    code, text = _info(bag)
    assert code == 1 and 'write error: No space left on device' in text
    assert _readable(text) > 0


@pytest.fixture
def three_mb_disk(tmp_path):
    """
    A real 3 MB tmpfs (root only; skipped otherwise), unmounted afterwards.
    """
    yield from mounted_tmpfs(str(tmp_path / 'small'), '3m')


@pytest.mark.timeout(120)
def test_grid_on_a_real_full_tmpfs_is_refused_naming_the_disk(three_mb_disk, rosmotor_bin,
                                                              ros_env, tmp_path):
    """Two 150 s runs cannot fit in 3 MB: refused in one line, before any pool or graph."""
    grid = tmp_path / 'grid.yaml'
    grid.write_text('- {observer: ii_observer}\n- {observer: sm_observer}\n')
    out = os.path.join(three_mb_disk, 'grid')
    p = subprocess.run([rosmotor_bin, 'grid', str(grid), '--out', out, '--quiet'],
                       env=ros_env, capture_output=True, text=True, timeout=100)
    assert p.returncode == EXIT_DISK, p.stderr
    line = _one_line(p.stderr)
    assert 'sim_clock.duration 150 s' in line and 'the 2 bags would take at least' in line
    assert '%s has' % three_mb_disk in line and 'scheduler' not in line
    assert os.listdir(three_mb_disk) == []
