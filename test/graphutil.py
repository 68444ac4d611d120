"""Helpers for tests that run the node graph: start launches, compare bags."""
import os
import signal
import subprocess
import sys

from rosmotor.wire.bag import read_raw

BIN = os.path.join(os.path.dirname(sys.executable), 'rosmotor')


def rosmotor(args, env, timeout=240, check=True):
    """
    Run the rosmotor command; returns the CompletedProcess (text).
    """
    r = subprocess.run([BIN] + list(args), env=env, capture_output=True, text=True,
                       timeout=timeout)
    if check:
        assert r.returncode == 0, 'rosmotor %s failed (%d):\n%s\n%s' % (
            ' '.join(args), r.returncode, r.stdout, r.stderr)
    return r


def start(args, env):
    """
    Start a rosmotor command in the background (own session; stop by PID).
    """
    return subprocess.Popen([BIN] + list(args), env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)


def assert_same_bag(a, b, topics=None):
    """
    Every topic of two bags holds the same messages, byte for byte, same log times.
    """
    ra, rb = read_raw(a, topics), read_raw(b, topics)
    assert sorted(ra) == sorted(rb)
    for topic in ra:
        assert len(ra[topic]) == len(rb[topic]), topic
        for i, (x, y) in enumerate(zip(ra[topic], rb[topic])):
            assert x == y, '%s: message %d differs (%r vs %r)' % (topic, i, x, y)


def wait_for_ticks(launcher, ticks, timeout=120.0):
    """
    Wait until the launch ``launcher`` (a Popen) reports ``ticks`` recorded ticks.

    Polls the launch's run marker; returns the ticks reported.
    """
    import time
    from rosmotor.graph.domains import active_runs
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        assert launcher.poll() is None, 'launch ended early: %s' % (launcher.communicate(),)
        for pid, _, _, done in active_runs():
            if pid == launcher.pid and done >= ticks:
                return done
        time.sleep(0.05)
    raise AssertionError('launch did not reach tick %d within %.0f s' % (ticks, timeout))


def swap_then_stop(p, env, observer, ticks=500):
    """
    Swap the running launch ``p`` to ``observer`` (``rosmotor param set``), let it run
    ``ticks`` more ticks, then Ctrl-C it; returns the launch's ``(stdout, stderr)``.
    """
    ok = rosmotor(['param', 'set', '/controller', 'active_observer', observer], env,
                  timeout=60)
    assert 'active_observer' in ok.stdout
    # Accepted means applied from the controller's next tick on: ``ticks`` after now.
    return run_on_then_stop(p, ticks)


def run_on_then_stop(p, ticks=500):
    """
    Let the running launch ``p`` record ``ticks`` more ticks, then Ctrl-C it; returns the
    launch's ``(stdout, stderr)``.
    """
    wait_for_ticks(p, wait_for_ticks(p, 0) + ticks)
    p.send_signal(signal.SIGINT)
    return p.communicate(timeout=120)


def swapped_at(bag, first, second):
    """
    The tick of the one swap from ``first`` to ``second`` in ``bag``, checked against the
    torque's observer on every tick; returns ``(Run, tick, ticks in the bag)``.
    """
    from rosmotor.wire.bag import Run
    run = Run(bag)
    swaps = run.strings('/controller/active_observer')
    assert [s for _, s in swaps] == [first, second]
    frames = run.series('/controller/torque')['frame_id']
    k = int(swaps[1][0] // 1000000)
    assert 0 < k < len(frames), (k, len(frames))
    assert set(frames[:k]) == {first} and set(frames[k:]) == {second}
    return run, k, len(frames)


def children(pid):
    """
    PIDs of the direct children of ``pid``.
    """
    out = []
    for task in os.listdir('/proc/%d/task' % pid):
        with open('/proc/%d/task/%s/children' % (pid, task)) as f:
            out += [int(x) for x in f.read().split()]
    return out


def cmdline(pid):
    """
    The command line of a process, as one string.
    """
    with open('/proc/%d/cmdline' % pid, 'rb') as f:
        return f.read().replace(b'\0', b' ').decode()


def alive(pid):
    """
    True if ``pid`` exists and is not a zombie.
    """
    try:
        with open('/proc/%d/stat' % pid) as f:
            return f.read().split(')')[-1].split()[0] != 'Z'
    except FileNotFoundError:
        return False


class running:
    """
    ``with running(args, env) as p``: a background rosmotor command that is
    killed (by PID) if the block leaves it running.
    """

    def __init__(self, args, env):
        self.p = start(args, env)

    def __enter__(self):
        return self.p

    def __exit__(self, *exc):
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait()


def scalar_rows(cfg):
    """
    ``(y, x1, x2, u, r, xh1, xh2, th1, th2)`` every tick of the reference loop (active observer).
    """
    import numpy as np
    from rosmotor.sim.reference import simulate
    rows = []

    def on_tick(k, v):
        e = v['estimates'][v['active']]
        rows.append((v['y'], v['x1'], v['x2'], v['u'], v['r'], e[0], e[1], e[2], e[3]))

    simulate(cfg, on_tick)
    return np.array(rows)


def simulated_run(cfg, label):
    """
    The :class:`~rosmotor.analysis.metrics.RunData` of the reference loop's run of ``cfg``.
    """
    from rosmotor.analysis.metrics import RunData
    from rosmotor.sim.reference import trace
    tr = trace(cfg)
    if tr.error is not None:
        raise tr.error
    return RunData.from_trace(cfg, tr, label)


def mounted_tmpfs(path, size):
    """
    A real tmpfs of ``size`` (mount's ``size=``, as ``1m``) at ``path``, for a fixture.

    Yields ``path`` once mounted and unmounts it afterwards; skips the test unless
    it runs as root and a tmpfs can be mounted here.
    """
    import pytest
    if os.geteuid() != 0:
        pytest.skip('mounting a tmpfs needs root')
    os.makedirs(path)
    r = subprocess.run(['mount', '-t', 'tmpfs', '-o', 'size=%s' % size, 'tmpfs', str(path)],
                       capture_output=True, text=True, timeout=20)
    if r.returncode != 0:
        pytest.skip('cannot mount a tmpfs here: %s' % r.stderr.strip())
    try:
        yield path
    finally:
        subprocess.run(['umount', str(path)], capture_output=True, timeout=20)
