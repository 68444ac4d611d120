"""
An observer numba cannot compile runs in Python, and every verb says why, once a run.

The plugin is a throw-away distribution (test/pluginutil.py) whose step reads a dict
global: numba's reason, deep inside its message, is that the dict has no numba type.
"""
import os
import subprocess
import sys

from pluginutil import one_plugin
import pytest

ROSMOTOR = os.path.join(os.path.dirname(sys.executable), 'rosmotor')

PLUGIN = '''
"""An observer whose step reads a dict global (numba has no type for it)."""
from rosmotor.observers.base import Observer

_GAINS = {'l1': 40.0}


def dict_advance(x, p, t0, y_prev, u_prev, x2_prev, dt, substeps):
    x[0] += dt * _GAINS['l1'] * (y_prev - x[0])


def dict_output(k, x, p, y, est):
    est[0], est[1], est[2], est[3] = x[0], 0.0, 0.4, 1.0


class DictObserver(Observer):
    """Follows y; its gain comes from a dict."""

    label = 'DICT'
    states = ('xh1', 'xh2')
    parameters = {}
    advance_state = staticmethod(dict_advance)
    output = staticmethod(dict_output)

    def params(self, c):
        return (0.0,)

    def initial(self, c):
        return (0.0, 0.0)
'''

LINE = ("rosmotor: observer dict_observer runs in Python: numba cannot compile it (Untyped "
        "global name '_GAINS': Cannot determine Numba type of <class 'dict'>)")


@pytest.fixture(scope='module')
def dict_env(tmp_path_factory):
    return one_plugin(tmp_path_factory, 'rosmotor-dict-observer',
                      'dict_observer = obs:DictObserver', PLUGIN)


@pytest.mark.graph
@pytest.mark.timeout(300)
@pytest.mark.parametrize('verb', [['reference'], ['launch', '--composed'], ['launch']],
                         ids=['reference', 'composed', 'multi-process'])
def test_why_an_observer_runs_in_python_is_said_once_in_every_verb(
        dict_env, verb, ros_env, tmp_path):
    env = dict(ros_env, **dict_env)
    env.pop('ROSMOTOR_JIT', None)
    r = subprocess.run([ROSMOTOR] + verb + ['--observer', 'dict_observer', '--duration', '0.2',
                                            '--bag', str(tmp_path / 'bag'), '--quiet'],
                       env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr
    said = [line for line in r.stderr.splitlines() if 'runs in Python' in line]
    assert said == [LINE], r.stderr
    assert ' at 0x' not in r.stderr
