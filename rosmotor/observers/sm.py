"""
sm_observer: the sliding-mode observer (paper eq. smobs).

State (xh1, xh2, dtheta, Gamma) with Gamma symmetric, stored as its upper
triangle; theta_hat = dtheta + thbar. The regressor's velocity sign comes from
the true state (the paper's comment C1) or from its own estimate.
"""
import numpy as np

from rosmotor.core.integrate import stepper
from rosmotor.core.loop import check_finite
from rosmotor.core.models import sm_estimate, sm_f, SMParams
from rosmotor.core.ops import ARRAY
from rosmotor.observers.base import ArrayModel, ESTIMATE, KernelModel, Observer, ObserverParam
from rosmotor.observers.base import per_run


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

    def __init__(self, c):
        super().__init__(c)
        tb = c['theta_bar']
        self.p = SMParams(c['c1'], c['c2'], tb[0], tb[1], c['vartheta'], self.needs_state)
        th0, g0 = c['theta_hat_0'], c['gamma_0']
        self.x = (c['xh1_0'], c['xh2_0'], th0[0] - tb[0], th0[1] - tb[1], g0[0], 0.0, g0[1])
        self._step = stepper(sm_f, self.p, self.dt, self.substeps, 7, 3)

    @classmethod
    def uses_true_state(cls, c):
        """
        The true x2 is needed with ``velocity_sign_source: true_state``.
        """
        return c['velocity_sign_source'] == 'true_state'

    def advance(self, y_prev, u_prev, x2_prev=None):
        """
        Integrate over one control period with y, u (and the true x2) held.
        """
        self.x = self._step(self.k * self.dt, self.x,
                            (y_prev, u_prev, 0.0 if x2_prev is None else x2_prev))
        self.k += 1
        check_finite(self.name, self.k, self.states, self.x, self.dt)
        return self.k

    def estimate(self, y=None):
        """
        ``(xh1, xh2, th1, th2)`` at the current tick.
        """
        est = sm_estimate(self.x, y, self.p)
        check_finite(self.name, self.k, ESTIMATE, est, self.dt)
        return est

    def kernel_model(self):
        """
        The model, its parameters and output map (:class:`~rosmotor.observers.base.KernelModel`).
        """
        return KernelModel(sm_f, self.p, ('y', 'u', 'x2'), sm_estimate)

    @classmethod
    def array_model(cls, cfgs):
        """
        The same equations over numpy arrays (one element per run).
        """
        n = cls.name
        vals = [per_run(cfgs, n, 'c1'), per_run(cfgs, n, 'c2'), per_run(cfgs, n, 'theta_bar', 0),
                per_run(cfgs, n, 'theta_bar', 1), per_run(cfgs, n, 'vartheta')]
        true_sign = cls.uses_true_state(cfgs[0][n])

        def params(idx):
            c1, c2, tb1, tb2, vt = (v if idx is None or np.ndim(v) == 0 else v[idx]
                                    for v in vals)
            return SMParams(c1, c2, tb1, tb2, vt, true_sign, ops=ARRAY)

        c = [cc[n] for cc in cfgs]
        col = lambda f: np.array([f(x) for x in c], dtype=float)  # noqa: E731
        x0 = [col(lambda x: x['xh1_0']), col(lambda x: x['xh2_0']),
              col(lambda x: x['theta_hat_0'][0] - x['theta_bar'][0]),
              col(lambda x: x['theta_hat_0'][1] - x['theta_bar'][1]),
              col(lambda x: x['gamma_0'][0]), np.zeros(len(c)), col(lambda x: x['gamma_0'][1])]
        return ArrayModel(sm_f, x0, params, lambda y, u, x2: (y, u, x2), sm_estimate)
