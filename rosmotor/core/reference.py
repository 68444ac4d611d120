"""
Reference profiles r(t) with their derivatives r'(t), r''(t).

Each profile maps a float time to ``(r, dr, ddr)``; :func:`evaluate` applies
one to an array of times.
"""
import math

import numpy as np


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


class SumOfSines:
    """
    Persistently exciting reference ``r = offset + sum a_i sin(w_i t)``.
    """

    def __init__(self, offset, amplitudes, frequencies):
        if len(amplitudes) != len(frequencies):
            raise ValueError('sines: amplitudes and frequencies differ in length')
        self.offset = float(offset)
        self.terms = tuple(zip(map(float, amplitudes), map(float, frequencies)))

    def __call__(self, t):
        r, dr, ddr = self.offset, 0.0, 0.0
        for a, w in self.terms:
            s, c = math.sin(w * t), math.cos(w * t)
            r += a * s
            dr += a * w * c
            ddr -= a * w * w * s
        return r, dr, ddr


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
    """
    out = np.array([profile(float(ti)) for ti in np.asarray(t, dtype=float)], dtype=float)
    out = out.reshape(-1, 3)
    return out[:, 0], out[:, 1], out[:, 2]
