"""
The paper's figures F1-F4 of a run, overlays of observers, Monte-Carlo bands, sweeps.

Call :func:`use_agg` (or import this module inside a command handler only):
matplotlib is imported lazily and always with the Agg backend. Long series
are drawn through a min/max envelope (the min and max sample of each column,
in time order), so chattering shows as it would at full resolution without
drawing every tick. The PNGs and report.html draw the same :class:`Figure`
specs.
"""
from dataclasses import dataclass, field
import re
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


def envelope(t, v, n=POINTS):
    """
    Decimate ``(t, v)`` to the minimum and maximum sample of each of ``n`` columns.

    The samples kept are real ones, at their own times and in time order, so a
    peak of one tick survives where a stride would drop it.

    Parameters
    ----------
    t, v : array_like
        Sample times (increasing) and values.
    n : int
        Columns.

    Returns
    -------
    tuple of numpy.ndarray
        The kept times and values (at most ``2 n`` of each).
    """
    t = np.asarray(t, dtype=float)
    v = np.asarray(v, dtype=float)
    if len(t) <= 2 * n:
        return t, v
    m = -(-len(t) // n)
    rows = -(-len(t) // m)
    lo = np.full(rows * m, np.inf)
    hi = np.full(rows * m, -np.inf)
    ok = np.isfinite(v)
    lo[:len(v)][ok] = v[ok]
    hi[:len(v)][ok] = v[ok]
    base = np.arange(rows) * m
    i_lo = base + np.argmin(lo.reshape(rows, m), axis=1)
    i_hi = base + np.argmax(hi.reshape(rows, m), axis=1)
    idx = np.column_stack([np.minimum(i_lo, i_hi), np.maximum(i_lo, i_hi)]).ravel()
    idx = np.minimum(idx, len(v) - 1)
    # A column with no finite sample keeps its first one (NaN), so the line breaks there.
    idx = idx[np.r_[True, np.diff(idx) != 0]]
    return t[idx], v[idx]


#: Start [s] of the late view: past the initial transient, the errors that matter show.
LATE = 10.0


@dataclass
class Line:
    """
    One drawn series of a panel.

    Attributes
    ----------
    label : str
        Legend and hover text.
    colour : str
        Line colour.
    t, v : numpy.ndarray
        Times [s] and values.
    group : str
        What the legend toggles: every line of one group (an observer, r, x2) in the figure.
    alpha : float
        Opacity.
    dash : str
        matplotlib line style: '-', '--' or ':'.
    """

    label: str
    colour: str
    t: np.ndarray
    v: np.ndarray
    group: str
    alpha: float = 1.0
    dash: str = '-'


@dataclass
class Panel:
    """
    One axes of a figure: a title, its lines, and whether it shows an error.

    Error panels get the log-scale |error| view in the interactive report, and
    those of F2 and F3 a late panel (t >= :data:`LATE`) in the PNG.
    """

    title: str
    lines: list
    error: bool = False
    zero: bool = False
    legend: bool = True


@dataclass
class Figure:
    """
    One of the paper's figures (F1-F4) of a run or an overlay of runs.

    Attributes
    ----------
    key : str
        F1 .. F4.
    title : str
        The figure's title.
    panels : list of Panel
        Drawn side by side in the PNG, one above the other in the interactive report.
    late : bool
        The PNG adds the last error panel over t >= :data:`LATE` (F2 and F3).
    """

    key: str
    title: str
    panels: list = field(default_factory=list)
    late: bool = False


def _plot(ax, t, v, **kw):
    tt, vv = envelope(t, v)
    ax.plot(tt, vv, linewidth=0.8, **kw)


#: Margins [in] around the axes of a PNG: room for the tick labels, an axis label, the titles.
MARGIN_IN = {'left': 0.75, 'ylabel': 0.3, 'right': 0.2, 'bottom': 0.55, 'gap': 0.85,
             'top': 0.3, 'title_line': 0.2}


def _layout(fig, axes, title):
    # Fixed margins in inches instead of tight_layout, which drew every figure once more
    # to measure its texts (a third of a PNG's time); tick labels stay short (matplotlib
    # moves a common factor into the axis' offset text).
    w, h = fig.get_size_inches()
    m = MARGIN_IN
    ylabel = m['ylabel'] if any(ax.get_ylabel() for ax in axes) else 0.0
    left, right = (m['left'] + ylabel) / w, 1.0 - m['right'] / w
    top = 1.0 - (m['top'] + m['title_line'] * (title.count('\n') + 1)) / h
    n = len(axes)
    gap = m['gap'] + ylabel
    width = (right - left) * w - gap * (n - 1)
    fig.subplots_adjust(left=left, right=right, bottom=m['bottom'] / h, top=top,
                        wspace=gap * n / width if n > 1 else 0.2)


def _finish(fig, axes, path, title, xlabel='t [s]'):
    for ax in axes:
        ax.grid(True, alpha=0.3)
        if xlabel is not None:
            ax.set_xlabel(xlabel)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc='best', fontsize=8)
    fig.suptitle(title, fontsize=10)
    _layout(fig, axes, title)
    import matplotlib.pyplot as plt
    try:
        fig.savefig(path, dpi=90)
    finally:
        plt.close(fig)
    return path


def _late_panel(panel):
    # The error panel from LATE on: the transient no longer sets the y axis.
    lines = []
    for ln in panel.lines:
        keep = ln.t >= LATE - 1e-9
        lines.append(Line(ln.label, ln.colour, ln.t[keep], ln.v[keep], ln.group, ln.alpha,
                          ln.dash))
    title = re.sub(r'^\([a-z]\) ', '', panel.title)
    return Panel('(c) %s, t >= %g s' % (title, LATE), lines, panel.error, panel.zero,
                 panel.legend)


def draw_png(spec, path):
    """
    Draw a :class:`Figure` to a PNG file, its panels side by side; returns ``path``.
    """
    plt = use_agg()
    panels = list(spec.panels)
    if spec.late and panels and any(len(ln.t) and ln.t[-1] > LATE for ln in panels[-1].lines):
        panels.append(_late_panel(panels[-1]))
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 3.6))
    axes = np.atleast_1d(axes)
    for ax, panel in zip(axes, panels):
        for ln in panel.lines:
            _plot(ax, ln.t, ln.v, color=ln.colour, alpha=ln.alpha, linestyle=ln.dash,
                  label=ln.label if panel.legend else None)
        if panel.zero:
            ax.axhline(0.0, color='k', linewidth=0.5)
        ax.set_title(panel.title, fontsize=9)
    return _finish(fig, axes, path, spec.title)


def _obs_name(run):
    loop = ' / '.join(registry.label(n) for _, n in run.segments())
    if getattr(run, 'open_loop', False):
        return '%s re-estimated on the recorded %s loop' % (
            registry.label(run.estimator), loop)
    return loop


def _colour(run):
    return registry.colour(getattr(run, 'estimator', None) or run.active[0])


def run_specs(run):
    """
    The paper's F1-F4 of one run as :class:`Figure` specs (the active observer's estimates).
    """
    t = run.t
    name = _obs_name(run)
    c = _colour(run)
    title = '%s: %s, noise a = %g' % (run.label, name, run.noise)
    if getattr(run, 'failure', None):
        title += '\n' + run.failure
    xh2 = run.active_estimate('xh2')

    def ln(label, v, colour=c, group=None, **kw):
        return Line(label, colour, t, v, group or label, **kw)
    return [
        Figure('F1', 'F1 position tracking - ' + title, [
            Panel('(a) reference r and position x1',
                  [ln('r', run.r, COLOURS['r']), ln('x1', run.x1)]),
            Panel('(b) tracking error r - x1', [ln('r - x1', run.r - run.x1, group='x1')],
                  error=True, legend=False)]),
        Figure('F2', 'F2 observer - ' + title, [
            Panel('(a) velocity x2 and its estimate xh2',
                  [ln('x2', run.x2, COLOURS['truth']),
                   ln('xh2 (%s)' % name, xh2, alpha=0.8)]),
            Panel('(b) observer error x2 - xh2',
                  [ln('x2 - xh2', run.x2 - xh2, group='xh2 (%s)' % name)], error=True,
                  legend=False)], late=True),
        Figure('F3', 'F3 control - ' + title, [
            Panel('(a) control u', [ln('u', run.u)]),
            Panel('(b) u - u* (ideal law with known x2, theta)',
                  [ln('u - u*', run.u - run.u_star, group='u')], error=True,
                  legend=False)], late=True),
        Figure('F4', 'F4 parameter errors - ' + title, [
            Panel('(a) theta1 error th1 - theta1',
                  [ln('th1 - theta1', run.active_estimate('th1') - run.theta[0])],
                  error=True, zero=True, legend=False),
            Panel('(b) theta2 error th2 - theta2',
                  [ln('th2 - theta2', run.active_estimate('th2') - run.theta[1])],
                  error=True, zero=True, legend=False)]),
    ]


def overlay_specs(runs, noise):
    """
    F1-F4 with several runs (one per observer) on the same axes, as :class:`Figure` specs.
    """
    title = 'noise a = %g: %s' % (noise, ' vs '.join(_obs_name(r) for r in runs))
    failed = ['%s %s' % (r.label, r.failure) for r in runs if getattr(r, 'failure', None)]
    if failed:
        title += '\n' + '; '.join(failed)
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
    out = []
    for key, what, sub, get, truth in specs:
        a, b = [], []
        if truth:
            ref = runs[0]
            if key == 'F1':
                a.append(Line('r', COLOURS['r'], ref.t, ref.r, 'r'))
            else:
                for r, style in zip(runs, ('-', '--', ':')):
                    n = 'x2 (%s run)' % _obs_name(r)
                    a.append(Line(n, COLOURS['truth'], r.t, r.x2, n, 0.6, style))
        for r in runs:
            va, vb = get(r)
            n = _obs_name(r)
            a.append(Line(n, _colour(r), r.t, va, n, 0.85))
            b.append(Line(n, _colour(r), r.t, vb, n, 0.85))
        out.append(Figure(key, '%s %s - %s' % (key, what, title), [
            Panel(sub[0], a, error=key == 'F4'), Panel(sub[1], b, error=True)],
            late=key in ('F2', 'F3')))
    return out


def band_percentiles(v, q):
    """
    ``np.nanpercentile(v, q, axis=1)``, the same numbers, vectorised.

    numpy's nanpercentile goes row by row in Python once any NaN is present (a
    diverged seed), about 0.4 ms a row: 15 s for the bands of one report. Rows
    with the same NaN columns are taken together instead, without those columns.

    Parameters
    ----------
    v : numpy.ndarray
        ``(samples, runs)``.
    q : sequence of float
        Percentiles, 0 to 100.

    Returns
    -------
    numpy.ndarray
        ``(len(q), samples)``; NaN where a row holds only NaN.
    """
    v = np.asarray(v, dtype=float)
    nan = np.isnan(v)
    if not nan.any():
        return np.percentile(v, q, axis=1)
    out = np.full((len(q), v.shape[0]), np.nan)
    patterns, which = np.unique(nan, axis=0, return_inverse=True)
    which = which.reshape(-1)
    for i, pattern in enumerate(patterns):
        if not pattern.all():
            rows = which == i
            out[:, rows] = np.percentile(v[rows][:, ~pattern], q, axis=1)
    return out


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
            lo, p10, med, p90, hi = band_percentiles(v, (0, 10, 50, 90, 100))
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
