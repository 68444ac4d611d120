"""
Elementary functions for scalar and batch evaluation of the models.

The models are written once and evaluated either on Python floats, with the
``math`` module (the fast path of a single run), or on numpy arrays holding a
whole batch of runs. Both namespaces expose the same names.
"""
import math

import numpy as np

_LOG2 = math.log(2.0)


def _sign_scalar(z):
    # sign(0) = 0, as numpy's sign; the SM observer relies on it at e = 0.
    # (Comparisons, not bool arithmetic: numpy scalars are floats too.)
    return 1.0 if z > 0.0 else (-1.0 if z < 0.0 else 0.0)


def _logcosh_scalar(z):
    a = abs(z)
    return a + math.log1p(math.exp(-2.0 * a)) - _LOG2


def _logcosh_array(z):
    a = np.abs(z)
    return a + np.log1p(np.exp(-2.0 * a)) - _LOG2


class ScalarOps:
    """
    Functions on Python floats (``math``).
    """

    tanh = staticmethod(math.tanh)
    sqrt = staticmethod(math.sqrt)
    abs = staticmethod(abs)
    sign = staticmethod(_sign_scalar)
    logcosh = staticmethod(_logcosh_scalar)
    isfinite = staticmethod(math.isfinite)


class ArrayOps:
    """
    Functions on numpy arrays (one element per run of a batch).
    """

    tanh = staticmethod(np.tanh)
    sqrt = staticmethod(np.sqrt)
    abs = staticmethod(np.abs)
    sign = staticmethod(np.sign)
    logcosh = staticmethod(_logcosh_array)
    isfinite = staticmethod(np.isfinite)


SCALAR = ScalarOps()
ARRAY = ArrayOps()


def logcosh(z):
    """
    Return log(cosh(z)) without overflow.

    Uses log(cosh z) = |z| + log1p(exp(-2|z|)) - log 2, exact in floating point
    for any finite z (cosh itself overflows beyond |z| ~ 710).

    Parameters
    ----------
    z : float or numpy.ndarray
        Argument.

    Returns
    -------
    float or numpy.ndarray
        log(cosh(z)).
    """
    if isinstance(z, np.ndarray):
        return _logcosh_array(z)
    return _logcosh_scalar(float(z))
