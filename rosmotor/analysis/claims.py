"""
The claims of the paper's section 3.4, as checks on the metrics of the four paper runs.

Each claim is stated with a threshold taken from its wording, not from our
numbers:

* "barely changes" / "regardless of noise": the noisy value is within
  :data:`BARELY` of the noise-free one (a change of at most 25 %);
* "grows several-fold": the noisy value is at least :data:`SEVERAL` times the
  noise-free one;
* "tracks almost perfectly": the rms observer error is at most
  :data:`ALMOST_PERFECT` of the rms velocity itself;
* "converges" / "does not converge": the final parameter error is within /
  beyond :data:`CONVERGED` of the true value;
* "not very sensitive" (the torque): the noise-induced torque error is below
  :data:`SMALL` of the torque's rms.

The claims speak of the paper's runs, t in [:data:`WINDOW_START`,
:data:`PAPER_DURATION`] s, with the steps at 0 and 50 s and the ramp from 90 s.
A claim is judged only on runs that cover that window; on shorter runs it is
listed as not judged, never as holding or differing.

:func:`table` returns, per claim, what the paper says, what we measure and
whether it holds (or that it was not judged); :func:`evaluate` the judged ones;
:func:`summary` the sentence under the table. The report prints them and
``test/test_claims.py`` asserts them.
"""
import math

from rosmotor.analysis.metrics import WINDOW_START
from rosmotor.observers import registry

BARELY = 1.25
SEVERAL = 3.0
ALMOST_PERFECT = 0.05
CONVERGED = 0.05
SMALL = 0.10
#: Length [s] of the paper's runs, the end of the window its claims speak of.
PAPER_DURATION = 150.0
# Float slack on a run's length (last tick + dt).
_TOL = 1e-6

# The paper's two observers, found by their labels.
II, SM = registry.by_label('I&I'), registry.by_label('SM')


def _ratio(a, b):
    if a is None or b is None or b == 0.0:
        return math.nan
    return a / b


def key_runs(metrics):
    """
    Index run metrics by ``(observer, noisy)``; the four paper runs must be there.

    Parameters
    ----------
    metrics : list of dict
        Metrics of :func:`rosmotor.analysis.metrics.run_metrics`.

    Returns
    -------
    dict
        ``{(observer, noisy): metrics}``; the last run wins on duplicates.
        Open-loop re-estimations (replay bags) are left out: their tracking
        belongs to another observer's closed loop.
    """
    out = {}
    for m in metrics:
        if m.get('open_loop'):
            continue
        out[(m['observer'], m['noise'] > 0.0)] = m
    return out


def complete(metrics):
    """
    Whether ``metrics`` hold the four paper runs (each observer, with and without noise).
    """
    k = key_runs(metrics)
    return all((o, n) in k for o in (II, SM) for n in (False, True))


def _short(runs):
    # The runs of a claim that end before the paper's window does.
    return [m for m in runs if m['duration'] < PAPER_DURATION - _TOL]


def table(metrics):
    """
    Every claim of section 3.4 on the four paper runs: judged, or why not.

    Parameters
    ----------
    metrics : list of dict
        Metrics of :func:`rosmotor.analysis.metrics.run_metrics` of the four runs.

    Returns
    -------
    list of dict
        ``id``, ``claim`` (the paper's words), ``criterion``, ``window``
        (``(t0, t1)`` [s], what the claim speaks of), ``judged`` (whether
        every run it needs covers the window), ``observed`` (text with the
        numbers, or why it was not judged), ``value`` (the number compared,
        None if not judged), ``holds`` (bool, None if not judged) and
        ``verdict`` (``holds``, ``differs`` or ``not judged``).
    """
    k = key_runs(metrics)
    ii0, ii1, sm0, sm1 = k[(II, False)], k[(II, True)], k[(SM, False)], k[(SM, True)]
    out = []

    def claim(cid, text, criterion, runs, compute):
        # ``compute()`` gives (value, holds, observed); it runs only on runs that cover
        # the window (a short run's metrics may lack what it needs).
        row = {'id': cid, 'claim': text, 'criterion': criterion,
               'window': (WINDOW_START, PAPER_DURATION)}
        short = _short(runs)
        if short:
            row.update(judged=False, value=None, holds=None, verdict='not judged',
                       observed='not judged: the run%s end%s at t = %g s, the claim speaks of '
                       't in [%g, %g] s' % ('s' if len(short) > 1 else '',
                                            '' if len(short) > 1 else 's',
                                            min(m['duration'] for m in short),
                                            WINDOW_START, PAPER_DURATION))
        else:
            value, holds, observed = compute()
            row.update(judged=True, value=value, holds=bool(holds), observed=observed,
                       verdict='holds' if holds else 'differs')
        out.append(row)

    def change(cid, text, m0, m1, key, what):
        def compute():
            r = _ratio(m1[key], m0[key])
            return (r, 1.0 / BARELY <= r <= BARELY,
                    '%s %.3g -> %.3g with noise (x%.2f)' % (what, m0[key], m1[key], r))
        claim(cid, text, 'noisy / noise-free %s in [1/%g, %g]' % (what, BARELY, BARELY),
              (m0, m1), compute)

    def grows(cid, text, m0, m1, key, what):
        def compute():
            r = _ratio(m1[key], m0[key])
            return (r, r >= SEVERAL,
                    '%s %.3g -> %.3g with noise (x%.2f)' % (what, m0[key], m1[key], r))
        claim(cid, text, 'noisy / noise-free %s >= %g' % (what, SEVERAL), (m0, m1), compute)

    def perfect(cid, text, m):
        def compute():
            r = _ratio(m['rms_velocity_error'], m['rms_velocity'])
            return (r, r <= ALMOST_PERFECT, 'rms(x2 - xh2) = %.3g = %.2g %% of rms(x2) = %.3g'
                    % (m['rms_velocity_error'], 100.0 * r, m['rms_velocity']))
        claim(cid, text, 'rms(x2 - xh2) <= %g rms(x2)' % ALMOST_PERFECT, (m,), compute)

    def converged(cid, text, m, i, want):
        def compute():
            theta = m['theta_true'][i]
            e = m['theta_error_final'][i]
            rel = abs(e) / abs(theta)
            ok = rel <= CONVERGED
            return (rel, ok if want else not ok,
                    'th%d - theta%d = %+.3g at t = %g s (%.1f %% of theta%d)'
                    % (i + 1, i + 1, e, m['duration'], 100.0 * rel, i + 1))
        claim(cid, text, '|th%d - theta%d| %s %g theta%d at the end'
              % (i + 1, i + 1, '<=' if want else '>', CONVERGED, i + 1), (m,), compute)

    def torque():
        r = _ratio(ii1['rms_torque_error'], ii1['rms_ideal_torque'])
        return (r, r <= SMALL,
                'rms(u - u*) = %.3g = %.2g %% of rms(u*) = %.3g (noise-free: %.3g); total '
                'variation of u %.3g -> %.3g per second'
                % (ii1['rms_torque_error'], 100.0 * r, ii1['rms_ideal_torque'],
                   ii0['rms_torque_error'], ii0['chattering'], ii1['chattering']))

    def oscillates():
        r = _ratio(sm0['chattering'], ii0['chattering'])
        return (r, r >= SEVERAL, 'total variation of u: SM %.3g, I&I %.3g per second (x%.2f)'
                % (sm0['chattering'], ii0['chattering'], r))

    def beats():
        r = _ratio(sm1['rms_tracking_error'], ii1['rms_tracking_error'])
        return (r, r >= SEVERAL, 'rms(r - x1) with noise: SM %.3g, I&I %.3g (x%.1f)'
                % (sm1['rms_tracking_error'], ii1['rms_tracking_error'], r))

    change('ii_tracking_noise', 'I&I: regardless of noise, x1 tracks r', ii0, ii1,
           'rms_tracking_error', 'rms(r - x1)')
    change('ii_noise', 'I&I: regardless of noise, xh2 tracks x2', ii0, ii1,
           'rms_velocity_error', 'rms(x2 - xh2)')
    perfect('ii_perfect', 'I&I: xh2 tracks x2 almost perfectly (noise-free)', ii0)
    perfect('ii_perfect_noisy', 'I&I: xh2 tracks x2 almost perfectly (noisy)', ii1)
    claim('ii_torque_noise', 'I&I: u is not very sensitive to noise, except at the beginning '
          'of the transient', 'rms(u - u*) <= %g rms(u*) with noise, t >= %g s'
          % (SMALL, ii1['window_start']), (ii0, ii1), torque)
    for m, case in ((ii0, 'noise-free'), (ii1, 'noisy')):
        converged('ii_theta1_%s' % case, 'I&I: th1 does not converge to theta1 (%s)' % case,
                  m, 0, False)
        converged('ii_theta2_%s' % case, 'I&I: th2 converges to theta2 (%s; implied: only '
                  'th1 is singled out)' % case, m, 1, True)
    perfect('sm_perfect', 'SM: without noise, xh2 tracks x2 almost perfectly', sm0)
    grows('sm_tracking_noise', 'SM: noise makes x1 diverge from r (tracking degrades)', sm0,
          sm1, 'rms_tracking_error', 'rms(r - x1)')
    grows('sm_noise', 'SM: with noise, xh2 fails to converge (observer error '
          'grows)', sm0, sm1, 'rms_velocity_error', 'rms(x2 - xh2)')
    claim('sm_u_oscillates', 'SM: even without noise, u oscillates', 'total variation of u per '
          'second >= %g x that of I&I (noise-free)' % SEVERAL, (sm0, ii0), oscillates)
    converged('sm_theta1_noise-free', 'SM: th1 does not converge (noise-free)', sm0, 0, False)
    converged('sm_theta2_noise-free', 'SM: th2 converges (noise-free; implied: only th1 is '
              'singled out)', sm0, 1, True)
    converged('sm_theta1_noisy', 'SM: th1 does not converge (noisy)', sm1, 0, False)
    converged('sm_theta2_noisy', 'SM: th2 does not converge (noisy)', sm1, 1, False)
    claim('ii_beats_sm_noisy', 'Overall: with noise, I&I tracks far better than SM',
          'SM / I&I rms(r - x1) with noise >= %g' % SEVERAL, (sm1, ii1), beats)
    return out


def evaluate(metrics):
    """
    The claims of :func:`table` that the runs let us judge (``holds`` is a bool).
    """
    return [row for row in table(metrics) if row['judged']]


def summary(rows):
    """
    The sentence under the claims table: how many hold, and which were not judged.

    Parameters
    ----------
    rows : list of dict
        :func:`table`'s rows.
    """
    judged = [r for r in rows if r['judged']]
    text = ('%d of %d claims hold on these runs.' % (sum(r['holds'] for r in judged),
                                                     len(judged))
            if judged else 'No claim is judged on these runs.')
    skipped = [r for r in rows if not r['judged']]
    if skipped:
        text += (' %d not judged, their runs being shorter than the paper\'s %g s: %s.'
                 % (len(skipped), PAPER_DURATION, ', '.join(r['id'] for r in skipped)))
    return text
