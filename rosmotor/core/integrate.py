"""
RK4, kept apart from the models.

:func:`rk4_of` gives the classic RK4 of a model ``f(t, x, u, p) -> dx`` (the
form of :mod:`rosmotor.core.models`): one function, specialised by numba for
each model it is given. It advances the state array in place; a model that
returns fewer values than the state holds moves only the leading part (the
EKF's mean, beside its covariance).
"""
from typing import Any, Callable, Dict, Sequence, Tuple

import numpy as np

from rosmotor.core.jit import compiled_as, jitable, stage_array

_RK4: Dict[Callable, Callable] = {}


def _same_array(x: Any) -> Any:
    return x


@compiled_as(_same_array)
def _working(x: Any) -> Any:
    # The state RK4 works on: compiled, the array itself; in Python, its values as
    # floats (arithmetic on numpy's scalars is several times slower).
    return x.tolist() if hasattr(x, 'tolist') else list(x)


@stage_array
def _stage(w: Any, a: Tuple[float, ...]) -> Any:
    # A stage state, of which the model reads the part it moves (len(a)): compiled, an
    # array on the stack (no allocation per call); in Python, a list of floats.
    return list(w)


def rk4_of(f: Callable) -> Callable:
    """
    ``rk4(t0, x, u, p, dt, substeps)``: ``x`` (an array) over [t0, t0 + dt], in place.

    Each of the ``substeps`` steps of h = dt/substeps is x + h/6 (k1 + 2 k2 +
    2 k3 + k4), the stages evaluated at x + h/2 k1, x + h/2 k2 and x + h k3,
    with ``u`` held. Compiled code calls it as any other model function.

    Parameters
    ----------
    f : callable
        Model ``f(t, x, u, p)`` returning a tuple (:func:`~rosmotor.core.jit.jitable`).

    Returns
    -------
    callable
        The integrator of ``f`` (the same one for every call with ``f``).
    """
    if f in _RK4:
        return _RK4[f]
    jitable(f)

    @jitable
    def rk4(t0: float, x: Any, u: Tuple[float, ...], p: Any, dt: float,
            substeps: int) -> None:
        h = dt / substeps
        h2 = 0.5 * h
        h6 = h / 6.0
        w = _working(x)
        for i in range(substeps):
            t = t0 + i * h
            a = f(t, w, u, p)
            s = _stage(w, a)
            for j in range(len(a)):
                s[j] = w[j] + h2 * a[j]
            b = f(t + h2, s, u, p)
            for j in range(len(a)):
                s[j] = w[j] + h2 * b[j]
            c = f(t + h2, s, u, p)
            for j in range(len(a)):
                s[j] = w[j] + h * c[j]
            d = f(t + h, s, u, p)
            for j in range(len(a)):
                w[j] = w[j] + h6 * (a[j] + 2.0 * b[j] + 2.0 * c[j] + d[j])
        for j in range(len(x)):
            x[j] = w[j]

    _RK4[f] = rk4      # named by jitable after f (jit.distinct)
    return rk4


def rk4(f: Callable, t0: float, x: Sequence[float], u: Tuple[float, ...], p: Any, dt: float,
        substeps: int) -> Tuple[float, ...]:
    """
    The state ``x`` (a tuple) integrated over [t0, t0 + dt]: :func:`rk4_of` in Python.

    Parameters
    ----------
    f : callable
        Model ``f(t, x, u, p)``.
    t0 : float
        Start of the interval.
    x : sequence of float
        State at ``t0``.
    u : tuple
        Inputs held constant over the interval.
    p : object
        Passed to ``f`` unchanged.
    dt : float
        Length of the interval.
    substeps : int
        Number of RK4 steps of length ``h = dt / substeps``.

    Returns
    -------
    tuple
        State at ``t0 + dt``.
    """
    out = np.array(x, dtype=float)
    rk4_of(f)(t0, out, u, p, dt, substeps)
    return tuple(out.tolist())
