"""
Progress of a run in ticks: a tqdm bar on a terminal, plain lines elsewhere.

Off a terminal (CI, ``> log``) a redrawn bar would fill the log with carriage
returns, so one plain line is printed every few seconds and a summary at the end.
"""
import sys
import time
from typing import Optional, Sequence, TextIO, Tuple

from tqdm import tqdm

LINE_PERIOD_S = 5.0


def _isatty(stream: TextIO) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


class TickProgress:
    """
    Progress of ``total`` ticks of ``dt`` simulated seconds each.

    Call it with the ticks done so far (and the total); ``final=True``, or
    reaching the total, ends the display with a summary.

    Parameters
    ----------
    stream : file
        Where the display goes (default stderr).
    dt : float
        Simulated seconds per tick.
    label : str
        What is running (``launch``, ``reference``, ...).
    """

    def __init__(self, stream: Optional[TextIO] = None, dt: float = 1e-3, label: str = 'sim'):
        self.stream = stream if stream is not None else sys.stderr
        self.dt, self.label = dt, label
        self.start = time.monotonic()
        self.last_line = self.start
        self.done = 0
        self.closed = False
        self._bar: Optional[tqdm] = None
        self._tty = _isatty(self.stream)

    def _text(self, done: int, total: int) -> str:
        wall = max(time.monotonic() - self.start, 1e-9)
        rate = done / wall
        eta = (total - done) / rate if rate > 0 else float('inf')
        return ('%s t = %.3f / %.3f s, %.0f ticks/s, RTF %.2f, ETA %.0f s'
                % (self.label, done * self.dt, total * self.dt, rate, rate * self.dt, eta))

    def __call__(self, done: int, total: int, final: bool = False) -> None:
        """
        Show ``done`` of ``total`` ticks.
        """
        if self.closed:
            return
        final = final or done >= total
        if self._tty:
            bar = self._bar
            if bar is None:
                bar = self._bar = tqdm(total=total, desc=self.label, unit='tick',
                                       file=self.stream, mininterval=0.5, dynamic_ncols=True,
                                       leave=True)
            if done > self.done:
                bar.set_postfix_str('t=%.3f s, RTF %.2f' % (
                    done * self.dt, bar.format_dict['rate'] * self.dt
                    if bar.format_dict.get('rate') else 0.0), refresh=False)
                bar.update(done - self.done)
            self.done = done
            if final:
                bar.close()
                self.closed = True
            return
        self.done = done
        now = time.monotonic()
        if final:
            wall = now - self.start
            self.stream.write('%s: %d of %d ticks (%.3f s simulated) in %.1f s wall, '
                              '%.0f ticks/s\n' % (self.label, done, total, done * self.dt, wall,
                                                  done / max(wall, 1e-9)))
            self.stream.flush()
            self.closed = True
        elif now - self.last_line >= LINE_PERIOD_S:
            self.last_line = now
            self.stream.write(self._text(done, total) + '\n')
            self.stream.flush()


class RunsProgress:
    """
    Progress of several runs at once (the paper's graph runs): one line every few seconds.

    Parameters
    ----------
    stream : file
        Where the lines go.
    label : str
        What is running (``paper``, ...).
    period : float
        Seconds between lines.
    """

    def __init__(self, stream: Optional[TextIO] = None, label: str = 'runs',
                 period: float = LINE_PERIOD_S):
        self.stream = stream if stream is not None else sys.stderr
        self.label, self.period = label, period
        self.last_line = time.monotonic()

    def due(self) -> bool:
        """
        Whether a line is due (call :meth:`__call__` then).
        """
        return time.monotonic() - self.last_line >= self.period

    def __call__(self, running: Sequence[Tuple[str, int, int, float]], finished: int,
                 total: int) -> None:
        """
        Show ``running``: ``[(name, ticks done, ticks, dt), ...]``.

        ``finished`` of ``total`` runs have ended.
        """
        self.last_line = time.monotonic()
        if not running:
            return
        parts = ['%s t = %.1f / %.1f s' % (name, done * dt, n * dt)
                 for name, done, n, dt in running]
        self.stream.write('%s: %s (%d of %d runs done)\n'
                          % (self.label, ', '.join(parts), finished, total))
        self.stream.flush()
