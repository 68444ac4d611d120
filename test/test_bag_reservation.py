"""
Every command that writes a bag reserves it; the reservation's lock file goes when it is done.

Two runs into one bag: the loser gets one line, never a traceback. The lock
file ``$TMPDIR/rosmotor-bags/<hash>.lock`` is removed on release, and removing
it keeps the reservation race-safe (a process that opened the file just before
it went starts again on the new one).
"""
import os
import subprocess
import sys

import pytest

from graphutil import rosmotor
from rosmotor import config
from rosmotor.wire import bag as bag_mod
from rosmotor.wire.bag import BagInUse, BagWriter, HOLDER_ENV, reserve_bag
from rosmotor.wire.bag import lock as lock_mod

ROSMOTOR = os.path.join(os.path.dirname(sys.executable), 'rosmotor')
OBSERVERS = ['ii_observer', 'sm_observer']
IN_USE = 'rosmotor: bag %s: another rosmotor run is writing it (choose a new directory)'
# Holds a reservation in a process of its own until its stdin closes.
HOLD = ('import sys; from rosmotor.wire.bag import reserve_bag; r = reserve_bag(sys.argv[1]); '
        'print("held", flush=True); sys.stdin.read(); r.release()')


@pytest.fixture
def tmpdir_env(tmp_path, monkeypatch):
    """A TMPDIR of this test's own (for this process and its children), and its lock dir."""
    tmp = tmp_path / 'tmpdir'
    tmp.mkdir()
    monkeypatch.setenv('TMPDIR', str(tmp))
    monkeypatch.delenv(HOLDER_ENV, raising=False)
    import tempfile
    monkeypatch.setattr(tempfile, 'tempdir', None)    # gettempdir() reads TMPDIR again
    return dict(os.environ), str(tmp / 'rosmotor-bags')


def _holder(bag, env):
    p = subprocess.Popen([sys.executable, '-c', HOLD, bag], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True, env=env)
    assert p.stdout.readline().strip() == 'held'
    return p


@pytest.mark.timeout(120)
def test_reference_into_a_reserved_bag_is_refused_in_one_line(tmp_path, tmpdir_env):
    env, _ = tmpdir_env
    bag = str(tmp_path / 'bag')
    holder = _holder(bag, env)
    try:
        r = subprocess.run([ROSMOTOR, 'reference', '--duration', '0.5', '--bag', bag,
                            '--quiet'], env=env, capture_output=True, text=True, timeout=60)
    finally:
        holder.communicate('', timeout=30)
    assert r.returncode == 2
    assert r.stderr.strip() == IN_USE % bag
    assert not os.path.exists(bag)


@pytest.mark.timeout(300)
def test_two_concurrent_references_into_one_bag(tmp_path, tmpdir_env):
    env, locks = tmpdir_env
    bag = str(tmp_path / 'same')
    cmd = [ROSMOTOR, 'reference', '--duration', '20', '--bag', bag, '--quiet']
    procs = [subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for _ in range(2)]
    outs = [p.communicate(timeout=240) for p in procs]
    codes = sorted(p.returncode for p in procs)
    assert codes == [0, 2], outs
    loser = outs[[p.returncode for p in procs].index(2)][1]
    assert 'Traceback' not in loser and len(loser.strip().splitlines()) == 1, loser
    # The loser met the reservation, or (started late) the finished bag.
    assert loser.strip() in (IN_USE % bag, 'rosmotor: bag %s: already exists (choose a new '
                                           'directory)' % bag)
    assert rosmotor(['bag', 'info', bag], env, check=False).returncode == 0
    assert os.listdir(locks) == []


@pytest.mark.timeout(120)
def test_lock_files_go_when_the_bag_is_done(tmp_path, tmpdir_env):
    env, locks = tmpdir_env
    cfg = config.load(None, [('sim_clock.duration', 0.1)])
    bag = str(tmp_path / 'a')
    with BagWriter(bag, OBSERVERS, {'config': cfg}) as w:
        assert len(os.listdir(locks)) == 1
        w.write('/clock', 0, b'\x00\x01\x00\x00' + bytes(8))
    assert os.listdir(locks) == []
    # A bag that cannot be created, a refused one and a reference run leave none either.
    with pytest.raises(bag_mod.BagError):
        BagWriter(bag, OBSERVERS, {'config': cfg})
    assert os.listdir(locks) == []
    r = subprocess.run([ROSMOTOR, 'reference', '--duration', '0.5', '--bag',
                        str(tmp_path / 'b'), '--quiet'], env=env, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert os.listdir(locks) == []


@pytest.mark.timeout(60)
def test_removing_the_lock_file_keeps_the_reservation_race_safe(tmp_path, tmpdir_env,
                                                                monkeypatch):
    """A process that opened the lock file just before its holder removed it starts again."""
    env, locks = tmpdir_env
    bag = str(tmp_path / 'bag')
    first = reserve_bag(bag)
    lock = lock_mod._lock_path(bag)
    real_open, opened = os.open, []

    def open_then_holder_lets_go(path, flags, mode=0o777):
        fd = real_open(path, flags, mode)
        if path == lock and not opened:
            opened.append(os.fstat(fd).st_ino)
            first.release()     # between this open and its flock
        return fd
    monkeypatch.setattr(os, 'open', open_then_holder_lets_go)
    second = reserve_bag(bag)
    monkeypatch.setattr(os, 'open', real_open)
    try:
        assert opened and second.held
        # It holds the file that is at the path now, not the one that was removed.
        assert os.stat(lock).st_ino == os.fstat(second._fd).st_ino
        # So a third process meets it, and is refused.
        r = subprocess.run([sys.executable, '-c', HOLD, bag], env=env, capture_output=True,
                           text=True, timeout=60, input='')
        assert r.returncode != 0 and 'another rosmotor run is writing it' in r.stderr
        with pytest.raises(BagInUse):
            reserve_bag(bag)
    finally:
        second.release()
    assert os.listdir(locks) == []


@pytest.mark.timeout(60)
def test_a_recorder_may_write_the_bag_its_launcher_holds(tmp_path, tmpdir_env):
    """The launcher's reservation passes to the processes it starts, and to no one else."""
    from rosmotor.graph.domains import reserve_bag as launcher_reserve
    env, locks = tmpdir_env
    bag = str(tmp_path / 'bag')
    held = launcher_reserve(bag)
    try:
        assert os.environ[HOLDER_ENV] == str(os.getpid())
        child = [sys.executable, '-c', 'import sys; from rosmotor.wire.bag import reserve_bag; '
                 'r = reserve_bag(sys.argv[1], handed_over=True); print(r.held)', bag]
        ok = subprocess.run(child, env=dict(os.environ), capture_output=True, text=True,
                            timeout=60)
        assert ok.returncode == 0 and ok.stdout.strip() == 'False', ok.stderr
        stranger = dict(os.environ)
        del stranger[HOLDER_ENV]
        no = subprocess.run(child, env=stranger, capture_output=True, text=True, timeout=60)
        assert no.returncode != 0 and 'another rosmotor run is writing it' in no.stderr
    finally:
        held.release()
    assert os.listdir(locks) == []
