"""
The compiled cache: an edit is always what runs, and a cache that fails never stops a run.

Each case runs in fresh processes on a copy of the rosmotor tree (and a plugin module
beside it), with a cache folder of its own.
"""
import glob
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

_PLUGIN = '''
"""A plugin's observer: a high-gain observer of (x1, x2)."""
import math

from rosmotor.core.integrate import rk4_of
from rosmotor.core.jit import jitable
from rosmotor.observers.base import Observer


@jitable
def gain(eps):
    return 2.0 / eps


@jitable
def hg_f(t, x, u, p):
    eps, tb1, tb2, vt = p
    e = u[0] - x[0]
    return (x[1] + gain(eps) * e,
            -tb1 * x[1] - tb2 * math.tanh(vt * x[1]) + u[1] + e / (eps * eps))


_rk4 = rk4_of(hg_f)


@jitable
def hg_advance(x, p, t0, y_prev, u_prev, x2_prev, dt, substeps):
    _rk4(t0, x, (y_prev, u_prev), p, dt, substeps)


@jitable
def hg_output(k, x, p, y, est):
    est[0], est[1], est[2], est[3] = x[0], x[1], p[1], p[2]


class HG(Observer):
    label = 'HG'
    states = ('xh1', 'xh2')
    advance_state = staticmethod(hg_advance)
    output = staticmethod(hg_output)

    def params(self, c):
        return (0.05, 0.3, 0.8, float(c['vartheta']))

    def initial(self, c):
        return (0.0, 0.0)
'''

_RUN = r'''
import sys
import numpy as np
import hgplug
from rosmotor import config
from rosmotor.observers import registry
from rosmotor.sim import reference
registry._load()
hgplug.HG.name = 'hg_observer'
registry._LOADED['hg_observer'] = hgplug.HG
cfg = config.load(None, [('sim_clock.duration', 95.0)])
cfg['hg_observer'] = dict(cfg['ii_observer'])
cfg['controller']['observers'] = ['ii_observer', 'hg_observer']
tr = reference.trace(cfg)
np.save(sys.argv[1], np.hstack([tr.values, tr.refs]))
'''


@pytest.fixture
def tree(tmp_path):
    src = tmp_path / 'src'
    shutil.copytree(os.path.join(ROOT, 'rosmotor'), src / 'rosmotor',
                    ignore=shutil.ignore_patterns('__pycache__'))
    shutil.copytree(os.path.join(ROOT, 'config'), src / 'config')
    (src / 'hgplug.py').write_text(_PLUGIN)
    return src


def _run(src, cache, out, **env):
    e = dict(os.environ, PYTHONPATH=str(src), ROSMOTOR_CACHE_DIR=str(cache), **env)
    e.pop('ROSMOTOR_JIT', None)
    r = subprocess.run([sys.executable, '-c', _RUN, str(out)], env=e, capture_output=True,
                       text=True, timeout=900, cwd=str(src))
    assert r.returncode == 0, r.stderr
    return np.load(str(out)), r.stderr


def _edit(path, old, new):
    text = path.read_text()
    assert old in text, (path, old)
    path.write_text(text.replace(old, new))


@pytest.mark.timeout(1800)
def test_an_edit_in_any_file_is_what_runs_next(tree, tmp_path):
    """Warm cache; a model, a reference and a plugin's function edited: the cold run's bytes."""
    cache = tmp_path / 'cache'
    before, _ = _run(tree, cache, tmp_path / 'a.npy')
    again, _ = _run(tree, cache, tmp_path / 'b.npy')
    assert np.array_equal(before, again)
    assert glob.glob(str(cache / 'jit' / '*' / '**' / '*.nbi'), recursive=True)
    _edit(tree / 'rosmotor' / 'core' / 'models.py', 'g = vt / k1 * (dx2I + k1 * xh2)',
          'g = 1.5 * vt / k1 * (dx2I + k1 * xh2)')
    _edit(tree / 'rosmotor' / 'core' / 'profiles.py', '-0.05, 0.0', '-0.5, 0.0')
    _edit(tree / 'hgplug.py', 'return 2.0 / eps', 'return 3.0 / eps')
    warm, _ = _run(tree, cache, tmp_path / 'c.npy')
    cold, _ = _run(tree, tmp_path / 'cold', tmp_path / 'd.npy')
    assert np.array_equal(warm, cold)
    # Each edit shows: the I&I estimate, the hg estimate, r' on the ramp.
    k = 95000 - 1
    assert warm[k, 5] != before[k, 5]            # I&I xh2 (the model)
    assert warm[k, 9] != before[k, 9]            # hg xh2 (the plugin)
    assert warm[91000, 13] == -0.5 and before[91000, 13] == -0.05   # dr on [90, 110)
    # Nothing of the cache in the source tree.
    assert not glob.glob(str(tree / '**' / '*.nb[ic]'), recursive=True)


@pytest.mark.timeout(1800)
def test_a_cache_that_cannot_be_written_or_read_never_stops_a_run(tree, tmp_path):
    """A cache folder that cannot be made, then a damaged index: one line each, same numbers."""
    blocker = tmp_path / 'file'
    blocker.write_text('not a folder')
    want, _ = _run(tree, tmp_path / 'ok', tmp_path / 'a.npy')
    got, err = _run(tree, blocker / 'sub', tmp_path / 'b.npy',
                    TMPDIR=str(tmp_path / 'tmp'))
    assert np.array_equal(got, want)
    lines = [ln for ln in err.splitlines() if 'compiled cache' in ln]
    assert len(lines) == 1 and 'cannot be written' in lines[0] and 'using' in lines[0], err
    assert 'Traceback' not in err
    # A damaged index: every .nbi of the warm cache overwritten.
    index = glob.glob(str(tmp_path / 'ok' / '**' / '*.nbi'), recursive=True)
    assert index
    for f in index:
        with open(f, 'wb') as out:
            out.write(b'\x80\x04damaged')
    got, err = _run(tree, tmp_path / 'ok', tmp_path / 'c.npy')
    assert np.array_equal(got, want)
    lines = [ln for ln in err.splitlines() if 'compiled cache' in ln]
    assert lines and all('cannot be read' in ln for ln in lines), err
    assert 'Traceback' not in err


_NAMES = r"""
from rosmotor import config
from rosmotor.core import models
from rosmotor.core.integrate import rk4_of
from rosmotor.observers import registry
from rosmotor.sim import reference
cfg = config.load(None, [('controller.observers', ['ii_observer', 'sm_observer',
                                                    'ekf_observer'])])
plant, obs, ctl = reference._components(cfg)
steps = [o.step_function() for _, o in obs]
print(rk4_of(models.sm_f_true).__qualname__, rk4_of(models.sm_f_own).__qualname__,
      reference.run_of(steps).__qualname__, reference.run_of(steps[::-1]).__qualname__,
      *(s.__qualname__ for s in steps))
"""


@pytest.mark.timeout(120)
def test_closures_of_one_factory_are_named_by_what_they_close_over():
    """
    Two bodies never share a compiled name (numba's symbol = name, counter, types).

    The RK4 of each model, the step of each observer and the run of each set of
    steps have names of their own, and the same names in every process: a
    process that loads code cached by two others then links each body to itself.
    """
    names = [subprocess.run([sys.executable, '-c', _NAMES], capture_output=True, text=True,
                            check=True, timeout=100).stdout.split() for _ in range(2)]
    assert names[0] == names[1]
    assert len(set(names[0])) == len(names[0]) == 7
    assert all(n.startswith(('rk4_of.<locals>.rk4_', 'run_of.<locals>.run_',
                             'observer_step_of.<locals>.step_')) for n in names[0])


_FACTORY = r"""
from rosmotor.core.jit import jitable


def gain(k):
    @jitable
    def times(x):
        return k * x
    return times


print(gain(2.0).__qualname__, gain(3.0).__qualname__, gain(2.0).__qualname__)
"""


@pytest.mark.timeout(120)
def test_closures_a_plugin_marks_are_named_by_what_they_close_over():
    # A plugin's own factory: jitable names each closure, with no call of the author's.
    names = [subprocess.run([sys.executable, '-c', _FACTORY], capture_output=True, text=True,
                            check=True, timeout=100).stdout.split() for _ in range(2)]
    assert names[0] == names[1]
    a, b, c = names[0]
    assert a != b and a == c
    assert a.startswith('gain.<locals>.times_')


@pytest.mark.timeout(60)
def test_parameters_of_one_class_with_other_item_types_get_their_own_compiled_form():
    """
    The compiled forms are kept by numba's type of the parameters, worked out once per
    class of parameters and classes of their items: an int where a float was is another
    type, and a compiled step of fixed types never gets it.
    """
    numba = pytest.importorskip('numba')
    from rosmotor.core.jit import type_of
    from rosmotor.core.loop import compiled, plant_step
    from rosmotor.core.models import PlantParams, SMParams
    a = SMParams(1.0, 2.0, 3.0, 4.0, 5.0, True)
    assert type_of(a) == numba.typeof(a)
    assert type_of(SMParams(9.0, 8.0, 7.0, 6.0, 5.0, False)) == numba.typeof(a)
    for other in (SMParams(1, 2.0, 3.0, 4.0, 5.0, True),
                  SMParams(1.0, 2.0, 3.0, 4.0, 5.0, 1)):
        assert type_of(other) == numba.typeof(other) != numba.typeof(a)
    numpy_float = SMParams(np.float64(1.0), 2.0, 3.0, 4.0, 5.0, True)
    assert type_of(numpy_float) == numba.typeof(numpy_float)
    p, q = PlantParams(1.0, 2.0, 3.0), PlantParams(1, 2.0, 3.0)
    assert compiled(plant_step, 'the plant', p, fixed_types=True) is compiled(
        plant_step, 'the plant', PlantParams(4.0, 5.0, 6.0), fixed_types=True)
    assert compiled(plant_step, 'the plant', p, fixed_types=True) is not compiled(
        plant_step, 'the plant', q, fixed_types=True)


ROSMOTOR = os.path.join(os.path.dirname(sys.executable), 'rosmotor')


def _cli(args, **env):
    e = dict(os.environ, **env)
    e.pop('ROSMOTOR_JIT', None)
    r = subprocess.run([ROSMOTOR] + args, env=e, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert 'Traceback' not in r.stderr
    return [ln for ln in r.stderr.splitlines() if 'compiled cache' in ln]


def _warm_copy(folder):
    """
    ``folder`` made a copy of the test run's warm compiled entries (empty if it has none).

    For a test about what is said of a cache, not about compiling into an empty one.
    """
    run_cache = os.environ.get('ROSMOTOR_CACHE_DIR')
    if run_cache and os.path.isdir(os.path.join(run_cache, 'jit')):
        shutil.copytree(os.path.join(run_cache, 'jit'), folder)
    else:
        os.makedirs(folder)
    return folder


@pytest.mark.timeout(1200)
def test_a_damaged_cache_entry_is_replaced_once_and_said_in_one_line(tmp_path):
    cache = str(tmp_path / 'cache')
    run = ['reference', '--duration', '0.2', '--quiet', '--bag']
    assert _cli(run + [str(tmp_path / 'a')], ROSMOTOR_CACHE_DIR=cache) == []
    data = glob.glob(os.path.join(cache, '**', '*.nbc'), recursive=True)
    index = glob.glob(os.path.join(cache, '**', '*.nbi'), recursive=True)
    assert data and index
    for f in data:
        with open(f, 'wb') as out:
            out.write(b'junk')
    for f in index:
        open(f, 'wb').close()
    lines = _cli(run + [str(tmp_path / 'b')], ROSMOTOR_CACHE_DIR=cache)
    assert len(lines) == 1, lines
    assert lines[0] == ('rosmotor: compiled cache %s cannot be read (EOFError: Ran out of '
                        'input); its damaged entries are compiled anew and replaced'
                        % os.path.join(cache, 'jit')), lines
    # Replaced: the next run reads it, and says nothing.
    assert all(os.path.getsize(f) > 0 for f in index)
    assert _cli(run + [str(tmp_path / 'c')], ROSMOTOR_CACHE_DIR=cache) == []


@pytest.mark.timeout(1200)
def test_a_cache_that_cannot_be_written_is_said_once_by_a_sweep_of_two_workers(tmp_path):
    blocker = tmp_path / 'file'
    blocker.write_text('not a folder')
    (tmp_path / 'tmp').mkdir()
    fallback = tmp_path / 'tmp' / ('rosmotor-jit-%d' % os.getuid())
    _warm_copy(str(fallback))
    lines = _cli(['sweep', '--param', 'ii_observer.k1', '--values', '1,2,3,4', '--duration',
                  '0.2', '--jobs', '2', '--out', str(tmp_path / 'sweep')],
                 ROSMOTOR_CACHE_DIR=str(blocker / 'sub'), TMPDIR=str(tmp_path / 'tmp'))
    assert len(lines) == 1, lines
    assert lines[0].startswith('rosmotor: compiled cache %s (' % (blocker / 'sub' / 'jit'))
    assert lines[0].endswith('; using %s' % fallback), lines
