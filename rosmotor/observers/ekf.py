"""
ekf_observer: the extended Kalman filter of SPEC section 1, the practitioner's first try.

State z = (x1, x2, theta1, theta2) and its covariance P (upper triangle). Each
control period predicts z by RK4 of the plant model with the parameters as
constant states and P with Phi = I + dt*A(z) at the previous posterior; each
tick updates with y_k in Joseph form. The estimate is the posterior. One
tuning serves every scenario.
"""
import numpy as np

from rosmotor.core.ekf import ekf_estimate, ekf_f, ekf_posterior, ekf_predict
from rosmotor.core.ekf import ekf_prior_covariance, ekf_update, EKFParams, P_NAMES
from rosmotor.core.loop import check_finite
from rosmotor.core.ops import ARRAY
from rosmotor.observers.base import KernelModel, Observer, ObserverParam


class EKFObserver(Observer):
    """
    Extended Kalman filter observer; estimate = posterior (xh1, xh2, th1, th2).

    ``x`` is ``(x1, x2, theta1, theta2, P11, ..., P44)``: the posterior of the
    current tick once :meth:`estimate` has run, else the prior left by
    :meth:`advance`. Before y_0 its x1 is NaN: SPEC takes it from y_0.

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
    # Kept for readers of the component alone.
    NAMES = states

    def __init__(self, c):
        super().__init__(c)
        self.p = EKFParams(tuple(c['q']), c['r'], c['vartheta'], c['dt'])
        th0, p0 = c['theta_hat_0'], c['p0']
        self._rest0 = (c['xh2_0'], th0[0], th0[1],
                       p0[0], 0.0, 0.0, 0.0, p0[1], 0.0, 0.0, p0[2], 0.0, p0[3])
        self.prior = None
        self.x = (float('nan'),) + self._rest0
        # (y, posterior) of the current tick: estimate(y) is idempotent, and
        # advance reuses it instead of updating a second time.
        self._post = None

    def _posterior(self, y):
        post = self._post
        if post is not None and post[0] == y:
            return post[1]
        prior = self.prior if self.k else (y,) + self._rest0
        x = ekf_posterior(prior, y, self.p)
        check_finite(self.name, self.k, self.states, x, self.dt)
        self._post = (y, x)
        self.x = x
        return x

    def advance(self, y_prev, u_prev, x2_prev=None):
        """
        Predict over one control period from the posterior of tick k (updated with y_k).
        """
        x = self._posterior(y_prev)
        z, P = ekf_predict(self.k * self.dt, x[:4], x[4:], (u_prev,), self.p, self.substeps)
        self.k += 1
        self.prior = self.x = z + P
        self._post = None
        check_finite(self.name, self.k, self.states, self.x, self.dt)
        return self.k

    def estimate(self, y):
        """
        ``(xh1, xh2, th1, th2)``: the posterior after the update with y_k.

        Computed from the stored prior, so a second call with the same y
        returns the same numbers and does not update twice.
        """
        x = self._posterior(y)
        return x[0], x[1], x[2], x[3]

    def kernel_model(self):
        """
        The filter for the compiled run (:class:`~rosmotor.observers.base.KernelModel`).

        The mean is the RK4 of :func:`~rosmotor.core.ekf.ekf_f`, the covariance
        predicted from the posterior, the update with y_k and the estimate as
        :meth:`advance` and :meth:`estimate` compute them.
        """
        return KernelModel(ekf_f, self.p, ('u',), ekf_estimate, integrated=4,
                           predict=ekf_prior_covariance, update=ekf_posterior,
                           start=self._start)

    def _start(self, x, y):
        # Tick 0's prior: x1 from y_0 (SPEC section 1).
        return (y,) + self._rest0

    @classmethod
    def array_model(cls, cfgs):
        """
        The same filter over numpy arrays (one element per run): a stepping component.
        """
        return _EKFArrays(cls.name, cfgs)


class _EKFArrays:
    """
    The EKF of a batch: the same functions as the scalar filter, on per-run arrays.
    """

    def __init__(self, name, cfgs):
        c = [cc[name] for cc in cfgs]
        col = lambda f: np.array([f(x) for x in c], dtype=float)  # noqa: E731
        self.full = {'q': tuple(col(lambda x, i=i: x['q'][i]) for i in range(4)),
                     'r': col(lambda x: x['r'])}
        self.vartheta, self.dt = c[0]['vartheta'], c[0]['dt']
        self.substeps = int(c[0]['substeps'])
        p0 = [col(lambda x, i=i: x['p0'][i]) for i in range(4)]
        zero = np.zeros(len(c))
        self.rest0 = [col(lambda x: x['xh2_0']), col(lambda x: x['theta_hat_0'][0]),
                      col(lambda x: x['theta_hat_0'][1]), p0[0], zero, zero, zero, p0[1],
                      zero, zero, p0[2], zero, p0[3]]
        self.k = 0
        self.prior = None
        self.post = None
        self.select(None)

    def select(self, idx):
        """
        Keep the runs ``idx`` (indices into the full batch, None: all).
        """
        if idx is not None:
            keep = lambda v: v if np.ndim(v) == 0 else v[idx]  # noqa: E731
            q = tuple(keep(v) for v in self.full['q'])
            self.p = EKFParams(q, keep(self.full['r']), self.vartheta, self.dt, ops=ARRAY)
        else:
            self.p = EKFParams(self.full['q'], self.full['r'], self.vartheta, self.dt,
                               ops=ARRAY)

    def keep(self, mask):
        """
        Drop the state of the runs not in the boolean ``mask`` (of the live runs).
        """
        for attr in ('prior', 'post'):
            v = getattr(self, attr)
            if v is not None:
                setattr(self, attr, tuple(a[mask] for a in v))
        self.rest0 = [a[mask] for a in self.rest0]

    def state(self):
        """
        The current state rows (posterior once estimated), for divergence checks.
        """
        return self.post if self.post is not None else self.prior

    def estimate(self, y):
        """
        ``(xh1, xh2, th1, th2)`` of every run after the update with y_k.
        """
        prior = self.prior if self.k else (y,) + tuple(self.rest0)
        z, P = ekf_update(prior[:4], prior[4:], y, self.p)
        self.post = z + P
        return z

    def advance(self, y_prev, u_prev, x2_prev=None):
        """
        Predict every run over one control period (after :meth:`estimate` of that tick).
        """
        x = self.post
        z, P = ekf_predict(self.k * self.dt, x[:4], x[4:], (u_prev,), self.p, self.substeps)
        self.k += 1
        self.prior, self.post = z + P, None
