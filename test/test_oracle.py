"""
Whole runs of the reference loop against an independent implementation of SPEC sections 1-3.

rosmotor's in-process reference loop (:func:`rosmotor.sim.reference.simulate`,
the loop that every bag and graph run is compared with) is run on the paper
scenario and on the sines reference, and every recorded series is recomputed
here by code that shares nothing with rosmotor.core: the scenario, the
references, the models, RK4, the noise draws and the control law are written
out again below from the SPEC and config/paper.yaml (and compiled by numba's njit
from that source, so that the whole runs take seconds).

What is compared, and why there:

- The paper reference, 150 s, with I&I and with SM as the active observer: the
  whole closed loop (plant, both observers, u, r, r') over all four segments of
  r, to 1e-9.
- The sines reference (r'' != 0), I&I active, 150 s: the closed loop of the
  plant, I&I and u over the whole run, to 1e-9.
- The sines reference, SM active: the closed loop only over the first
  ``SM_WINDOW`` seconds. Noise-free, this loop amplifies last-bit differences
  chaotically: changing only the rounding of r (summing its sines in another
  order) leaves the trajectories within 1e-15 up to about 10 s, and then they
  part to 1e-3 in x1 and 0.4 in u. An equality test beyond the window would
  check the order of floating-point operations, not the equations.
- The SM observer under sines over the whole run, open loop: the recorded
  y_{k-1}, u_{k-1}, x2(t_{k-1}) of the 150 s I&I run (where SM runs in hot
  standby) are fed to the independent SM observer, and its estimates are
  compared with the recorded ones. Open loop the error does not grow: with the
  same change of rounding it stays below 1e-8 over 150 s. The tolerance is 1e-6.
- Tick by tick, on every run: u_k recomputed from the recorded y_k, the active
  observer's estimate and the independent r, r', r'' (``control_law_every_tick``);
  the plant and the I&I observer advanced one tick from their recorded state
  (``one_tick_every_tick``). These need no closed loop and no window.

Mutation testing, by hand: each mutation of rosmotor/core below was applied alone and the
tests named beside it failed (every test here is fast, none is marked slow); the file was then
restored. Run per mutation: W, U[sines-sm] and T[sines-sm] (all on the 8 s sines-sm run, a few
seconds), or, for the paper reference, U[paper-ii], T[paper-ii] and P[paper-ii]; for the two
mutations of issue 11 (r'' and r' in the law), the whole file. (D): rosmotor's loop diverges
(DivergenceError) under the mutation, which fails the test before any comparison.

- W: test_sines_run_with_sm_matches_independent_loop_in_window
- S: test_sines_run_with_ii_matches_independent_loop
- P[run]: test_paper_run_matches_independent_loop
- U[run]: test_control_law_every_tick
- T[run]: test_one_tick_every_tick

=========  ==========================================  ============================================
model      mutation                                    failing tests
=========  ==========================================  ============================================
plant_f    x1' = x2 -> -x2                             W, T[sines-sm]
plant_f    -theta1*x2 -> +theta1*x2                    W, T[sines-sm]
plant_f    -theta2*tanh -> +theta2*tanh                W, T[sines-sm]
plant_f    tanh(vartheta*x2) -> tanh(x2)               W, T[sines-sm]
plant_f    +u -> -u                                    W, T[sines-sm]
ii_velocity_and_parameters  xh2 = x2I + k1*y -> x2I - k1*y              W, T[sines-sm]
ii_velocity_and_parameters  th1 = theta1I - ... -> theta1I + ...        W, T[sines-sm]
ii_velocity_and_parameters  th2 = theta2I - logcosh/k1 -> + logcosh/k1  W, T[sines-sm]
ii_f       -(th1 + k1)*xh2 -> -(-th1 + k1)*xh2         W, U[sines-sm], T[sines-sm] (D)
ii_f       -(th1 + k1)*xh2 -> -(th1 - k1)*xh2          W, T[sines-sm]
ii_f       -th2*tanh -> +th2*tanh                      W, T[sines-sm]
ii_f       +u -> -u                                    W, T[sines-sm]
ii_f       (x2I' + k1*xh2) -> (x2I' - k1*xh2)          W, U[sines-sm], T[sines-sm] (D)
ii_f       theta1I' sign                               W, U[sines-sm], T[sines-sm] (D)
ii_f       theta2I' sign                               W, T[sines-sm]
sm_f       e = y - xh1 -> xh1 - y                      W
sm_f       phi1 = -xh2 -> xh2                          W
sm_f       phi2 = -tanh -> tanh                        W
sm_f       sign source true x2 <-> xh2                 W
sm_f       xh1' = xh2 + ... -> -xh2 + ...              W
sm_f       xh1' + c2 sqrt|e| sign e -> -               W
sm_f       xh2' + u -> -u                              W
sm_f       xh2' + phi1*thbar1 -> -                     W
sm_f       xh2' + phi2*thbar2 -> -                     W
sm_f       xh2' + c1 sign e -> -                       W
sm_f       Gamma*phi row 1, +G12*phi2 -> -             W, U[sines-sm], T[sines-sm] (D)
sm_f       Gamma*phi row 2, +G22*phi2 -> -             W, U[sines-sm], T[sines-sm] (D)
sm_f       w: -phi.dth, phi2*d2 term sign              W
sm_f       w: -phi.dth -> +phi.dth                     W, U[sines-sm], T[sines-sm] (D)
sm_f       w: + c1 sign e -> -                         W
sm_f       d1' = (Gamma phi)_1 w sign                  W
sm_f       d2' = (Gamma phi)_2 w sign                  W
sm_f       G11' sign                                   W, U[sines-sm], T[sines-sm] (D)
sm_f       G12' sign                                   W, U[sines-sm], T[sines-sm] (D)
sm_f       G22' sign                                   W, U[sines-sm], T[sines-sm] (D)
control    th1*xh2 -> -th1*xh2                         W, U[sines-sm]
control    +th2*tanh -> -th2*tanh                      W, U[sines-sm]
control    + r'' -> - r''                              S, W, U[sines-ii], U[sines-sm]
control    - alpha1*e1 -> + alpha1*e1                  W, U[sines-sm]
control    e1 = y - r -> y + r                         W, U[sines-sm]
control    - alpha2*(xh2 - r') -> + alpha2*(...)       W, U[sines-sm], T[sines-sm] (D)
control    - alpha2*(xh2 - r') -> - alpha2*(xh2 + r')  P[paper-ii, paper-sm], S, W, U[every run]
paper      r = 1 on [0, 50) -> 1.1                     U[paper-ii], P[paper-ii]
paper      step at 50 s -> 49 s                        U[paper-ii], P[paper-ii]
paper      r = 1.5 on [50, 90) -> 1.6                  U[paper-ii], P[paper-ii]
paper      ramp start 90 s -> 91 s                     U[paper-ii], P[paper-ii]
paper      ramp slope /20 -> /25                       U[paper-ii], P[paper-ii]
paper      ramp r' = -0.05 -> +0.05                    U[paper-ii], P[paper-ii]
paper      ramp r'' = 0 -> 0.01                        U[paper-ii], P[paper-ii]
paper      ramp end 110 s -> 111 s                     U[paper-ii], P[paper-ii]
paper      r = 0.5 after 110 s -> 0.6                  U[paper-ii], P[paper-ii]
sines      offset -> offset + 0.1                      W, U[sines-sm]
sines      r += a sin -> r -= a sin                    W, U[sines-sm]
sines      r' += a w cos -> -=                         W, U[sines-sm]
sines      r'' -= a w^2 sin -> +=                      W, U[sines-sm]
sines      sin(w t) -> sin(t)                          W, U[sines-sm]
=========  ==========================================  ============================================
"""
import math

import numba
import numpy as np
import pytest

from rosmotor import config
from rosmotor.sim.reference import simulate

# SPEC section 2, written out again here on purpose.
PAPER = dict(theta1=0.4, theta2=1.0, vartheta=100.0, x1_0=0.1, x2_0=0.5, alpha1=0.49,
             alpha2=1.4, k1=1.0, c1=0.5, c2=25.0, theta_bar=(0.2, 0.5), xh1_0=0.0, xh2_0=0.1,
             theta_hat_0=(-0.5, -9.306852821501208), gamma_0=(500.0, 500.0), dt=1e-3,
             substeps=10, seed=0)
# The sines reference of config/paper.yaml (controller.reference_value, sines_amplitudes,
# sines_frequencies), written out again; the runs set the same values explicitly.
SINES = dict(offset=1.0, amplitudes=(0.5, 0.3), frequencies=(0.5, 1.3))
NOISE = 3e-4
FULL = 150.0
SM_WINDOW = 8.0
TOL = 1e-9
SM_OPEN_LOOP_TOL = 1e-6
COLUMNS = ('y', 'x1', 'x2', 'u', 'r', 'dr', 'ii.xh2', 'ii.th1', 'ii.th2', 'sm.xh1', 'sm.xh2',
           'sm.th1', 'sm.th2')
COL = {name: i for i, name in enumerate(COLUMNS)}
II_COLUMNS = ('y', 'x1', 'x2', 'u', 'r', 'dr', 'ii.xh2', 'ii.th1', 'ii.th2')
SM_COLUMNS = ('sm.xh1', 'sm.xh2', 'sm.th1', 'sm.th2')
# The four segments of the paper reference: [start, end) in seconds.
SEGMENTS = ((0.0, 50.0), (50.0, 90.0), (90.0, 110.0), (110.0, 150.0))

# name -> (reference, duration [s], active observer, noise amplitude)
RUNS = {
    'paper-ii': ('paper', FULL, 'ii_observer', NOISE),
    'paper-sm': ('paper', FULL, 'sm_observer', NOISE),
    'sines-ii': ('sines', FULL, 'ii_observer', 0.0),
    'sines-sm': ('sines', SM_WINDOW, 'sm_observer', 0.0),
}


# --- An independent implementation of SPEC sections 1-3 ------------------------------------
#
# Compiled by numba's njit from the source below (nothing of rosmotor.core is used): the
# floats are those of the same code run by Python, and a 150 s run takes a fraction of a
# second instead of half a minute. ``independent.py_func`` is the plain-Python function.

_TH1, _TH2, _VT = PAPER['theta1'], PAPER['theta2'], PAPER['vartheta']
_K1, _C1, _C2 = PAPER['k1'], PAPER['c1'], PAPER['c2']
_TB1, _TB2 = PAPER['theta_bar']
_A1, _A2 = PAPER['alpha1'], PAPER['alpha2']
_DT, _N_SUB = PAPER['dt'], PAPER['substeps']
_OFFSET, _AMPS, _FREQS = SINES['offset'], SINES['amplitudes'], SINES['frequencies']


def _njit(fn):
    return numba.njit(cache=False)(fn)


@_njit
def paper_reference(t):
    """
    SPEC section 2: ``(r, r', r'')`` of the paper's reference at time t.
    """
    if t < 50.0:
        return 1.0, 0.0, 0.0
    if t < 90.0:
        return 1.5, 0.0, 0.0
    if t < 110.0:
        return 1.5 - (t - 90.0) / 20.0, -0.05, 0.0
    return 0.5, 0.0, 0.0


@_njit
def sines_reference(t):
    """
    ``r = offset + sum a sin(w t)`` with its first and second derivatives.
    """
    r, dr, ddr = _OFFSET, 0.0, 0.0
    for i in range(len(_AMPS)):
        a, w = _AMPS[i], _FREQS[i]
        r += a * math.sin(w * t)
        dr += a * w * math.cos(w * t)
        ddr += -a * w * w * math.sin(w * t)
    return r, dr, ddr


REFERENCES = {'paper': paper_reference, 'sines': sines_reference}
#: The references by number, for the compiled loop.
_REFERENCE_KIND = {'paper': 0, 'sines': 1}


@_njit
def _logcosh(z):
    a = abs(z)
    return a + math.log1p(math.exp(-2.0 * a)) - math.log(2.0)


@_njit
def _ii_map(x2i, t1i, t2i, y):
    """
    I&I output map: ``(xh2, th1, th2)``.
    """
    xh2 = x2i + _K1 * y
    return xh2, t1i - _VT / (2.0 * _K1) * xh2 * xh2, t2i - _logcosh(_VT * xh2) / _K1


@_njit
def _sm_f(xh1, xh2, d1, d2, g11, g12, g22, y, u, phi2):
    e = y - xh1
    sg = 1.0 if e > 0.0 else (-1.0 if e < 0.0 else 0.0)
    phi1 = -xh2
    gp1 = g11 * phi1 + g12 * phi2
    gp2 = g12 * phi1 + g22 * phi2
    w = _C1 * sg - (phi1 * d1 + phi2 * d2)
    return (xh2 + _C2 * math.sqrt(abs(e)) * sg, u + phi1 * _TB1 + phi2 * _TB2 + _C1 * sg,
            gp1 * w, gp2 * w, -gp1 * gp1, -gp1 * gp2, -gp2 * gp2)


@_njit
def _sm_advance(s, y, u, x2):
    """
    The SM observer state ``(xh1, xh2, d1, d2, G11, G12, G22)`` over one tick, inputs held.
    """
    phi2 = -math.tanh(_VT * x2)       # the true-velocity sign source (paper, comment C1)
    h = _DT / _N_SUB
    h2, h6 = 0.5 * h, h / 6.0
    x0, x1, x2_, x3, x4, x5, x6 = s
    for _ in range(_N_SUB):
        a0, a1, a2, a3, a4, a5, a6 = _sm_f(x0, x1, x2_, x3, x4, x5, x6, y, u, phi2)
        b0, b1, b2, b3, b4, b5, b6 = _sm_f(x0 + h2 * a0, x1 + h2 * a1, x2_ + h2 * a2,
                                           x3 + h2 * a3, x4 + h2 * a4, x5 + h2 * a5,
                                           x6 + h2 * a6, y, u, phi2)
        c0, c1_, c2_, c3, c4, c5, c6 = _sm_f(x0 + h2 * b0, x1 + h2 * b1, x2_ + h2 * b2,
                                             x3 + h2 * b3, x4 + h2 * b4, x5 + h2 * b5,
                                             x6 + h2 * b6, y, u, phi2)
        d0, d1, d2, d3, d4, d5, d6 = _sm_f(x0 + h * c0, x1 + h * c1_, x2_ + h * c2_,
                                           x3 + h * c3, x4 + h * c4, x5 + h * c5, x6 + h * c6,
                                           y, u, phi2)
        x0 = x0 + h6 * (a0 + 2.0 * b0 + 2.0 * c0 + d0)
        x1 = x1 + h6 * (a1 + 2.0 * b1 + 2.0 * c1_ + d1)
        x2_ = x2_ + h6 * (a2 + 2.0 * b2 + 2.0 * c2_ + d2)
        x3 = x3 + h6 * (a3 + 2.0 * b3 + 2.0 * c3 + d3)
        x4 = x4 + h6 * (a4 + 2.0 * b4 + 2.0 * c4 + d4)
        x5 = x5 + h6 * (a5 + 2.0 * b5 + 2.0 * c5 + d5)
        x6 = x6 + h6 * (a6 + 2.0 * b6 + 2.0 * c6 + d6)
    return x0, x1, x2_, x3, x4, x5, x6


def _sm_initial():
    th0, g0 = PAPER['theta_hat_0'], PAPER['gamma_0']
    return (float(PAPER['xh1_0']), float(PAPER['xh2_0']), th0[0] - _TB1, th0[1] - _TB2,
            float(g0[0]), 0.0, float(g0[1]))


@_njit
def _plant_f(w, u):
    return -_TH1 * w - _TH2 * math.tanh(_VT * w) + u


@_njit
def _plant_advance(x1, x2, u):
    """
    The plant over one tick with u held: ``substeps`` RK4 steps, written out.
    """
    h = _DT / _N_SUB
    for _ in range(_N_SUB):
        fa = _plant_f(x2, u)
        wb = x2 + 0.5 * h * fa
        fb = _plant_f(wb, u)
        wc = x2 + 0.5 * h * fb
        fc = _plant_f(wc, u)
        wd = x2 + h * fc
        fd = _plant_f(wd, u)
        x1 = x1 + h / 6.0 * (x2 + 2.0 * wb + 2.0 * wc + wd)
        x2 = x2 + h / 6.0 * (fa + 2.0 * fb + 2.0 * fc + fd)
    return x1, x2


@_njit
def _ii_f(a, b, c, y, u):
    xh2, th1, th2 = _ii_map(a, b, c, y)
    tz = math.tanh(_VT * xh2)
    dx2i = -(th1 + _K1) * xh2 - th2 * tz + u
    g = _VT / _K1 * (dx2i + _K1 * xh2)
    return dx2i, g * xh2, g * tz


@_njit
def _ii_advance(s, y, u):
    """
    The I&I observer state ``(x2I, theta1I, theta2I)`` over one tick, y and u held.
    """
    h = _DT / _N_SUB
    h2, h6 = 0.5 * h, h / 6.0
    x0, x1, x2 = s
    for _ in range(_N_SUB):
        a0, a1, a2 = _ii_f(x0, x1, x2, y, u)
        b0, b1, b2 = _ii_f(x0 + h2 * a0, x1 + h2 * a1, x2 + h2 * a2, y, u)
        c0, c1, c2 = _ii_f(x0 + h2 * b0, x1 + h2 * b1, x2 + h2 * b2, y, u)
        d0, d1, d2 = _ii_f(x0 + h * c0, x1 + h * c1, x2 + h * c2, y, u)
        x0 = x0 + h6 * (a0 + 2.0 * b0 + 2.0 * c0 + d0)
        x1 = x1 + h6 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
        x2 = x2 + h6 * (a2 + 2.0 * b2 + 2.0 * c2 + d2)
    return x0, x1, x2


@_njit
def _control(y, xh2, th1, th2, r, dr, ddr):
    """
    SPEC section 1, the certainty-equivalent law, e1 = y - r.
    """
    return (th1 * xh2 + th2 * math.tanh(_VT * xh2) + ddr - _A1 * (y - r)
            - _A2 * (xh2 - dr))


@_njit
def _loop(kind, draws, ii_active, noise, x1, x2, sm, out):
    # The closed loop over len(draws) ticks into out (COLUMNS); see independent_loop.
    ii = (0.0, 0.0, 0.0)
    u = y_prev = x2_prev = 0.0
    for k in range(len(draws)):
        if k:
            x1, x2 = _plant_advance(x1, x2, u)
            ii = _ii_advance(ii, y_prev, u)
            sm = _sm_advance(sm, y_prev, u, x2_prev)
        y = x1 + noise * x1 * draws[k]
        iie = _ii_map(ii[0], ii[1], ii[2], y)
        sme = (sm[1], sm[2] + _TB1, sm[3] + _TB2)
        t = k * _DT
        r, dr, ddr = paper_reference(t) if kind == 0 else sines_reference(t)
        e = iie if ii_active else sme
        u = _control(y, e[0], e[1], e[2], r, dr, ddr)
        row = (y, x1, x2, u, r, dr, iie[0], iie[1], iie[2], sm[0], sme[0], sme[1], sme[2])
        for c in range(13):
            out[k, c] = row[c]
        y_prev, x2_prev = y, x2


def independent_loop(reference, n, active, noise):
    """
    The closed loop of SPEC section 3, ticks 0..n-1, both observers running.

    Parameters
    ----------
    reference : str
        ``'paper'`` or ``'sines'`` (:data:`REFERENCES`).
    n : int
        Number of ticks.
    active : str
        The observer whose estimate the controller uses.
    noise : float
        Amplitude a of the paper's noise ``a * x1 * U[-1, 1]``.

    Returns
    -------
    numpy.ndarray
        Shape ``(n, len(COLUMNS))``, one column per name of COLUMNS.
    """
    rng = np.random.default_rng(PAPER['seed'])
    draws = np.array([rng.uniform(-1.0, 1.0) for _ in range(n)])
    out = np.empty((n, len(COLUMNS)))
    _loop(_REFERENCE_KIND[reference], draws, active == 'ii_observer', float(noise),
          float(PAPER['x1_0']), float(PAPER['x2_0']), _sm_initial(), out)
    return out


@_njit
def _sm_open_loop(y, u, x2, s, out):
    for k in range(len(y)):
        if k:
            s = _sm_advance(s, y[k - 1], u[k - 1], x2[k - 1])
        out[k, 0], out[k, 1], out[k, 2], out[k, 3] = s[0], s[1], s[2] + _TB1, s[3] + _TB2


def independent_sm_open_loop(y, u, x2):
    """
    The SM observer alone, driven by recorded y_k, u_k, x2(t_k): ``(xh1, xh2, th1, th2)``.
    """
    out = np.empty((len(y), 4))
    _sm_open_loop(np.asarray(y, dtype=float), np.asarray(u, dtype=float),
                  np.asarray(x2, dtype=float), _sm_initial(), out)
    return out


# --- rosmotor's reference loop ----------------------------------------------------------------

def rosmotor_run(reference, duration, active, noise):
    """
    rosmotor's in-process reference loop on the packaged config: an array like independent_loop.
    """
    cfg = config.load(None, [
        ('sim_clock.duration', duration), ('controller.active_observer', active),
        ('plant.noise', noise), ('controller.reference', reference),
        ('controller.reference_value', SINES['offset']),
        ('controller.sines_amplitudes', list(SINES['amplitudes'])),
        ('controller.sines_frequencies', list(SINES['frequencies']))])
    rows = []

    def on_tick(k, v):
        ii, sm = v['estimates']['ii_observer'], v['estimates']['sm_observer']
        assert v['active'] == active
        rows.append((v['y'], v['x1'], v['x2'], v['u'], v['r'], v['dr'], ii[1], ii[2], ii[3],
                     sm[0], sm[1], sm[2], sm[3]))

    simulate(cfg, on_tick)
    return np.array(rows)


@pytest.fixture(scope='module')
def recorded():
    """
    ``recorded(name)``: rosmotor's array of run ``name`` of RUNS, made once per module.
    """
    cache = {}

    def get(name):
        if name not in cache:
            reference, duration, active, noise = RUNS[name]
            cache[name] = rosmotor_run(reference, duration, active, noise)
            assert cache[name].shape == (int(round(duration / PAPER['dt'])), len(COLUMNS))
        return cache[name]
    return get


@pytest.fixture(scope='module')
def independent():
    """
    ``independent(name)``: independent_loop's array of run ``name`` of RUNS, made once.
    """
    cache = {}

    def get(name):
        if name not in cache:
            reference, duration, active, noise = RUNS[name]
            cache[name] = independent_loop(reference,
                                           int(round(duration / PAPER['dt'])), active, noise)
        return cache[name]
    return get


def _times(n):
    return np.arange(n) * PAPER['dt']


def _assert_close(got, want, columns, tol, where='', t0=0.0):
    for c in columns:
        i = COL[c]
        err = np.abs(got[:, i] - want[:, i])
        k = int(np.argmax(err))
        assert err[k] <= tol * (1.0 + abs(want[k, i])), (
            '%s%s differs by %.3g at t = %.3f s (rosmotor %r, independent %r)'
            % (c, where, err[k], t0 + k * PAPER['dt'], got[k, i], want[k, i]))


# --- Tests -----------------------------------------------------------------------------------

@pytest.mark.timeout(180)
@pytest.mark.parametrize('name', ['paper-ii', 'paper-sm'])
def test_paper_run_matches_independent_loop(recorded, independent, name):
    """
    A whole 150 s paper run, each segment of r, equals the independent closed loop to 1e-9.
    """
    got, want = recorded(name), independent(name)
    t = _times(len(got))
    for lo, hi in SEGMENTS:
        seg = (t >= lo) & (t < hi)
        _assert_close(got[seg], want[seg], COLUMNS, TOL, ' on [%g, %g) s' % (lo, hi), lo)
        # the segment is really there
        r, dr = got[seg, COL['r']], got[seg, COL['dr']]
        if lo == 90.0:
            assert np.all(dr == -0.05) and r[0] == 1.5 and abs(r[-1] - 0.5) < 1e-4
        else:
            assert np.all(dr == 0.0) and np.all(r == r[0])
    starts = [got[int(round(lo / PAPER['dt'])), COL['r']] for lo, _ in SEGMENTS]
    assert starts == [1.0, 1.5, 1.5, 0.5]
    assert np.ptp(got[:, COL['x1']]) > 0.5 and np.ptp(got[:, COL['sm.th2']]) > 1.0


@pytest.mark.timeout(180)
def test_sines_run_with_ii_matches_independent_loop(recorded, independent):
    """
    150 s under the sines reference (r'' != 0), I&I active: plant, I&I and u to 1e-9.
    """
    got, want = recorded('sines-ii'), independent('sines-ii')
    _assert_close(got, want, II_COLUMNS, TOL)
    ddr = np.array([sines_reference(t)[2] for t in _times(len(got))])
    assert np.ptp(ddr) > 0.5 and np.ptp(want[:, COL['dr']]) > 0.5


@pytest.mark.timeout(120)
def test_sines_run_with_sm_matches_independent_loop_in_window(recorded, independent):
    """
    SM active under sines: the closed loop equals the independent one over the first window.

    Only the first ``SM_WINDOW`` seconds: noise-free, this loop amplifies last-bit
    differences chaotically after about 10 s (see the module docstring). The SM observer
    is checked over a whole sines run open loop, and u tick by tick, elsewhere.
    """
    got, want = recorded('sines-sm'), independent('sines-sm')
    _assert_close(got, want, COLUMNS, TOL)
    ddr = np.array([sines_reference(t)[2] for t in _times(len(got))])
    assert np.ptp(ddr) > 0.5


@pytest.mark.timeout(180)
def test_sm_open_loop_reestimation_on_sines_run(recorded):
    """
    The SM observer fed the recorded y, u, x2 of a 150 s sines run gives the recorded estimates.

    Open loop, last-bit differences do not grow (below 1e-8 over 150 s when only
    the rounding of r changes), so the whole run is compared, to 1e-6.
    """
    got = recorded('sines-ii')
    want = independent_sm_open_loop(got[:, COL['y']].tolist(), got[:, COL['u']].tolist(),
                                    got[:, COL['x2']].tolist())
    for j, c in enumerate(SM_COLUMNS):
        err = np.abs(got[:, COL[c]] - want[:, j])
        k = int(np.argmax(err))
        assert err[k] <= SM_OPEN_LOOP_TOL, '%s differs by %.3g at t = %.3f s' % (
            c, err[k], k * PAPER['dt'])
    # the observer is doing something: xh2 and theta_hat move
    assert np.ptp(want[:, 1]) > 0.5 and np.ptp(want[:, 3]) > 1.0


@pytest.mark.timeout(180)
@pytest.mark.parametrize('name', list(RUNS))
def test_control_law_every_tick(recorded, name):
    """
    u_k equals the law of SPEC section 1 on the recorded y_k and the active estimate, every tick.
    """
    reference, _, active, _ = RUNS[name]
    got = recorded(name)
    pre = 'ii.' if active == 'ii_observer' else 'sm.'
    refs = np.array([REFERENCES[reference](t) for t in _times(len(got))])
    np.testing.assert_allclose(got[:, COL['r']], refs[:, 0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(got[:, COL['dr']], refs[:, 1], rtol=0, atol=1e-12)
    u = [_control(row[COL['y']], row[COL[pre + 'xh2']], row[COL[pre + 'th1']],
                  row[COL[pre + 'th2']], r, dr, ddr) for row, (r, dr, ddr) in zip(got, refs)]
    err = np.abs(got[:, COL['u']] - np.array(u))
    k = int(np.argmax(err))
    assert err[k] <= 1e-12 * (1.0 + abs(u[k])), 'u differs by %.3g at t = %.3f s' % (
        err[k], k * PAPER['dt'])


@pytest.mark.timeout(180)
@pytest.mark.parametrize('name', list(RUNS))
def test_one_tick_every_tick(recorded, name):
    """
    The plant and I&I, advanced one tick from their recorded state at every tick, land on the next.

    The I&I state is recovered from its recorded output through the output map.
    Every tick is checked on its own, so nothing accumulates.
    """
    k1, v = PAPER['k1'], PAPER['vartheta']
    got = recorded(name)
    step = max(1, len(got) // 20000)    # every tick of the short runs, 20000 of the long ones
    worst = {'x1': 0.0, 'x2': 0.0, 'ii.xh2': 0.0, 'ii.th1': 0.0, 'ii.th2': 0.0}
    for k in range(1, len(got), step):
        p, q = got[k - 1], got[k]
        x = _plant_advance(p[COL['x1']], p[COL['x2']], p[COL['u']])
        xh2, th1, th2 = p[COL['ii.xh2']], p[COL['ii.th1']], p[COL['ii.th2']]
        s = (xh2 - k1 * p[COL['y']], th1 + v / (2.0 * k1) * xh2 * xh2,
             th2 + _logcosh(v * xh2) / k1)
        est = _ii_map(*_ii_advance(s, p[COL['y']], p[COL['u']]), q[COL['y']])
        for c, val in zip(worst, x + est):
            worst[c] = max(worst[c], abs(val - q[COL[c]]))
    assert all(e <= TOL for e in worst.values()), worst
