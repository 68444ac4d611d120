"""
Measurement noise models (SPEC section 3).

One draw per tick, in tick order, from ``numpy.random.default_rng(seed)``.
Draws are taken in blocks, which yields exactly the sequence of one-at-a-time
draws (tested) at a fraction of the cost.
"""
from typing import Any, List

import numpy as np

from rosmotor.core.jit import jitable

MODELS = ('paper', 'gaussian')
_BLOCK = 4096


@jitable
def paper_measurement(x1: float, d: float, a: float) -> float:
    """
    y = x1 + a*x1*d, d ~ U[-1, 1]: the paper's multiplicative noise.
    """
    return x1 + a * x1 * d


@jitable
def gaussian_measurement(x1: float, d: float, a: float) -> float:
    """
    y = x1 + a*d, d ~ N(0, 1).
    """
    return x1 + a * d


@jitable
def measure(kind: int, x1: float, d: float, a: float) -> float:
    """
    The measurement of noise model ``kind`` (its index in :data:`MODELS`).
    """
    if kind == 0:
        return paper_measurement(x1, d, a)
    return gaussian_measurement(x1, d, a)


#: The measurement of each noise model, from x1, the draw d and the amplitude a.
MEASUREMENT = {'paper': paper_measurement, 'gaussian': gaussian_measurement}


class Noise:
    """
    Noise source ``n_k``; ``paper``: a*x1*U[-1, 1], ``gaussian``: a*N(0, 1).

    Parameters
    ----------
    model : str
        ``paper`` (multiplicative uniform, the paper's) or ``gaussian``.
    amplitude : float
        a; zero gives y_k = x1(t_k) exactly.
    seed : int
        Seed of ``numpy.random.default_rng``.
    """

    def __init__(self, model: str, amplitude: float, seed: int):
        if model not in MODELS:
            raise ValueError('unknown noise model %r (%s)' % (model, ', '.join(MODELS)))
        self.model = model
        self.kind = MODELS.index(model)
        self.amplitude = float(amplitude)
        self._rng = np.random.default_rng(int(seed))
        self._block: List[float] = []
        self._i = 0
        self._measure = MEASUREMENT[model]

    def _take(self, n: int) -> Any:
        # The generator's next n draws, as an array: how they are split into calls
        # changes no draw (each value consumes its own outputs of the bit generator).
        if self.model == 'paper':
            return self._rng.uniform(-1.0, 1.0, size=n)
        return self._rng.standard_normal(size=n)

    def _refill(self) -> None:
        self._block = self._take(_BLOCK).tolist()
        self._i = 0

    def draw(self) -> float:
        """
        The next draw (the one :meth:`sample` would consume).
        """
        if self._i == len(self._block):
            self._refill()
        v = self._block[self._i]
        self._i += 1
        return v

    _draw = draw

    def sample(self, x1: float) -> float:
        """
        Return the measurement y_k = x1 + n_k (consumes one draw).
        """
        return self._measure(x1, self.draw(), self.amplitude)

    def draws(self, n: int) -> Any:
        """
        The next ``n`` draws as an array (the ones ``n`` calls of :meth:`sample` consume).
        """
        # What is left of the block, then straight from the generator (a run's
        # draws at once, not as a list of blocks).
        take = min(n, len(self._block) - self._i)
        head = self._block[self._i:self._i + take]
        self._i += take
        if take == n:
            return np.array(head, dtype=float)
        return np.concatenate([np.array(head, dtype=float), self._take(n - take)])
