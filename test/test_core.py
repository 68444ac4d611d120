"""
The paper's mathematics (rosmotor.core) against closed forms and identities.

Covers the RK4 integrator on the linear plant, the I&I observer's invariance
identities in continuous time, the SM observer's Gamma, the reference
profiles, the overflow-free logcosh, the noise sequence of SPEC section 3 and
the agreement of the compiled (numba) and Python evaluations of the same functions.
"""
import math

import numba
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from rosmotor import config
from rosmotor.core import jit, models as ops, profiles
from rosmotor.core.integrate import rk4
from rosmotor.core.loop import Clock, Controller, DivergenceError, Plant
from rosmotor.core.models import (
    control, ControlParams, ii_f, ii_velocity_and_parameters, IIParams, plant_f, PlantParams, sm_f,
    SMParams)
from rosmotor.core.noise import Noise
from rosmotor.observers import registry
from rosmotor.sim.reference import simulate

LOG2 = math.log(2.0)


# --- RK4 on the linear plant (theta2 = 0) ---------------------------------------------------

def linear_plant_exact(t, x1_0, x2_0, a, u):
    """
    Exact solution of x1' = x2, x2' = -a*x2 + u (u constant) at time t.

    Returns
    -------
    tuple of float
        ``(x1(t), x2(t))``.
    """
    c = x2_0 - u / a
    e = math.exp(-a * t)
    return x1_0 + u / a * t + c * (1.0 - e) / a, u / a + c * e


@pytest.mark.timeout(30)
@pytest.mark.parametrize('theta1,u', [(0.4, 0.7), (2.5, -1.3)])
def test_rk4_linear_plant_matches_closed_form(theta1, u):
    """
    RK4 over [t0, t0 + T] agrees with the exact solution within the RK4 error bound.

    For x' = lambda*(x - x_inf) RK4's one-step error is |lambda h|^5/120 times the
    decaying mode (plus smaller terms), so after n = T/h steps the error in x2
    is at most T*a^5*h^4/120*|c| (a = theta1, c = x2(0) - u/a); x1 + x2/a grows
    linearly and is integrated exactly, so the x1 error is the x2 error over a.
    The test also checks the order (error ratio ~16 when h halves).
    """
    p = PlantParams(theta1, 0.0, 100.0)
    x0 = (0.1, 0.5)
    t0, T = 3.0, 2.0
    exact = linear_plant_exact(T, x0[0], x0[1], theta1, u)
    c = abs(x0[1] - u / theta1)
    errs = []
    n0 = int(math.ceil(4.0 * theta1 * T))      # theta1*h <= 0.25: the asymptotic range
    for n in (n0, 2 * n0, 4 * n0, 8 * n0):
        h = T / n
        x1, x2 = rk4(plant_f, t0, x0, (u,), p, T, n)
        e1, e2 = abs(x1 - exact[0]), abs(x2 - exact[1])
        bound2 = 1.2 * T * theta1 ** 5 * h ** 4 / 120.0 * c + 1e-14
        assert e2 <= bound2, (n, e2, bound2)
        assert e1 <= bound2 / theta1 + 1e-14, (n, e1, bound2 / theta1)
        errs.append(max(e1, e2))
    ratios = [errs[i] / errs[i + 1] for i in range(len(errs) - 1)]
    for r in ratios:
        assert 13.0 < r < 19.0, ratios


@pytest.mark.timeout(30)
def test_rk4_passes_stage_times():
    """
    RK4 on x' = cos(t) is exact up to its h^4 error only if every stage sees its own time.
    """
    def f(t, x, u, p):
        return (math.cos(t),)

    t0, dt = 0.7, 0.5
    for n in (1, 5, 50):
        (x,) = rk4(f, t0, (2.0,), (), None, dt, n)
        exact = 2.0 + math.sin(t0 + dt) - math.sin(t0)
        h = dt / n
        assert abs(x - exact) <= dt * h ** 4 / 2880.0 * 1.5 + 1e-15, (n, x - exact)


@pytest.mark.timeout(30)
def test_plant_component_is_rk4_of_the_model():
    """
    The Plant component advances with the configured substeps and measures y = x1 when a = 0.
    """
    c = dict(config.load()['plant'], theta2=0.0)
    plant = Plant(c)
    assert plant.step(0, 0.0) == c['x1_0']
    u = 0.3
    for k in range(1, 6):
        y = plant.step(k, u)
    exact = linear_plant_exact(5 * c['dt'], c['x1_0'], c['x2_0'], c['theta1'], u)
    assert plant.k == 5
    assert abs(plant.x[0] - exact[0]) < 1e-13
    assert abs(plant.x[1] - exact[1]) < 1e-13
    assert y == plant.x[0]


# --- The I&I identities in continuous time ---------------------------------------------------

@pytest.mark.timeout(60)
def test_ii_identities_along_continuous_trajectory():
    """
    With y = x1 at every instant, d(th1)/dt and d(th2)/dt follow the I&I identities.

    The joint plant + I&I + controller ODE (paper values, y replaced by x1 in
    the observer's right-hand side) is integrated by solve_ivp (DOP853, dense
    output); the output map's time derivative, by 4th-order central differences,
    must equal vartheta*xh2*(xh2 - x2) and vartheta*tanh(vartheta*xh2)*(xh2 - x2).
    """
    cfg = config.load()
    pc, ic, cc = cfg['plant'], cfg['ii_observer'], cfg['controller']
    v = pc['vartheta']
    pp = PlantParams(pc['theta1'], pc['theta2'], v)
    ip = IIParams(ic['k1'], v)
    cp = ControlParams(cc['alpha1'], cc['alpha2'], v)

    def rhs(t, s):
        x1 = s[0]
        obs = (s[2], s[3], s[4])
        xh2, th1, th2 = ii_velocity_and_parameters(obs, x1, ip)
        u = control(x1, xh2, th1, th2, 1.0, 0.0, 0.0, cp)
        return list(plant_f(t, (s[0], s[1]), (u,), pp)) + list(ii_f(t, obs, (x1, u), ip))

    s0 = [pc['x1_0'], pc['x2_0'], ic['x2I_0'], ic['theta1I_0'], ic['theta2I_0']]
    sol = solve_ivp(rhs, (0.0, 2.0), s0, method='DOP853', rtol=1e-12, atol=1e-12,
                    dense_output=True)
    assert sol.success, sol.message

    def outputs(t):
        return np.array([ii_velocity_and_parameters((s[2], s[3], s[4]), s[0], ip)
                         for s in sol.sol(t).T])

    tc = np.linspace(0.05, 1.95, 77)
    d = 1e-5
    fd = (-outputs(tc + 2 * d) + 8 * outputs(tc + d) - 8 * outputs(tc - d)
          + outputs(tc - 2 * d)) / (12 * d)
    xh2 = outputs(tc)[:, 0]
    x2 = sol.sol(tc)[1]
    dth1 = v * xh2 * (xh2 - x2)
    dth2 = v * np.tanh(v * xh2) * (xh2 - x2)
    # The trajectory is a real transient: the identities are not trivially zero.
    assert np.abs(dth1).max() > 1.0 and np.abs(dth2).max() > 10.0
    np.testing.assert_allclose(fd[:, 1], dth1, rtol=0, atol=1e-6 * (1 + np.abs(dth1).max()))
    np.testing.assert_allclose(fd[:, 2], dth2, rtol=0, atol=1e-6 * (1 + np.abs(dth2).max()))


# --- Gamma of the SM observer ---------------------------------------------------------------

@pytest.mark.timeout(60)
@pytest.mark.parametrize('noise', [0.0, 3e-4])
def test_sm_gamma_stays_symmetric_positive_definite(noise):
    """
    Along an SM-controlled run Gamma stays SPD and never grows (Gamma' <= 0).
    """
    cfg = config.load(overrides=[('plant.noise', noise), ('sim_clock.duration', 3.0),
                                 ('controller.active_observer', 'sm_observer')])
    plant = Plant(cfg['plant'])
    sm = registry.make('sm_observer', cfg['sm_observer'])
    ctl = Controller(cfg['controller'])
    g0 = max(cfg['sm_observer']['gamma_0'])
    u = y_prev = x2_prev = 0.0
    lam_min = []
    for k in range(config.ticks(cfg)):
        y = plant.step(k, u)
        est = sm.tick(k, y_prev, u, x2_prev, y)
        u = ctl.torque(k, y, est, ctl.reference(k))
        g11, g12, g22 = sm.x[4:7]
        lam = np.linalg.eigvalsh(np.array([[g11, g12], [g12, g22]]))
        assert lam[0] > 0.0, (k, lam)
        assert lam[1] <= g0 * (1.0 + 1e-9), (k, lam)
        lam_min.append(lam[0])
        y_prev, x2_prev = y, plant.x[1]
    # Gamma does adapt (the regressor excites it), so the checks above are not vacuous.
    assert min(lam_min) < 0.5 * g0


# --- Reference profiles ---------------------------------------------------------------------

@pytest.mark.timeout(10)
@pytest.mark.parametrize('t,r,dr', [
    (0.0, 1.0, 0.0), (49.999, 1.0, 0.0), (50.0, 1.5, 0.0), (89.999, 1.5, 0.0),
    (90.0, 1.5, -0.05), (95.0, 1.25, -0.05), (100.0, 1.0, -0.05), (109.999, 0.50005, -0.05),
    (110.0, 0.5, 0.0), (150.0, 0.5, 0.0)])
def test_paper_reference_piecewise(t, r, dr):
    """
    The paper's r(t): steps at 0 and 50 s, ramp on [90, 110), 0.5 after; r'' = 0.
    """
    got = profiles.make('paper')(t)
    assert got[0] == pytest.approx(r, abs=1e-12)
    assert got[1] == dr
    assert got[2] == 0.0


@pytest.mark.timeout(10)
def test_paper_reference_derivative_on_ramp():
    """
    On the ramp r' equals the finite difference of r.
    """
    prof = profiles.make('paper')
    for t in (90.5, 100.0, 109.0):
        h = 1e-4
        fd = (prof(t + h)[0] - prof(t - h)[0]) / (2 * h)
        assert fd == pytest.approx(prof(t)[1], abs=1e-9)


@pytest.mark.timeout(10)
def test_sines_derivatives_match_finite_differences():
    """
    The sum of sines gives r' and r'' consistent with finite differences of r and r'.
    """
    prof = profiles.make('sines', 0.3, (0.5, 0.3), (0.5, 1.3))
    t = np.linspace(0.0, 20.0, 41)
    h = 1e-5
    r, dr, ddr = profiles.evaluate(prof, t)
    rp, drp, _ = profiles.evaluate(prof, t + h)
    rm, drm, _ = profiles.evaluate(prof, t - h)
    np.testing.assert_allclose(r, 0.3 + 0.5 * np.sin(0.5 * t) + 0.3 * np.sin(1.3 * t),
                               atol=1e-15)
    np.testing.assert_allclose((rp - rm) / (2 * h), dr, atol=1e-9)
    np.testing.assert_allclose((drp - drm) / (2 * h), ddr, atol=1e-9)


@pytest.mark.timeout(10)
def test_constant_reference_and_unknown_profile():
    """
    ``constant`` is flat; an unknown profile name is refused.
    """
    assert profiles.make('constant', 0.25)(12.0) == (0.25, 0.0, 0.0)
    with pytest.raises(ValueError, match='unknown reference'):
        profiles.make('square')
    with pytest.raises(ValueError):
        profiles.make('sines', 0.0, (1.0,), (1.0, 2.0))


# --- logcosh ---------------------------------------------------------------------------------

@pytest.mark.timeout(10)
def test_logcosh_large_arguments():
    """
    logcosh(z) = |z| - log 2 to rounding for |z| from 30 up to 1e6 (cosh overflows past ~710).
    """
    for z in (30.0, 700.0, 711.0, 1000.0, 12345.6, 1e5, 1e6):
        for s in (z, -z):
            got = ops.logcosh(s)
            assert math.isfinite(got)
            assert got == pytest.approx(z - LOG2, rel=4e-16, abs=0), s


@pytest.mark.timeout(10)
def test_logcosh_moderate_arguments():
    """
    logcosh(z) equals log(cosh(z)) wherever the latter can be computed.
    """
    for z in np.concatenate([np.linspace(-300.0, 300.0, 601), [1e-3, -0.5, 0.1, 10.0]]):
        want = math.log(math.cosh(z))
        assert ops.logcosh(float(z)) == pytest.approx(want, rel=1e-14, abs=1e-15), z


@pytest.mark.timeout(60)
def test_logcosh_compiled_version():
    """
    The compiled logcosh agrees with the Python one and raises no floating-point warnings.
    """
    z = np.array([[-1e6, -711.0, -3.0, 0.0], [1e-8, 0.5, 20.0, 1e6]])
    jit.jit_enabled()          # numba imported, the models marked for it

    @numba.njit
    def each(z, out):
        for i in range(z.shape[0]):
            for j in range(z.shape[1]):
                out[i, j] = ops.logcosh(z[i, j])
    got = np.empty_like(z)
    with np.errstate(over='raise', invalid='raise', divide='raise'):
        each(z, got)
    assert got.shape == z.shape
    want = np.array([[ops.logcosh(float(v)) for v in row] for row in z])
    np.testing.assert_array_equal(got, want)
    assert got[0, 0] == pytest.approx(1e6 - LOG2, rel=1e-15)
    assert got[0, 3] == 0.0


# --- Noise (SPEC section 3) ------------------------------------------------------------------

@pytest.mark.timeout(30)
@pytest.mark.parametrize('seed', [0, 7])
def test_paper_noise_sequence_one_draw_per_sample(seed):
    """
    Paper noise: y_k = x1 + a*x1*U_k, U_k drawn one at a time from default_rng(seed).

    The draws are ``uniform(-1.0, 1.0)``, one per sample, in order; 10000 samples
    span more than two of the Noise class's internal blocks of draws.
    """
    a = 3e-4
    noise = Noise('paper', a, seed)
    rng = np.random.default_rng(seed)
    x1s = np.cos(np.arange(10000) * 1e-3) + 0.5
    got = [noise.sample(float(x1)) for x1 in x1s]
    want = [float(x1) + a * float(x1) * rng.uniform(-1.0, 1.0) for x1 in x1s]
    assert got == want
    assert got != list(x1s)


@pytest.mark.timeout(30)
def test_gaussian_noise_sequence():
    """
    ``gaussian``: y_k = x1 + a*N_k with N_k the one-at-a-time standard normal draws.
    """
    a = 1e-3
    noise = Noise('gaussian', a, 3)
    rng = np.random.default_rng(3)
    got = [noise.sample(1.25) for _ in range(9000)]
    want = [1.25 + a * rng.standard_normal() for _ in range(9000)]
    assert got == want


@pytest.mark.timeout(30)
@pytest.mark.parametrize('model', ['paper', 'gaussian'])
def test_zero_amplitude_noise_is_exact(model):
    """
    Zero amplitude gives y == x1 exactly (bit for bit).
    """
    noise = Noise(model, 0.0, 0)
    x1s = np.linspace(-3.0, 3.0, 5000) * math.pi
    assert [noise.sample(float(x)) for x in x1s] == [float(x) for x in x1s]


@pytest.mark.timeout(10)
def test_unknown_noise_model_refused():
    """
    A noise model other than paper or gaussian is refused.
    """
    with pytest.raises(ValueError, match='unknown noise model'):
        Noise('pink', 1.0, 0)


# --- Scalar (math) vs array (numpy) evaluation --------------------------------------------

def _batch(rng, n, lo, hi):
    return rng.uniform(lo, hi, n)


def _each(f, arrays, i):
    return f(*[a[i] if isinstance(a, np.ndarray) else a for a in arrays])


def _compiled(fn):
    # The plain function compiled by numba, as compiled code calls it.
    jit.jit_enabled()          # numba imported, the models marked for it
    return numba.njit(lambda *args: fn(*args))


@pytest.mark.timeout(300)
def test_compiled_and_python_models_agree():
    """
    Every model gives the same numbers compiled by numba and run in Python, bit for bit.
    """
    rng = np.random.default_rng(1)
    n = 64

    def close(arr, scal):
        np.testing.assert_array_equal(np.asarray(arr), np.asarray(scal))

    # plant
    th1, th2 = _batch(rng, n, 0.1, 1.0), _batch(rng, n, 0.5, 2.0)
    x = (_batch(rng, n, -2, 2), _batch(rng, n, -0.05, 0.05))
    u = _batch(rng, n, -3, 3)
    cplant = _compiled(plant_f)
    for i in range(n):
        p = PlantParams(th1[i], th2[i], 100.0)
        want = plant_f(0.0, (x[0][i], x[1][i]), (u[i],), p)
        close(cplant(0.0, (x[0][i], x[1][i]), (u[i],), p), want)

    # I&I output map and right-hand side
    k1 = _batch(rng, n, 0.5, 5.0)
    xi = (_batch(rng, n, -0.5, 0.5), _batch(rng, n, -2, 2), _batch(rng, n, -10, 10))
    y = _batch(rng, n, -1, 1)
    cout, cf = _compiled(ii_velocity_and_parameters), _compiled(ii_f)
    for i in range(n):
        ps = IIParams(k1[i], 100.0)
        xs = tuple(c[i] for c in xi)
        close(cout(xs, y[i], ps), ii_velocity_and_parameters(xs, y[i], ps))
        close(cf(0.0, xs, (y[i], u[i]), ps), ii_f(0.0, xs, (y[i], u[i]), ps))

    # SM right-hand side, both velocity sign sources, e = 0 included (sign(0) = 0)
    xs_sm = (_batch(rng, n, -1, 1), _batch(rng, n, -0.05, 0.05), _batch(rng, n, -1, 1),
             _batch(rng, n, -1, 1), _batch(rng, n, 1, 500), _batch(rng, n, -1, 1),
             _batch(rng, n, 1, 500))
    ysm = y.copy()
    ysm[:4] = xs_sm[0][:4]
    x2t = _batch(rng, n, -0.05, 0.05)
    csm = _compiled(sm_f)
    for true_sign in (True, False):
        ss = SMParams(0.5, 25.0, 0.2, 0.5, 100.0, true_sign)
        got = []
        for i in range(n):
            xs = tuple(c[i] for c in xs_sm)
            want = sm_f(0.0, xs, (ysm[i], u[i], x2t[i]), ss)
            got.append(csm(0.0, xs, (ysm[i], u[i], x2t[i]), ss))
            close(got[-1], want)
        # at e = 0 the switching terms vanish in both evaluations
        np.testing.assert_array_equal([g[0] for g in got[:4]], xs_sm[1][:4])

    # controller
    args = (_batch(rng, n, -1, 1), _batch(rng, n, -0.1, 0.1), _batch(rng, n, -1, 1),
            _batch(rng, n, -10, 10), _batch(rng, n, 0, 2), _batch(rng, n, -1, 1),
            _batch(rng, n, -1, 1))
    cctl = _compiled(control)
    for i in range(n):
        a = [float(v[i]) for v in args]
        cp = ControlParams(0.49, 1.4, 100.0)
        close(cctl(*a, cp), control(*a, cp))

    # the compiled RK4 of the SM model = its RK4 in Python
    from rosmotor.core.integrate import rk4_of
    step = rk4_of(sm_f)
    # (compiled into its caller, which numba does not do through *args)
    cstep = numba.njit(lambda t0, x, u, p, dt, substeps: step(t0, x, u, p, dt, substeps))
    ss = SMParams(0.5, 25.0, 0.2, 0.5, 100.0, True)
    for i in range(n):
        a = np.array([c[i] for c in xs_sm])
        b = a.copy()
        step(0.0, a, (ysm[i], u[i], x2t[i]), ss, 1e-3, 10)
        cstep(0.0, b, (ysm[i], u[i], x2t[i]), ss, 1e-3, 10)
        want = rk4(sm_f, 0.0, tuple(c[i] for c in xs_sm), (ysm[i], u[i], x2t[i]), ss, 1e-3, 10)
        close(a, want)
        close(b, want)


@pytest.mark.timeout(60)
def test_compiled_and_python_elementary_functions():
    """
    Compiled and Python agree on tanh, sqrt, abs, sign (sign(0) = 0) and logcosh.
    """
    z = np.array([-1e3, -2.5, -1e-300, 0.0, 1e-300, 0.3, 7.0, 1e3])
    for name, f in (('tanh', math.tanh), ('abs', abs), ('sign', ops.sign),
                    ('logcosh', ops.logcosh)):
        cf = _compiled(f)
        arr = [cf(float(v)) for v in z]
        scal = [f(float(v)) for v in z]
        np.testing.assert_allclose(arr, scal, rtol=1e-15, atol=0, err_msg=name)
    assert ops.sign(0.0) == 0 and _compiled(ops.sign)(0.0) == 0
    zp = np.abs(z)
    np.testing.assert_allclose([_compiled(math.sqrt)(float(v)) for v in zp],
                               [math.sqrt(float(v)) for v in zp], rtol=1e-15)


# --- Ticks and divergence ----------------------------------------------------------------

@pytest.mark.timeout(10)
def test_clock_arithmetic():
    """
    N = round(duration/dt); stamps are k*dt in whole nanoseconds.
    """
    c = Clock(1e-3, 150.0)
    assert c.n == 150000 and c.dt_ns == 1000000
    for k in (0, 1, 999, 149999):
        assert c.stamp(k) == k * 1000000
        assert c.tick(c.stamp(k)) == k
        assert c.time(k) == k * 1e-3
    assert Clock(5e-4, 1.0).n == 2000 and Clock(5e-4, 1.0).dt_ns == 500000


@pytest.mark.timeout(30)
def test_divergence_names_node_and_tick():
    """
    A non-finite state stops the loop with an error naming the node and the tick.
    """
    cfg = config.load(overrides=[('ii_observer.k1', 1e5), ('sim_clock.duration', 0.1)])
    ticks = []
    with pytest.raises(DivergenceError) as info:
        simulate(cfg, lambda k, v: ticks.append(k))
    err = info.value
    assert err.node == 'ii_observer'
    assert err.tick >= 1 and ticks == list(range(err.tick))
    assert not math.isfinite(err.value)
    assert 'ii_observer' in str(err) and 'tick %d' % err.tick in str(err)
    assert 't = ' in err.describe(1e-3)
