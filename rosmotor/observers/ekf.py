"""
ekf_observer: the extended Kalman filter of SPEC section 1, the practitioner's first try.

State z = (x1, x2, theta1, theta2) and its covariance P (upper triangle). Each
control period predicts z by RK4 of the plant model with the parameters as
constant states and P with Phi = I + dt*A(z) at the previous posterior; each
tick updates with y_k in Joseph form. The estimate is the posterior. One
tuning serves every scenario.
"""
from typing import Any, Dict, Tuple

from rosmotor.core.ekf import ekf_advance, ekf_output, EKFParams, P_NAMES
from rosmotor.observers.base import Observer, ObserverParam


class EKFObserver(Observer):
    """
    Extended Kalman filter observer; estimate = posterior (xh1, xh2, th1, th2).

    ``x`` is ``(x1, x2, theta1, theta2, P11, ..., P44)``: after a tick, its
    posterior. Before y_0 its x1 is NaN: SPEC takes it from y_0.

    Tick 0, as SPEC section 1 reads: the prior is z = (y_0, xh2_0, theta_hat_0)
    with P = diag(p0), and the update of "every tick" applies to it too. Its
    innovation is exactly zero, so z stays the prior, but P11 shrinks from
    p0[0] to p0[0]*r/(p0[0] + r), and the tick-1 prediction starts from that P.
    """

    label = 'EKF'
    order = 2
    colour = '#9467bd'
    paper = True
    states = ('x1', 'x2', 'theta1', 'theta2') + P_NAMES
    parameters = {
        'q': ObserverParam('float[]', [0.0, 1e-4, 1e-3, 1e-3],
                           'process noise intensities per second for (x1, x2, theta1, '
                           'theta2): P gains dt*q each control period', lo=0.0, length=4),
        'r': ObserverParam('float', 3e-8, 'measurement noise variance of y (the default is '
                           'the variance (3e-4)^2/3 of the paper noise at x1 = 1)', lo=0.0,
                           strict=True),
        'p0': ObserverParam('float[]', [1e-6, 1.0, 1.0, 1.0],
                            'diagonal of the initial covariance P for (x1, x2, theta1, theta2)',
                            lo=0.0, strict=True, length=4),
        'xh2_0': ObserverParam('float', 0.0, 'initial velocity estimate (the position '
                               'estimate starts at y_0)'),
        'theta_hat_0': ObserverParam('float[]', [0.0, 0.0],
                                     'initial estimates of (theta1, theta2)', length=2),
    }
    advance_state = staticmethod(ekf_advance)
    output = staticmethod(ekf_output)
    # Kept for readers of the component alone.
    NAMES = states

    def params(self, c: Dict[str, Any]) -> EKFParams:
        """
        q, r, vartheta and the control period.
        """
        q = tuple(float(v) for v in c['q'])
        return EKFParams((q[0], q[1], q[2], q[3]), float(c['r']), float(c['vartheta']),
                         float(c['dt']))

    def initial(self, c: Dict[str, Any]) -> Tuple[float, ...]:
        """
        The prior before y_0: x1 unknown (NaN), then xh2_0, theta_hat_0 and diag(p0).
        """
        th0, p0 = c['theta_hat_0'], c['p0']
        return (float('nan'), c['xh2_0'], th0[0], th0[1],
                p0[0], 0.0, 0.0, 0.0, p0[1], 0.0, 0.0, p0[2], 0.0, p0[3])
