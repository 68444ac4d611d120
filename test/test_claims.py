"""
The claims of the paper's section 3.4 on the four full-length (150 s) paper runs.

Each test states one claim with the threshold its wording gives (see
rosmotor.analysis.claims: "barely" = within x1.25, "several-fold" = x3 or more,
"almost perfectly" = rms error at most 5 % of rms(x2), converged = final error
within 5 % of the true value). Where our runs disagree with the paper, the test
asserts what we observe and its docstring says what the paper claims.
"""
import concurrent.futures
import multiprocessing

import numpy as np
import pytest

from graphutil import simulated_run
from rosmotor.analysis import claims
from rosmotor.analysis.metrics import run_metrics
from rosmotor.analysis.report import paper_configs

pytestmark = pytest.mark.slow


def _run(item):
    name, cfg = item
    run = simulated_run(cfg, name)
    m = run_metrics(run)
    w = run.t >= m['window_start']
    # Measurement noise actually added, for the feed-through bound of the I&I estimate.
    m['rms_noise'] = float(np.sqrt(np.mean((run.y - run.x1)[w] ** 2)))
    return m


@pytest.fixture(scope='module')
def paper():
    """
    The four paper runs of the reference loop (150 s each, two at a time).
    """
    items = paper_configs()
    assert all(c['sim_clock']['duration'] == 150.0 for _, c in items)
    ctx = multiprocessing.get_context('fork')
    with concurrent.futures.ProcessPoolExecutor(2, mp_context=ctx) as ex:
        metrics = list(ex.map(_run, items))
    by = claims.key_runs(metrics)
    checks = {c['id']: c for c in claims.evaluate(metrics)}
    return by, checks


II, SM = 'ii_observer', 'sm_observer'


def _ratio(by, obs, key):
    return by[(obs, True)][key] / by[(obs, False)][key]


@pytest.mark.timeout(600)
def test_ii_tracking_barely_changes_with_noise(paper):
    """I&I: 'regardless of the presence of noise ... x1 successfully tracks r'."""
    by, _ = paper
    r = _ratio(by, II, 'rms_tracking_error')
    assert 1.0 / claims.BARELY <= r <= claims.BARELY


@pytest.mark.timeout(600)
def test_ii_observer_error_grows_with_noise_but_stays_at_the_noise_level(paper):
    """
    I&I: the paper says xh2 tracks x2 almost perfectly regardless of noise.

    Read as 'the observer error barely changes with noise' this does not hold: the
    rms of x2 - xh2 grows about 7-fold (4e-5 -> 2.6e-4). The growth is the noise
    itself: xh2 = x2I + k1*y passes k1 times the measurement noise straight through,
    and the noisy error stays within twice that feed-through. Read as 'almost
    perfectly' (next test) the claim holds.
    """
    by, _ = paper
    r = _ratio(by, II, 'rms_velocity_error')
    assert r > claims.BARELY
    noisy = by[(II, True)]
    k1 = 1.0
    assert noisy['rms_velocity_error'] <= 2.0 * k1 * noisy['rms_noise']


@pytest.mark.timeout(600)
@pytest.mark.parametrize('noisy', [False, True])
def test_ii_observer_tracks_x2_almost_perfectly(paper, noisy):
    """I&I: 'xh2 tracks the actual state x2 almost perfectly', with and without noise."""
    by, _ = paper
    m = by[(II, noisy)]
    assert m['rms_velocity_error'] <= claims.ALMOST_PERFECT * m['rms_velocity']


@pytest.mark.timeout(600)
def test_ii_torque_is_not_very_sensitive_to_noise(paper):
    """I&I: 'u is not very sensitive to noise, except at the beginning of the transient'."""
    by, _ = paper
    m = by[(II, True)]
    assert m['window_start'] == 10.0
    assert m['rms_torque_error'] <= claims.SMALL * m['rms_ideal_torque']


@pytest.mark.timeout(600)
@pytest.mark.parametrize('noisy', [False, True])
def test_ii_theta1_does_not_converge_theta2_does(paper, noisy):
    """I&I: 'th1 does not converge to its true value' (too little excitation); th2 does."""
    by, _ = paper
    m = by[(II, noisy)]
    e1, e2 = m['theta_error_final']
    assert abs(e1) > claims.CONVERGED * 0.4
    assert abs(e2) <= claims.CONVERGED * 1.0


@pytest.mark.timeout(600)
def test_sm_observer_without_noise_does_not_track_x2(paper):
    """
    SM: the paper says that without noise 'xh2 tracks x2 almost perfectly'.

    We see a persistent offset instead: rms(x2 - xh2) is about 3 times rms(x2)
    (0.077 against 0.026), and x1 lags r with 79 % overshoot after the 50 s step.
    With c1 = 0.5 the relay gain only just equals the model error it must dominate
    (|theta2 - thbar2| = 0.5, plus 0.2 |x2|), so the observer leaves the sliding
    regime; with the measurement held over each 1 ms period it loses more (in 30 s
    batch runs, c1 = 1 gives 0.007, and dt = 0.1 ms 0.025).
    """
    by, _ = paper
    m = by[(SM, False)]
    assert m['rms_velocity_error'] > claims.ALMOST_PERFECT * m['rms_velocity']
    assert m['rms_velocity_error'] > 100.0 * by[(II, False)]['rms_velocity_error']


@pytest.mark.timeout(600)
@pytest.mark.parametrize('key', ['rms_tracking_error', 'rms_velocity_error'])
def test_sm_degrades_with_noise(paper, key):
    """
    SM: the paper says noise makes x1 and xh1 diverge and xh2 fail to converge.

    The SM loop does degrade clearly with noise (far beyond 'barely'), and x1
    drifts away from r after the ramp; but over t >= 10 s the rms tracking and
    observer errors grow about 2.4-fold and 2-fold, not several-fold, because
    the noise-free SM run is already poor (previous test).
    """
    by, _ = paper
    r = _ratio(by, SM, key)
    assert claims.BARELY < r < claims.SEVERAL


@pytest.mark.timeout(600)
def test_sm_noisy_loses_the_reference(paper):
    """SM with noise: 'x1 and xh1 diverge' - at the end x1 is far from r, unlike I&I."""
    by, _ = paper
    assert by[(SM, True)]['rms_tracking_error'] > claims.SEVERAL * by[(II, True)][
        'rms_tracking_error']
    assert by[(SM, True)]['rms_tracking_error'] > by[(SM, False)]['rms_tracking_error']


@pytest.mark.timeout(600)
def test_sm_control_without_noise_is_not_oscillatory(paper):
    """
    SM: the paper says that even without noise u oscillates (xh2 oscillates around 0).

    We do not see it: the total variation of u per second after 10 s is under
    twice that of the I&I loop (0.08 against 0.04 per second), because our SM
    estimate xh2 sits at an offset from zero rather than chattering around it.
    """
    by, _ = paper
    r = by[(SM, False)]['chattering'] / by[(II, False)]['chattering']
    assert r < claims.SEVERAL


@pytest.mark.timeout(600)
def test_sm_parameter_estimates(paper):
    """SM: th1 does not converge without noise; with noise neither th1 nor th2 does."""
    by, _ = paper
    e1, e2 = by[(SM, False)]['theta_error_final']
    assert abs(e1) > claims.CONVERGED * 0.4
    assert abs(e2) <= claims.CONVERGED * 1.0
    e1, e2 = by[(SM, True)]['theta_error_final']
    assert abs(e1) > claims.CONVERGED * 0.4
    assert abs(e2) > claims.CONVERGED * 1.0


@pytest.mark.timeout(600)
def test_report_verdicts_are_these(paper):
    """The report's claim table says the same as these tests: which claims differ."""
    _, checks = paper
    differs = sorted(k for k, c in checks.items() if not c['holds'])
    assert differs == ['ii_noise', 'sm_noise', 'sm_perfect',
                       'sm_tracking_noise', 'sm_u_oscillates']
