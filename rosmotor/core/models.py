"""
The paper's models (eqs. sys1, iiobs, smobs, u), each written once.

Plain functions over floats (``math``): Python runs them as they are, and numba
compiles them where compiled code calls them (:func:`rosmotor.core.jit.jitable`).
A model is ``f(t, x, u, p) -> dx``: ``x`` the state (any indexable of floats),
``u`` the tuple of inputs held over the step, ``p`` its parameters (a
NamedTuple of floats), ``dx`` a tuple as long as the part of ``x`` it moves.
"""
import math
from typing import Any, NamedTuple, Tuple

from rosmotor.core.jit import jitable

_LOG2 = math.log(2.0)


@jitable
def sign(z: float) -> float:
    """
    sign(z), with sign(0) = 0 (the SM observer relies on it at e = 0).
    """
    return 1.0 if z > 0.0 else (-1.0 if z < 0.0 else 0.0)


@jitable
def logcosh(z: float) -> float:
    """
    log(cosh(z)) without overflow: |z| + log1p(exp(-2|z|)) - log 2.

    Exact in floating point for any finite z (cosh itself overflows beyond |z| ~ 710).
    """
    a = abs(z)
    return a + math.log1p(math.exp(-2.0 * a)) - _LOG2


class PlantParams(NamedTuple):
    """
    Plant parameters: friction coefficients and the known tanh slope.
    """

    theta1: float
    theta2: float
    vartheta: float


@jitable
def plant_f(t: float, x: Any, u: Tuple[float], p: PlantParams) -> Tuple[float, float]:
    """
    Mechanical system with viscous and Coulomb friction (eq. sys1).

    ``x = (x1, x2)``, ``u = (torque,)``.
    """
    x2 = x[1]
    return (x2, -p.theta1 * x2 - p.theta2 * math.tanh(p.vartheta * x2) + u[0])


class IIParams(NamedTuple):
    """
    I&I observer parameters: the gain k1 and the known vartheta.
    """

    k1: float
    vartheta: float


@jitable
def ii_velocity_and_parameters(x: Any, y: float, p: IIParams) -> Tuple[float, float, float]:
    """
    I&I output map: ``(xh2, th1, th2)`` from the state and the measurement y.

    ``x = (x2I, theta1I, theta2I)``.
    """
    k1, vt = p.k1, p.vartheta
    xh2 = x[0] + k1 * y
    th1 = x[1] - vt / (2.0 * k1) * xh2 * xh2
    th2 = x[2] - logcosh(vt * xh2) / k1
    return xh2, th1, th2


@jitable
def ii_estimate(x: Any, y: float, p: IIParams) -> Tuple[float, float, float, float]:
    """
    The I&I estimate ``(xh1, xh2, th1, th2)`` at t_k: xh1 = y, the rest by
    :func:`ii_velocity_and_parameters`.
    """
    xh2, th1, th2 = ii_velocity_and_parameters(x, y, p)
    return y, xh2, th1, th2


@jitable
def ii_f(t: float, x: Any, u: Tuple[float, float], p: IIParams) -> Tuple[float, float, float]:
    """
    I&I adaptive observer (eq. iiobs), ``u = (y, torque)``.
    """
    k1, vt = p.k1, p.vartheta
    xh2, th1, th2 = ii_velocity_and_parameters(x, u[0], p)
    tz = math.tanh(vt * xh2)
    dx2I = -(th1 + k1) * xh2 - th2 * tz + u[1]
    g = vt / k1 * (dx2I + k1 * xh2)
    return (dx2I, g * xh2, g * tz)


class SMParams(NamedTuple):
    """
    Sliding-mode observer parameters.

    ``true_sign`` selects the velocity in the regressor's tanh: the held true
    velocity (the paper's comment C1) or the observer's own estimate.
    """

    c1: float
    c2: float
    theta_bar1: float
    theta_bar2: float
    vartheta: float
    true_sign: bool = True


@jitable
def sm_model(t: float, x: Any, u: Tuple[float, float, float], p: SMParams,
             v: float) -> Tuple[float, float, float, float, float, float, float]:
    """
    Sliding-mode observer (eq. smobs) with ``v`` the velocity in the regressor's tanh.

    ``x = (xh1, xh2, d1, d2, G11, G12, G22)`` with Gamma symmetric, stored as
    its upper triangle; ``u = (y, torque, x2)``.
    """
    xh1, xh2, d1, d2, g11, g12, g22 = x[0], x[1], x[2], x[3], x[4], x[5], x[6]
    e = u[0] - xh1
    s = sign(e)
    c1s = p.c1 * s
    phi1 = -xh2
    phi2 = -math.tanh(p.vartheta * v)
    dxh1 = xh2 + p.c2 * math.sqrt(abs(e)) * s
    dxh2 = u[1] + phi1 * p.theta_bar1 + phi2 * p.theta_bar2 + c1s
    # Gamma*phi; Gamma' = -(Gamma phi)(Gamma phi)^T because Gamma is symmetric.
    gp1 = g11 * phi1 + g12 * phi2
    gp2 = g12 * phi1 + g22 * phi2
    w = -(phi1 * d1 + phi2 * d2) + c1s
    return (dxh1, dxh2, gp1 * w, gp2 * w, -gp1 * gp1, -gp1 * gp2, -gp2 * gp2)


@jitable
def sm_f(t: float, x: Any, u: Tuple[float, float, float],
         p: SMParams) -> Tuple[float, float, float, float, float, float, float]:
    """
    Sliding-mode observer (eq. smobs), ``u = (y, torque, x2)``: the held true
    velocity in the regressor (``p.true_sign``, the paper's comment C1) or the
    observer's own estimate.
    """
    return sm_model(t, x, u, p, u[2] if p.true_sign else x[1])


@jitable
def sm_f_true(t: float, x: Any, u: Tuple[float, float, float],
              p: SMParams) -> Tuple[float, float, float, float, float, float, float]:
    """
    :func:`sm_f` with the true velocity (the regressor then is the same at every stage).
    """
    return sm_model(t, x, u, p, u[2])


@jitable
def sm_f_own(t: float, x: Any, u: Tuple[float, float, float],
             p: SMParams) -> Tuple[float, float, float, float, float, float, float]:
    """
    :func:`sm_f` with the observer's own velocity estimate.
    """
    return sm_model(t, x, u, p, x[1])


@jitable
def sm_estimate(x: Any, y: float, p: SMParams) -> Tuple[float, float, float, float]:
    """
    The SM estimate ``(xh1, xh2, th1, th2)``: theta_hat = dtheta + theta_bar.
    """
    return x[0], x[1], x[2] + p.theta_bar1, x[3] + p.theta_bar2


class ControlParams(NamedTuple):
    """
    Controller gains and the known vartheta.
    """

    alpha1: float
    alpha2: float
    vartheta: float


@jitable
def control(x1: float, x2: float, theta1: float, theta2: float, r: float, dr: float,
            ddr: float, p: ControlParams) -> float:
    """
    Certainty-equivalent control law (eq. u).

    With estimates ``(y, xh2, th1, th2)`` it is the controller's u; with the
    ground truth ``(x1, x2, theta1, theta2)`` it is the ideal law u* (eq. uid).
    """
    return (theta1 * x2 + theta2 * math.tanh(p.vartheta * x2) + ddr
            - p.alpha1 * (x1 - r) - p.alpha2 * (x2 - dr))
