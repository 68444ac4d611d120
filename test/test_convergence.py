"""
The sampled-data loop converges to the continuous-time closed loop as dt shrinks.

The continuous-time solution comes from an independent integrator (scipy's
Radau at tight tolerances) applied to the paper's equations written out here;
the sampled loop (zero-order hold on u and y, SPEC section 3) is the reference
loop of rosmotor. Holding the inputs makes the sampled loop first order in dt,
so halving dt must halve the error.
"""
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from rosmotor import config
from rosmotor.sim.reference import simulate

DTS = (4e-3, 2e-3, 1e-3, 5e-4)
HORIZON = 2.0
GRID = DTS[0]          # compare on the coarsest tick grid, common to all dt


def logcosh(z):
    """
    Return log(cosh(z)) without overflow.
    """
    a = abs(z)
    return a + math.log1p(math.exp(-2.0 * a)) - math.log(2.0)


def continuous_ii_loop(cfg, times):
    """
    Plant + I&I observer + controller in continuous time (y = x1, u from the current state).

    Parameters
    ----------
    cfg : dict
        Run configuration (rosmotor.config.load); the reference must be constant on
        the horizon (the paper's r = 1 for t < 50 s).
    times : numpy.ndarray
        Output times.

    Returns
    -------
    numpy.ndarray
        One row per time: ``x1, x2, xh2, th1, th2, u``.
    """
    p, o, c = cfg['plant'], cfg['ii_observer'], cfg['controller']
    th1p, th2p, v = p['theta1'], p['theta2'], p['vartheta']
    k1, a1, a2 = o['k1'], c['alpha1'], c['alpha2']
    r = 1.0

    def output(s):
        x1, x2i, t1i, t2i = s[0], s[2], s[3], s[4]
        xh2 = x2i + k1 * x1
        th1 = t1i - v / (2.0 * k1) * xh2 ** 2
        th2 = t2i - logcosh(v * xh2) / k1
        u = th1 * xh2 + th2 * math.tanh(v * xh2) - a1 * (x1 - r) - a2 * xh2
        return xh2, th1, th2, u

    def rhs(t, s):
        x2 = s[1]
        xh2, th1, th2, u = output(s)
        dx2i = -(th1 + k1) * xh2 - th2 * math.tanh(v * xh2) + u
        return [x2, -th1p * x2 - th2p * math.tanh(v * x2) + u, dx2i,
                v / k1 * xh2 * (dx2i + k1 * xh2),
                v / k1 * math.tanh(v * xh2) * (dx2i + k1 * xh2)]

    s0 = [p['x1_0'], p['x2_0'], o['x2I_0'], o['theta1I_0'], o['theta2I_0']]
    sol = solve_ivp(rhs, (0.0, times[-1]), s0, method='Radau', rtol=1e-10, atol=1e-12,
                    t_eval=times)
    assert sol.success, sol.message
    return np.array([[s[0], s[1]] + list(output(s)) for s in sol.y.T])


def sampled_ii_loop(dt):
    """
    The reference loop at control period dt, sampled on the common grid.

    Returns
    -------
    numpy.ndarray
        One row per grid time: ``x1, x2, xh2, th1, th2, u`` at tick k.
    """
    cfg = config.load(overrides=[
        ('controller.observers', ['ii_observer']), ('controller.active_observer', 'ii_observer'),
        ('plant.noise', 0.0), ('sim_clock.dt', dt), ('sim_clock.duration', HORIZON + dt)])
    stride = int(round(GRID / dt))
    assert abs(stride * dt - GRID) < 1e-15
    rows = []

    def on_tick(k, v):
        if k % stride == 0:
            _, xh2, th1, th2 = v['estimates']['ii_observer']
            rows.append([v['x1'], v['x2'], xh2, th1, th2, v['u']])

    simulate(cfg, on_tick)
    return np.array(rows)


@pytest.mark.timeout(120)
def test_sampled_loop_converges_first_order_to_continuous_loop():
    """
    Errors of the sampled I&I closed loop (noise-free, paper values) halve with dt.
    """
    for dt in DTS:
        assert abs(dt * 1e9 - round(dt * 1e9)) == 0.0      # a whole number of ns
    cfg = config.load()
    times = np.arange(int(round(HORIZON / GRID)) + 1) * GRID
    exact = continuous_ii_loop(cfg, times)
    errors = []
    for dt in DTS:
        got = sampled_ii_loop(dt)
        assert got.shape == exact.shape
        np.testing.assert_array_equal(got[0, :2], exact[0, :2])
        errors.append(np.abs(got - exact).max())
    ratios = [errors[i] / errors[i + 1] for i in range(len(errors) - 1)]
    print('\nsampled vs continuous I&I loop on [0, %g] s:' % HORIZON)
    for dt, e in zip(DTS, errors):
        print('  dt = %-7g max error %.4e' % (dt, e))
    print('  ratios of successive errors: %s' % ', '.join('%.3f' % r for r in ratios))
    # The loop is not trivially exact, and the error is small where it should be.
    assert errors[-1] < 0.1 and errors[-1] > 1e-6
    for r in ratios:
        assert 1.6 < r < 2.5, ratios
