"""
hg_observer: a high-gain velocity observer with fixed nominal friction parameters.

    e    = y - xh1
    xh1' = xh2 + (2/eps) e
    xh2' = -thbar1*xh2 - thbar2*tanh(vartheta*xh2) + u + (1/eps^2) e

It does not adapt: its parameter estimates are the nominal thbar. A small eps
gives a fast observer that also amplifies measurement noise by about 1/eps.
"""
import math
from typing import Any, Dict, Tuple

from rosmotor.core.integrate import rk4_of
from rosmotor.core.jit import jitable
from rosmotor.observers.base import Observer, ObserverParam


@jitable
def hg_f(t: float, x: Any, u: Tuple[float, float], p: Tuple[float, float, float, float]
         ) -> Tuple[float, float]:
    """
    The observer's model, ``x = (xh1, xh2)``, ``u = (y, torque)``.
    """
    eps, tb1, tb2, vt = p
    e = u[0] - x[0]
    return (x[1] + 2.0 / eps * e,
            -tb1 * x[1] - tb2 * math.tanh(vt * x[1]) + u[1] + e / (eps * eps))


_rk4 = rk4_of(hg_f)


@jitable
def hg_advance(x: Any, p: Tuple[float, float, float, float], t0: float, y_prev: float,
               u_prev: float, x2_prev: float, dt: float, substeps: int) -> None:
    """
    Integrate over one control period with y and u held.
    """
    _rk4(t0, x, (y_prev, u_prev), p, dt, substeps)


@jitable
def hg_output(k: int, x: Any, p: Tuple[float, float, float, float], y: float,
              est: Any) -> None:
    """
    ``(xh1, xh2, th1, th2)``: the state and the nominal parameters.
    """
    est[0], est[1], est[2], est[3] = x[0], x[1], p[1], p[2]


class HighGainObserver(Observer):
    """
    High-gain observer of (x1, x2) with the friction parameters fixed at thbar.
    """

    label = 'HG'
    states = ('xh1', 'xh2')
    parameters = {
        'eps': ObserverParam('float', 0.05, 'high-gain time constant eps [s]', lo=0.0,
                             strict=True),
        'theta_bar': ObserverParam('float[]', [0.3, 0.8], 'fixed nominal [theta1, theta2]',
                                   length=2),
        'xh1_0': ObserverParam('float', 0.0, 'initial position estimate'),
        'xh2_0': ObserverParam('float', 0.0, 'initial velocity estimate'),
    }
    advance_state = staticmethod(hg_advance)
    output = staticmethod(hg_output)

    def params(self, c: Dict[str, Any]) -> Tuple[float, float, float, float]:
        """
        ``(eps, thbar1, thbar2, vartheta)``.
        """
        tb = c['theta_bar']
        return float(c['eps']), float(tb[0]), float(tb[1]), float(c['vartheta'])

    def initial(self, c: Dict[str, Any]) -> Tuple[float, float]:
        """
        ``(xh1_0, xh2_0)``.
        """
        return c['xh1_0'], c['xh2_0']
