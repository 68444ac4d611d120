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
from rosmotor.wire.bag import Run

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
