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
    # Paced, and far longer than the test: it runs until the Ctrl-C below.
    with running(['launch', '--bag', bag, '--duration', '3600', '--quiet',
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


@pytest.mark.timeout(120)
def test_a_run_whose_active_observer_never_started_fails(tmp_path, ros_env, domain,
                                                         monkeypatch):
    import io
    import sys
    from rosmotor import config
    from rosmotor.graph.launch import Graph
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))
    cfg = config.load(overrides=[('sim_clock.duration', 2.0)])
    assert cfg['controller']['observers'] == ['ii_observer', 'sm_observer']
    stream = io.StringIO()
    g = Graph(cfg, str(tmp_path / 'a'), stream=stream, commands={
        'ii_observer': [sys.executable, '-c', 'import sys; sys.exit(1)']})
    assert g.run(show_progress=False) == 1
    assert g.failed == ['ii_observer']
    text = stream.getvalue()
    assert ('launch: the active observer ii_observer ended (exit code 1) before the recorder '
            'reported any tick: the run is stopped') in text, text
    assert 'goes on without it' not in text
    assert not [k for k in g.procs.values() if k.poll() is None]


PAPER = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'config',
                     'paper.yaml')


@pytest.mark.timeout(120)
@pytest.mark.parametrize('node, value, line', [
    ('ii_observer', 'k1: -3.0', 'ii_observer.k1 = -3.0: must be a finite number > 0'),
    ('plant', 'seed: -1', 'plant.seed = -1: must be an integer >= 0'),
    ('sim_clock', 'recorder_window: -5', 'sim_clock.recorder_window = -5: must be an integer'),
    ('controller', 'alpha1: -1.0', 'controller.alpha1 = -1.0: must be a finite number > 0'),
    ('sm_observer', 'gamma_0: [1.0, -2.0]', 'sm_observer.gamma_0 = [1.0, -2.0]: every element')])
def test_a_node_started_directly_refuses_a_bad_value_in_one_line(node, value, line, tmp_path,
                                                                 ros_env):
    import subprocess
    import sys
    bad = tmp_path / 'bad.yaml'
    bad.write_text('%s:\n  ros__parameters:\n    %s\n' % (node, value))
    r = subprocess.run([os.path.join(os.path.dirname(sys.executable), node), '--ros-args',
                        '--params-file', PAPER, '--params-file', str(bad)], env=ros_env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().startswith('%s: configuration error: %s' % (node, line)), r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
