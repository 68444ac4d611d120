"""
report.html: the comparison report as one self-contained, interactive page.

The page is report.md rendered to HTML (the same headings, text and tables),
with every figure of a run or an overlay drawn by plotly.js instead of its
PNG. plotly.js is embedded once; nothing is fetched from the network. Each
figure stacks its panels with linked x axes, adds a log-scale |error| row,
and has buttons for the whole run and for the view past the transient
(t >= :data:`rosmotor.analysis.figures.LATE`). Series are decimated to the
minimum and maximum of each pixel column, so peaks (SM's chattering) survive.
"""
import base64
import html
import math
import os
import re
import warnings

import numpy as np

from rosmotor.analysis.figures import envelope, LATE

#: Pixel columns of a figure's plotting area: each keeps its min and max sample.
COLUMNS = 1400
#: plotly dash names of the matplotlib line styles.
_DASH = {'-': 'solid', '--': 'dash', ':': 'dot'}
_ROW_HEIGHT = 210


def _range(values, log=False):
    # The y range of a view: [min, max] of the finite values with a margin.
    v = np.concatenate([np.asarray(x, dtype=float) for x in values]) if values else np.array([])
    v = v[np.isfinite(v)]
    if log:
        v = v[v > 0]
    if not len(v):
        return None
    lo, hi = float(v.min()), float(v.max())
    if log:
        lo, hi = math.log10(lo), math.log10(hi)
    pad = 0.05 * (hi - lo) if hi > lo else (0.5 if log else max(abs(hi), 1e-12) * 0.05)
    return [lo - pad, hi + pad]


def _arr(x):
    # float32 halves the page; 7 digits are more than a pixel needs.
    return np.ascontiguousarray(x, dtype=np.float32)


def _height(rows):
    return _ROW_HEIGHT * rows + 110


def figure_json(spec):
    """
    The plotly figure of a :class:`rosmotor.analysis.figures.Figure`, as JSON text.

    Rows: the figure's panels, then one log-scale row of |error| over every
    error panel's lines. The x axes of the rows are linked. One legend entry per
    line group toggles that group in every row.
    """
    from plotly.subplots import make_subplots
    import plotly.graph_objects as go
    errors = [p for p in spec.panels if p.error]
    titles = [p.title for p in spec.panels]
    if errors:
        titles.append('|error| (log scale): ' + ', '.join(
            re.sub(r'^\([a-z]\) ', '', p.title) for p in errors))
    n = len(titles)
    fig = make_subplots(rows=n, cols=1, shared_xaxes=True, vertical_spacing=0.28 / n,
                        subplot_titles=titles)
    seen = set()
    late = {row: [] for row in range(1, n + 1)}
    t_end = 0.0

    def add(row, ln, v, name, dash=None):
        nonlocal t_end
        tt, vv = envelope(ln.t, v, COLUMNS)
        if len(ln.t):
            t_end = max(t_end, float(ln.t[-1]))
        first = ln.group not in seen
        seen.add(ln.group)
        fig.add_trace(go.Scatter(
            x=_arr(tt), y=_arr(vv), mode='lines', name=name, legendgroup=ln.group,
            showlegend=first,
            line={'color': ln.colour, 'width': 1, 'dash': _DASH.get(dash or ln.dash, 'solid')},
            opacity=ln.alpha, hovertemplate='%{y:.4g}<extra>' + html.escape(name) + '</extra>'),
            row=row, col=1)
        keep = tt >= LATE - 1e-9
        late[row].append(vv[keep])

    for row, p in enumerate(spec.panels, start=1):
        for ln in p.lines:
            add(row, ln, ln.v, ln.label)
    for j, p in enumerate(errors):
        what = re.sub(r'^\([a-z]\) ', '', p.title)
        for ln in p.lines:
            with warnings.catch_warnings():
                warnings.simplefilter('ignore', RuntimeWarning)
                a = np.abs(ln.v)
            # Several error panels share the log row: each keeps its own dash.
            name = '|%s|' % what + (' ' + ln.label if ln.label == ln.group else '')
            add(n, ln, a, name, dash=('-', '--', ':')[j % 3] if len(errors) > 1 else None)
    for row in range(1, n + 1):
        fig.update_yaxes(row=row, col=1, exponentformat='e', showexponent='all')
    if errors:
        fig.update_yaxes(type='log', row=n, col=1)
    fig.update_xaxes(title_text='t [s]', row=n, col=1)
    whole = {'xaxis%s.autorange' % ('' if i == 1 else i): True for i in range(1, n + 1)}
    whole.update({'yaxis%s.autorange' % ('' if i == 1 else i): True for i in range(1, n + 1)})
    buttons = [{'label': 'whole run', 'method': 'relayout', 'args': [whole]}]
    if t_end > LATE:
        view = {'xaxis%s.range' % ('' if i == 1 else i): [LATE, t_end]
                for i in range(1, n + 1)}
        for row in range(1, n + 1):
            r = _range(late[row], log=bool(errors) and row == n)
            if r is not None:
                view['yaxis%s.range' % ('' if row == 1 else row)] = r
        buttons.append({'label': 't >= %g s' % LATE, 'method': 'relayout', 'args': [view]})
    fig.update_layout(
        title={'text': _title(spec.title), 'font': {'size': 14}, 'x': 0.5,
               'xanchor': 'center'},
        height=_height(n), margin={'l': 70, 'r': 20, 't': 80, 'b': 45},
        hovermode='x', template='plotly_white', legend={'groupclick': 'togglegroup'},
        updatemenus=[{'type': 'buttons', 'direction': 'right', 'buttons': buttons,
                      'x': 0.0, 'xanchor': 'left', 'y': 1.0, 'yanchor': 'bottom',
                      'pad': {'b': 30}, 'showactive': True}])
    return fig.to_json()


def _title(text: str) -> str:
    # A figure's title, escaped; its lines (a failed run's mark) as plotly's line breaks.
    return html.escape(text).replace('\n', '<br>')


_CSS = """
body { font-family: sans-serif; margin: 1.5em auto; max-width: 1500px; padding: 0 1em;
       color: #222; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.85em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.5em; }
th { background: #f2f2f2; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
code { background: #f4f4f4; padding: 0 0.2em; }
.figure { border: 1px solid #e3e3e3; margin: 0.8em 0; }
img { max-width: 100%; }
"""

_LOADER = """
(function () {
  // Figures near the window are drawn first, the others one at a time after them, so
  // the page is usable at once and drawing never blocks scrolling for long.
  var started = performance.now();
  var specs = Array.prototype.slice.call(document.querySelectorAll('script.rosmotor-figure'));
  var config = {responsive: true, displaylogo: false, scrollZoom: false};
  var left = specs.length;
  var byTarget = {};
  function draw(s) {
    if (s.rosmotorDrawn) { return; }
    s.rosmotorDrawn = true;
    var div = document.getElementById(s.dataset.target);
    var fig = JSON.parse(s.textContent);
    Plotly.newPlot(div, fig.data, fig.layout, config).then(function () {
      div.dataset.drawn = '1';
      left -= 1;
      if (!document.body.dataset.firstDrawMs) {
        document.body.dataset.firstDrawMs = String(Math.round(performance.now() - started));
      }
      if (left === 0) {
        document.body.dataset.figuresDrawn = String(specs.length);
        document.body.dataset.drawMs = String(Math.round(performance.now() - started));
      }
    });
  }
  specs.forEach(function (s) { byTarget[s.dataset.target] = s; });
  if (window.IntersectionObserver) {
    var seen = new IntersectionObserver(function (entries) {
      entries.forEach(function (e) {
        if (e.isIntersecting) { draw(byTarget[e.target.id]); seen.unobserve(e.target); }
      });
    }, {rootMargin: '600px 0px'});
    specs.forEach(function (s) { seen.observe(document.getElementById(s.dataset.target)); });
  }
  var i = 0;
  function next() {
    while (i < specs.length && specs[i].rosmotorDrawn) { i += 1; }
    if (i < specs.length) { draw(specs[i]); setTimeout(next, 0); }
  }
  if (specs.length === 0) { document.body.dataset.figuresDrawn = '0'; }
  setTimeout(next, 0);
})();
"""


def _inline(text):
    out = html.escape(text, quote=False)
    out = re.sub(r'`([^`]+)`', r'<code>\1</code>', out)
    return re.sub(r'\*\*(.+?)\*\*', r'<strong>\1</strong>', out)


def table_cells(line):
    """
    The cells of one markdown table row (``| a | b |``), stripped; ``\\|`` is a ``|`` in a cell.
    """
    inner = line.strip()[1:-1] if line.strip().endswith('|') else line.strip()[1:]
    return [c.strip().replace('\\|', '|') for c in re.split(r'(?<!\\)\|', inner)]


def _table(lines):
    head = table_cells(lines[0])
    align = ['num' if c.strip().endswith(':') else '' for c in table_cells(lines[1])]
    out = ['<table>', '<thead><tr>%s</tr></thead>' % ''.join(
        '<th>%s</th>' % _inline(c) for c in head), '<tbody>']
    for ln in lines[2:]:
        cells = table_cells(ln)
        out.append('<tr>%s</tr>' % ''.join(
            '<td%s>%s</td>' % (' class="num"' if i < len(align) and align[i] else '',
                               _inline(c)) for i, c in enumerate(cells)))
    out += ['</tbody>', '</table>']
    return out


_IMAGE = re.compile(r'^!\[([^\]]*)\]\(([^)]+)\)$')


def render(md_text, out_dir, interactive):
    """
    The body of report.html from report.md's text.

    Parameters
    ----------
    md_text : str
        The markdown report.
    out_dir : str
        Its directory (image links are relative to it).
    interactive : dict
        ``{relative PNG path: Figure}``: images drawn interactively; any other
        image is embedded as its PNG.

    Returns
    -------
    tuple
        ``(body_html, figures)``: the HTML and the number of interactive figures.
    """
    lines = md_text.split('\n')
    out, para, i, nfig = [], [], 0, 0

    def flush():
        if para:
            out.append('<p>%s</p>' % _inline(' '.join(para)))
            para.clear()
    while i < len(lines):
        ln = lines[i]
        m = _IMAGE.match(ln.strip())
        if not ln.strip():
            flush()
        elif ln.startswith('#'):
            flush()
            level = len(ln) - len(ln.lstrip('#'))
            out.append('<h%d>%s</h%d>' % (level, _inline(ln[level:].strip()), level))
        elif ln.startswith('|') and i + 1 < len(lines) and \
                re.match(r'^\|[-:| ]+\|$', lines[i + 1].strip()):
            flush()
            j = i
            while j < len(lines) and lines[j].startswith('|'):
                j += 1
            out += _table(lines[i:j])
            i = j
            continue
        elif ln.startswith('- '):
            flush()
            items = []
            while i < len(lines) and lines[i].startswith('- '):
                items.append('<li>%s</li>' % _inline(lines[i][2:]))
                i += 1
            out += ['<ul>'] + items + ['</ul>']
            continue
        elif m:
            flush()
            alt, rel = m.groups()
            spec = interactive.get(rel)
            if spec is not None:
                nfig += 1
                fid = 'fig-%d' % nfig
                data = figure_json(spec).replace('</', '<\\/')
                height = _height(len(spec.panels) + any(p.error for p in spec.panels))
                out.append('<div class="figure" id="%s" data-key="%s" style="height: %dpx">'
                           '</div>' % (fid, html.escape(spec.key), height))
                out.append('<script type="application/json" class="rosmotor-figure" '
                           'data-target="%s">%s</script>' % (fid, data))
            else:
                with open(os.path.join(out_dir, rel), 'rb') as f:
                    b64 = base64.b64encode(f.read()).decode('ascii')
                out.append('<p><img alt="%s" src="data:image/png;base64,%s"></p>'
                           % (html.escape(alt), b64))
        else:
            para.append(ln.strip())
        i += 1
    flush()
    return '\n'.join(out), nfig


def write_report(md_text, out_dir, interactive, path, title):
    """
    Write report.html: ``md_text`` rendered, the figures interactive, plotly.js embedded once.

    The file is written beside ``path`` first and renamed, so it is never left half written.

    Returns
    -------
    str
        ``path``.
    """
    from plotly.offline import get_plotlyjs
    body, _ = render(md_text, out_dir, interactive)
    page = '\n'.join([
        '<!DOCTYPE html>', '<html lang="en">', '<head>', '<meta charset="utf-8">',
        '<title>%s</title>' % html.escape(title), '<style>%s</style>' % _CSS,
        # plotly.js, once; the page loads nothing else.
        '<script>%s</script>' % get_plotlyjs(), '</head>', '<body>', body,
        '<script>%s</script>' % _LOADER, '</body>', '</html>', ''])
    part = path + '.part'
    try:
        with open(part, 'w', encoding='utf-8') as f:
            f.write(page)
        os.replace(part, path)
    finally:
        if os.path.exists(part):
            os.remove(part)
    return path
