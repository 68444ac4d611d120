"""
The extended Kalman filter of SPEC section 1: model, covariance predict, update.

State z = (x1, x2, theta1, theta2) with the covariance P, a symmetric 4x4
matrix kept as its upper triangle ``(P11, P12, P13, P14, P22, P23, P24, P33,
P34, P44)``. The matrix products are written out on the ten entries of P,
exploiting the sparsity of Phi = I + dt*A(z) and of H = [1, 0, 0, 0]. Plain
functions over floats, as :mod:`rosmotor.core.models`; the observer built on
them is the plugin :mod:`rosmotor.observers.ekf`, whose state is ``x = z + P``
(14 numbers) and whose step is :func:`ekf_advance` and :func:`ekf_output`.
"""
import math
from typing import Any, NamedTuple, Tuple

from rosmotor.core.integrate import rk4_of
from rosmotor.core.jit import jitable

P_NAMES = ('P11', 'P12', 'P13', 'P14', 'P22', 'P23', 'P24', 'P33', 'P34', 'P44')


class EKFParams(NamedTuple):
    """
    EKF parameters.

    ``q`` holds the four process noise intensities (per second), ``r`` the
    measurement variance, ``dt`` the control period over which Phi and
    dt*diag(q) are formed.
    """

    q: Tuple[float, float, float, float]
    r: float
    vartheta: float
    dt: float


@jitable
def ekf_f(t: float, z: Any, u: Tuple[float], p: EKFParams) -> Tuple[float, float, float, float]:
    """
    The EKF's model z' = f(z, u): the plant with the parameters as constant states.

    ``z = (x1, x2, theta1, theta2)``, ``u = (torque,)``.
    """
    x2 = z[1]
    return (x2, -z[2] * x2 - z[3] * math.tanh(p.vartheta * x2) + u[0], 0.0, 0.0)


@jitable
def ekf_covariance_predict(z: Any, P: Any, p: EKFParams) -> Tuple[float, ...]:
    """
    P <- Phi P Phi^T + dt*diag(q) with Phi = I + dt*A(z).

    Parameters
    ----------
    z : sequence of float
        ``(x1, x2, theta1, theta2)`` at which A is evaluated (the posterior of
        the previous tick).
    P : sequence of float
        Upper triangle of P, ordered as :data:`P_NAMES`.
    p : EKFParams
        Parameters.

    Returns
    -------
    tuple
        Upper triangle of the predicted P.
    """
    p11, p12, p13, p14, p22 = P[0], P[1], P[2], P[3], P[4]
    p23, p24, p33, p34, p44 = P[5], P[6], P[7], P[8], P[9]
    x2, th1, th2 = z[1], z[2], z[3]
    dt, vt, q = p.dt, p.vartheta, p.q
    tz = math.tanh(vt * x2)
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


@jitable
def ekf_update(z: Any, P: Any, y: float,
               p: EKFParams) -> Tuple[Tuple[float, ...], Tuple[float, ...]]:
    """
    Measurement update with y (H = [1, 0, 0, 0]) in Joseph form.

    S = P11 + r, K = P[:, 1]/S, z <- z + K (y - x1) and
    P <- (I - K H) P (I - K H)^T + r K K^T, written out as G = (I - K H) P,
    then G (I - K H)^T + r K K^T.

    Parameters
    ----------
    z : sequence of float
        Prior mean.
    P : sequence of float
        Prior covariance (upper triangle).
    y : float
        Measurement y_k.
    p : EKFParams
        Parameters (``r``).

    Returns
    -------
    tuple
        ``(z, P)``, the posterior.
    """
    p11, p12, p13, p14, p22 = P[0], P[1], P[2], P[3], P[4]
    p23, p24, p33, p34, p44 = P[5], P[6], P[7], P[8], P[9]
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


_mean_rk4 = rk4_of(ekf_f)


# -- the observer's step on its whole state x = z + P (14 numbers) ----------


@jitable
def ekf_advance(x: Any, p: EKFParams, t0: float, y_prev: float, u_prev: float,
                x2_prev: float, dt: float, substeps: int) -> None:
    """
    Predict over one control period in place: P from the posterior z, then z by RK4.
    """
    P = ekf_covariance_predict(x, x[4:], p)
    _mean_rk4(t0, x, (u_prev,), p, dt, substeps)
    for i in range(10):
        x[4 + i] = P[i]


@jitable
def ekf_output(k: int, x: Any, p: EKFParams, y: float, est: Any) -> None:
    """
    The update with y_k in place (at tick 0 the prior's x1 is y_0); the estimate is its mean.
    """
    if k == 0:
        x[0] = y
    z, P = ekf_update(x, x[4:], y, p)
    for i in range(4):
        x[i] = z[i]
        est[i] = z[i]
    for i in range(10):
        x[4 + i] = P[i]
