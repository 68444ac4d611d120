"""
A third-party observer plugin, installed apart from rosmotor, through every verb of SPEC section 7.

``examples/rosmotor_hg_observer`` is a separate ament_python package that registers
``hg_observer`` (a high-gain observer without an array model) under the entry-point
group ``rosmotor.observers``. It is installed with pip into a temporary directory
that only the child processes of these tests see (PYTHONPATH); rosmotor itself is
not touched. Then: its node starts, ``launch --observer`` and ``--param`` run it in
the graph (bag equal to the reference loop's), a live swap reaches it, ``compare``
labels and overlays it, ``replay --observer`` re-estimates with it and ``sweep``
sweeps it one run at a time.
"""
import json
import os
import subprocess
import sys

import pytest

from graphutil import assert_same_bag, rosmotor, running, swap_then_stop, swapped_at, \
    wait_for_ticks
from rosmotor.wire.bag import Run

pytestmark = pytest.mark.graph
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXAMPLE = os.path.join(ROOT, 'examples', 'rosmotor_hg_observer')
BIN = os.path.dirname(sys.executable)


@pytest.fixture(scope='module')
def site(tmp_path_factory):
    target = tmp_path_factory.mktemp('plugin') / 'site'
    r = subprocess.run([sys.executable, '-m', 'pip', 'install', '-q', '--no-deps',
                        '--no-build-isolation', '--disable-pip-version-check', '--target',
                        str(target), EXAMPLE], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert not os.path.exists(os.path.join(ROOT, 'rosmotor_hg_observer'))
    return str(target)


@pytest.fixture
def env(site, ros_env):
    return dict(ros_env, PYTHONPATH=site)


RUN = ['--noise', '3e-4', '--duration', '2', '--quiet']


@pytest.mark.timeout(120)
def test_the_plugin_is_registered_and_its_node_starts(env, site):
    r = subprocess.run([sys.executable, '-c', 'from rosmotor import config; '
                        'print(" ".join(config.OBSERVERS))'], env=env, capture_output=True,
                       text=True, timeout=60)
    assert r.stdout.split() == ['ii_observer', 'sm_observer', 'ekf_observer', 'hg_observer'], \
        r.stderr
    for cmd in ([os.path.join(site, 'bin', 'hg_observer'), '--help'],
                [os.path.join(BIN, 'observer'), '--help', '--ros-args', '-r',
                 '__node:=hg_observer']):
        h = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=60)
        assert h.returncode == 0 and 'usage: hg_observer' in h.stdout, h.stdout + h.stderr
        assert 'high-gain' in h.stdout
    # Without the plugin installed the name is refused in one line.
    bad = rosmotor(['reference', '--observer', 'hg_observer', '--bag', '/nonexistent/x'],
                   dict(env, PYTHONPATH=''), check=False, timeout=60)
    assert bad.returncode == 2 and 'hg_observer' in bad.stderr


@pytest.mark.timeout(300)
def test_launch_param_compare_replay_with_the_plugin(env, tmp_path):
    over = ['--param', 'hg_observer.eps=0.1']
    ref, g = str(tmp_path / 'ref'), str(tmp_path / 'g')
    rosmotor(['reference', '--observer', 'hg_observer', '--bag', ref] + RUN + over, env)
    out = rosmotor(['launch', '--observer', 'hg_observer', '--bag', g] + RUN + over, env)
    assert 'ticks' in out.stdout
    assert_same_bag(ref, g)
    run = Run(g)
    assert run.config['hg_observer']['eps'] == 0.1
    assert set(run.series('/controller/torque')['frame_id']) == {'hg_observer'}
    assert len(run.raw['/hg_observer/estimate']) == 2000
    # Re-estimation with another eps, then a comparison with an I&I run.
    ii, rep = str(tmp_path / 'ii'), str(tmp_path / 'rep')
    rosmotor(['reference', '--observer', 'ii_observer', '--bag', ii] + RUN, env)
    rosmotor(['replay', ii, '--observer', 'hg_observer', '--param', 'hg_observer.eps=0.02',
              '--bag', rep, '--quiet'], env)
    assert len(Run(rep).raw['/hg_observer/estimate']) == 2000
    cmp_dir = str(tmp_path / 'cmp')
    rosmotor(['compare', g, ii, rep, '--out', cmp_dir, '--window', '0.5'], env)
    with open(os.path.join(cmp_dir, 'metrics.json')) as f:
        metrics = json.load(f)
    assert [m['observer'] for m in metrics][:2] == ['hg_observer', 'ii_observer']
    report = open(os.path.join(cmp_dir, 'report.md')).read()
    assert '| HG |' in report.replace('  ', ' ') or ' HG ' in report
    assert '## I&I vs HG' in report
    assert any('overlay' in p for m in metrics for p in m['figures']) or \
        any(n.startswith('overlay') for n in os.listdir(os.path.join(cmp_dir, 'figures')))


@pytest.mark.timeout(300)
def test_live_swap_to_the_plugin(env, tmp_path):
    bag = str(tmp_path / 'live')
    # Far longer than the test: stopped by Ctrl-C once the swap has run for 500 ticks.
    args = ['launch', '--bag', bag, '--duration', '3600', '--quiet', '--param',
            'controller.observers=[ii_observer, hg_observer]']
    with running(args, env) as p:
        wait_for_ticks(p, 200)
        out, err = swap_then_stop(p, env, 'hg_observer')
    assert p.returncode == 130, err
    _, k, _ = swapped_at(bag, 'ii_observer', 'hg_observer')
    assert k >= 200


@pytest.mark.timeout(300)
def test_sweep_of_the_plugin_one_run_at_a_time(env, tmp_path):
    out = str(tmp_path / 'sweep')
    r = rosmotor(['sweep', '--param', 'hg_observer.eps', '--values', '0.02,0.1',
                  '--duration', '1', '--noise', '3e-4', '--seeds', '2', '--out', out,
                  '--quiet'], env, timeout=240)
    assert '4 runs' in r.stdout
    with open(os.path.join(out, 'sweep.json')) as f:
        table = json.load(f)['table']
    assert [row['value'] for row in table] == [0.02, 0.1]
    assert [row['runs'] for row in table] == [2, 2]
    # A smaller eps is a faster observer that passes more noise: the rows must differ.
    by = {row['value']: row['rms_velocity_error_median'] for row in table}
    assert by[0.02] is not None and by[0.02] != by[0.1]
