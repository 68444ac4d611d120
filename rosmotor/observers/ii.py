"""
ii_observer: the Immersion-and-Invariance adaptive observer (paper eq. iiobs).

State (x2I, theta1I, theta2I); the output map gives xh2 = x2I + k1*y and the
parameter estimates from the measurement y_k, so xh1 = y_k.
"""
from typing import Any, Dict, Tuple

from rosmotor.core.integrate import rk4_of
from rosmotor.core.jit import jitable
from rosmotor.core.models import ii_estimate, ii_f, IIParams
from rosmotor.observers.base import Observer, ObserverParam

_rk4 = rk4_of(ii_f)


@jitable
def ii_advance(x: Any, p: IIParams, t0: float, y_prev: float, u_prev: float, x2_prev: float,
               dt: float, substeps: int) -> None:
    """
    Integrate over one control period with y, u held at their tick-(k-1) values.
    """
    _rk4(t0, x, (y_prev, u_prev), p, dt, substeps)


@jitable
def ii_output(k: int, x: Any, p: IIParams, y: float, est: Any) -> None:
    """
    ``(xh1, xh2, th1, th2)`` at the current tick from the measurement y_k.
    """
    est[0], est[1], est[2], est[3] = ii_estimate(x, y, p)


class IIObserver(Observer):
    """
    I&I adaptive observer; estimate = (xh1 = y, xh2, th1, th2).
    """

    label = 'I&I'
    order = 0
    colour = '#1f77b4'
    paper = True
    states = ('x2I', 'theta1I', 'theta2I')
    parameters = {
        'k1': ObserverParam('float', 1.0, 'I&I observer gain k1', lo=0.0, strict=True),
        'x2I_0': ObserverParam('float', 0.0, 'initial x2I'),
        'theta1I_0': ObserverParam('float', 0.0, 'initial theta1I'),
        'theta2I_0': ObserverParam('float', 0.0, 'initial theta2I'),
    }
    advance_state = staticmethod(ii_advance)
    output = staticmethod(ii_output)

    def params(self, c: Dict[str, Any]) -> IIParams:
        """
        The gain k1 and vartheta.
        """
        return IIParams(float(c['k1']), float(c['vartheta']))

    def initial(self, c: Dict[str, Any]) -> Tuple[float, float, float]:
        """
        ``(x2I_0, theta1I_0, theta2I_0)``.
        """
        return c['x2I_0'], c['theta1I_0'], c['theta2I_0']
