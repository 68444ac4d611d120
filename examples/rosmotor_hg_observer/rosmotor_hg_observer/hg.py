"""
hg_observer: a high-gain velocity observer with fixed nominal friction parameters.

    e    = y - xh1
    xh1' = xh2 + (2/eps) e
    xh2' = -thbar1*xh2 - thbar2*tanh(vartheta*xh2) + u + (1/eps^2) e

It does not adapt: its parameter estimates are the nominal thbar. A small eps
gives a fast observer that also amplifies measurement noise by about 1/eps.
"""
import math

from rosmotor.core.integrate import rk4
from rosmotor.core.loop import check_finite
from rosmotor.observers.base import Observer, ObserverParam


def hg_f(t, x, u, p):
    """
    The observer's model, ``x = (xh1, xh2)``, ``u = (y, torque)``.
    """
    eps, tb1, tb2, vt = p
    e = u[0] - x[0]
    return (x[1] + 2.0 / eps * e,
            -tb1 * x[1] - tb2 * math.tanh(vt * x[1]) + u[1] + e / (eps * eps))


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

    def __init__(self, c):
        super().__init__(c)
        self.p = (c['eps'], c['theta_bar'][0], c['theta_bar'][1], c['vartheta'])
        self.x = (c['xh1_0'], c['xh2_0'])

    def advance(self, y_prev, u_prev, x2_prev=None):
        """
        Integrate over one control period with y and u held.
        """
        self.x = rk4(hg_f, self.k * self.dt, self.x, (y_prev, u_prev), self.p, self.dt,
                     self.substeps)
        self.k += 1
        check_finite(self.name, self.k, self.states, self.x, self.dt)
        return self.k

    def estimate(self, y):
        """
        ``(xh1, xh2, th1, th2)``: the state and the nominal parameters.
        """
        return self.x[0], self.x[1], self.p[1], self.p[2]
