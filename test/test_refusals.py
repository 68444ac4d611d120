"""
Refusals of the launcher, replay and param set: one line that names the problem, nothing written.
"""
import os

import pytest

from graphutil import rosmotor, running, wait_for_ticks

pytestmark = pytest.mark.graph
RUN = ['--noise', '3e-4', '--duration', '3', '--quiet']


@pytest.mark.timeout(120)
def test_two_launches_into_one_bag_the_loser_is_refused(tmp_path, ros_env):
    from rosmotor.graph.domains import reserve_bag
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
    for cmd in (['launch'], ['reference']):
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


@pytest.mark.timeout(120)
@pytest.mark.parametrize('rate', ['-1', 'nan', 'inf'])
def test_replay_refuses_a_bad_rate(rate, tmp_path, ros_env):
    bag = str(tmp_path / 'a')
    rosmotor(['reference', '--bag', bag, '--duration', '0.05', '--quiet'], ros_env)
    r = rosmotor(['replay', bag, '--rate', rate, '--quiet'], ros_env, check=False, timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip().startswith('rosmotor: replay: --rate') and '>= 0' in r.stderr


@pytest.mark.timeout(300)
def test_param_set_of_an_unknown_name_lists_the_node_parameters(tmp_path, ros_env):
    bag = str(tmp_path / 'live')
    with running(['launch', '--bag', bag, '--duration', '20', '--quiet',
                  '--param', 'sim_clock.real_time_factor=2.0'], ros_env) as p:
        wait_for_ticks(p, 100)
        r = rosmotor(['param', 'set', '/controller', 'nosuchparam', '1'], ros_env,
                     check=False, timeout=60)
        os.killpg(p.pid, 2)
        p.communicate(timeout=120)
    assert r.returncode == 1
    line = r.stderr.strip()
    assert line.startswith('rosmotor param: /controller has no parameter nosuchparam'), line
    assert 'active_observer' in line and 'alpha1' in line and '[]' not in line
