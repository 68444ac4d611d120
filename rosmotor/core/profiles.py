"""
Reference profiles r(t) with their derivatives r'(t), r''(t).

Each profile maps a float time to ``(r, dr, ddr)``; :func:`evaluate` applies
one to an array of times.
"""
import math
from typing import Any, Callable, Dict, Sequence, Tuple

import numpy as np

from rosmotor.core.jit import Compiled, jitable


@jitable
def paper(t: float) -> Tuple[float, float, float]:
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

    def __init__(self, value: float):
        self.value = float(value)

    def __call__(self, t: float) -> Tuple[float, float, float]:
        return self.value, 0.0, 0.0


@jitable
def sum_of_sines(t: float, offset: float, amplitudes: Any,
                 frequencies: Any) -> Tuple[float, float, float]:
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

    def __init__(self, offset: float, amplitudes: Sequence[float],
                 frequencies: Sequence[float]):
        if len(amplitudes) != len(frequencies):
            raise ValueError('sines: amplitudes and frequencies differ in length')
        self.offset = float(offset)
        self.amplitudes = tuple(map(float, amplitudes))
        self.frequencies = tuple(map(float, frequencies))

    def __call__(self, t: float) -> Tuple[float, float, float]:
        return sum_of_sines(t, self.offset, self.amplitudes, self.frequencies)


def make(kind: str, value: float = 1.0, amplitudes: Sequence[float] = (),
         frequencies: Sequence[float] = ()) -> Callable:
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


def fill_paper(t: Any, out: Any) -> None:
    """
    ``out[i] = paper(t[i])``.
    """
    for i in range(len(t)):
        out[i, 0], out[i, 1], out[i, 2] = paper(t[i])


def fill_sines(t: Any, out: Any, offset: float, amplitudes: Any, frequencies: Any) -> None:
    """
    ``out[i] = sum_of_sines(t[i], ...)``.
    """
    for i in range(len(t)):
        out[i, 0], out[i, 1], out[i, 2] = sum_of_sines(t[i], offset, amplitudes, frequencies)


_FILL: Dict[Callable, Compiled] = {}


def evaluate(profile: Callable, t: Any) -> Tuple[Any, Any, Any]:
    """
    Evaluate ``profile`` on an array of times: three arrays ``r, dr, ddr``.

    The profiles of :func:`make` are evaluated by their own functions compiled
    (the same floats as calling them), any other one time by time.
    """
    t = np.ascontiguousarray(t, dtype=float)
    if isinstance(profile, Constant):
        return np.full(t.shape, profile.value), np.zeros(t.shape), np.zeros(t.shape)
    out = np.empty((len(t), 3))
    if profile is paper:
        _fill(fill_paper)(t, out)
    elif isinstance(profile, SumOfSines):
        _fill(fill_sines)(t, out, profile.offset, np.array(profile.amplitudes),
                          np.array(profile.frequencies))
    else:
        out = np.array([profile(float(ti)) for ti in t], dtype=float).reshape(-1, 3)
    return out[:, 0], out[:, 1], out[:, 2]


def _fill(fn: Callable) -> Compiled:
    if fn not in _FILL:
        _FILL[fn] = Compiled(fn, 'the reference profile')
    return _FILL[fn]
