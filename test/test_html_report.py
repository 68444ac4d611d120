"""
report.html in a real browser: headless Debian chromium, driven through /usr/bin/chromedriver.

The paper-style report of short reference runs is opened offline (every host
name resolves to nothing, so a fetch from the network would fail and show as
a console error). The test checks that nothing logs an error, that every
figure draws, that a drag zooms every linked axis, that a legend click hides
an observer, and that the page's tables are report.md's. It keeps a
screenshot in its tmp_path.

Run as a script, it measures a report: ``python test/test_html_report.py
REPORT.html`` prints the file size and the time until every figure is drawn.
"""
import os
import re
import sys
import time

import numpy as np
import pytest

CHROMIUM = '/usr/bin/chromium'
CHROMEDRIVER = '/usr/bin/chromedriver'
DURATION = 12.0


def _missing():
    return [p for p in (CHROMIUM, CHROMEDRIVER) if not os.access(p, os.X_OK)]


def start_browser(width=1400, height=1000):
    """
    Headless chromium through the system chromedriver (selenium never downloads a driver).
    """
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in ('--headless=new', '--no-sandbox', '--disable-gpu', '--disable-dev-shm-usage',
                 '--window-size=%d,%d' % (width, height),
                 # Offline: a page that fetched anything would log a failed load.
                 '--host-resolver-rules=MAP * ~NOTFOUND', '--no-first-run',
                 '--disable-background-networking', '--disable-extensions'):
        opts.add_argument(flag)
    opts.set_capability('goog:loggingPrefs', {'browser': 'ALL'})
    return webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=opts)


def open_report(driver, path, timeout=120):
    """
    Load ``path`` and wait until every figure has drawn; returns seconds from request to drawn.
    """
    t0 = time.monotonic()
    driver.get('file://' + os.path.abspath(path))
    wait_for(lambda: driver.execute_script(
        'return document.body && document.body.dataset.figuresDrawn'), timeout)
    return time.monotonic() - t0


def wait_for(get, timeout=10.0):
    """
    Poll ``get()`` until it returns something other than None; returns it.
    """
    t0 = time.monotonic()
    while True:
        v = get()
        if v is not None:
            return v
        assert time.monotonic() - t0 < timeout, 'nothing changed within %g s' % timeout
        time.sleep(0.05)


def click(driver, element):
    """
    Scroll ``element`` to the middle of the window, then click it.
    """
    driver.execute_script("arguments[0].scrollIntoView({block: 'center'})", element)
    element.click()


def md_tables(text):
    """
    report.md's tables as lists of rows of cell texts, markup removed; the test's own parser.
    """
    tables, cur = [], None
    for line in text.split('\n'):
        if line.startswith('|'):
            if cur is None:
                cur = []
                tables.append(cur)
            cells = [c.strip().replace('\\|', '|')
                     for c in re.split(r'(?<!\\)\|', line.strip()[1:-1])]
            if all(re.fullmatch(r':?-+:?', c) for c in cells):
                continue
            cur.append([re.sub(r'\*\*|`', '', c) for c in cells])
        else:
            cur = None
    return tables


@pytest.fixture(scope='module')
def browser():
    """
    The browser; missing chromium fails where the suite can install it (root, CI).
    """
    missing = _missing()
    if missing:
        text = ('%s missing: ./scripts/test installs Debian\'s chromium and chromium-driver '
                'when it runs as root' % ', '.join(missing))
        if os.geteuid() == 0 or os.environ.get('CI'):
            pytest.fail(text)
        pytest.skip(text)
    driver = start_browser()
    yield driver
    driver.quit()


@pytest.fixture(scope='module')
def report(tmp_path_factory):
    """
    The paper report of six 12 s reference runs, with the batch section (2 seeds).
    """
    from rosmotor.analysis.report import paper_report
    out = tmp_path_factory.mktemp('html') / 'paper'
    paper_report(None, str(out), reference=True, overrides=[('sim_clock.duration', DURATION)],
                 seeds=2, extras_duration=3.0)
    return out


@pytest.fixture(scope='module')
def page(browser, report):
    """
    report.html opened, every figure drawn; the browser's log so far.
    """
    open_report(browser, str(report / 'report.html'))
    return browser, browser.get_log('browser')


def _layout(driver, fid, key):
    return driver.execute_script(
        'var l = document.getElementById(arguments[0])._fullLayout[arguments[1]];'
        'return {range: l.range.slice(), type: l.type};', fid, key)


def _overlay(driver, key):
    # The first overlay figure KEY (observers on the same axes), scrolled into view.
    from selenium.webdriver.common.by import By
    fid = driver.execute_script(
        "var d = document.querySelectorAll('div.figure[data-key=' + arguments[0] + ']');"
        "for (var i = 0; i < d.length; i++) {"
        "  if (d[i].layout.title.text.indexOf(' vs ') >= 0) return d[i].id; }", key)
    assert fid is not None
    div = driver.find_element(By.ID, fid)
    driver.execute_script('arguments[0].scrollIntoView()', div)
    return fid, div


def _axes(driver, fid):
    return driver.execute_script(
        'var l = document.getElementById(arguments[0])._fullLayout;'
        'return Object.keys(l).filter(function (k) { return /^[xy]axis[0-9]*$/.test(k); })'
        '.sort();', fid)


@pytest.mark.timeout(900)
def test_no_console_errors_and_nothing_fetched(page, report):
    """The browser logs no error or warning, and the page loaded no resource at all."""
    driver, log = page
    bad = [e for e in log if e['level'] in ('SEVERE', 'WARNING')]
    assert bad == []
    assert driver.execute_script(
        "return performance.getEntriesByType('resource').length") == 0
    text = (report / 'report.html').read_text()
    # plotly.js once, and no script or stylesheet from elsewhere.
    assert len(re.findall(r'<script>', text)) == 2
    assert not re.search(r'<(script|link|img)[^>]+(src|href)="(https?:)?//', text)


@pytest.mark.timeout(900)
def test_every_figure_draws(page, report):
    """Each run's F1-F4 and each overlay's are drawn, each with its lines and a log row."""
    driver, _ = page
    figs = driver.execute_script(
        "return Array.prototype.map.call(document.querySelectorAll('div.figure'), function (d) {"
        "  return {id: d.id, key: d.dataset.key, drawn: d.dataset.drawn,"
        "          lines: d.querySelectorAll('g.trace.scatter path.js-line').length,"
        "          traces: d.data ? d.data.length : 0,"
        "          log: Object.keys(d._fullLayout || {}).filter(function (k) {"
        "            return /^yaxis/.test(k) && d._fullLayout[k].type === 'log'; }).length};"
        "});")
    # Six runs, and the overlays of the two noise levels.
    assert len(figs) == 6 * 4 + 2 * 4
    assert int(driver.execute_script('return document.body.dataset.figuresDrawn')) == len(figs)
    assert sorted(f['key'] for f in figs) == sorted(['F1', 'F2', 'F3', 'F4'] * 8)
    for f in figs:
        assert f['drawn'] == '1', f
        assert f['lines'] == f['traces'] > 0, f
        assert f['log'] == 1, f
    # The PNGs stay for report.md; report.html embeds only the Monte-Carlo bands'.
    html = (report / 'report.html').read_text()
    assert html.count('<img alt=') == html.count('src="data:image/png;base64,') - 1 == len(
        [f for f in os.listdir(report / 'figures') if f.startswith('mc-')]) == 8
    assert 'figures/' not in re.sub(r'<script.*?</script>', '', html, flags=re.S)


@pytest.mark.timeout(900)
def test_a_drag_zooms_every_linked_x_axis(page):
    """A mouse drag over the top row narrows its x range, and every row of the figure follows."""
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    driver, _ = page
    fid = 'fig-1'
    div = driver.find_element(By.ID, fid)
    driver.execute_script('arguments[0].scrollIntoView()', div)
    xs = [k for k in _axes(driver, fid) if k.startswith('xaxis')]
    assert len(xs) >= 3
    before = {k: _layout(driver, fid, k)['range'] for k in xs}
    assert len({tuple(r) for r in before.values()}) == 1
    drag = div.find_element(By.CSS_SELECTOR, 'g.draglayer .xy rect.nsewdrag, '
                            'g.draglayer .xy .nsewdrag')
    w = drag.size['width']
    ActionChains(driver).move_to_element_with_offset(drag, int(-w * 0.3), 0).click_and_hold() \
        .move_by_offset(int(w * 0.25), 5).move_by_offset(int(w * 0.05), 5).release().perform()
    after = {k: _layout(driver, fid, k)['range'] for k in xs}
    lo, hi = before['xaxis']
    new = after['xaxis']
    assert lo < new[0] < new[1] < hi
    assert new[1] - new[0] < 0.5 * (hi - lo)
    assert all(r == new for r in after.values()), after
    # The 'whole run' button goes back.
    whole = [b for b in div.find_elements(By.CSS_SELECTOR, 'g.updatemenu-button')
             if b.text == 'whole run']
    whole[0].click()
    assert _layout(driver, fid, 'xaxis')['range'] == pytest.approx(before['xaxis'])


@pytest.mark.timeout(900)
def test_the_late_view_starts_at_10_s_with_its_own_y_range(page):
    """The 't >= 10 s' button sets every x axis to [10, end] and narrows the error row's y."""
    from selenium.webdriver.common.by import By
    driver, _ = page
    # An overlay's F2: I&I, SM and the EKF, where the transient sets the y axis.
    fid, div = _overlay(driver, 'F2')
    ys = [k for k in _axes(driver, fid) if k.startswith('yaxis')]
    before = {k: _layout(driver, fid, k)['range'] for k in ys}
    button = [b for b in div.find_elements(By.CSS_SELECTOR, 'g.updatemenu-button')
              if b.text.startswith('t >=')]
    assert len(button) == 1
    button[0].click()
    xr = _layout(driver, fid, 'xaxis')['range']
    assert xr[0] == pytest.approx(10.0)
    assert xr[1] == pytest.approx(DURATION, abs=0.01)
    err = _layout(driver, fid, 'yaxis2')['range']
    # The observer error past the transient spans far less than over the whole run.
    assert err[1] - err[0] < 0.5 * (before['yaxis2'][1] - before['yaxis2'][0])


@pytest.mark.timeout(900)
def test_a_legend_click_hides_an_observer_in_every_row(page):
    """Clicking an observer's legend entry hides each of its traces; a second click shows them."""
    from selenium.webdriver.common.by import By
    driver, _ = page
    fid, div = _overlay(driver, 'F1')
    items = div.find_elements(By.CSS_SELECTOR, 'g.legend g.traces')
    names = [i.text for i in items]
    assert 'I&I' in names, names
    group = driver.execute_script(
        "return document.getElementById(arguments[0]).data.filter(function (t) {"
        "  return t.legendgroup === 'I&I'; }).length", fid)
    assert group == 3  # x1, r - x1 and |r - x1|

    def visible():
        return driver.execute_script(
            "return document.getElementById(arguments[0]).data.map(function (t) {"
            "  return [t.legendgroup, t.visible === undefined ? true : t.visible]; })", fid)
    shown = visible()
    click(driver, items[names.index('I&I')].find_element(By.CSS_SELECTOR, 'rect.legendtoggle'))
    # plotly acts on a single click once its double-click delay has passed.
    state = wait_for(lambda: (lambda s: s if s != shown else None)(visible()))
    assert [v for g, v in state if g == 'I&I'] == ['legendonly'] * 3
    assert all(v is True for g, v in state if g != 'I&I')
    items = div.find_elements(By.CSS_SELECTOR, 'g.legend g.traces')
    click(driver, items[names.index('I&I')].find_element(By.CSS_SELECTOR, 'rect.legendtoggle'))
    assert wait_for(lambda: all(v is True for _, v in visible()) or None)


@pytest.mark.timeout(900)
def test_the_tables_are_those_of_report_md(page, report, tmp_path):
    """Every table of the page has report.md's cells, in order: metrics, claims, EKF, batch."""
    driver, _ = page
    md = (report / 'report.md').read_text()
    want = md_tables(md)
    got = driver.execute_script(
        "return Array.prototype.map.call(document.querySelectorAll('table'), function (t) {"
        "  return Array.prototype.map.call(t.querySelectorAll('tr'), function (r) {"
        "    return Array.prototype.map.call(r.children, function (c) {"
        "      return c.textContent.trim(); }); }); });")
    assert len(want) >= 3  # metrics, claims, batch
    # A '|' inside a cell (|th1 - theta1|) is escaped, so every row has the header's cells.
    for table in want:
        assert all(len(row) == len(table[0]) for row in table), table
    assert any('|th1 - theta1|' in c for table in want for row in table for c in row)
    assert got == want
    for heading in ('## Metrics', "## The paper's claims", '## Beyond the paper',
                    '## The EKF against I&I and SM'):
        assert heading in md
        level = len(heading.split()[0])
        text = heading[level + 1:]
        assert driver.execute_script(
            "var want = arguments[0];"
            "return Array.prototype.some.call(document.querySelectorAll('h%d'), function (h) {"
            "  return h.textContent.indexOf(want) === 0; })" % level, text)
    driver.execute_script('window.scrollTo(0, 0)')
    shot = tmp_path / 'report.png'
    assert driver.save_screenshot(str(shot))
    with open(shot, 'rb') as f:
        assert f.read(8) == b'\x89PNG\r\n\x1a\n'
    print('screenshot: %s' % shot)


def test_decimation_keeps_one_tick_peaks():
    """Min/max per column keeps a one-tick spike and real samples in time order; a stride not."""
    from rosmotor.analysis.figures import envelope
    t = np.arange(150000) * 1e-3
    v = 1e-3 * np.sin(t)
    v[77777] = 0.5    # one tick of chattering
    v[123457] = -0.25
    v[5000] = np.nan  # never turned into a number
    tt, vv = envelope(t, v, 1400)
    assert len(tt) <= 2 * 1400
    assert np.all(np.diff(tt) > 0)
    assert 0.5 in vv and -0.25 in vv
    assert tt[list(vv).index(0.5)] == t[77777]
    i = np.searchsorted(t, tt)
    assert np.array_equal(t[i], tt)
    assert np.array_equal(v[i], vv, equal_nan=True)
    assert np.nanmax(v[::len(t) // 1400]) < 0.01  # what a stride would draw
    short_t, short_v = envelope(t[:100], v[:100], 1400)
    assert np.array_equal(short_v, v[:100])


def main(argv):
    """
    ``python test/test_html_report.py REPORT.html [N]``: size and load time (median of N).
    """
    path = argv[1]
    n = int(argv[2]) if len(argv) > 2 else 3
    driver = start_browser()
    try:
        times, draws, firsts, ready = [], [], [], []
        for _ in range(n):
            times.append(open_report(driver, path))
            draws.append(int(driver.execute_script('return document.body.dataset.drawMs')))
            firsts.append(int(driver.execute_script(
                'return document.body.dataset.firstDrawMs')))
            ready.append(driver.execute_script(
                "var n = performance.getEntriesByType('navigation')[0];"
                "return n.domContentLoadedEventEnd - n.startTime;"))
            log = [e for e in driver.get_log('browser') if e['level'] in ('SEVERE', 'WARNING')]
            assert not log, log
        figs = driver.execute_script('return document.body.dataset.figuresDrawn')
    finally:
        driver.quit()
    for v in (times, draws, firsts, ready):
        v.sort()
    print('%s: %.1f MB, %s figures; medians of %d loads: page ready (parsed, plotly.js run) '
          '%.2f s, first figure drawn %.2f s after that, every figure %.2f s after that; '
          'request to every figure drawn %.2f s (min %.2f, max %.2f)'
          % (path, os.path.getsize(path) / 1e6, figs, n, ready[n // 2] / 1000.0,
             firsts[n // 2] / 1000.0, draws[n // 2] / 1000.0, times[n // 2], times[0],
             times[-1]))
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv))
