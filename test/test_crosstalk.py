"""
Graphs never hear each other, and the launcher never claims more than the bag holds.

Two launches in one user-set ROS_DOMAIN_ID (as with an ``export`` in ``.bashrc``):
the second is refused before any node starts. A foreign graph that joins the
domain during a run (nodes started by hand) is found by the clock within a
moment: the run stops, names the domain and keeps the bag closed.
"""
import os
import signal
import subprocess
import sys

import pytest

from graphutil import assert_same_bag, rosmotor, running, start, wait_for_ticks
from rosmotor.bag import Run

pytestmark = pytest.mark.graph
RUN = ['--noise', '3e-4', '--duration', '3', '--quiet']
BIN = os.path.dirname(sys.executable)


@pytest.mark.timeout(300)
@pytest.mark.parametrize('mode', [[], ['--composed']], ids=['multi-process', 'composed'])
def test_second_launch_in_a_user_set_domain_is_refused(mode, tmp_path, ros_env):
    ref, a, b = (str(tmp_path / n) for n in ('ref', 'a', 'b'))
    rosmotor(['reference', '--bag', ref] + RUN, ros_env)
    with running(['launch', '--bag', a] + RUN + mode, ros_env) as pa:
        wait_for_ticks(pa, 100)
        second = rosmotor(['launch', '--bag', b, '--noise', '0'] + RUN[2:] + mode, ros_env,
                          check=False, timeout=60)
        out, err = pa.communicate(timeout=240)
    assert second.returncode == 2
    lines = second.stderr.strip().splitlines()
    assert len(lines) == 1, second.stderr
    assert 'ROS_DOMAIN_ID=%s is in use by another rosmotor graph' % ros_env['ROS_DOMAIN_ID'] \
        in lines[0] and 'unset ROS_DOMAIN_ID' in lines[0]
    assert not os.path.exists(b)
    assert pa.returncode == 0, err
    assert_same_bag(ref, a)


def _foreign(env, tmp_path, what):
    """
    Start a foreign graph by hand in the same domain (no launcher, no domain lock).
    """
    from rosmotor import config
    params = tmp_path / 'foreign.yaml'
    cfg = config.load(None, [('sim_clock.duration', 60.0)])
    cfg['recorder'].update(bag=str(tmp_path / 'foreign_bag'))
    params.write_text(config.to_params_yaml(cfg))
    if what == 'composed':
        cmd = [sys.executable, '-m', 'rosmotor.nodes.composed']
    else:
        cmd = [os.path.join(BIN, what)]
    return subprocess.Popen(cmd + ['--ros-args', '--params-file', str(params)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)


@pytest.mark.timeout(300)
@pytest.mark.parametrize('mode,foreign', [([], 'plant'), (['--composed'], 'composed')],
                         ids=['multi-process', 'composed'])
def test_foreign_graph_joining_the_domain_stops_the_run(mode, foreign, tmp_path, ros_env):
    bag = str(tmp_path / 'g')
    p = start(['launch', '--bag', bag, '--duration', '60', '--quiet'] + mode, ros_env)
    intruder = None
    try:
        wait_for_ticks(p, 1000)
        intruder = _foreign(ros_env, tmp_path, foreign)
        out, err = p.communicate(timeout=120)
    finally:
        for q in (p, intruder):
            if q is not None and q.poll() is None:
                os.killpg(q.pid, signal.SIGKILL)
                q.wait()
    assert p.returncode == 1, err
    assert 'another graph runs in ROS_DOMAIN_ID=%s' % ros_env['ROS_DOMAIN_ID'] in err, err
    assert 'Traceback' not in err
    run = Run(bag)   # closed, and what it holds is said
    n = len(run.raw['/clock'])
    assert 1000 <= n < 60000
    assert 'holds %d complete ticks' % n in err, err


@pytest.mark.timeout(120)
def test_two_launches_into_one_bag_the_loser_is_refused(tmp_path, ros_env):
    from rosmotor.domains import reserve_bag
    bag = str(tmp_path / 'same')
    held = reserve_bag(bag)     # what a first launch into this bag holds while it starts
    try:
        r = rosmotor(['launch', '--bag', bag] + RUN, ros_env, check=False, timeout=60)
    finally:
        held.release()
    assert r.returncode == 2
    assert r.stderr.strip() == ('rosmotor: bag %s: another rosmotor run is writing it '
                                '(choose a new directory)' % bag)
    assert not os.path.exists(bag)


@pytest.mark.timeout(120)
def test_bag_whose_parent_is_a_file_is_named_so(tmp_path, ros_env):
    (tmp_path / 'file').write_text('x')
    bag = str(tmp_path / 'file' / 'bag')
    for cmd in (['launch'],):
        r = rosmotor(cmd + ['--bag', bag] + RUN, ros_env, check=False, timeout=60)
        assert r.returncode == 2
        assert 'is not a directory' in r.stderr and 'Traceback' not in r.stderr, r.stderr


@pytest.mark.timeout(300)
def test_launch_leaves_no_temporary_directory(tmp_path, ros_env):
    env = dict(ros_env, TMPDIR=str(tmp_path / 'tmp'))
    os.makedirs(env['TMPDIR'])
    rosmotor(['launch', '--bag', str(tmp_path / 'a')] + RUN[2:] + ['--duration', '0.2'], env)
    src = str(tmp_path / 'a')
    rosmotor(['replay', src, '--observer', 'sm_observer', '--bag', str(tmp_path / 'r'),
              '--quiet'], env)
    left = [n for n in os.listdir(env['TMPDIR']) if n.startswith(('rosmotor-run-',
                                                                  'rosmotor-replay-'))]
    assert left == []


@pytest.mark.timeout(120)
def test_paper_with_a_bad_duration_writes_nothing(tmp_path, ros_env):
    out = str(tmp_path / 'paper')
    r = rosmotor(['paper', '--out', out, '--duration', '-1'], ros_env, check=False, timeout=60)
    assert r.returncode == 2 and 'duration' in r.stderr and 'Traceback' not in r.stderr
    assert not os.path.exists(out)
