"""
Refuse, before tick 0, a run whose bag cannot fit on its disk.

A bag's size is bounded from below by what no compression removes: the MCAP
message index, 16 bytes (log time and offset) for every message, written
uncompressed after each chunk. That is most of a bag (about 144 of 250 bytes a
tick for two observers), so a run refused here would surely have filled the disk;
one that passes may still meet a full disk, which stops it with one line and
keeps every tick written.
"""
import os
from typing import Any, Dict, Sequence, Tuple

from rosmotor.cli.common import UsageError
from rosmotor.config import ticks
from rosmotor.wire import msgs
from rosmotor.wire.bag import EXIT_DISK

#: Bytes of the MCAP message index per message (log time and offset).
INDEX_BYTES = 16


class NoRoom(UsageError):
    """
    The bags of a run cannot fit on their disk (the exit code of a full disk).
    """

    exit_code = EXIT_DISK


def bag_bytes_at_least(cfg: Dict[str, Any]) -> int:
    """
    A lower bound of the size [bytes] of the bag of run ``cfg``.
    """
    lockstep = sum(t.lockstep for t in msgs.topics(cfg['controller']['observers']))
    return ticks(cfg) * lockstep * INDEX_BYTES


def _free_bytes(path: str) -> Tuple[int, str]:
    # The free space of the existing directory nearest to ``path``.
    d = os.path.dirname(os.path.abspath(path))
    while not os.path.isdir(d):
        d = os.path.dirname(d)
    st = os.statvfs(d)
    return st.f_bavail * st.f_frsize, d


def _size(n: float) -> str:
    for unit in ('bytes', 'kB', 'MB', 'GB', 'TB'):
        if n < 1000.0:
            return ('%.0f %s' if unit == 'bytes' else '%.3g %s') % (n, unit)
        n /= 1000.0
    return '%.3g PB' % n


def check_room(runs: Sequence[Tuple[Dict[str, Any], str]]) -> None:
    """
    Refuse runs whose bags cannot fit together on the disk that is to hold them.

    Parameters
    ----------
    runs : list of (dict, str)
        ``(configuration, bag path)`` of each run to be recorded.

    Raises
    ------
    NoRoom
        Naming the duration, the least size of the bags and the free space.
    """
    need: Dict[str, Any] = {}
    for cfg, bag in runs:
        free, where = _free_bytes(bag)
        total, _, durations = need.get(where, (0, free, set()))
        durations.add(cfg['sim_clock']['duration'])
        need[where] = (total + bag_bytes_at_least(cfg), free, durations)
    for where, (total, free, durations) in need.items():
        if total > free:
            n = len(runs)
            raise NoRoom(
                'sim_clock.duration %s s (--duration): %s would take at least %s for %.3g ticks, '
                'and %s has %s free; give a shorter duration, or a --bag on a larger disk'
                % (', '.join('%g' % d for d in sorted(durations)),
                   'the bag' if n == 1 else 'the %d bags' % n, _size(total),
                   float(sum(ticks(c) for c, _ in runs)), where, _size(free)))
