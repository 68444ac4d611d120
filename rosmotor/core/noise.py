"""
Measurement noise models (SPEC section 3).

One draw per tick, in tick order, from ``numpy.random.default_rng(seed)``.
Draws are taken in blocks, which yields exactly the sequence of one-at-a-time
draws (tested) at a fraction of the cost.
"""
import numpy as np

MODELS = ('paper', 'gaussian')
_BLOCK = 4096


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

    def __init__(self, model, amplitude, seed):
        if model not in MODELS:
            raise ValueError('unknown noise model %r (%s)' % (model, ', '.join(MODELS)))
        self.model = model
        self.amplitude = float(amplitude)
        self._rng = np.random.default_rng(int(seed))
        self._block = []
        self._i = 0

    def _draw(self):
        if self._i == len(self._block):
            if self.model == 'paper':
                self._block = self._rng.uniform(-1.0, 1.0, size=_BLOCK).tolist()
            else:
                self._block = self._rng.standard_normal(size=_BLOCK).tolist()
            self._i = 0
        v = self._block[self._i]
        self._i += 1
        return v

    def sample(self, x1):
        """
        Return the measurement y_k = x1 + n_k (consumes one draw).
        """
        d = self._draw()
        if self.model == 'paper':
            return x1 + self.amplitude * x1 * d
        return x1 + self.amplitude * d
