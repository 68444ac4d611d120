"""
The fused RK4 of the models against the generic RK4 (the oracle): identical floats.
"""
import math
import random

import numpy as np
import pytest

from rosmotor.core import ekf, integrate, models
from rosmotor.core.ops import ARRAY

CASES = [
    (models.plant_f, 2, 1, models.PlantParams(0.4, 1.0, 100.0)),
    (models.ii_f, 3, 2, models.IIParams(1.0, 100.0)),
    (models.sm_f, 7, 3, models.SMParams(0.5, 25.0, 0.2, 0.5, 100.0, True)),
    (models.sm_f, 7, 3, models.SMParams(0.5, 25.0, 0.2, 0.5, 100.0, False)),
    (ekf.ekf_f, 4, 1, ekf.EKFParams((0.0, 1e-4, 1e-3, 1e-3), 3e-8, 100.0, 1e-3)),
]


def _random_cases(n, m, seed, count):
    """``count`` random ``(t0, x, u)`` for a model of ``n`` states and ``m`` inputs."""
    rnd = random.Random(seed)
    for _ in range(count):
        x = tuple(rnd.uniform(-3.0, 3.0) for _ in range(n))
        u = tuple(rnd.uniform(-3.0, 3.0) for _ in range(m))
        yield rnd.uniform(0.0, 150.0), x, u


@pytest.mark.parametrize('f, n, m, p', CASES, ids=lambda c: getattr(c, '__name__', ''))
def test_fused_equals_generic(f, n, m, p):
    fused = integrate._fused_for(f, n, m)
    assert fused is not None, 'the model is on the generic path'
    generic = integrate._rk4_for(n)
    for t0, x, u in _random_cases(n, m, 7, 300):
        assert fused(t0, x, u, p, 1e-3, 10) == generic(f, t0, x, u, p, 1e-3, 10)
    # e = 0 exactly (the SM observer's sign) and a state of zeros
    x, u = (0.0,) * n, (0.0,) * m
    assert fused(0.0, x, u, p, 1e-3, 1) == generic(f, 0.0, x, u, p, 1e-3, 1)
    assert integrate.rk4(f, 0.0, x, u, p, 1e-3, 1) == generic(f, 0.0, x, u, p, 1e-3, 1)


def test_fused_on_arrays():
    # The same generated code runs on numpy arrays (ops=ARRAY).
    p = models.IIParams(np.array([0.5, 1.0, 2.0]), 100.0, ops=ARRAY)
    x = tuple(np.array([0.1, -0.2, 0.3]) for _ in range(3))
    u = (np.array([1.0, 0.9, 1.1]), np.array([0.2, 0.1, -0.3]))
    a = integrate.rk4(models.ii_f, 0.0, x, u, p, 1e-3, 10)
    b = integrate._rk4_for(3)(models.ii_f, 0.0, x, u, p, 1e-3, 10)
    for ai, bi in zip(a, b):
        assert np.array_equal(ai, bi)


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


def test_plain_python_models_take_the_generic_path():
    # Parameters unpacked as a tuple, or a loop: not fused, and still integrated.
    assert integrate._fused_for(_tuple_params, 2, 1) is None
    assert integrate._fused_for(_loop_model, 3, 0) is None
    x = integrate.rk4(_tuple_params, 0.0, (0.0, 1.0), (0.5,), (0.05, 100.0), 1e-3, 10)
    assert x == integrate._rk4_for(2)(_tuple_params, 0.0, (0.0, 1.0), (0.5,), (0.05, 100.0),
                                      1e-3, 10)
    x = integrate.rk4(_loop_model, 0.0, (1.0, 2.0, 3.0), (), _K(), 1e-3, 10)
    assert abs(x[0] - math.exp(-2e-3)) < 1e-12


@pytest.mark.parametrize('f, n, m, p', CASES, ids=lambda c: getattr(c, '__name__', ''))
def test_compiled_equals_generic(f, n, m, p):
    pytest.importorskip('numba')
    compiled = integrate._jit_for(f, n, m)
    assert compiled is not None, 'the model is not compiled'
    generic = integrate._rk4_for(n)
    for t0, x, u in _random_cases(n, m, 11, 300):
        assert compiled(t0, x, u, p, 1e-3, 10) == generic(f, t0, x, u, p, 1e-3, 10)
    x, u = (0.0,) * n, (0.0,) * m
    assert compiled(0.0, x, u, p, 1e-3, 1) == generic(f, 0.0, x, u, p, 1e-3, 1)
    # diverging states stay non-finite (the nodes' divergence check sees them)
    x = (float('inf'),) + (1.0,) * (n - 1)
    a, b = compiled(0.0, x, u, p, 1e-3, 1), generic(f, 0.0, x, u, p, 1e-3, 1)
    assert [repr(v) for v in a] == [repr(v) for v in b]


def test_compiled_path_can_be_switched_off(monkeypatch):
    monkeypatch.setenv('ROSMOTOR_JIT', '0')
    assert not integrate.jit_enabled()
    assert integrate._jit_for(_tuple_params, 2, 1) is None


def test_compiled_needs_scalar_ops():
    # Array parameters never reach the compiled path.
    p = models.PlantParams(np.array([0.4, 0.5]), 1.0, 100.0, ops=ARRAY)
    x = (np.zeros(2), np.ones(2))
    a = integrate.rk4(models.plant_f, 0.0, x, (np.zeros(2),), p, 1e-3, 10)
    b = integrate._rk4_for(2)(models.plant_f, 0.0, x, (np.zeros(2),), p, 1e-3, 10)
    assert all(np.array_equal(ai, bi) for ai, bi in zip(a, b))


@pytest.mark.parametrize('f, n, m, p', CASES, ids=lambda c: getattr(c, '__name__', ''))
def test_stepper_equals_rk4(f, n, m, p):
    # A node's bound step gives rk4's floats, whatever path it took.
    step = integrate.stepper(f, p, 1e-3, 10, n, m)
    for t0, x, u in _random_cases(n, m, 11, 100):
        assert step(t0, x, u) == integrate.rk4(f, t0, x, u, p, 1e-3, 10)


def test_stepper_off_the_compiled_path(monkeypatch):
    # Without the compiler (or for parameters it cannot read) the stepper is rk4 itself.
    p = models.PlantParams(0.4, 1.0, 100.0)
    x, u = (0.1, -0.2), (0.3,)
    want = integrate._rk4_for(2)(models.plant_f, 0.0, x, u, p, 1e-3, 10)
    monkeypatch.setattr(integrate, '_JIT', {})
    monkeypatch.setenv('ROSMOTOR_JIT', '0')
    assert integrate.stepper(models.plant_f, p, 1e-3, 10, 2, 1)(0.0, x, u) == want
    q = (0.05, 100.0)
    step = integrate.stepper(_tuple_params, q, 1e-3, 10, 2, 1)
    assert step(0.0, x, u) == integrate._rk4_for(2)(_tuple_params, 0.0, x, u, q, 1e-3, 10)
