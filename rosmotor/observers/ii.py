"""
ii_observer: the Immersion-and-Invariance adaptive observer (paper eq. iiobs).

State (x2I, theta1I, theta2I); the output map gives xh2 = x2I + k1*y and the
parameter estimates from the measurement y_k, so xh1 = y_k.
"""
import numpy as np

from rosmotor.core.integrate import stepper
from rosmotor.core.loop import check_finite
from rosmotor.core.models import ii_estimate, ii_f, IIParams
from rosmotor.core.ops import ARRAY
from rosmotor.observers.base import ArrayModel, ESTIMATE, KernelModel, Observer, ObserverParam
from rosmotor.observers.base import per_run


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

    def __init__(self, c):
        super().__init__(c)
        self.p = IIParams(c['k1'], c['vartheta'])
        self.x = (c['x2I_0'], c['theta1I_0'], c['theta2I_0'])
        self._step = stepper(ii_f, self.p, self.dt, self.substeps, 3, 2)

    def advance(self, y_prev, u_prev, x2_prev=None):
        """
        Integrate over one control period with y, u held at their tick-(k-1) values.
        """
        self.x = self._step(self.k * self.dt, self.x, (y_prev, u_prev))
        self.k += 1
        check_finite(self.name, self.k, self.states, self.x, self.dt)
        return self.k

    def estimate(self, y):
        """
        ``(xh1, xh2, th1, th2)`` at the current tick from the measurement y_k.
        """
        est = ii_estimate(self.x, y, self.p)
        check_finite(self.name, self.k, ESTIMATE, est, self.dt)
        return est

    def kernel_model(self):
        """
        The model, its parameters and output map (:class:`~rosmotor.observers.base.KernelModel`).
        """
        return KernelModel(ii_f, self.p, ('y', 'u'), ii_estimate)

    @classmethod
    def array_model(cls, cfgs):
        """
        The same equations over numpy arrays (one element per run).
        """
        k1, vt = per_run(cfgs, cls.name, 'k1'), per_run(cfgs, cls.name, 'vartheta')

        def params(idx):
            return IIParams(*(v if idx is None or np.ndim(v) == 0 else v[idx]
                              for v in (k1, vt)), ops=ARRAY)

        x0 = [np.array([c[cls.name][k] for c in cfgs], dtype=float)
              for k in ('x2I_0', 'theta1I_0', 'theta2I_0')]
        return ArrayModel(ii_f, x0, params, lambda y, u, x2: (y, u), ii_estimate)
