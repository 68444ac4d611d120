"""
The paper's figures F1-F4 of a run, overlays of observers, Monte-Carlo bands, sweeps.

Call :func:`use_agg` (or import this module inside a command handler only):
matplotlib is imported lazily and always with the Agg backend. Long series
are drawn through a min/max envelope, so chattering shows as it would at full
resolution without drawing every tick.
"""
import os
import warnings

import numpy as np

from rosmotor.observers import registry

#: Colours of the reference and the ground truth; observers have theirs (registry.colour).
COLOURS = {'r': '#2ca02c', 'truth': '#333333'}
#: Colours of the sweep figure: the band of the observer error, the diverged share.
BAND, DIVERGED = '#1f77b4', '#d62728'
#: Envelope buckets of a drawn series.
POINTS = 2500


def use_agg():
    """
    Import matplotlib with the Agg backend; returns pyplot.
    """
    import matplotlib
    matplotlib.use('Agg', force=True)
    import matplotlib.pyplot as plt
    return plt


def envelope(t, v, points=POINTS):
    """
    Decimate ``(t, v)`` to at most ``2*points`` samples keeping each bucket's min and max.
    """
    t = np.asarray(t)
    v = np.asarray(v, dtype=float)
    if len(t) <= 2 * points:
        return t, v
    m = -(-len(t) // points)
    rows = -(-len(t) // m)
    vv = np.full(rows * m, np.nan)
    vv[:len(v)] = v
    vv = vv.reshape(rows, m)
    with warnings.catch_warnings():
        warnings.simplefilter('ignore', RuntimeWarning)
        lo, hi = np.nanmin(vv, axis=1), np.nanmax(vv, axis=1)
    tt = t[::m]
    return np.repeat(tt, 2), np.column_stack([lo, hi]).ravel()


def _plot(ax, t, v, **kw):
    tt, vv = envelope(t, v)
    ax.plot(tt, vv, linewidth=0.8, **kw)


def _finish(fig, axes, path, title, xlabel='t [s]'):
    for ax in axes:
        ax.grid(True, alpha=0.3)
        if xlabel is not None:
            ax.set_xlabel(xlabel)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc='best', fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    import matplotlib.pyplot as plt
    plt.close(fig)
    return path


def _two(plt):
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    return fig, axes


def _obs_name(run):
    loop = ' / '.join(registry.label(n) for _, n in run.segments())
    if getattr(run, 'open_loop', False):
        return '%s re-estimated on the recorded %s loop' % (
            registry.label(run.estimator), loop)
    return loop


def _colour(run):
    return registry.colour(getattr(run, 'estimator', None) or run.active[0])


def run_figures(run, out_dir, stem):
    """
    The paper's F1-F4 of one run; returns the four PNG paths.

    Parameters
    ----------
    run : rosmotor.analysis.metrics.RunData
        The run.
    out_dir : str
        Directory of the PNG files.
    stem : str
        File name prefix.

    Returns
    -------
    list of str
        ``STEM_F1.png`` (r, x1; r - x1), ``_F2`` (x2, xh2; x2 - xh2), ``_F3``
        (u; u - u*), ``_F4`` (th1 - theta1; th2 - theta2), active observer.
    """
    plt = use_agg()
    t = run.t
    name = _obs_name(run)
    colour = _colour(run)
    title = '%s: %s, noise a = %g' % (run.label, name, run.noise)
    xh2 = run.active_estimate('xh2')
    paths = []

    fig, (a, b) = _two(plt)
    _plot(a, t, run.r, color=COLOURS['r'], label='r')
    _plot(a, t, run.x1, color=colour, label='x1')
    a.set_title('(a) reference r and position x1', fontsize=9)
    _plot(b, t, run.r - run.x1, color=colour)
    b.set_title('(b) tracking error r - x1', fontsize=9)
    paths.append(_finish(fig, (a, b), os.path.join(out_dir, stem + '_F1.png'),
                         'F1 position tracking - ' + title))

    fig, (a, b) = _two(plt)
    _plot(a, t, run.x2, color=COLOURS['truth'], label='x2')
    _plot(a, t, xh2, color=colour, label='xh2 (%s)' % name, alpha=0.8)
    a.set_title('(a) velocity x2 and its estimate xh2', fontsize=9)
    _plot(b, t, run.x2 - xh2, color=colour)
    b.set_title('(b) observer error x2 - xh2', fontsize=9)
    paths.append(_finish(fig, (a, b), os.path.join(out_dir, stem + '_F2.png'),
                         'F2 observer - ' + title))

    fig, (a, b) = _two(plt)
    _plot(a, t, run.u, color=colour, label='u')
    a.set_title('(a) control u', fontsize=9)
    _plot(b, t, run.u - run.u_star, color=colour)
    b.set_title('(b) u - u* (ideal law with known x2, theta)', fontsize=9)
    paths.append(_finish(fig, (a, b), os.path.join(out_dir, stem + '_F3.png'),
                         'F3 control - ' + title))

    fig, (a, b) = _two(plt)
    _plot(a, t, run.active_estimate('th1') - run.theta[0], color=colour)
    a.set_title('(a) theta1 error th1 - theta1', fontsize=9)
    _plot(b, t, run.active_estimate('th2') - run.theta[1], color=colour)
    b.set_title('(b) theta2 error th2 - theta2', fontsize=9)
    for ax in (a, b):
        ax.axhline(0.0, color='k', linewidth=0.5)
    paths.append(_finish(fig, (a, b), os.path.join(out_dir, stem + '_F4.png'),
                         'F4 parameter errors - ' + title))
    return paths


def overlay_figures(runs, out_dir, stem, noise):
    """
    F1-F4 with several runs (I&I and SM) on the same axes; returns the PNG paths.

    Parameters
    ----------
    runs : list of rosmotor.analysis.metrics.RunData
        Runs at one noise level, one per observer.
    out_dir, stem : str
        Where, and the file name prefix (``STEM_F1.png`` ...).
    noise : float
        The noise level, for the titles.

    Returns
    -------
    list of str
        Four paths.
    """
    plt = use_agg()
    title = 'noise a = %g: %s' % (noise, ' vs '.join(_obs_name(r) for r in runs))
    specs = [
        ('F1', 'position tracking', ('(a) r and x1', '(b) r - x1'),
         lambda r: (r.x1, r.r - r.x1), True),
        ('F2', 'observer', ('(a) x2 and xh2', '(b) x2 - xh2'),
         lambda r: (r.active_estimate('xh2'), r.x2 - r.active_estimate('xh2')), True),
        ('F3', 'control', ('(a) u', '(b) u - u*'), lambda r: (r.u, r.u - r.u_star), False),
        ('F4', 'parameter errors', ('(a) th1 - theta1', '(b) th2 - theta2'),
         lambda r: (r.active_estimate('th1') - r.theta[0],
                    r.active_estimate('th2') - r.theta[1]), False),
    ]
    paths = []
    for key, what, sub, get, truth in specs:
        fig, (a, b) = _two(plt)
        if truth:
            ref = runs[0]
            if key == 'F1':
                _plot(a, ref.t, ref.r, color=COLOURS['r'], label='r')
            else:
                for r, style in zip(runs, ('-', '--', ':')):
                    _plot(a, r.t, r.x2, color=COLOURS['truth'], alpha=0.6, linestyle=style,
                          label='x2 (%s run)' % _obs_name(r))
        for r in runs:
            va, vb = get(r)
            c = _colour(r)
            n = _obs_name(r)
            _plot(a, r.t, va, color=c, label=n, alpha=0.85)
            _plot(b, r.t, vb, color=c, label=n, alpha=0.85)
        a.set_title(sub[0], fontsize=9)
        b.set_title(sub[1], fontsize=9)
        paths.append(_finish(fig, (a, b), os.path.join(out_dir, '%s_%s.png' % (stem, key)),
                             '%s %s - %s' % (key, what, title)))
    return paths


def band_figure(t, groups, path, title, ylabel):
    """
    Monte-Carlo bands: median and min-max (and 10-90 %) envelope over seeds.

    Parameters
    ----------
    t : numpy.ndarray
        Sample times.
    groups : list of tuple
        ``(label, colour, values (len(t), runs))``.
    path : str
        PNG file.
    title, ylabel : str
        Axis texts.

    Returns
    -------
    str
        ``path``.
    """
    plt = use_agg()
    fig, ax = plt.subplots(1, 1, figsize=(11, 3.6))
    with warnings.catch_warnings():
        warnings.simplefilter('ignore', RuntimeWarning)
        for label, colour, v in groups:
            lo, p10, med, p90, hi = np.nanpercentile(v, [0, 10, 50, 90, 100], axis=1)
            ax.fill_between(t, lo, hi, color=colour, alpha=0.15, linewidth=0)
            ax.fill_between(t, p10, p90, color=colour, alpha=0.3, linewidth=0)
            ax.plot(t, med, color=colour, linewidth=0.9,
                    label='%s (median, 10-90 %%, min-max of %d)' % (label, v.shape[1]))
    ax.set_ylabel(ylabel)
    return _finish(fig, (ax,), path, title)


def sweep_figure(table, param, path, title):
    """
    Observer error and divergence against the swept parameter.

    Parameters
    ----------
    table : list of dict
        Rows of :func:`rosmotor.analysis.sweep.summarise` (one per value).
    param : str
        The swept NODE.NAME.
    path : str
        PNG file.
    title : str
        Figure title.

    Returns
    -------
    str
        ``path``.
    """
    plt = use_agg()
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 3.8))
    x = np.array([r['value'] for r in table], dtype=float)
    med = np.array([_nan(r['rms_velocity_error_median']) for r in table])
    lo = np.array([_nan(r['rms_velocity_error_min']) for r in table])
    hi = np.array([_nan(r['rms_velocity_error_max']) for r in table])
    frac = np.array([r['diverged_fraction'] for r in table])
    a.fill_between(x, lo, hi, color=BAND, alpha=0.25, linewidth=0,
                   label='min-max over seeds')
    a.plot(x, med, 'o-', color=BAND, markersize=3, label='median')
    bad = frac > 0
    if bad.any():
        top = np.nanmax(hi[np.isfinite(hi)]) if np.isfinite(hi).any() else 1.0
        a.plot(x[bad], np.full(bad.sum(), top), 'x', color=DIVERGED,
               label='some runs diverged')
    a.set_yscale('log')
    a.set_ylabel('rms x2 - xh2 (t >= window)')
    a.set_xlabel(param)
    a.set_title('(a) observer error', fontsize=9)
    b.plot(x, frac * 100.0, 's-', color=DIVERGED, markersize=3)
    b.set_ylim(-5, 105)
    b.set_ylabel('diverged runs [%]')
    b.set_xlabel(param)
    b.set_title('(b) divergence', fontsize=9)
    return _finish(fig, (a, b), path, title, xlabel=None)


def _nan(v):
    return np.nan if v is None else float(v)
