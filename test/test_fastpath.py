"""
The one RK4 compiled by numba against the same function in Python and the textbook loop.
"""
import math
import os
import random
import subprocess
import sys

import numba
import numpy as np
import pytest

from rosmotor import config
from rosmotor.core import ekf, jit, models
from rosmotor.core.integrate import rk4, rk4_of

CASES = [
    (models.plant_f, 2, 1, models.PlantParams(0.4, 1.0, 100.0)),
    (models.ii_f, 3, 2, models.IIParams(1.0, 100.0)),
    (models.sm_f, 7, 3, models.SMParams(0.5, 25.0, 0.2, 0.5, 100.0, True)),
    (models.sm_f, 7, 3, models.SMParams(0.5, 25.0, 0.2, 0.5, 100.0, False)),
    (ekf.ekf_f, 4, 1, ekf.EKFParams((0.0, 1e-4, 1e-3, 1e-3), 3e-8, 100.0, 1e-3)),
]


def _textbook(f, t0, x, u, p, dt, substeps):
    """The classic RK4 loop over components, written apart (the oracle)."""
    h = dt / substeps
    x = list(x)
    for i in range(substeps):
        t = t0 + i * h
        k1 = f(t, tuple(x), u, p)
        k2 = f(t + 0.5 * h, tuple(xi + 0.5 * h * ki for xi, ki in zip(x, k1)), u, p)
        k3 = f(t + 0.5 * h, tuple(xi + 0.5 * h * ki for xi, ki in zip(x, k2)), u, p)
        k4 = f(t + h, tuple(xi + h * ki for xi, ki in zip(x, k3)), u, p)
        x = [xi + h / 6.0 * (a + 2.0 * b + 2.0 * c + d)
             for xi, a, b, c, d in zip(x, k1, k2, k3, k4)]
    return tuple(x)


def _random_cases(n, m, seed, count):
    """``count`` random ``(t0, x, u)`` for a model of ``n`` states and ``m`` inputs."""
    rnd = random.Random(seed)
    for _ in range(count):
        x = tuple(rnd.uniform(-3.0, 3.0) for _ in range(n))
        u = tuple(rnd.uniform(-3.0, 3.0) for _ in range(m))
        yield rnd.uniform(0.0, 150.0), x, u


def _compiled_rk4(f):
    step = rk4_of(f)
    jit.jit_enabled()          # numba imported, the models marked for it

    @numba.njit
    def run(t0, x, u, p, dt, substeps):
        out = x.copy()
        step(t0, out, u, p, dt, substeps)
        return out
    return lambda t0, x, u, p, dt, n: tuple(run(t0, np.array(x), u, p, dt, n).tolist())


@pytest.mark.timeout(300)
@pytest.mark.parametrize('f, n, m, p', CASES, ids=lambda c: getattr(c, '__name__', ''))
def test_python_rk4_equals_the_textbook_loop(f, n, m, p):
    for t0, x, u in _random_cases(n, m, 7, 300):
        assert rk4(f, t0, x, u, p, 1e-3, 10) == _textbook(f, t0, x, u, p, 1e-3, 10)
    # e = 0 exactly (the SM observer's sign) and a state of zeros
    x, u = (0.0,) * n, (0.0,) * m
    assert rk4(f, 0.0, x, u, p, 1e-3, 1) == _textbook(f, 0.0, x, u, p, 1e-3, 1)


def _tuple_params(t, x, u, p):
    eps, vt = p
    return (x[1], -math.tanh(vt * x[1]) / eps + u[0])


def _loop_model(t, x, u, p):
    out = []
    for xi in x:
        out.append(-p.k * xi)
    return tuple(out)


class _K:
    k = 2.0


def test_plain_python_models_are_integrated_in_python():
    # Parameters unpacked as a tuple, or a loop building a list: RK4 runs them as they are.
    x = rk4(_tuple_params, 0.0, (0.0, 1.0), (0.5,), (0.05, 100.0), 1e-3, 10)
    assert x == _textbook(_tuple_params, 0.0, (0.0, 1.0), (0.5,), (0.05, 100.0), 1e-3, 10)
    x = rk4(_loop_model, 0.0, (1.0, 2.0, 3.0), (), _K(), 1e-3, 10)
    assert abs(x[0] - math.exp(-2e-3)) < 1e-12


@pytest.mark.timeout(300)
@pytest.mark.parametrize('f, n, m, p', CASES, ids=lambda c: getattr(c, '__name__', ''))
def test_compiled_equals_python(f, n, m, p):
    compiled = _compiled_rk4(f)
    for t0, x, u in _random_cases(n, m, 11, 300):
        assert compiled(t0, x, u, p, 1e-3, 10) == rk4(f, t0, x, u, p, 1e-3, 10)
    x, u = (0.0,) * n, (0.0,) * m
    assert compiled(0.0, x, u, p, 1e-3, 1) == rk4(f, 0.0, x, u, p, 1e-3, 1)
    # diverging states stay non-finite (the nodes' divergence check sees them)
    x = (float('inf'),) + (1.0,) * (n - 1)
    a, b = compiled(0.0, x, u, p, 1e-3, 1), rk4(f, 0.0, x, u, p, 1e-3, 1)
    assert [repr(v) for v in a] == [repr(v) for v in b]


@pytest.mark.timeout(300)
def test_compiled_rk4_allocates_nothing_per_call():
    # The stage states are on the stack (jit.stage_array): a call allocates no array.
    step = rk4_of(models.ii_f)
    jit.jit_enabled()
    run = numba.njit(lambda x, p: step(0.0, x, (0.5, 0.1), p, 1e-3, 10))
    p = models.IIParams(1.0, 100.0)
    x = np.array([0.1, 0.2, 0.3])
    run(x, p)
    llvm = run.inspect_llvm(run.signatures[0])
    assert 'NRT_MemInfo_alloc' not in llvm
    assert x.tolist() == list(rk4(models.ii_f, 0.0, (0.1, 0.2, 0.3), (0.5, 0.1), p, 1e-3, 10))


def _array_plant(t, x, u, p):
    # A model that returns an array, not a tuple: its stages are arrays as long as x.
    return np.array([x[1], -p.theta1 * x[1] + u[0]])


@pytest.mark.timeout(300)
def test_a_model_returning_an_array_is_integrated_compiled():
    p = models.PlantParams(0.4, 1.0, 100.0)
    compiled = _compiled_rk4(jit.jitable(_array_plant))
    for t0, x, u in _random_cases(2, 1, 5, 20):
        assert compiled(t0, x, u, p, 1e-3, 10) == _textbook(
            lambda t, x, u, p: tuple(_array_plant(t, x, u, p).tolist()), t0, x, u, p, 1e-3,
            10)


def test_compiled_path_can_be_switched_off(monkeypatch):
    monkeypatch.setenv('ROSMOTOR_JIT', '0')
    assert not jit.jit_enabled()
    c = jit.Compiled(models.control, 'the control law')
    p = models.ControlParams(0.49, 1.4, 100.0)
    args = (0.1, 0.2, 0.3, 0.4, 1.0, 0.0, 0.0, p)
    assert c(*args) == models.control(*args)
    assert not c.is_compiled and c.fn is models.control


@pytest.mark.timeout(120)
def test_fixed_type_calls_skip_typing_and_keep_the_floats():
    """
    A node's step, called each tick with the types of its first call, goes to the
    compiled code of that signature; parameters holding ints are compiled apart.
    """
    from rosmotor.core.loop import compiled
    p = models.ControlParams(0.49, 1.4, 100.0)
    c = compiled(models.control, 'the controller', p, fixed_types=True)
    rng = random.Random(3)
    cases = [tuple(rng.uniform(-2.0, 2.0) for _ in range(7)) for _ in range(50)]
    assert c(*cases[0], p) == models.control(*cases[0], p)
    assert not hasattr(c.fn, 'signatures')     # the compiled code itself, not the dispatcher
    for args in cases:
        assert c(*args, p) == models.control(*args, p)
    q = models.ControlParams(1, 2, 100)         # ints: numba types them otherwise
    d = compiled(models.control, 'the controller', q, fixed_types=True)
    assert d is not c
    for args in cases:
        assert d(*args, q) == models.control(*args, q)
    assert compiled(models.control, 'the controller', p) is not c   # a caller of any types


@pytest.mark.timeout(300)
@pytest.mark.parametrize('f, n, m, p', CASES[:3], ids=lambda c: getattr(c, '__name__', ''))
def test_components_step_as_rk4(f, n, m, p):
    # A node's compiled step gives rk4's floats: the plant's, the observers'.
    from rosmotor.core.loop import Plant
    from rosmotor.observers import registry
    cfg = config.load(None, [('sim_clock.duration', 0.01)])
    if f is models.plant_f:
        comp = Plant(cfg['plant'])
        for t0, x, u in _random_cases(n, m, 11, 50):
            comp.state[:] = x
            comp.k = int(round(t0 / 1e-3))
            comp.step(comp.k + 1, u[0])
            assert comp.x == rk4(f, comp.k * 1e-3 - 1e-3, x, u, comp.p, 1e-3, 10)
        return
    name = 'ii_observer' if f is models.ii_f else 'sm_observer'
    o = registry.make(name, cfg[name])
    for t0, x, u in _random_cases(n, m, 11, 50):
        o.state[:] = x
        o.tick(1, u[0], u[1], u[2] if m == 3 else None, 0.0)
        assert o.x == rk4(f, 0.0, x, u + (0.0,) * (3 - m) if m < 3 else u, o.p, 1e-3, 10)[:n]
    assert o.compiled_step().is_compiled


_TRACE = r"""
import sys
import numpy as np
from rosmotor import config
from rosmotor.sim import reference
cfg = config.load(None, [('sim_clock.duration', 0.6), ('plant.noise', 3e-4),
                         ('controller.observers', ['ii_observer', 'sm_observer', 'ekf_observer']),
                         ('controller.swap_schedule', '0.2:ekf_observer, 0.4:sm_observer')])
np.save(sys.argv[1], reference.trace(cfg).values)
"""


@pytest.mark.timeout(600)
def test_numba_disabled_gives_the_same_floats(tmp_path):
    """NUMBA_DISABLE_JIT=1 runs the same functions in Python: the compiled run's floats."""
    runs = {}
    for case, extra in (('compiled', {}), ('python', {'NUMBA_DISABLE_JIT': '1'})):
        out = str(tmp_path / ('%s.npy' % case))
        env = dict(os.environ, **extra)
        env.pop('ROSMOTOR_JIT', None)
        subprocess.run([sys.executable, '-c', _TRACE, out], env=env, check=True, timeout=500)
        runs[case] = np.load(out)
    assert runs['compiled'].shape == (600, 16)
    assert np.array_equal(runs['compiled'], runs['python'])
