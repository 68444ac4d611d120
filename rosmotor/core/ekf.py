"""
The extended Kalman filter of SPEC section 1: model, covariance predict, update.

State z = (x1, x2, theta1, theta2) with the covariance P, a symmetric 4x4
matrix kept as its upper triangle ``(P11, P12, P13, P14, P22, P23, P24, P33,
P34, P44)``. The model functions take an ``ops`` namespace inside their
parameters, as those of :mod:`rosmotor.core.models`: the same code runs on
Python floats (:data:`~rosmotor.core.ops.SCALAR`, one run) and elementwise on
numpy arrays (:data:`~rosmotor.core.ops.ARRAY`, a batch of runs). The matrix
products are written out on the ten entries of P, exploiting the sparsity of
Phi = I + dt*A(z) and of H = [1, 0, 0, 0]. The observer built on them is the
plugin :mod:`rosmotor.observers.ekf`.
"""
from typing import Any, NamedTuple

from rosmotor.core.integrate import rk4
from rosmotor.core.ops import SCALAR

P_NAMES = ('P11', 'P12', 'P13', 'P14', 'P22', 'P23', 'P24', 'P33', 'P34', 'P44')


class EKFParams(NamedTuple):
    """
    EKF parameters.

    ``q`` holds the four process noise intensities (per second), ``r`` the
    measurement variance, ``dt`` the control period over which Phi and
    dt*diag(q) are formed.
    """

    q: Any
    r: Any
    vartheta: Any
    dt: Any
    ops: Any = SCALAR


def ekf_f(t, z, u, p):
    """
    The EKF's model z' = f(z, u): the plant with the parameters as constant states.

    ``z = (x1, x2, theta1, theta2)``, ``u = (torque,)``.
    """
    x2 = z[1]
    return (x2, -z[2] * x2 - z[3] * p.ops.tanh(p.vartheta * x2) + u[0], 0.0, 0.0)


def ekf_covariance_predict(z, P, p):
    """
    P <- Phi P Phi^T + dt*diag(q) with Phi = I + dt*A(z).

    Parameters
    ----------
    z : tuple
        ``(x1, x2, theta1, theta2)`` at which A is evaluated (the posterior of
        the previous tick).
    P : tuple
        Upper triangle of P, ordered as :data:`P_NAMES`.
    p : EKFParams
        Parameters.

    Returns
    -------
    tuple
        Upper triangle of the predicted P.
    """
    p11, p12, p13, p14, p22, p23, p24, p33, p34, p44 = P
    x2, th1, th2 = z[1], z[2], z[3]
    dt, vt, q = p.dt, p.vartheta, p.q
    tz = p.ops.tanh(vt * x2)
    # The only rows of Phi other than identity rows: [1, dt, 0, 0] and [0, f22, f23, f24].
    f22 = 1.0 + dt * (-th1 - th2 * vt * (1.0 - tz * tz))
    f23 = dt * -x2
    f24 = dt * -tz
    # M = Phi P: row 1 and row 2 (rows 3, 4 are those of P).
    m11 = p11 + dt * p12
    m12 = p12 + dt * p22
    m13 = p13 + dt * p23
    m14 = p14 + dt * p24
    m22 = f22 * p22 + f23 * p23 + f24 * p24
    m23 = f22 * p23 + f23 * p33 + f24 * p34
    m24 = f22 * p24 + f23 * p34 + f24 * p44
    # M Phi^T, upper triangle; the theta block is unchanged by Phi.
    return (m11 + dt * m12 + dt * q[0],
            f22 * m12 + f23 * m13 + f24 * m14,
            m13,
            m14,
            m22 * f22 + m23 * f23 + m24 * f24 + dt * q[1],
            m23,
            m24,
            p33 + dt * q[2],
            p34,
            p44 + dt * q[3])


def ekf_predict(t0, z, P, u, p, substeps):
    """
    Predict over [t0, t0 + dt] with u held.

    Phi comes from the incoming (posterior) z; the mean is integrated by
    ``substeps`` RK4 steps of :func:`ekf_f`.

    Parameters
    ----------
    t0 : float
        Start of the control period.
    z : tuple
        Posterior mean of the previous tick.
    P : tuple
        Posterior covariance (upper triangle) of the previous tick.
    u : tuple
        ``(torque,)`` held over the period.
    p : EKFParams
        Parameters.
    substeps : int
        RK4 steps per control period.

    Returns
    -------
    tuple
        ``(z, P)``, the prior of the next tick.
    """
    P = ekf_covariance_predict(z, P, p)
    return rk4(ekf_f, t0, z, u, p, p.dt, substeps), P


def ekf_update(z, P, y, p):
    """
    Measurement update with y (H = [1, 0, 0, 0]) in Joseph form.

    S = P11 + r, K = P[:, 1]/S, z <- z + K (y - x1) and
    P <- (I - K H) P (I - K H)^T + r K K^T, written out as G = (I - K H) P,
    then G (I - K H)^T + r K K^T.

    Parameters
    ----------
    z : tuple
        Prior mean.
    P : tuple
        Prior covariance (upper triangle).
    y : float or numpy.ndarray
        Measurement y_k.
    p : EKFParams
        Parameters (``r``).

    Returns
    -------
    tuple
        ``(z, P)``, the posterior.
    """
    p11, p12, p13, p14, p22, p23, p24, p33, p34, p44 = P
    r = p.r
    s = p11 + r
    k1, k2, k3, k4 = p11 / s, p12 / s, p13 / s, p14 / s
    e = y - z[0]
    # G = (I - K H) P: G_ij = P_ij - K_i P_1j; its first column is needed in full.
    g11 = p11 - k1 * p11
    g12 = p12 - k1 * p12
    g13 = p13 - k1 * p13
    g14 = p14 - k1 * p14
    g21 = p12 - k2 * p11
    g22 = p22 - k2 * p12
    g23 = p23 - k2 * p13
    g24 = p24 - k2 * p14
    g31 = p13 - k3 * p11
    g33 = p33 - k3 * p13
    g34 = p34 - k3 * p14
    g41 = p14 - k4 * p11
    g44 = p44 - k4 * p14
    # (G (I - K H)^T)_ij = G_ij - G_i1 K_j, plus r K_i K_j.
    rk1, rk2, rk3, rk4_ = r * k1, r * k2, r * k3, r * k4
    P = (g11 - g11 * k1 + rk1 * k1,
         g12 - g11 * k2 + rk1 * k2,
         g13 - g11 * k3 + rk1 * k3,
         g14 - g11 * k4 + rk1 * k4,
         g22 - g21 * k2 + rk2 * k2,
         g23 - g21 * k3 + rk2 * k3,
         g24 - g21 * k4 + rk2 * k4,
         g33 - g31 * k3 + rk3 * k3,
         g34 - g31 * k4 + rk3 * k4,
         g44 - g41 * k4 + rk4_ * k4)
    return (z[0] + k1 * e, z[1] + k2 * e, z[2] + k3 * e, z[3] + k4 * e), P


# -- the whole state, as the observer keeps it: x = z + P (14 numbers) -------


def ekf_prior_covariance(x, p):
    """
    The prior's P over the next control period, from the posterior state ``x = z + P``.
    """
    p11, p12, p13, p14, p22, p23, p24, p33, p34, p44 = ekf_covariance_predict(
        (x[0], x[1], x[2], x[3]), (x[4], x[5], x[6], x[7], x[8], x[9], x[10], x[11], x[12],
                                   x[13]), p)
    return p11, p12, p13, p14, p22, p23, p24, p33, p34, p44


def ekf_posterior(x, y, p):
    """
    The posterior state ``z + P`` after the update of the prior state ``x`` with y.
    """
    z, P = ekf_update((x[0], x[1], x[2], x[3]),
                      (x[4], x[5], x[6], x[7], x[8], x[9], x[10], x[11], x[12], x[13]), y, p)
    return z + P


def ekf_estimate(x, y, p):
    """
    The estimate ``(xh1, xh2, th1, th2)``: the mean of the posterior state ``x``.
    """
    return x[0], x[1], x[2], x[3]
