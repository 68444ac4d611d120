"""
sm_observer: the sliding-mode observer (paper eq. smobs).

State (xh1, xh2, dtheta, Gamma) with Gamma symmetric, stored as its upper
triangle; theta_hat = dtheta + thbar. The regressor's velocity sign comes from
the true state (the paper's comment C1) or from its own estimate.
"""
from typing import Any, Dict, Tuple

from rosmotor.core.integrate import rk4_of
from rosmotor.core.jit import jitable
from rosmotor.core.models import sm_estimate, sm_f_own, sm_f_true, SMParams
from rosmotor.observers.base import Observer, ObserverParam

# Two integrators, so that the compiled code sees which velocity the regressor takes.
_rk4_true, _rk4_own = rk4_of(sm_f_true), rk4_of(sm_f_own)


@jitable
def sm_advance(x: Any, p: SMParams, t0: float, y_prev: float, u_prev: float, x2_prev: float,
               dt: float, substeps: int) -> None:
    """
    Integrate over one control period with y, u (and the true x2) held.
    """
    if p.true_sign:
        _rk4_true(t0, x, (y_prev, u_prev, x2_prev), p, dt, substeps)
    else:
        _rk4_own(t0, x, (y_prev, u_prev, x2_prev), p, dt, substeps)


@jitable
def sm_output(k: int, x: Any, p: SMParams, y: float, est: Any) -> None:
    """
    ``(xh1, xh2, th1, th2)`` at the current tick.
    """
    est[0], est[1], est[2], est[3] = sm_estimate(x, y, p)


class SMObserver(Observer):
    """
    Sliding-mode observer; estimate = (xh1, xh2, th1, th2).
    """

    label = 'SM'
    order = 1
    colour = '#d62728'
    paper = True
    states = ('xh1', 'xh2', 'dtheta1', 'dtheta2', 'Gamma11', 'Gamma12', 'Gamma22')
    parameters = {
        'c1': ObserverParam('float', 0.5, 'SM gain c1', lo=0.0, strict=True),
        'c2': ObserverParam('float', 25.0, 'SM gain c2', lo=0.0, strict=True),
        'theta_bar': ObserverParam('float[]', [0.2, 0.5], 'nominal parameters [theta1, theta2]',
                                   length=2),
        'gamma_0': ObserverParam('float[]', [500.0, 500.0], 'diagonal of Gamma(0)', lo=0.0,
                                 strict=True, length=2),
        'xh1_0': ObserverParam('float', 0.0, 'initial position estimate'),
        'xh2_0': ObserverParam('float', 0.1, 'initial velocity estimate'),
        'theta_hat_0': ObserverParam('float[]', [-0.5, -9.306852821501208],
                                     'initial parameter estimates', length=2),
        'velocity_sign_source': ObserverParam(
            'str', 'true_state', 'velocity in the regressor: true_state or estimate',
            choices=('true_state', 'estimate')),
    }
    advance_state = staticmethod(sm_advance)
    output = staticmethod(sm_output)

    @classmethod
    def uses_true_state(cls, c: Dict[str, Any]) -> bool:
        """
        The true x2 is needed with ``velocity_sign_source: true_state``.
        """
        return c['velocity_sign_source'] == 'true_state'

    def params(self, c: Dict[str, Any]) -> SMParams:
        """
        Gains, the nominal parameters, vartheta and the velocity sign source.
        """
        tb = c['theta_bar']
        return SMParams(float(c['c1']), float(c['c2']), float(tb[0]), float(tb[1]),
                        float(c['vartheta']), self.uses_true_state(c))

    def initial(self, c: Dict[str, Any]) -> Tuple[float, ...]:
        """
        ``(xh1, xh2, dtheta, Gamma)`` from the initial estimates and Gamma(0).
        """
        tb, th0, g0 = c['theta_bar'], c['theta_hat_0'], c['gamma_0']
        return (c['xh1_0'], c['xh2_0'], th0[0] - tb[0], th0[1] - tb[1], g0[0], 0.0, g0[1])
