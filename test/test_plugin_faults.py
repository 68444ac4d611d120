"""
Plugins that cannot be used, and plugin edges: each refused in one line, only where it is used.

Every plugin here is a throw-away distribution of its own (``pluginutil``),
pip-installed into a temporary directory that only the child processes of
these tests see (PYTHONPATH):

- ``rosmotor-twin-ii`` registers ``ii_observer``, rosmotor's own I&I's name;
- ``rosmotor-dup-a`` and ``rosmotor-dup-b`` both register ``dup_observer``;
- ``rosmotor-fake-ii`` registers ``fake_observer`` under the label ``I&I``;
- ``rosmotor-noimport``'s module fails to import;
- ``rosmotor-baddef`` declares a float parameter with a str default;
- ``rosmotor-intpar`` declares an int parameter with only a lower bound (it works).
"""
import os
import subprocess
import sys

from pluginutil import install, write_plugin
import pytest

from graphutil import assert_same_bag, rosmotor
from rosmotor.wire.bag import Run

pytestmark = pytest.mark.graph
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.dirname(sys.executable)
PAPER = os.path.join(ROOT, 'config', 'paper.yaml')
SHORT = ['--duration', '0.05', '--quiet']


@pytest.fixture(scope='module')
def sites(tmp_path_factory):
    src = str(tmp_path_factory.mktemp('plugin-src'))
    sources = [
        write_plugin(src, 'rosmotor-twin-ii', ['ii_observer = obs:LuObserver'], label='TWIN'),
        write_plugin(src, 'rosmotor-dup-a', ['dup_observer = obs:LuObserver'], label='DUPA'),
        write_plugin(src, 'rosmotor-dup-b', ['dup_observer = obs:LuObserver'], label='DUPB'),
        write_plugin(src, 'rosmotor-fake-ii', ['fake_observer = obs:LuObserver'], label='I&I'),
        write_plugin(src, 'rosmotor-noimport', ['gone_observer = obs:LuObserver'],
                     body='import rosmotor_no_such_dependency\n'),
        write_plugin(src, 'rosmotor-baddef', ['baddef_observer = obs:LuObserver'], label='BAD',
                     extra="'mode': ObserverParam('float', 'fast', 'a float, str default'),"),
        write_plugin(src, 'rosmotor-intpar', ['int_observer = obs:LuObserver'], label='INT',
                     extra="'window': ObserverParam('int', 3, 'ticks of a window', lo=0),"),
    ]
    return install(sources, str(tmp_path_factory.mktemp('plugin-sites')))


def _env(ros_env, sites, *dists):
    return dict(ros_env, PYTHONPATH=os.pathsep.join(sites[d] for d in dists))


def _one_line(r, *words):
    """
    The command failed with exit code 2 and one line on stderr holding every word.
    """
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, (r.returncode, r.stderr)
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


def _names(env):
    r = subprocess.run([sys.executable, '-c', 'from rosmotor.observers import registry; '
                        'print(" ".join(registry.names()))'], env=env, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return r.stdout.split()


@pytest.mark.timeout(180)
def test_a_plugin_over_a_builtin_is_refused_naming_both(sites, ros_env, tmp_path):
    env = _env(ros_env, sites, 'rosmotor-twin-ii')
    assert 'ii_observer' not in _names(env)
    bag = str(tmp_path / 'a')
    r = rosmotor(['reference', '--bag', bag] + SHORT, env, check=False, timeout=120)
    line = _one_line(r, 'ii_observer', 'rosmotor (rosmotor.observers.ii:IIObserver)',
                     'rosmotor-twin-ii (rosmotor_twin_ii.obs:LuObserver)')
    assert 'configuration error' not in line
    assert not os.path.exists(bag)
    # A run that does not use the name is not affected.
    rosmotor(['reference', '--bag', str(tmp_path / 'b'), '--param',
              'controller.observers=[sm_observer]', '--param',
              'controller.active_observer=sm_observer'] + SHORT, env, timeout=120)


@pytest.mark.timeout(180)
def test_two_plugins_under_one_name_are_refused_naming_both(sites, ros_env, tmp_path):
    env = _env(ros_env, sites, 'rosmotor-dup-a', 'rosmotor-dup-b')
    assert _names(env) == ['ii_observer', 'sm_observer', 'ekf_observer']
    r = rosmotor(['reference', '--observer', 'dup_observer', '--bag', str(tmp_path / 'a')] +
                 SHORT, env, check=False, timeout=120)
    _one_line(r, 'dup_observer', 'rosmotor-dup-a', 'rosmotor-dup-b')
    rosmotor(['reference', '--bag', str(tmp_path / 'b')] + SHORT, env, timeout=120)


@pytest.mark.timeout(180)
def test_a_plugin_with_a_taken_label_is_refused_naming_both(sites, ros_env, tmp_path):
    env = _env(ros_env, sites, 'rosmotor-fake-ii')
    assert 'fake_observer' not in _names(env)
    r = rosmotor(['reference', '--observer', 'fake_observer', '--bag', str(tmp_path / 'a')] +
                 SHORT, env, check=False, timeout=120)
    _one_line(r, 'fake_observer', 'rosmotor-fake-ii', "'I&I'", 'ii_observer', '(from rosmotor)')
    rosmotor(['reference', '--bag', str(tmp_path / 'b')] + SHORT, env, timeout=120)


@pytest.mark.timeout(240)
def test_a_plugin_that_fails_to_import_is_named_with_its_error(sites, ros_env, tmp_path):
    env = _env(ros_env, sites, 'rosmotor-noimport')
    words = ('gone_observer', 'entry point gone_observer = rosmotor_noimport.obs:LuObserver',
             'rosmotor-noimport',
             "ModuleNotFoundError: No module named 'rosmotor_no_such_dependency'")
    for cmd in (['reference'], ['launch']):
        bag = str(tmp_path / cmd[0])
        r = rosmotor(cmd + ['--observer', 'gone_observer', '--bag', bag] + SHORT, env,
                     check=False, timeout=120)
        _one_line(r, *words)
        assert not os.path.exists(bag)
    node = subprocess.run([os.path.join(BIN, 'observer'), '--ros-args', '-r',
                           '__node:=gone_observer'], env=env, capture_output=True, text=True,
                          timeout=60)
    _one_line(node, *words)
    bad = rosmotor(['reference', '--observer', 'nosuch_observer'] + SHORT, env, check=False)
    _one_line(bad, "unknown observer 'nosuch_observer'", 'broken: gone_observer')


@pytest.mark.timeout(300)
def test_a_plugin_whose_default_breaks_its_rule_is_refused_only_where_used(
        sites, ros_env, tmp_path):
    env = _env(ros_env, sites, 'rosmotor-baddef')
    words = ('baddef_observer', 'rosmotor-baddef', "parameter mode: its default 'fast' is "
             'not a number')
    for cmd in (['reference', '--observer', 'baddef_observer'],
                ['launch', '--observer', 'baddef_observer'],
                ['reference', '--param', 'baddef_observer.l1=3.0'],
                ['reference', '--param', 'controller.observers=[ii_observer, baddef_observer]']):
        bag = str(tmp_path / 'never')
        line = _one_line(rosmotor(cmd + ['--bag', bag] + SHORT, env, check=False, timeout=120),
                         *words)
        assert 'configuration error' not in line
        assert not os.path.exists(bag)
    sweep = rosmotor(['sweep', '--param', 'baddef_observer.l1', '--values', '1,2', '--out',
                      str(tmp_path / 'sw')] + SHORT, env, check=False)
    _one_line(sweep, *words)
    _one_line(rosmotor(['param', 'list', 'baddef_observer'], env, check=False), *words)
    listed = rosmotor(['param', 'list'], env).stdout
    assert 'ii_observer.k1' in listed and 'baddef_observer' not in listed
    # Runs that do not use it are unaffected.
    rosmotor(['reference', '--bag', str(tmp_path / 'ok')] + SHORT, env, timeout=120)
    out = str(tmp_path / 'sweep')
    r = rosmotor(['sweep', '--param', 'ii_observer.k1', '--values', '1,2', '--out', out] +
                 SHORT, env, timeout=180)
    assert '2 runs' in r.stdout and 'Traceback' not in r.stderr


@pytest.mark.timeout(400)
@pytest.mark.parametrize('mode', [[], ['--composed']], ids=['multi-process', 'composed'])
def test_an_int_parameter_with_only_a_lower_bound_runs_everywhere(
        mode, sites, ros_env, tmp_path):
    env = _env(ros_env, sites, 'rosmotor-intpar')
    run = ['--observer', 'int_observer', '--param', 'int_observer.window=5', '--noise', '3e-4',
           '--duration', '1', '--quiet']
    ref, g = str(tmp_path / 'ref'), str(tmp_path / 'g')
    rosmotor(['reference', '--bag', ref] + run, env, timeout=120)
    r = rosmotor(['launch', '--bag', g] + mode + run, env, timeout=300)
    assert 'WARNING' not in r.stderr, r.stderr
    assert_same_bag(ref, g)
    bag = Run(g)
    assert bag.config['int_observer']['window'] == 5
    listed = rosmotor(['param', 'list', 'int_observer'], env).stdout
    row = next(line for line in listed.splitlines() if line.startswith('int_observer.window'))
    assert row.split()[:3] == ['int_observer.window', 'int', '3'] and 'an integer >= 0' in row
    assert set(bag.series('/controller/torque')['frame_id']) == {'int_observer'}


@pytest.mark.timeout(120)
@pytest.mark.parametrize('value, rule', [
    ('l1: -3.0', 'int_observer.l1 = -3.0: must be a finite number > 0'),
    ('window: -1', 'int_observer.window = -1: must be a finite number >= 0'),
    ('window: 2.5', "int_observer.window: 2.5 is not a whole number")])
def test_a_plugin_node_started_directly_refuses_a_bad_value_in_one_line(
        value, rule, sites, ros_env, tmp_path):
    env = _env(ros_env, sites, 'rosmotor-intpar')
    bad = tmp_path / 'bad.yaml'
    bad.write_text('int_observer:\n  ros__parameters:\n    %s\n' % value)
    r = subprocess.run([os.path.join(BIN, 'observer'), '--ros-args', '-r', '__node:=int_observer',
                        '--params-file', PAPER, '--params-file', str(bad)], env=env,
                       capture_output=True, text=True, timeout=60)
    _one_line(r, 'int_observer: configuration error: ' + rule)
