"""
Reference profiles r(t) with their derivatives r'(t), r''(t).

Each profile maps a float time to ``(r, dr, ddr)``; :func:`evaluate` applies
one to an array of times.
"""
import math

import numpy as np

from rosmotor.core.integrate import jit_enabled, jit_errors, jit_module, load_jit


def paper(t):
    """
    The paper's reference: a step at 0, a step at 50 s and a ramp on [90, 110).
    """
    if t < 50.0:
        return 1.0, 0.0, 0.0
    if t < 90.0:
        return 1.5, 0.0, 0.0
    if t < 110.0:
        return 1.5 + (0.5 - 1.5) * (t - 90.0) / 20.0, -0.05, 0.0
    return 0.5, 0.0, 0.0


class Constant:
    """
    Constant reference ``r = value``.
    """

    def __init__(self, value):
        self.value = float(value)

    def __call__(self, t):
        return self.value, 0.0, 0.0


def sum_of_sines(t, offset, amplitudes, frequencies):
    """
    ``offset + sum a_i sin(w_i t)`` and its two derivatives at t.
    """
    r, dr, ddr = offset, 0.0, 0.0
    for i in range(len(amplitudes)):
        a, w = amplitudes[i], frequencies[i]
        s, c = math.sin(w * t), math.cos(w * t)
        r += a * s
        dr += a * w * c
        ddr -= a * w * w * s
    return r, dr, ddr


class SumOfSines:
    """
    Persistently exciting reference ``r = offset + sum a_i sin(w_i t)``.
    """

    def __init__(self, offset, amplitudes, frequencies):
        if len(amplitudes) != len(frequencies):
            raise ValueError('sines: amplitudes and frequencies differ in length')
        self.offset = float(offset)
        self.amplitudes = tuple(map(float, amplitudes))
        self.frequencies = tuple(map(float, frequencies))

    def __call__(self, t):
        return sum_of_sines(t, self.offset, self.amplitudes, self.frequencies)


def make(kind, value=1.0, amplitudes=(), frequencies=()):
    """
    Build a profile by name: ``paper``, ``constant`` or ``sines``.
    """
    if kind == 'paper':
        return paper
    if kind == 'constant':
        return Constant(value)
    if kind == 'sines':
        return SumOfSines(value, amplitudes, frequencies)
    raise ValueError('unknown reference %r (paper, constant, sines)' % (kind,))


def evaluate(profile, t):
    """
    Evaluate ``profile`` on an array of times: three arrays ``r, dr, ddr``.

    The profiles of :func:`make` are evaluated by their own functions compiled
    (the same floats as calling them), any other one time by time.
    """
    t = np.ascontiguousarray(t, dtype=float)
    if isinstance(profile, Constant):
        return np.full(t.shape, profile.value), np.zeros(t.shape), np.zeros(t.shape)
    compiled = _compiled(profile)
    if compiled is not None:
        out = np.empty((len(t), 3))
        try:
            compiled(t, out)
            return out[:, 0], out[:, 1], out[:, 2]
        except jit_errors():
            pass
    out = np.array([profile(float(ti)) for ti in t], dtype=float)
    out = out.reshape(-1, 3)
    return out[:, 0], out[:, 1], out[:, 2]


_COMPILED = {}


def _compiled(profile):
    # ``fill(t, out)`` by the profile's own function, compiled by numba; None without numba.
    if not (profile is paper or isinstance(profile, SumOfSines)) or not jit_enabled():
        return None
    if 'fill' not in _COMPILED:
        bind = ['_%s = numba.njit(cache=True)(importlib.import_module(%r).%s)' % (f, __name__, f)
                for f in ('paper', 'sum_of_sines')]
        fills = [['def fill_paper(t, out):',
                  '    for i in range(len(t)):',
                  '        out[i, 0], out[i, 1], out[i, 2] = _paper(t[i])'],
                 ['def fill_sines(t, out, offset, amplitudes, frequencies):',
                  '    for i in range(len(t)):',
                  '        out[i, 0], out[i, 1], out[i, 2] = _sum_of_sines(',
                  '            t[i], offset, amplitudes, frequencies)']]
        mod = load_jit(jit_module('Reference profiles over arrays of times', bind, fills),
                       'reference')
        _COMPILED['fill'] = mod.fill_paper, mod.fill_sines
    fill_paper, fill_sines = _COMPILED['fill']
    if profile is paper:
        return fill_paper
    a, w = np.array(profile.amplitudes), np.array(profile.frequencies)
    return lambda t, out: fill_sines(t, out, profile.offset, a, w)
