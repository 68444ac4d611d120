"""
The EKF observer (SPEC section 1) against an independent implementation and closed forms.

What the EKF does on the paper scenario with the SPEC's one tuning (``pytest -s`` prints these
numbers; measured here, t >= 10 s for the rms, rms(x2) about 0.03):

Open loop, on the (y, u) that the I&I closed loop records (55 s):

- noise-free: theta1 = 0.3998 at 55 s (true 0.4), theta2 = 1.0000;
  rms(x2 - xh2) = 3.0e-8 (1e-4 % of rms(x2)).
- noisy (a = 3e-4): theta1 = 0.440, theta2 = 1.003; rms(x2 - xh2) = 4.2e-4 (1.4 %).

Closed loop, the EKF driving the controller (150 s):

- noise-free: theta1 = 0.3977 at 60 s and 0.3980 at 150 s, theta2 = 1.0000;
  rms(x2 - xh2) = 2.7e-7 (1e-3 %); rms(r - x1) = 0.057.
- noisy: theta1 = 0.467 at 60 s and 0.674 at 150 s, theta2 = 1.146;
  rms(x2 - xh2) = 4.9e-4 (1.9 %); rms(r - x1) = 0.056.

Without noise theta1 converges (within 0.6 % of 0.4, where I&I's th1 stays 0.27 off, README).
With noise it does not: the random walk q[2] = 1e-3 per second lets it drift wherever the
reference excites little (after t = 110 s r is constant and x2 ~ 0, so theta1 is not
observable), and it ends 68 % off at 150 s. The velocity error without noise is far below
I&I's (0.15 % in README); with noise it is about twice I&I's 1 %. P stays positive definite,
with a condition number near 1e9 (P11 ~ 1e-9 against the theta entries).
"""
import functools
import math
import timeit

import numpy as np
import pytest

from rosmotor import config
from rosmotor.core.ekf import ekf_advance, ekf_update, EKFParams
from rosmotor.core.loop import Controller, DivergenceError, Plant
from rosmotor.observers.ekf import EKFObserver
from rosmotor.sim.reference import simulate

# SPEC section 1 defaults, written here from the SPEC (not read from the code under test).
SPEC_Q = [0.0, 1e-4, 1e-3, 1e-3]
SPEC_R = 3e-8
SPEC_P0 = [1e-6, 1.0, 1.0, 1.0]
THETA = (0.4, 1.0)
DT, SUBSTEPS, VARTHETA = 1e-3, 10, 100.0


def ekf_predict(t0, z, P, u, p, substeps):
    """The EKF's predict over [t0, t0 + dt] with u held, on tuples: ``(z, P)``."""
    x = np.array(tuple(z) + tuple(P), dtype=float)
    ekf_advance(x, p, t0, 0.0, u[0], 0.0, p.dt, substeps)
    v = x.tolist()
    return tuple(v[:4]), tuple(v[4:])


RECORD_S = 55.0


def _ekf_config(**changes):
    c = dict(dt=DT, substeps=SUBSTEPS, vartheta=VARTHETA, q=SPEC_Q, r=SPEC_R, p0=SPEC_P0,
             xh2_0=0.0, theta_hat_0=[0.0, 0.0])
    c.update(changes)
    return c


@functools.lru_cache(maxsize=None)
def _record(noise, duration):
    """
    (t, y, u, x2) of the reference loop with the I&I observer active.
    """
    cfg = config.load(None, [('sim_clock.duration', duration), ('plant.noise', noise),
                             ('controller.observers', ['ii_observer'])])
    assert cfg['sim_clock']['dt'] == DT and cfg['plant']['substeps'] == SUBSTEPS
    rows = []
    simulate(cfg, lambda k, v: rows.append((k * DT, v['y'], v['u'], v['x2'])))
    t, y, u, x2 = (np.array(c) for c in zip(*rows))
    return t, y, u, x2


def _run_component(y, u, c):
    """
    Drive an EKFObserver open loop as the reference loop does; returns estimates, states.
    """
    o = EKFObserver(c)
    est, states = [], []
    for k in range(len(y)):
        est.append(o.tick(k, y[k - 1] if k else 0.0, u[k - 1] if k else 0.0, None, y[k]))
        states.append(o.x)
    return np.array(est), np.array(states)


class IndependentEKF:
    """
    SPEC section 1 from its text: full 4x4 matrices, explicit Joseph form, own RK4.
    """

    H = np.array([[1.0, 0.0, 0.0, 0.0]])

    def __init__(self, q, r, p0, xh2_0, theta_hat_0, vartheta, dt, substeps):
        self.Q = dt * np.diag(q)
        self.r, self.vt, self.dt, self.n = r, vartheta, dt, substeps
        self.p0, self.rest0 = np.diag(p0), [xh2_0, theta_hat_0[0], theta_hat_0[1]]
        self.z = self.P = None

    def f(self, z, u):
        return [z[1], -z[2] * z[1] - z[3] * math.tanh(self.vt * z[1]) + u, 0.0, 0.0]

    def rk4(self, z, u):
        h = self.dt / self.n
        for _ in range(self.n):
            a = self.f(z, u)
            b = self.f([zi + h / 2 * ai for zi, ai in zip(z, a)], u)
            c = self.f([zi + h / 2 * bi for zi, bi in zip(z, b)], u)
            d = self.f([zi + h * ci for zi, ci in zip(z, c)], u)
            z = [zi + h / 6 * (ai + 2 * bi + 2 * ci + di)
                 for zi, ai, bi, ci, di in zip(z, a, b, c, d)]
        return z

    def start(self, y0):
        self.z, self.P = [y0] + self.rest0, self.p0.copy()

    def predict(self, u):
        x1, x2, th1, th2 = self.z
        tz = math.tanh(self.vt * x2)
        A = np.zeros((4, 4))
        A[0, 1] = 1.0
        A[1, 1] = -th1 - th2 * self.vt * (1.0 - tz ** 2)
        A[1, 2] = -x2
        A[1, 3] = -tz
        Phi = np.eye(4) + self.dt * A
        self.z = self.rk4(self.z, u)
        self.P = Phi @ self.P @ Phi.T + self.Q

    def update(self, y):
        S = (self.H @ self.P @ self.H.T)[0, 0] + self.r
        K = (self.P @ self.H.T)[:, 0] / S
        self.z = list(np.array(self.z) + K * (y - self.z[0]))
        IKH = np.eye(4) - np.outer(K, self.H[0])
        self.P = IKH @ self.P @ IKH.T + self.r * np.outer(K, K)

    def run(self, y, u, k0=0, z=None, P=None):
        """
        Ticks k0.. of (y, u); from k0 > 0 on, starting from the posterior (z, P) of k0 - 1.
        """
        if k0:
            self.z, self.P = list(z), np.array(P, dtype=float)
        est, Ps = [], []
        for k in range(k0, len(y)):
            if k:
                self.predict(u[k - 1])
            else:
                self.start(y[0])
            self.update(y[k])
            est.append(self.z)
            Ps.append(self.P)
        return np.array(est), np.array(Ps)


def _upper(P):
    """
    Upper triangle of a stack of 4x4 matrices in the order P11, P12, ..., P44.
    """
    i, j = np.triu_indices(4)
    return P[:, i, j]


def _close(a, b):
    """
    Largest |a - b| relative to |b|, floored at 1e-3 of the column's largest |b|.

    The floor keeps components that pass through zero (x2, the theta estimates at
    the start) from turning rounding into a large relative error.
    """
    scale = np.maximum(np.abs(b), 1e-3 * np.max(np.abs(b), axis=0))
    return float(np.max(np.abs(a - b) / scale))


def _rms(v):
    return float(np.sqrt(np.mean(np.square(v))))


def _full(upper):
    i, j = np.triu_indices(4)
    P = np.zeros((4, 4))
    P[i, j] = upper
    P[j, i] = upper
    return P


@pytest.mark.timeout(90)
@pytest.mark.parametrize('noise', [0.0, 3e-4])
def test_matches_independent_ekf(noise):
    t, y, u, x2 = _record(noise, RECORD_S)
    est, states = _run_component(y, u, _ekf_config())
    assert np.all(np.isfinite(est))
    ref = IndependentEKF(SPEC_Q, SPEC_R, SPEC_P0, 0.0, [0.0, 0.0], VARTHETA, DT, SUBSTEPS)
    # Every tick of the first 25 s (the transient and beyond), from tick 0.
    n = int(round(25.0 / DT))
    ref_est, ref_P = ref.run(y[:n], u[:n])
    # Full-matrix Joseph form keeps P symmetric to rounding.
    asym = np.abs(ref_P - ref_P.transpose(0, 2, 1)).max(axis=(1, 2))
    assert np.all(asym <= 1e-12 * np.abs(ref_P).max(axis=(1, 2)))
    d_est = _close(est[:n], ref_est)
    d_P = _close(states[:n, 4:], _upper(ref_P))
    # Every tick of [45, 55] s, over the step at 50 s, from the component's posterior at 45 s
    # (running the independent filter through 45 s would only repeat the check above).
    k0 = int(round(45.0 / DT))
    step_est, step_P = ref.run(y, u, k0, states[k0 - 1, :4], _full(states[k0 - 1, 4:]))
    d_step = _close(est[k0:], step_est)
    d_step_P = _close(states[k0:, 4:], _upper(step_P))
    after = t >= 10.0
    print('\nopen loop on I&I data, noise %g: theta1(%g s) = %.5f, theta2 = %.5f, '
          'rms(x2 - xh2, t >= 10) = %.3g (%.3g %% of rms x2); max rel diff from the '
          'independent EKF: est %.2g, P %.2g (0-25 s), est %.2g, P %.2g (45-55 s)'
          % (noise, RECORD_S, est[-1, 2], est[-1, 3], _rms(x2[after] - est[after, 1]),
             100 * _rms(x2[after] - est[after, 1]) / _rms(x2[after]), d_est, d_P, d_step,
             d_step_P))
    assert max(d_est, d_P, d_step, d_step_P) < 1e-9
    # The step really moved the filter: it is exercised, not idle.
    assert np.ptp(est[k0:, 0]) > 0.4


@pytest.mark.timeout(300)
def test_compiled_step_and_python_functions_agree():
    """The observer's compiled step gives the tuple functions' floats in Python, bit for bit."""
    t, y, u, _ = _record(3e-4, RECORD_S)
    n = 5000
    rs = np.array([3e-8, 1e-7, 1e-9, 3e-8, 3e-8])
    qs = np.array([SPEC_Q, SPEC_Q, SPEC_Q, [0.0, 1e-2, 1e-4, 0.0], [1e-9, 0.0, 1e-2, 1e-2]])
    m = len(rs)
    scalar = [EKFParams(tuple(qs[i]), float(rs[i]), VARTHETA, DT) for i in range(m)]
    z0 = (float(y[0]), 0.0, 0.0, 0.0)
    P0 = (SPEC_P0[0], 0.0, 0.0, 0.0, SPEC_P0[1], 0.0, 0.0, SPEC_P0[2], 0.0, SPEC_P0[3])

    def step(k, z, P, p, yk, uk):
        if k:
            z, P = ekf_predict((k - 1) * DT, z, P, (uk,), p, SUBSTEPS)
        return ekf_update(z, P, yk, p)

    obs = [EKFObserver(_ekf_config(q=list(qs[i]), r=float(rs[i]))) for i in range(m)]
    for o in obs:
        o.name = 'ekf_observer'
    runs = [(z0, P0)] * m
    locked = []
    for k in range(n):
        uk = float(u[k - 1]) if k else 0.0
        yp = float(y[k - 1]) if k else 0.0
        runs = [step(k, z, P, scalar[i], float(y[k]), uk) for i, (z, P) in enumerate(runs)]
        for o in obs:
            o.tick(k, yp, uk, None, float(y[k]))
        locked.append(all(o.x == z + P for o, (z, P) in zip(obs, runs)))
    print('\ncompiled step vs Python functions over %d ticks, %d runs: bit for bit: %s'
          % (n, m, all(locked)))
    assert all(locked)
    assert obs[0].compiled_step().is_compiled
    # The runs really differ.
    assert len({o.x[4] for o in obs}) == m


def _closed_loop(noise, duration, every=10):
    """
    Paper scenario with the EKF active; P's eigenvalues checked every ``every`` ticks.
    """
    cfg = config.load(None, [('sim_clock.duration', duration), ('plant.noise', noise)])
    plant = Plant(cfg['plant'])
    ctl = Controller(dict(cfg['controller'], observers=['ekf_observer'],
                          active_observer='ekf_observer'))
    obs = EKFObserver(_ekf_config())
    n = config.ticks(cfg)
    i, j = np.triu_indices(4)
    out = np.empty((n, 6))
    min_eig, max_cond = math.inf, 0.0
    u = y_prev = 0.0
    for k in range(n):
        y = plant.step(k, u)
        est = obs.tick(k, y_prev, u, None, y)
        ref = ctl.reference(k)
        u = ctl.torque(k, y, est, ref)
        out[k] = (plant.x[0], plant.x[1], est[1], est[2], est[3], ref[0])
        if k % every == 0:
            P = np.zeros((4, 4))
            P[i, j] = obs.x[4:]
            P[j, i] = obs.x[4:]
            w = np.linalg.eigvalsh(P)
            min_eig = min(min_eig, w[0])
            max_cond = max(max_cond, w[-1] / w[0])
        y_prev = y
    return out, min_eig, max_cond


@pytest.mark.timeout(90)
@pytest.mark.parametrize('noise', [0.0, 3e-4])
def test_closed_loop_covariance_positive_definite(noise):
    # 150 s, the paper's full run, with the EKF driving the controller.
    out, min_eig, cond = _closed_loop(noise, 150.0)
    x1, x2, xh2, th1, th2, r = out.T
    t = np.arange(len(x1)) * DT
    after = t >= 10.0
    assert np.all(np.isfinite(out))
    # Positive definite at every checked tick (eigenvalues of P built from the state; the
    # state holds the upper triangle, so the matrix is symmetric by construction).
    assert min_eig > 0.0
    print('\nclosed loop with the EKF, noise %g: theta1(60 s) = %.5f, theta1(150 s) = %.5f, '
          'theta2(150 s) = %.5f, rms(x2 - xh2, t >= 10) = %.3g (%.3g %% of rms x2), '
          'rms(r - x1) = %.3g, min eig(P) = %.3g, max cond(P) = %.3g'
          % (noise, th1[60000], th1[-1], th2[-1], _rms(x2[after] - xh2[after]),
             100 * _rms(x2[after] - xh2[after]) / _rms(x2[after]),
             _rms(r[after] - x1[after]), min_eig, cond))


@pytest.mark.timeout(30)
def test_linear_case_is_the_closed_form_kalman_filter():
    # theta_hat = (0, 0) held (q = 0, p0 tiny on theta): the model is the double integrator
    # x1' = x2, x2' = u, for which A is nilpotent, so RK4 gives exactly Phi = I + dt*A for
    # the mean (with B = (dt^2/2, dt)) and the EKF is the linear KF of that discrete system.
    # With no process noise its posterior is the batch least-squares estimate of x(0).
    n, r = 3000, SPEC_R
    rng = np.random.default_rng(7)
    u = rng.uniform(-1.0, 1.0, n)
    F = np.array([[1.0, DT], [0.0, 1.0]])
    B = np.array([DT * DT / 2.0, DT])
    x = np.array([0.3, -0.7])
    y = np.empty(n)
    for k in range(n):
        y[k] = x[0] + math.sqrt(r) * rng.standard_normal()
        x = F @ x + B * u[k]
    p0 = [1e-6, 1.0, 1e-30, 1e-30]
    est, states = _run_component(y, u, _ekf_config(q=[0.0] * 4, p0=p0))
    # Closed form: x_k = F^k x_0 + c_k; J = P0^-1 + sum_j a_j a_j^T / r with a_j = (1, j dt).
    m0 = np.array([y[0], 0.0])
    J = np.diag([1.0 / p0[0], 1.0 / p0[1]])
    b = J @ m0
    c = np.zeros(2)
    worst_z = worst_P = 0.0
    for k in range(n):
        a = np.array([1.0, k * DT])
        J = J + np.outer(a, a) / r
        b = b + a * (y[k] - c[0]) / r
        Fk = np.array([[1.0, k * DT], [0.0, 1.0]])
        z = Fk @ np.linalg.solve(J, b) + c
        P = Fk @ np.linalg.inv(J) @ Fk.T
        if k % 10 == 0 or k == n - 1:
            worst_z = max(worst_z, float(np.max(np.abs(est[k, :2] - z) / np.abs(z).max())))
            worst_P = max(worst_P, float(np.max(np.abs(
                states[k, [4, 5, 8]] - P[[0, 0, 1], [0, 1, 1]]) / np.abs(P).max())))
        c = F @ c + B * u[k]
    print('\nlinear case: max rel diff from the closed form, mean %.2g, P %.2g'
          % (worst_z, worst_P))
    assert worst_z < 1e-8
    assert worst_P < 1e-8
    # theta stayed at theta_hat_0 (to the 1e-30 prior).
    assert np.max(np.abs(est[:, 2:])) < 1e-12


@pytest.mark.timeout(30)
def test_tick0_update_then_a_tick():
    y0, y1 = 0.1003, 0.1007
    c = _ekf_config(xh2_0=0.2, theta_hat_0=[0.3, 0.6])
    o = EKFObserver(c)
    e = o.tick(0, 0.0, 0.0, None, y0)
    # Tick 0: prior (y0, xh2_0, theta_hat_0) with diag(p0), then the update with y0: zero
    # innovation, so the mean stays and only P11 shrinks to p0 r / (p0 + r).
    assert e == (y0, 0.2, 0.3, 0.6)
    assert math.isclose(o.x[4], SPEC_P0[0] * SPEC_R / (SPEC_P0[0] + SPEC_R), rel_tol=1e-12)
    assert o.x[5:] == (0.0, 0.0, 0.0, SPEC_P0[1], 0.0, 0.0, SPEC_P0[2], 0.0, SPEC_P0[3])
    e1 = o.tick(1, y0, 0.5, None, y1)
    x1 = o.x
    # The same ticks in a fresh observer: the same numbers.
    o2 = EKFObserver(c)
    o2.tick(0, 0.0, 0.0, None, y0)
    assert o2.tick(1, y0, 0.5, None, y1) == e1 and o2.x == x1
    # Another y at tick 1 gives another estimate.
    o3 = EKFObserver(c)
    o3.tick(0, 0.0, 0.0, None, y0)
    assert o3.tick(1, y0, 0.5, None, y1 + 1e-4) != e1
    # The predict moved x1 by about dt*xh2 and changed the covariance.
    assert abs(e1[0] - y0) > 0.0 and x1[4] != SPEC_P0[0]


@pytest.mark.timeout(30)
def test_divergence_names_observer_and_tick():
    o = EKFObserver(_ekf_config())
    o.tick(0, 0.0, 0.0, None, 0.1)
    with pytest.raises(DivergenceError) as info:
        o.tick(1, 0.1, 0.0, None, float('nan'))
    assert info.value.node == 'ekf_observer' and info.value.tick == 1
    o = EKFObserver(_ekf_config())
    o.tick(0, 0.0, 0.0, None, 0.1)
    with pytest.raises(DivergenceError) as info:
        o.tick(1, 0.1, float('inf'), None, 0.1)
    assert info.value.tick == 1 and info.value.variable in EKFObserver.states


@pytest.mark.timeout(30)
def test_parameters_declare_the_spec_defaults():
    params = EKFObserver.parameters
    assert set(params) == {'q', 'r', 'p0', 'xh2_0', 'theta_hat_0'}
    expect = {'q': ('float[]', SPEC_Q, 4), 'r': ('float', SPEC_R, None),
              'p0': ('float[]', SPEC_P0, 4), 'xh2_0': ('float', 0.0, None),
              'theta_hat_0': ('float[]', [0.0, 0.0], 2)}
    for name, (kind, default, length) in expect.items():
        d = params[name]
        assert (d.kind, d.default, d.length) == (kind, default, length), name
        assert d.description and not d.runtime
    # The rules of SPEC: q >= 0, r > 0, p0 > 0; and the paper.yaml values are the SPEC's.
    assert params['q'].check([0.0, 0.0, 0.0, 0.0]) is None
    assert params['q'].check([0.0, -1e-9, 0.0, 0.0]) is not None
    assert params['r'].check(0.0) is not None and params['r'].check(1e-12) is None
    assert params['p0'].check([1.0, 1.0, 0.0, 1.0]) is not None
    cfg = config.load()['ekf_observer']
    assert (cfg['q'], cfg['r'], cfg['p0']) == (SPEC_Q, SPEC_R, SPEC_P0)
    assert EKFObserver.states[:4] == ('x1', 'x2', 'theta1', 'theta2')
    assert len(EKFObserver.states) == 14 and len(set(EKFObserver.states)) == 14
    assert EKFObserver.name == 'ekf_observer' and not EKFObserver.needs_true_state


@pytest.mark.timeout(30)
def test_cost_per_tick():
    o = EKFObserver(_ekf_config())
    o.tick(0, 0.0, 0.0, None, 1.0)
    ys = [1.0 + 1e-5 * math.sin(k) for k in range(2001)]
    k = [0]

    def tick():
        i = k[0]
        o.tick(i + 1, ys[i], 0.1, None, ys[i + 1])
        k[0] = i + 1

    us = timeit.timeit(tick, number=2000) / 2000 * 1e6
    print('\nEKF tick: %.1f us per tick' % us)
    assert np.all(np.isfinite(o.x))
