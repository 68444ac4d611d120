"""
The progress display: a tqdm bar on a terminal, plain lines off it (CI, ``> log``).
"""
import io

import pytest

from rosmotor import progress


class _Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


@pytest.mark.timeout(30)
def test_off_a_terminal_one_plain_line_every_few_seconds_and_a_summary(monkeypatch):
    clock = _Clock()
    monkeypatch.setattr(progress.time, 'monotonic', clock)
    out = io.StringIO()
    show = progress.TickProgress(out, 1e-3, 'launch')
    for k in range(0, 40001, 100):       # 40 s simulated in 20 s of wall time
        clock.t = 100.0 + k / 2000.0
        show(k, 40000)
    text = out.getvalue()
    assert '\r' not in text
    lines = text.splitlines()
    # One line at 5, 10 and 15 s of wall time; at 20 s the run ends with the summary.
    assert progress.LINE_PERIOD_S == 5.0
    assert len(lines) == 4, lines
    assert lines[0].startswith('launch t = ') and 'ticks/s' in lines[0]
    assert lines[-1] == ('launch: 40000 of 40000 ticks (40.000 s simulated) in 20.0 s wall, '
                         '2000 ticks/s')
    show(40000, 40000, final=True)   # nothing after the summary
    assert out.getvalue() == text


@pytest.mark.timeout(30)
def test_on_a_terminal_a_bar_that_ends_with_its_line():
    class Tty(io.StringIO):
        def isatty(self):
            return True
    out = Tty()
    show = progress.TickProgress(out, 1e-3, 'reference')
    for k in (0, 500, 1000):
        show(k, 1000)
    text = out.getvalue()
    assert '\r' in text and 'reference' in text and '1000/1000' in text
    assert text.endswith('\n')
