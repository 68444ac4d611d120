"""
``rosmotor param``: the parameter listing, offline from the schema and live from a graph,
and a swap asked for before tick 0.
"""
import os
import signal
import subprocess
import sys

import pytest

from graphutil import rosmotor, running, wait_for_ticks
from rosmotor import config

pytestmark = pytest.mark.graph
BIN = os.path.dirname(sys.executable)
PAPER = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'config',
                     'paper.yaml')


def _rows(text):
    lines = text.splitlines()
    assert lines[0].startswith('# parameters from') and lines[1].split()[0] == 'PARAMETER'
    return {line.split()[0]: line for line in lines[2:]}


@pytest.mark.timeout(60)
def test_offline_listing_has_every_parameter_with_its_rule(ros_env, tmp_path):
    rows = _rows(rosmotor(['param', 'list'], ros_env).stdout)
    assert sorted(rows) == sorted('%s.%s' % (n, k) for n in config.NODES
                                  for k in config.SCHEMA[n])
    assert rows['ii_observer.k1'].split()[:3] == ['ii_observer.k1', 'float', '1.0']
    assert 'a finite number > 0' in rows['ii_observer.k1']
    assert 'read-only' in rows['ii_observer.k1'] and 'I&I observer gain k1' in rows[
        'ii_observer.k1']
    assert 'runtime' in rows['controller.active_observer']
    assert 'an integer >= 0' in rows['plant.seed']
    assert 'a list of 2 numbers, each a finite number > 0' in rows['sm_observer.gamma_0']
    # One node, with the values of another parameters file.
    f = tmp_path / 'k1.yaml'
    f.write_text('ii_observer:\n  ros__parameters:\n    k1: 7.5\n')
    one = _rows(rosmotor(['param', 'list', '/ii_observer', '--config', str(f)], ros_env).stdout)
    assert set(k.split('.')[0] for k in one) == {'ii_observer'}
    assert one['ii_observer.k1'].split()[2] == '7.5'
    bad = rosmotor(['param', 'list', 'nosuch'], ros_env, check=False)
    assert bad.returncode == 2 and bad.stderr.strip().startswith(
        "rosmotor: param list: no node 'nosuch' (nodes: sim_clock, plant, ii_observer")


@pytest.mark.timeout(300)
def test_live_listing_reads_the_running_nodes(tmp_path, ros_env):
    bag = str(tmp_path / 'live')
    # Paced, and far longer than the test: it runs until the Ctrl-C below.
    with running(['launch', '--bag', bag, '--duration', '3600', '--quiet', '--param',
                  'ii_observer.k1=3.5', '--param', 'sim_clock.real_time_factor=2.0'],
                 ros_env) as p:
        wait_for_ticks(p, 100)
        one = rosmotor(['param', 'list', '/ii_observer', '--live', '--timeout', '30'],
                       ros_env, timeout=90)
        every = rosmotor(['param', 'list', '--live', '--timeout', '30'], ros_env, timeout=90)
        os.killpg(p.pid, signal.SIGINT)
        p.communicate(timeout=120)
    rows = _rows(one.stdout)
    assert rows['ii_observer.k1'].split()[:3] == ['ii_observer.k1', 'float', '3.5']
    assert 'a finite number > 0' in rows['ii_observer.k1'] and 'read-only' in rows[
        'ii_observer.k1']
    assert 'use_sim_time' in ' '.join(rows)
    nodes = {k.split('.')[0] for k in _rows(every.stdout)}
    assert nodes == {'sim_clock', 'plant', 'ii_observer', 'sm_observer', 'controller',
                     'recorder'}
    assert 'runtime' in _rows(every.stdout)['controller.active_observer']


@pytest.mark.timeout(120)
def test_a_swap_asked_for_before_tick_0_is_refused(ros_env):
    # The controller alone never reaches tick 0: no measurement comes.
    node = subprocess.Popen([os.path.join(BIN, 'controller'), '--ros-args', '--params-file',
                             PAPER], env=ros_env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        r = rosmotor(['param', 'set', '/controller', 'active_observer', 'sm_observer',
                      '--timeout', '30'], ros_env, check=False, timeout=90)
        bad = rosmotor(['param', 'set', '/controller', 'active_observer', 'kalman',
                        '--timeout', '30'], ros_env, check=False, timeout=90)
    finally:
        node.send_signal(signal.SIGINT)
        try:
            node.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            node.kill()
            node.communicate()
    assert r.returncode == 1, r.stdout + r.stderr
    assert r.stderr.strip() == (
        'rosmotor param: /controller refused active_observer = sm_observer: the run has not '
        'reached tick 0 yet: active_observer can change once the graph runs (to start with '
        'another observer, set controller.active_observer or controller.swap_schedule in the '
        'configuration)')
    # A bad value is refused for what it is, before tick 0 as after.
    assert bad.returncode == 1 and 'must be one of' in bad.stderr, bad.stderr
